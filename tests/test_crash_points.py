"""Crash-point sweep of the replay's write path (as SQLite's crash tests do theirs).

A real `bher-replay` serves three concurrent writers and a sampler; the test-only fault hook
(`BHER_REPLAY_FAULT=<point>:<n>`, replay/faults.py) ends it with os._exit at the n-th passage
through one durability point. The replay is then restarted on its data directory and must hold
every acknowledged episode, nothing that was never sent, and counters (rate limiter, warm-up,
inserts_by_actor, dedup table) that agree with what it holds, without a traceback or an error.
docs/operations.md has the table of points, counts and results.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from helpers import stop_processes, wait_for

from bher.app.forkserver import ForkServer
from bher.common.bus import session as bus
from bher.common.bus.codec import decode
from bher.common.bus.keys import Keys
from bher.common.bus.messages import encode_insert, encode_sample_request
from bher.common.config.settings import build_config, with_derived
from bher.common.envs.registry import make_env
from bher.common.types import EnvSpec, Episodes
from bher.replay import faults
from bher.replay.service import ReplayService

T, K, WRITERS, WARMUP_INSERTS = 50, 2, 3, 3
RUN = "crash"
POINTS = [("log_write", 40), ("log_torn", 40), ("log_synced", 25), ("log_acked", 25),
          ("checkpoint_write", 5), ("checkpoint_renamed", 5), ("segment_rotate", 8),
          ("refill_scored", 1), ("refill_swapped", 1)]
"""(point, passage it crashes at): past start-up and a few checkpoints, under all writers."""
CLI = ("--agent.heads", str(K), "--random-init", "4", "--tolerance", "1000",
       "--checkpoint-every", "0.25", "--log-segment-bytes", "16384")


def _cfg():
    return with_derived(build_config("Point2DLargeEnv", overrides={"agent": {"heads": K},
                                                              "random_init": 4}), T)


def _episodes(writer: int, seq: int) -> Episodes:
    """Two episodes whose first observation names them: (writer * 1000 + seq, row)."""
    rng = np.random.default_rng(writer * 1000 + seq)
    o = rng.uniform(-1, 1, (2, T + 1, 2)).astype(np.float32)
    o[:, 0, 0], o[:, 0, 1] = writer * 1000 + seq, [0, 1]
    return Episodes(o=o, ag=rng.uniform(-1, 1, (2, T + 1, 2)).astype(np.float32),
                    g=rng.uniform(-1, 1, (2, T, 2)).astype(np.float32),
                    u=rng.uniform(-1, 1, (2, T, 2)).astype(np.float32),
                    success=np.zeros(2, np.float32))


class Traffic:
    """What the writers sent and what the replay acknowledged as stored."""

    def __init__(self) -> None:
        self.sent: set[tuple[int, int]] = set()  # (writer, seq)
        self.acked: set[tuple[int, int]] = set()
        self.samples_sent = self.samples_acked = 0
        self.lock = threading.Lock()


def _writer(session, w: int, traffic: Traffic, alive, deadline: float) -> None:
    for seq in range(400):
        warmup = w == 0 and seq < WARMUP_INSERTS  # the third is past the quota of 4
        payload = encode_insert(f"w{w}", "x", seq, [0, 1], _episodes(w, seq), -1 if warmup
                                else 0, warmup)
        with traffic.lock:
            traffic.sent.add((w, seq))
        while True:
            if not alive() or time.monotonic() > deadline:
                return
            try:
                reply = decode(bus.request(session, Keys(RUN).insert(f"w{w}"), payload, 3.0))
            except (bus.NoReply, bus.RemoteError):
                return  # the replay is gone: this insert may or may not be stored
            if reply["type"] != "busy":
                break
        if reply["stored"]:
            with traffic.lock:
                traffic.acked.add((w, seq))


def _sampler(session, traffic: Traffic, alive, deadline: float) -> None:
    while alive() and time.monotonic() < deadline:
        traffic.samples_sent += 1
        try:
            reply = decode(bus.request(session, Keys(RUN).sample,
                                       encode_sample_request("L", K, 8), 3.0))
        except (bus.NoReply, bus.RemoteError):
            return
        if reply["type"] == "batch":
            traffic.samples_acked += 1


@pytest.fixture(scope="module")
def forks(tmp_path_factory) -> Iterator[ForkServer]:
    """bher-replay forked from one process that imported it once (as bher run starts it): a
    fresh interpreter's imports would be most of each point's time."""
    server = ForkServer(["bher.replay.main", "bher.replay.service", "bher.common.envs.registry"],
                        tmp_path_factory.mktemp("forks") / "forkserver.log")
    try:
        yield server
    finally:
        server.close()


def _crash(tmp_path: Path, forks: ForkServer, router: str, client, point: str,
           count: int) -> Traffic:
    log_path = tmp_path / "replay.log"
    args = ["--connect", router, "--no-multicast", "--run", RUN, "--env", "Point2DLargeEnv",
            "--threads", "1", "--data-dir", str(tmp_path / "data"), *CLI]
    proc = forks.spawn("bher.replay.main", args, log_path, {faults.ENV: f"{point}:{count}"})
    traffic = Traffic()
    try:
        s = client()
        wait_for(lambda: proc.poll() is not None or _stats(s), 60, "the replay")
        alive = lambda: proc.poll() is None  # noqa: E731
        deadline = time.monotonic() + 20
        threads = [threading.Thread(target=_writer, args=(client(), w, traffic, alive,
                                                           deadline)) for w in range(WRITERS)]
        threads.append(threading.Thread(target=_sampler, args=(client(), traffic, alive,
                                                                deadline)))
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=30)
        assert proc.wait(timeout=10) == faults.FAULT_EXIT, (
            f"{point}:{count} was not reached: {log_path.read_text()[-2000:]}")
    finally:
        stop_processes([proc])
    assert "Traceback" not in log_path.read_text()
    return traffic


def _stats(session) -> dict | None:
    try:
        return decode(bus.request(session, Keys(RUN).stats, None, timeout=2.0))
    except (bus.NoReply, bus.RemoteError):
        return None


@pytest.mark.parametrize(("point", "count"), POINTS)
def test_a_crash_at_each_durability_point_loses_nothing_acknowledged(
        tmp_path, forks, router, client, caplog, point: str, count: int) -> None:
    traffic = _crash(tmp_path, forks, router, client, point, count)
    print(f"{point}:{count}: {len(traffic.acked)} inserts acknowledged before the crash")
    assert len(traffic.acked) >= 3, "too little traffic before the crash to test anything"
    env = make_env("Point2DLargeEnv")
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u, T)
    with caplog.at_level(logging.WARNING):
        server = ReplayService(_cfg(), spec, env.compute_reward, client(), Keys(RUN),
                               tolerance=1000.0, data_dir=tmp_path / "data")
    try:
        b = server.core.original
        names = [(int(b.o[i, 0, 0]) // 1000, int(b.o[i, 0, 0]) % 1000, int(b.o[i, 0, 1]))
                 for i in range(b.size)]
        assert len(set(names)) == len(names), "an episode restored twice"
        restored = {(w, seq) for w, seq, _ in names}
        assert Counter((w, seq) for w, seq, _ in names) == Counter(
            {ws: 2 for ws in restored}), "an insert restored in part"
        assert traffic.acked <= restored, f"lost: {sorted(traffic.acked - restored)}"
        assert restored <= traffic.sent, f"never sent: {sorted(restored - traffic.sent)}"
        warm = {(w, seq) for w, seq in restored if w == 0 and seq < WARMUP_INSERTS}
        assert len(warm) <= 2  # the quota of 4 episodes
        assert server.replay.admission.warmup_inserted == 2 * len(warm)
        assert server.limiter.inserted == 2 * (len(restored) - len(warm))
        # the core counts the policy's episodes and the warm-up's apart
        assert server.core.inserted == 2 * (len(restored) - len(warm))
        assert server.core.warmup_inserted == 2 * len(warm)
        assert server.replay.inserts_by_actor == Counter(
            {f"w{w}": 2 * n for w, n in Counter(w for w, _ in restored).items()})
        assert server.replay.admission.last_seq == {
            (f"w{w}", "x"): max(seq for v, seq in restored if v == w) for w in
            {w for w, _ in restored}}
        assert traffic.samples_acked <= server.limiter.sampled <= traffic.samples_sent
        problems = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
        assert not problems, problems
        torn = [r.getMessage() for r in caplog.records if "torn tail" in r.getMessage()]
        assert not torn or point == "log_torn", torn
    finally:
        server.close()
