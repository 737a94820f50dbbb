"""`--publish-every`: an asynchronous learner bounds its weights traffic, never an epoch's last
weights, and the replay's policy lag still counts the versions the actors did not get; a
lock-step replay makes the learner publish every version."""

from __future__ import annotations

import threading
import time

import pytest
from test_replay_service import K, T, _ask, _episodes, _publish_critic, _stats

from bher.common.bus.codec import ProtocolError, decode, encode
from bher.common.bus.keys import Keys
from bher.common.bus.messages import decode_sample_request, encode_insert, encode_sample_request
from bher.common.config.flags import DEFAULT_PREFETCH
from bher.common.config.settings import build_config, with_derived
from bher.common.envs.registry import make_env
from bher.common.types import EnvSpec
from bher.learner.service import LearnerService
from bher.replay.service import ReplayService

EPOCHS, CYCLES = 2, 4


def _train(client, tmp_path, tolerance: float, publish_every_s: float,
           evaluator_token: bool = False) -> tuple[list, dict, LearnerService]:
    """A learner and a replay on a real router; this test plays the actors (every episode
    in before the learner starts, so that nothing waits for them), and with
    `evaluator_token` an evaluator that is alive and never evaluates. Returns the (version,
    epoch) of each policy publication and the replay's stats at the end."""
    env = make_env("Point2DLargeEnv")
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u, T)
    cfg = with_derived(build_config("Point2DLargeEnv", overrides={
        "agent": {"heads": K, "hidden": 16}, "epochs": EPOCHS, "n_cycles": CYCLES,
        "n_batches": 2, "random_init": 0}), T)
    keys = Keys("t")
    replay = ReplayService(cfg, spec, env.compute_reward, client(), keys, tolerance=tolerance,
                           park_s=0.3)
    stop = threading.Event()
    thread = threading.Thread(target=replay.serve, args=(stop,), daemon=True)
    thread.start()
    s, seen = client(), []
    # the test's own critic stands in for none: the lag below must come from the request
    _publish_critic(s, keys, spec, cfg, 0, replay)
    sub = s.declare_subscriber(keys.policy_weights, lambda sample: seen.append(
        decode(sample.payload.to_bytes(), "weights")))
    learner = LearnerService(cfg, spec, client(), keys, tmp_path, tensorboard=False,
                             publish_every_s=publish_every_s)
    token = s.liveliness().declare_token(keys.alive("evaluator", "0")) if evaluator_token \
        else None
    try:
        cycles = EPOCHS * CYCLES if tolerance > 0 else 1
        for seq in range(cycles):  # lock-step takes one cycle; it is all the test needs
            assert _ask(s, keys.insert("a"), encode_insert(
                "a", "i", seq, list(range(K)), _episodes(spec, K, seq), 0))["stored"] == K
        if tolerance == 0:
            learner.loop.run = lambda *a, **k: []  # only the start matters here
        learner.run(threading.Event())
        time.sleep(0.5)  # the last publication's way to the subscriber
        return [(int(m["version"]), int(m["epoch"])) for m in seen], _stats(s), learner
    finally:
        if token is not None:
            token.undeclare()
        sub.undeclare()
        learner.close()
        stop.set()
        thread.join(timeout=5)
        replay.close()


def test_an_asynchronous_learner_publishes_at_most_every_interval_and_every_epoch_end(
        client, tmp_path) -> None:
    published, stats, _ = _train(client, tmp_path, 1e9, publish_every_s=1e6)
    # version 0 at the start, then only the epochs' last weights (versions 4 and 8)
    assert published == [(0, 0), (CYCLES, 1), (2 * CYCLES, 2)]
    # the learner trained on exactly its cycles' minibatches; the replay may have served up to
    # prefetch - 1 more, drawn ahead and never used once the run ended
    used = EPOCHS * CYCLES * 2
    assert used <= stats["sampled_batches"] <= used + DEFAULT_PREFETCH - 1


def test_without_an_interval_every_cycle_is_published(client, tmp_path) -> None:
    published, _, _ = _train(client, tmp_path / "every", 1e9, publish_every_s=0.0)
    assert [v for v, _ in published] == list(range(EPOCHS * CYCLES + 1))


def test_a_lock_step_replay_makes_the_learner_publish_every_version(client, tmp_path) -> None:
    _, _, learner = _train(client, tmp_path, 0.0, publish_every_s=5.0)
    assert learner.publish_every_s == 0.0


def test_sample_requests_carry_the_learner_s_version_or_say_nothing() -> None:
    assert decode_sample_request(encode_sample_request("L", K, 8, 7), K).version == 7
    assert decode_sample_request(encode_sample_request("L", K, 8), K).version == -1
    assert b"version" not in encode_sample_request("L", K, 8)  # the old request, unchanged
    for bad in (-1, True, 1.5):
        with pytest.raises(ProtocolError) as err:
            decode_sample_request(encode("sample", {"learner": "L", "heads": K,
                                                    "batch_size": 8, "version": bad}), K)
        assert err.value.code == "bad_field"


def test_the_policy_lag_counts_the_learner_s_versions_not_only_the_critic_s(client) -> None:
    env = make_env("Point2DLargeEnv")
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u, T)
    cfg = with_derived(build_config("Point2DLargeEnv", overrides={"agent": {"heads": K},
                                                             "n_batches": 2}), T)
    keys = Keys("t")
    replay = ReplayService(cfg, spec, env.compute_reward, client(), keys, tolerance=1e9,
                           park_s=0.3)
    stop = threading.Event()
    thread = threading.Thread(target=replay.serve, args=(stop,), daemon=True)
    thread.start()
    s = client()
    try:
        _publish_critic(s, keys, spec, cfg, 3, replay)  # the last weights that went out: 3
        for seq, version in enumerate((3, 3)):
            _ask(s, keys.insert("a"), encode_insert("a", "i", seq, list(range(K)),
                                                    _episodes(spec, K, seq), version))
        assert _stats(s)["policy_lag_last"] == 0
        _ask(s, keys.sample, encode_sample_request("L", K, 8, 11))  # the learner is at 11
        _ask(s, keys.insert("a"), encode_insert("a", "i", 2, list(range(K)),
                                                _episodes(spec, K, 2), 3))
        st = _stats(s)
        assert st["policy_lag_last"] == 8 and st["policy_lag_max"] == 8
    finally:
        stop.set()
        thread.join(timeout=5)
        replay.close()


def test_the_learner_neither_waits_for_nor_paces_the_evaluator(client, tmp_path) -> None:
    """An evaluator is alive and never evaluates: the learner trains its epochs anyway and
    writes its part of every row; metrics.csv has them all, without a success rate until
    the evaluator writes one, which is joined by epoch and learner process. (The learner once
    waited up to --eval-wait, 300 s, before each epoch and at the end.)"""
    from bher.common.metrics import (
        EVALUATION_COLUMNS,
        EVALUATIONS_CSV,
        PartLog,
        read_metrics,
        read_rows,
    )

    t0 = time.monotonic()
    _, _, learner = _train(client, tmp_path, 1e9, publish_every_s=0.0, evaluator_token=True)
    assert time.monotonic() - t0 < 120.0, "the learner waited for the evaluator"
    parts = read_rows(tmp_path / "learner.csv")
    assert [int(r["epoch"]) for r in parts] == [1, 2]
    assert {r["instance"] for r in parts} == {learner.instance}
    rows = read_metrics(tmp_path / "metrics.csv")
    assert [r["epoch"] for r in rows] == [1.0, 2.0]
    assert all(r["success_rate"] != r["success_rate"] for r in rows)  # NaN: not evaluated
    assert rows[1]["updates"] == 2 * CYCLES * 2 and rows[1]["env_steps"] > 0
    evaluations = PartLog(tmp_path, EVALUATIONS_CSV, EVALUATION_COLUMNS, tensorboard=False)
    evaluations.write({"epoch": 2, "success_rate": 0.75, "version": 2 * CYCLES,
                       "instance": learner.instance, "eval_s": 0.1})
    evaluations.write({"epoch": 1, "success_rate": 0.5, "version": CYCLES,
                       "instance": "another-learner", "eval_s": 0.1})  # a restart undid it
    evaluations.close()
    rates = [r["success_rate"] for r in read_metrics(tmp_path / "metrics.csv")]
    assert rates[0] != rates[0] and rates[1] == 0.75
