"""The bus-free `Replay` both runners drive: its admission, lock-step critic wait, asynchronous
refills scored by worker threads, and the order parked minibatches go out in."""

from __future__ import annotations

import time

import numpy as np
import pytest
from test_replay_service import K, T, _episodes

from bher.common.bus.messages import InsertRequest
from bher.common.config.settings import build_config, with_derived
from bher.common.envs.registry import make_env
from bher.common.nets.policy import make_critic
from bher.common.types import EnvSpec
from bher.replay.admission import Parked, Parking
from bher.replay.replay import Admit, Replay


def _replay(tolerance: float, workers: int = 0) -> tuple[Replay, EnvSpec]:
    env = make_env("Point2DLargeEnv")
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u, T)
    cfg = with_derived(build_config("Point2DLargeEnv", overrides={
        "agent": {"heads": K}, "n_batches": 2, "random_init": 0}), T)
    return Replay(cfg, spec, env.compute_reward, tolerance=tolerance,
                  scorer_workers=workers), spec


def _req(spec: EnvSpec, seq: int, version: int = 0) -> InsertRequest:
    return InsertRequest("a", "i", seq, list(range(K)), _episodes(spec, K, seq), version)


def test_admission_says_what_an_insert_gets() -> None:
    replay, spec = _replay(0.0)
    first = _req(spec, 0)
    assert replay.admit(first) is Admit.STORE
    replay.store(first)
    assert replay.admit(first) is Admit.DUPLICATE  # a resend
    assert replay.admit(_req(spec, 1)) is Admit.LATER  # lock-step: the learner owes a cycle
    assert replay.limiter.inserted == K


def test_a_lock_step_refill_waits_for_the_critic_of_its_round() -> None:
    replay, spec = _replay(0.0)
    critic = make_critic(spec, replay.cfg.agent).state_dict()
    replay.store(_req(spec, 0))  # cycle 1's round, played with version 0
    assert replay.awaits_critic() and replay.sample(K, 4) is None and replay.core.her.size == 0
    replay.offer_critic(critic, 0)
    assert not replay.awaits_critic() and replay.core.her.size == replay.cfg.refill()
    for _ in range(replay.cfg.n_batches):
        assert replay.sample(K, 4) is not None
    assert replay.sample(K, 4) is None  # the cycle's minibatches are drawn
    replay.store(_req(spec, 1, 1))  # cycle 2, played with version 1: waits for critic 1
    replay.offer_critic(critic, 0)
    assert replay.awaits_critic()
    replay.offer_critic(critic, 1)
    assert replay.sample(K, 4) is not None


@pytest.mark.parametrize("workers", [1, 2])
def test_asynchronous_refills_are_scored_beside_and_swapped_in_whole(workers: int) -> None:
    replay, spec = _replay(1e9, workers)
    inline, _ = _replay(1e9, 0)
    inline.scorer.critic.load_state_dict(replay.scorer.critic.state_dict())  # one random critic
    try:
        for seq in range(3):
            replay.store(_req(spec, seq))
            inline.store(_req(spec, seq))
        assert replay.sample(K, 4) is None  # B_h empty: the first refill is being scored
        state = replay.state_dict()  # a checkpoint now: the refill counts as still owed
        assert state["core"]["refill_due"] == pytest.approx(3 * replay.cfg.refill())
        assert replay.core.refill_due == pytest.approx(0.0) and replay.refiller.busy
        assert replay.poll(wait=True) and replay.core.her.size == replay.cfg.refill()
        assert replay.sample(K, 4) is not None and replay.refills == 1
        assert inline.sample(K, 4) is not None
        if workers == 1:  # one slice: the same draws, scored by a thread or inline, same B_h
            np.testing.assert_array_equal(replay.core.her.variance, inline.core.her.variance)
            np.testing.assert_array_equal(replay.core.her.o, inline.core.her.o)
        else:  # a slice per thread: other draws, of the same size
            assert replay.core.her.size == inline.core.her.size
        # one more cycle under the same critic: no refill until the next critic version
        replay.store(_req(spec, 3))
        assert replay.sample(K, 4) is not None and not replay.refiller.busy
        replay.offer_critic(make_critic(spec, replay.cfg.agent).state_dict(), 1)
        assert replay.sample(K, 4) is not None  # from the B_h there is, while scoring
        deadline = time.monotonic() + 10
        while not replay.poll() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert replay.refills == 2 and replay.refilled_version == 1
    finally:
        replay.close()


def test_parked_minibatches_go_out_in_the_order_they_were_asked_for() -> None:
    """[s1, i1, s2]: i1 makes sampling possible; s2 must not go out before s1."""
    parking = Parking(10, park_s=60.0)
    now = time.monotonic()
    for kind, name in (("sample", "s1"), ("insert", "i1"), ("sample", "s2")):
        parking.park(Parked(kind, None, name, now))
    served: list[str] = []
    state = {"open": False}

    def serve(p: Parked) -> bool:
        if p.kind == "insert":
            state["open"] = True
        elif not state["open"]:
            return False
        served.append(p.req)
        return True

    assert parking.retry(serve) == [] and served == ["i1", "s1", "s2"]
    assert parking.holds("sample") is False


def test_a_retry_stopped_at_its_deadline_keeps_the_rest_parked_in_order(monkeypatch) -> None:
    """[s1, i1, s2, i2]: s1 cannot go yet, i1 is served, then the deadline passes. The next
    retry must still see s1 before s2 (none overtakes an older minibatch request) and i2."""
    parking = Parking(10, park_s=60.0)
    now = time.monotonic()
    for kind, name in (("sample", "s1"), ("insert", "i1"), ("sample", "s2"),
                       ("insert", "i2")):
        parking.park(Parked(kind, None, name, now))
    served: list[str] = []
    clock = {"deadline_passed": False, "open": False}

    def serve(p: Parked) -> bool:
        if p.kind == "sample" and not clock["open"]:
            return False
        served.append(p.req)
        clock["deadline_passed"] = True  # the first item served uses the turn up
        return True

    real = time.monotonic
    with monkeypatch.context() as m:  # a clock past the deadline once the first is served
        m.setattr(time, "monotonic",
                  lambda: real() + (3600.0 if clock["deadline_passed"] else 0.0))
        assert parking.retry(serve, deadline=real() + 60.0) == []
    assert served == ["i1"] and parking.cut_short and len(parking) == 3
    clock["open"] = True
    assert parking.retry(serve) == [] and served == ["i1", "s1", "s2", "i2"]
    assert not parking.cut_short and len(parking) == 0


def test_a_checkpoint_of_live_b_o_restores_exactly_once_the_log_is_replayed(tmp_path) -> None:
    """The background checkpoint writes B_o's arrays as they live: inserts stored while it is
    written overwrite slots (here the ring wraps) that replaying the log past the checkpoint
    writes again, so the restore equals the replay that kept going; everything else in the
    checkpoint is a copy taken when it began."""
    from bher.common.types import Transitions
    from bher.replay import snapshot
    from bher.replay.service import _detached

    def small() -> tuple[Replay, EnvSpec]:
        env = make_env("Point2DLargeEnv")
        spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u, T)
        cfg = with_derived(build_config("Point2DLargeEnv", overrides={
            "agent": {"heads": K}, "n_batches": 2, "random_init": 0,
            "replay": {"buffer_size": 5 * T}}), T)  # B_o: 5 episodes, wrapping
        return Replay(cfg, spec, env.compute_reward, tolerance=1e9), spec

    live, spec = small()
    for seq in range(4):
        live.store(_req(spec, seq))
    live.core.refill(lambda tr: np.abs(tr.o[:, 0]).astype(np.float64))  # B_h not empty
    state = _detached(live.state_dict())  # the checkpoint begins: B_o as it lives
    her_then = {k: np.array(v, copy=True) for k, v in state["core"]["her"].items()
                if isinstance(v, np.ndarray)}
    her = live.core.her  # a push in place (not a whole refill): copy-on-write
    part = Transitions(*(np.array(a[:7]) for a in (her.o, her.g, her.u, her.r, her.o2,
                                                   her.relabeled)))
    her.push(part, np.full(7, 9.0))
    for k, v in her_then.items():  # what the writer reads of B_h is still the checkpoint's
        np.testing.assert_array_equal(state["core"]["her"][k], v)
    later = [_req(spec, seq) for seq in range(4, 7)]  # in the log past the checkpoint
    for req in later:
        live.store(req)  # overwrites slots the writer may not have read yet
    snapshot.save(tmp_path / "replay.npz", state)  # the writer reads the slots only now
    restored, _ = small()
    restored.load_state_dict(snapshot.load(tmp_path / "replay.npz"))
    for req in later:
        restored.store(req)  # the restore replays the log
    a, b = live.core, restored.core
    assert (a.original.size, a.original.next) == (b.original.size, b.original.next)
    for name in ("o", "ag", "g", "u"):
        np.testing.assert_array_equal(getattr(a.original, name), getattr(b.original, name))
    for x, y in ((a.o_stats, b.o_stats), (a.g_stats, b.g_stats)):
        np.testing.assert_array_equal(x.sum, y.sum)
        assert x.count == y.count
    assert a.inserted == b.inserted and len(a.coverage) == len(b.coverage)
    assert live.limiter.inserted == restored.limiter.inserted


def test_a_refill_is_drawn_in_slices_and_every_slice_scored_by_the_refill_s_critic(
        monkeypatch) -> None:
    """The serve thread draws a refill a slice at a time (`poll` each turn of its loop, never
    inside a minibatch request); the scorers score every slice with the critic the refill
    began with; B_h takes the whole."""
    import bher.replay.replay as replay_module
    from bher.common.types import Transitions

    monkeypatch.setattr(replay_module, "CHUNK", 7)
    replay, spec = _replay(1e9, 2)
    try:
        for seq in range(2):
            replay.store(_req(spec, seq))
        # the request begins the refill and draws nothing of it: every slice is the loop's
        assert replay.sample(K, 4) is None and replay.drawing
        assert replay.refiller.wanted == replay.cfg.refill()
        slices = 0
        while replay.drawing:
            replay.poll()
            slices += 1
        n = replay.cfg.refill()
        assert slices == -(-n // 7)
        # a newer critic arriving now does not change what the refill is scored with
        before = {k: v.clone() for k, v in replay.scorer.critic.state_dict().items()}
        other = make_critic(spec, replay.cfg.agent).state_dict()
        replay.offer_critic(other, 1)
        assert replay.poll(wait=True) and replay.core.her.size == n
        her = replay.core.her
        replay.scorer.load(before, 0)
        want = replay.scorer(Transitions(her.o, her.g, her.u, her.r, her.o2, her.relabeled))
        np.testing.assert_allclose(her.variance, want, rtol=1e-4, atol=1e-9)  # float32 sums
        assert replay.refilled_version == -1  # begun under the random critic
    finally:
        replay.close()


def test_two_processes_under_one_actor_id_are_a_warning_a_restart_is_not(caplog) -> None:
    import logging

    replay, spec = _replay(1e9)

    def insert(actor: str, instance: str, seq: int) -> None:
        replay.store(InsertRequest(actor, instance, seq, list(range(K)),
                                   _episodes(spec, K, seq), 0))

    with caplog.at_level(logging.WARNING, logger="bher.replay"):
        insert("h0-1.a", "first", 0)
        insert("h0-1.a", "restarted", 0)  # a restart: a new instance, the old one gone
        insert("h0-1.a", "restarted", 1)
        assert not replay.admission.collisions and not caplog.records
        insert("h0-1.b", "x", 0)  # two processes, one id: their inserts interleave
        insert("h0-1.b", "y", 0)
        insert("h0-1.b", "x", 1)
        insert("h0-1.b", "y", 1)
    said = [r.getMessage() for r in caplog.records]
    assert len(said) == 1 and "'h0-1.b'" in said[0] and "--id" in said[0]
    assert replay.stats()["actor_id_collisions"] == ["h0-1.b"]


def test_default_actor_ids_differ_across_hosts_and_print_id_says_them() -> None:
    import socket
    import subprocess
    import sys

    from bher.actor.replica import actor_id
    from bher.common.bus.keys import is_name

    hosts = ["node-1", "node-2", "GPU_box.lan", "a" * 80, "héte/x"]
    ids = [actor_id([0, 1, 2, 3], h) for h in hosts]
    assert len(set(ids)) == len(ids) and all(is_name(i) and len(i) <= 64 for i in ids)
    assert ids[0] == "h0-3.node-1" and actor_id([5], "n") == "h5.n"
    out = subprocess.run([sys.executable, "-m", "bher.actor.main", "--print-id", "--head",
                          "0-3"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == actor_id([0, 1, 2, 3],
                                                                   socket.gethostname())
