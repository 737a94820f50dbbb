"""The replay server over a real Zenoh router: inserts, samples, backpressure, bad messages."""

from __future__ import annotations

import os
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
from helpers import wait_for

from bher.common.bus import session as bus
from bher.common.bus.codec import decode, encode
from bher.common.bus.keys import Keys
from bher.common.bus.messages import (
    decode_batch,
    encode_insert,
    encode_sample_request,
    insert_bytes_bound,
)
from bher.common.config.settings import build_config, with_derived
from bher.common.envs.registry import make_env
from bher.common.types import EnvSpec, Episodes
from bher.replay.service import ReplayService

K, T = 2, 50


@pytest.fixture
def replay(client) -> Iterator[tuple[ReplayService, object, EnvSpec]]:
    env = make_env("Point2DLargeEnv")
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u, T)
    cfg = with_derived(build_config("Point2DLargeEnv", overrides={"agent": {"heads": K},
                                                             "n_batches": 2}), T)
    server = ReplayService(cfg, spec, env.compute_reward, client(), Keys("t"), tolerance=0.0,
                           park_s=0.3, stats_every_s=0.5)
    stop = threading.Event()
    thread = threading.Thread(target=server.serve, args=(stop,), daemon=True)
    thread.start()
    s = client()
    _publish_critic(s, Keys("t"), spec, cfg, 0, server)
    try:
        yield server, s, spec
    finally:
        stop.set()
        thread.join(timeout=5)
        server.close()


def _publish_critic(session, keys: Keys, spec: EnvSpec, cfg, version: int = 0,
                    server: ReplayService | None = None) -> None:
    """What the learner publishes after `version` cycles: lock-step refills wait for the
    critic of their cycle's weights. With `server`, wait until it has taken it."""
    from bher.common.bus.messages import encode_weights
    from bher.common.nets.policy import make_critic

    payload = encode_weights("critic", version, 0, make_critic(spec, cfg.agent).state_dict(),
                             {}, "test-learner")
    session.put(keys.critic_weights, payload)
    if server is not None:
        # a put from a session opened a moment ago can precede the router's knowledge of the
        # replay's subscription and reach no one: send it again, as a learner does each cycle
        def taken() -> bool:
            if server.scorer.version != version:
                session.put(keys.critic_weights, payload)
            return server.scorer.version == version

        wait_for(taken, 10, f"critic {version}")


def _episodes(spec: EnvSpec, e: int, seed: int = 0) -> Episodes:
    rng = np.random.default_rng(seed)
    return Episodes(
        o=rng.uniform(-4, 4, (e, T + 1, spec.obs_dim)).astype(np.float32),
        ag=rng.uniform(-4, 4, (e, T + 1, spec.goal_dim)).astype(np.float32),
        g=np.repeat(rng.uniform(-4, 4, (e, 1, spec.goal_dim)), T, axis=1).astype(np.float32),
        u=rng.uniform(-1, 1, (e, T, spec.act_dim)).astype(np.float32),
        success=np.zeros(e, np.float32))


def _ask(session, key: str, payload: bytes | None) -> dict:
    return decode(bus.request(session, key, payload, timeout=5.0))


def _stats(session) -> dict:
    return _ask(session, Keys("t").stats, None)


def test_insert_sample_and_lock_step_backpressure(replay) -> None:
    server, s, spec = replay
    keys = Keys("t")
    sample_req = encode_sample_request("L", K, 16)
    assert _ask(s, keys.sample, sample_req)["type"] == "busy"  # no data yet: held, then busy
    ack = _ask(s, keys.insert("a"), encode_insert("a", "i1", 0, [0, 1], _episodes(spec, 2), 0))
    assert ack["type"] == "insert_ok" and ack["stored"] == 2
    # sync: the next cycle's episodes wait until the learner drew this cycle's 2 minibatches
    assert _ask(s, keys.insert("a"), encode_insert("a", "i1", 1, [0, 1], _episodes(spec, 2, 1), 0))[
        "type"] == "busy"
    batch, norm, info = decode_batch(_ask(s, keys.sample, sample_req), spec, K, 16)
    assert batch.transitions.o.shape == (K, 16, spec.obs_dim)
    assert norm is not None and norm["o"]["count"] > 0 and info["her_size"] > 0
    # the statistics travel one way, only when they changed: a learner that says it holds
    # them (their count) gets the minibatch alone
    held = encode_sample_request("L", K, 16, norm_count=int(norm["o"]["count"]))
    batch, again, _ = decode_batch(_ask(s, keys.sample, held), spec, K, 16)
    assert again is None and batch.transitions.o.shape == (K, 16, spec.obs_dim)
    assert _ask(s, keys.sample, sample_req)["type"] == "busy"  # learner may not run ahead
    # cycle 2, played with weights 1: its refill is scored by critic 1
    _publish_critic(s, keys, spec, server.cfg, 1, server)
    assert _ask(s, keys.insert("a"), encode_insert("a", "i1", 1, [0, 1], _episodes(spec, 2, 1), 1))[
        "stored"] == 2
    # a resend of an acknowledged insert is acknowledged again but not stored twice
    dup = _ask(s, keys.insert("a"), encode_insert("a", "i1", 1, [0, 1], _episodes(spec, 2, 1), 1))
    assert dup["duplicate"] is True and dup["stored"] == 0
    # a restarted actor (new instance) starts again at seq 0, and is stored
    assert _ask(s, keys.sample, sample_req)["type"] == "batch"
    assert _ask(s, keys.sample, sample_req)["type"] == "batch"
    _publish_critic(s, keys, spec, server.cfg, 2, server)
    fresh = _ask(s, keys.insert("a"), encode_insert("a", "i2", 0, [0, 1], _episodes(spec, 2, 2), 2))
    assert fresh["stored"] == 2
    st = _stats(s)
    assert st["inserted_episodes"] == 6 and st["original_episodes"] == 6
    assert st["sampled_batches"] == 4 and st["duplicate_inserts"] == 1
    assert st["errors_total"] == 0 and st["inserts_by_actor"] == {"a": 6}
    assert st["samples_by_learner"] == {"L": 4} and st["policy_lag_max"] == 0
    # an episode played by weights 1 and scored by critic 3 is 2 cycles old
    for _ in range(2):
        assert _ask(s, keys.sample, sample_req)["type"] == "batch"
    server.scorer.version = 3  # as if critic 3 had arrived
    assert _ask(s, keys.insert("a"), encode_insert("a", "i2", 1, [0, 1], _episodes(spec, 2, 3),
                                                   1))["stored"] == 2
    st = _stats(s)
    assert (st["policy_lag_last"], st["policy_lag_max"]) == (2, 2)
    assert st["policy_lag_mean"] == pytest.approx(2 / 4)  # 4 stored inserts, lags 0, 0, 0, 2


def _bad_inserts(spec: EnvSpec) -> list[tuple[str, bytes]]:
    """(the error code the replay must answer, a bad insert payload)"""
    ep = _episodes(spec, 1)
    nan = ep.o.copy()
    nan[0, 3, 0] = np.nan
    big_u = ep.u * 3
    good = msgpack.unpackb(encode_insert("a", "i1", 0, [0], ep, 0))
    return [
        ("malformed", b"\x00\xffnot msgpack"),
        ("version", msgpack.packb({**good, "v": 99})),
        ("wrong_type", encode("sample", {"learner": "x", "heads": K, "batch_size": 4})),
        ("bad_shape", encode_insert("a", "i1", 0, [0], ep._replace(o=ep.o[:, :-1]), 0)),
        ("not_finite", encode_insert("a", "i1", 0, [0], ep._replace(o=nan), 0)),
        ("out_of_range", encode_insert("a", "i1", 0, [0], ep._replace(u=big_u), 0)),
        ("bad_field", encode_insert("a", "i1", 0, [K + 3], ep, 0)),
        ("version", msgpack.packb({**good, "v": True})),
        ("bad_field", msgpack.packb({**good, "warmup": 1})),
        ("missing_field", msgpack.packb({k: v for k, v in good.items() if k != "seq"})),
        ("bad_array", msgpack.packb({**good, "o": {"__nd__": 1, "dtype": "<f4",
                                                  "shape": [1, 51, 2], "data": b"\x00" * 7}})),
    ]


def test_bad_messages_get_error_replies_are_counted_and_change_nothing(replay) -> None:
    server, s, spec = replay
    keys = Keys("t")
    for code, payload in _bad_inserts(spec):
        with pytest.raises(bus.RemoteError) as info:
            bus.request(s, keys.insert("a"), payload, timeout=5.0)
        assert info.value.code == code, (code, str(info.value))
    # a message bigger than any valid insert is refused before it is copied
    bound = insert_bytes_bound(spec, server.cfg.cycle_episodes())
    oversized = server.inbox.oversized
    with pytest.raises(bus.RemoteError) as info:
        bus.request(s, keys.insert("a"), b"\0" * (bound + 1), timeout=5.0)
    assert info.value.code == "too_large" and server.inbox.oversized == oversized + 1
    # the key names the actor: a payload claiming another actor is refused
    with pytest.raises(bus.RemoteError) as info:
        bus.request(s, keys.insert("b"), encode_insert("a", "i9", 0, [0], _episodes(spec, 1), 0),
                    timeout=5.0)
    assert info.value.code == "bad_field" and "key of actor 'b'" in str(info.value)
    for payload in (encode_sample_request("L", K + 1, 16), encode_sample_request("L", K, 0),
                    b"garbage"):
        with pytest.raises(bus.RemoteError):
            bus.request(s, keys.sample, payload, timeout=5.0)
    s.put(keys.critic_weights, b"not weights")  # a bad publication is counted, not applied
    time.sleep(0.3)
    st = _stats(s)
    assert st["inserted_episodes"] == 0 and st["original_episodes"] == 0
    assert st["her_size"] == 0 and st["critic_version"] == 0  # the fixture's critic only
    assert st["errors_total"] == len(_bad_inserts(spec)) + 2 + 3 + 1
    # and the replay still serves good requests
    ack = _ask(s, keys.insert("a"), encode_insert("a", "i1", 0, [0, 1], _episodes(spec, 2), 0))
    assert ack["stored"] == 2


@pytest.fixture
def small_disk(tmp_path) -> Iterator[Path]:
    """An 8 MiB tmpfs (root only; skipped elsewhere)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(disk)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def test_full_disk_refuses_inserts_keeps_sampling_and_recovers(small_disk, client) -> None:
    env = make_env("Point2DLargeEnv")
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u, T)
    cfg = with_derived(build_config("Point2DLargeEnv", overrides={"agent": {"heads": K},
                                                             "n_batches": 2}), T)
    server = ReplayService(cfg, spec, env.compute_reward, client(), Keys("t"), tolerance=1000.0,
                           park_s=0.3, data_dir=small_disk / "data", checkpoint_s=1000.0,
                           min_free_bytes=1 << 20)
    stop = threading.Event()
    thread = threading.Thread(target=server.serve, args=(stop,), daemon=True)
    thread.start()
    s = client()
    try:
        def insert(seq: int) -> dict:
            return _ask(s, Keys("t").insert("a"), encode_insert("a", "i", seq, [0, 1],
                                                           _episodes(spec, 2, seq), 0))

        assert insert(0)["type"] == "insert_ok"
        st = os.statvfs(small_disk)
        filler = small_disk / "filler"
        filler.write_bytes(bytes(st.f_bavail * st.f_frsize - (1 << 20)))  # ~1 MiB left
        with pytest.raises(bus.RemoteError) as info:
            insert(1)
        assert info.value.code == "disk_full" and info.value.code in bus.RETRYABLE
        reply = _ask(s, Keys("t").sample, encode_sample_request("l", K, 8))
        assert reply["type"] == "batch"  # samples are still served
        assert _stats(s)["original_episodes"] == 2  # the refused insert changed nothing
        filler.unlink()
        assert insert(1)["type"] == "insert_ok"  # room again: inserts are taken
        assert _stats(s)["original_episodes"] == 4 and thread.is_alive()
    finally:
        stop.set()
        thread.join(timeout=5)
        server.close()


def test_dedup_table_is_bounded_and_keeps_the_latest_instances(client, monkeypatch) -> None:
    import bher.replay.admission as admission

    monkeypatch.setattr(admission, "MAX_DEDUP_ENTRIES", 3)
    env = make_env("Point2DLargeEnv")
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u, T)
    cfg = with_derived(build_config("Point2DLargeEnv", overrides={"agent": {"heads": K}}), T)
    server = ReplayService(cfg, spec, env.compute_reward, client(), Keys("t"), tolerance=1000.0)
    stop = threading.Event()
    thread = threading.Thread(target=server.serve, args=(stop,), daemon=True)
    thread.start()
    s = client()
    try:
        for i in range(5):  # five actor restarts: five instances
            ack = _ask(s, Keys("t").insert("a"), encode_insert("a", f"inst{i}", 0, [0, 1],
                                                          _episodes(spec, 2, i), 0))
            assert ack["type"] == "insert_ok" and not ack["duplicate"]
        assert list(server.replay.admission.last_seq) == [
            ("a", "inst2"), ("a", "inst3"), ("a", "inst4")]
        again = _ask(s, Keys("t").insert("a"), encode_insert("a", "inst4", 0, [0, 1],
                                                        _episodes(spec, 2, 4), 0))
        assert again["duplicate"]  # the latest instances are still deduplicated
    finally:
        stop.set()
        thread.join(timeout=5)
        server.close()


def test_warm_up_inserts_fill_b_o_outside_the_rate_limiter_up_to_the_run_s_share(
        client, tmp_path) -> None:
    """The authors' random_init in bher run: warm-up episodes go into B_o and the normalizer
    but not into the rate limiter's count (as bher train's), at most warmup_rounds x C of them
    (a restarted actor's second warm-up is acknowledged and not stored), and a restarted
    replay remembers how many it holds."""
    env = make_env("Point2DLargeEnv")
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u, T)
    cfg = with_derived(build_config("Point2DLargeEnv", overrides={
        "agent": {"heads": K}, "n_batches": 2, "random_init": 4}), T)
    assert cfg.warmup_rounds() * cfg.cycle_episodes() == 4
    keys, data = Keys("t"), tmp_path / "data"

    def serve(data_dir=data):
        server = ReplayService(cfg, spec, env.compute_reward, client(), keys, tolerance=0.0,
                               park_s=0.3, stats_every_s=0.5, data_dir=data_dir)
        stop = threading.Event()
        thread = threading.Thread(target=server.serve, args=(stop,), daemon=True)
        thread.start()
        _publish_critic(client(), keys, spec, cfg, 0, server)

        def close() -> None:
            stop.set()
            thread.join(timeout=5)
            server.close()
        return server, close

    server, close = serve()
    s = client()
    try:
        for seq in range(2):  # lock-step: two ordinary inserts in a row would be held
            ack = _ask(s, keys.insert("a"), encode_insert("a", "i1", seq, [0, 1],
                                                          _episodes(spec, 2, seq), -1, True))
            assert ack["type"] == "insert_ok" and ack["stored"] == 2, ack
        st = _stats(s)
        assert (st["inserted_episodes"], st["warmup_episodes"], st["original_episodes"]) == \
            (0, 4, 4)
        assert server.core.o_stats.state_dict()["count"] > 0
        # no cycle of policy episodes yet: the learner still waits
        assert _ask(s, keys.sample, encode_sample_request("L", K, 16))["type"] == "busy"
        beyond = _ask(s, keys.insert("b"), encode_insert("b", "j1", 0, [0, 1],
                                                         _episodes(spec, 2, 7), -1, True))
        assert beyond["stored"] == 0 and beyond["duplicate"] is False
        assert _ask(s, keys.insert("a"), encode_insert("a", "i1", 2, [0, 1],
                                                       _episodes(spec, 2, 2), 0))["stored"] == 2
        assert _ask(s, keys.sample, encode_sample_request("L", K, 16))["type"] == "batch"
        st = _stats(s)
        assert (st["inserted_episodes"], st["warmup_episodes"], st["original_episodes"]) == \
            (2, 4, 6)
        assert st["policy_lag_max"] == 0 and st["errors_total"] == 0
        # as a crash would leave it: no snapshot yet, every acknowledged insert in the log
        shutil.copytree(data, tmp_path / "crashed")
    finally:
        close()
    for restored_from in (data, tmp_path / "crashed"):  # the snapshot; the log alone
        server, close = serve(restored_from)
        try:
            st = _stats(s)
            assert (st["inserted_episodes"], st["warmup_episodes"], st["original_episodes"]) \
                == (2, 4, 6), restored_from
        finally:
            close()
    server, close = serve()
    try:
        st = _stats(s)
        assert (st["inserted_episodes"], st["warmup_episodes"], st["original_episodes"]) == \
            (2, 4, 6)
        late = _ask(s, keys.insert("c"), encode_insert("c", "k1", 0, [0, 1],
                                                       _episodes(spec, 2, 9), -1, True))
        assert late["stored"] == 0
    finally:
        close()


def test_ids_outside_the_key_alphabet_are_refused_and_store_nothing(replay) -> None:
    """An actor id is a key chunk (protocol §1.2): `*` on the wildcard key itself once stored
    an insert under the id `*`; ids with `# ? $ *` or spaces have no key of their own."""
    server, s, spec = replay
    ep = _episodes(spec, 1)
    for key_actor, actor, instance in [("*", "*", "i1"), ("**", "**", "i1"),
                                       ("a", "a", "in stance"), ("a", "a", "i#1"),
                                       ("a", "a", "*")]:
        key = f"{Keys('t').root}/replay/insert/{key_actor}"
        with pytest.raises(bus.RemoteError) as info:
            bus.request(s, key, encode_insert(actor, instance, 0, [0], ep, 0), timeout=5.0)
        assert info.value.code == "bad_field", (key_actor, instance, str(info.value))
    for bad in ("a#b", "a?b", "a$b", "a b", "-a", "x" * 65):
        with pytest.raises(bus.RemoteError) as info:  # on a valid key, naming another id
            bus.request(s, Keys("t").insert("a"), encode_insert(bad, "i1", 0, [0], ep, 0),
                        timeout=5.0)
        assert info.value.code == "bad_field"
    st = _stats(s)
    assert st["original_episodes"] == 0 and st["inserts_by_actor"] == {}
    assert _ask(s, Keys("t").insert("a.b_c-1"), encode_insert("a.b_c-1", "0f3a", 0, [0], ep,
                                                              0))["stored"] == 1


def _serve_in_thread(server: ReplayService):
    stop = threading.Event()
    thread = threading.Thread(target=server.serve, args=(stop,), daemon=True)
    thread.start()

    def close() -> None:
        stop.set()
        thread.join(timeout=5)
        server.close()
    return close


def _point_server(client, data_dir: Path, **kw) -> ReplayService:
    env = make_env("Point2DLargeEnv")
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u, T)
    cfg = with_derived(build_config("Point2DLargeEnv", overrides={"agent": {"heads": K},
                                                             "n_batches": 2}), T)
    return ReplayService(cfg, spec, env.compute_reward, client(), Keys("t"), tolerance=1000.0,
                         park_s=0.3, data_dir=data_dir, **kw)


def test_a_replay_stopped_before_its_first_insert_starts_again(client, tmp_path) -> None:
    """Its checkpoint holds empty counters (no actor yet); the restart once failed on them
    with KeyError: 'inserts_by_actor'."""
    data = tmp_path / "data"
    _point_server(client, data).close()  # stopped at once: a checkpoint of nothing
    assert (data / "replay.npz").exists()
    server = _point_server(client, data)
    close = _serve_in_thread(server)
    s = client()
    try:
        st = _stats(s)
        assert st["inserted_episodes"] == 0 and st["inserts_by_actor"] == {}
        ep = _episodes(server.spec, 2)
        assert _ask(s, Keys("t").insert("a"), encode_insert("a", "i", 0, [0, 1], ep, 0))[
            "stored"] == 2
    finally:
        close()
    server = _point_server(client, data)  # and again, with the counters filled
    try:
        assert server.replay.inserts_by_actor == {"a": 2} and server.limiter.inserted == 2
        assert server.replay.admission.last_seq == {("a", "i"): 0}
    finally:
        server.close()


def test_a_checkpoint_missing_a_field_is_a_clear_error_not_a_traceback(client,
                                                                        tmp_path) -> None:
    from bher.replay import snapshot

    data = tmp_path / "data"
    _point_server(client, data).close()
    state = snapshot.load(data / "replay.npz")
    del state["last_seq"]
    snapshot.save(data / "replay.npz", state)
    with pytest.raises(ValueError, match="cannot restore the replay from .*replay.npz"):
        _point_server(client, data)


def test_a_log_record_that_is_not_an_insert_stops_the_restart_naming_its_file(
        client, tmp_path) -> None:
    """A record with a valid CRC that is no insert was written by something else than this
    replay: the restart refuses it (exit 2 in bher-replay), naming the segment and offset."""
    from bher.replay.episode_log import EpisodeLog

    data = tmp_path / "data"
    log = EpisodeLog(data / "log")
    log.append(encode("stats", {}))
    log.close()
    with pytest.raises(ValueError, match=r"seg-00000000\.log.* byte 0.*not an insert"):
        _point_server(client, data)


def test_a_slow_fsync_holds_its_replies_not_the_serve_loop(client, tmp_path,
                                                            monkeypatch) -> None:
    """The episode log's fsync runs in the syncer's thread: while a disk takes its time, the
    serve loop goes on (here: it answers stats, and has stored the insert), and the insert's
    acknowledgement waits until its record is durable."""
    import bher.replay.episode_log as episode_log

    gate, real_fsync = threading.Event(), os.fsync
    gate.set()

    def slow_fsync(fd: int) -> None:
        gate.wait(30)
        real_fsync(fd)

    server = _point_server(client, tmp_path / "data")
    monkeypatch.setattr(episode_log.os, "fsync", slow_fsync)
    close = _serve_in_thread(server)
    s = client()
    try:
        gate.clear()  # the disk stalls from here
        acks: list[dict] = []
        sender = threading.Thread(target=lambda: acks.append(_ask(
            s, Keys("t").insert("a"), encode_insert("a", "i", 0, [0, 1],
                                                    _episodes(server.spec, 2), 0))))
        sender.start()
        wait_for(lambda: _stats(s)["inserted_episodes"] == 2, 3, "the insert stored")
        assert acks == []  # stored, and not acknowledged before its fsync
        gate.set()
        sender.join(10)
        assert acks and acks[0]["type"] == "insert_ok" and acks[0]["stored"] == 2
        assert _stats(s)["log_syncs"] >= 1
    finally:
        gate.set()
        close()
