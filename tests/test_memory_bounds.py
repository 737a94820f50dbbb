"""What arrives is bounded, not only what is stored: a bher-replay's transport drops a message
bigger than the largest it takes before reassembling it, so refused inserts cost it no memory."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from helpers import stop_processes, wait_for

from bher.common.bus import session as bus
from bher.common.bus.keys import Keys


def _kb(pid: int, key: str) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    raise KeyError(key)


def _stats(session, keys):
    try:
        return bus.request(session, keys.stats, None, 2.0)
    except (bus.NoReply, bus.RemoteError):
        return None


def test_oversized_inserts_cost_the_replay_no_memory(router, client) -> None:
    keys = Keys("mem")
    proc = subprocess.Popen([sys.executable, "-m", "bher.replay.main", "--connect", router,
                             "--no-multicast", "--run", "mem", "--env", "FetchReach",
                             "--no-persist", "--log-level", "WARNING"])
    try:
        s = client()
        wait_for(lambda: _stats(s, keys), 60, "the replay")
        time.sleep(1.0)
        before = _kb(proc.pid, "VmRSS")

        def big(n: int) -> None:
            try:
                bus.request(s, keys.insert("x"), b"\x00" * n, timeout=6.0)
            except (bus.NoReply, bus.RemoteError):
                pass  # dropped by the replay's transport: no reply

        burst = [threading.Thread(target=big, args=(100 << 20,)) for _ in range(8)]
        for t in burst:
            t.start()
        for t in burst:
            t.join(60)
        time.sleep(1.0)
        after = _kb(proc.pid, "VmRSS")
        assert after - before < 20, f"RSS {before:.0f} -> {after:.0f} MB after 8 x 100 MB"
        peak_before = _kb(proc.pid, "VmHWM")
        big(300 << 20)
        assert _kb(proc.pid, "VmHWM") - max(peak_before, after) < 64
        assert _stats(s, keys) is not None  # and it still serves
    finally:
        stop_processes([proc])


@pytest.mark.parametrize("shm", [True, False])
def test_no_shared_memory_segment_outlives_a_hand_started_replay(router, client,
                                                                 shm: bool) -> None:
    """A process started by hand (no launcher outlives it) has its segments removed once it
    has exited, with Zenoh's shared memory on or off; one killed is cleaned up by the next
    process that starts."""
    from bher.common.bus.shm import is_orphan, zenoh_segments

    def orphans_since(before: set) -> list:
        return sorted(p for p in zenoh_segments() - before if is_orphan(p))

    def replay() -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-m", "bher.replay.main", "--connect", router,
                                 "--no-multicast", "--run", "shm", "--env", "Point2DLargeEnv",
                                 "--no-persist", "--log-level", "WARNING",
                                 *([] if shm else ["--no-shm"])])

    keys, s = Keys("shm"), client()
    before = zenoh_segments()
    proc = replay()
    try:
        wait_for(lambda: _stats(s, keys), 60, "the replay")
        bus.request(s, keys.stats, None, 2.0)
    finally:
        stop_processes([proc])
    wait_for(lambda: not orphans_since(before), 20, "the replay's segments to go")
    killed = replay()  # killed: it cannot remove its own
    wait_for(lambda: _stats(s, keys), 60, "the replay")
    killed.kill()
    killed.wait(10)
    again = replay()  # the next process to start removes them
    try:
        wait_for(lambda: _stats(s, keys), 60, "the replay")
        assert not orphans_since(before)
    finally:
        stop_processes([again])
    wait_for(lambda: not orphans_since(before), 20, "the replay's segments to go")
