"""What arrives is bounded, not only what is stored: a bher-replay's transport drops a message
bigger than the largest it takes before reassembling it, so refused inserts cost it no memory."""

from __future__ import annotations

import os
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


CLIENT = """
import sys, time
from bher.common.bus import session as bus
from bher.common.bus.keys import Keys
for _ in range(120):  # the router may not listen yet
    try:
        s = bus.open_session(bus.BusOptions(mode="client", connect=[sys.argv[1]],
                                            multicast=False))
        break
    except Exception:
        time.sleep(0.5)
for _ in range(120):
    try:
        bus.request(s, Keys("shm").stats, None, 2.0)
        break
    except (bus.NoReply, bus.RemoteError):
        time.sleep(0.5)
for _ in range(5):  # over 3 KiB: through this session's shared memory, where it is on
    try:
        bus.request(s, Keys("shm").insert("x"), bytes(20000), 2.0)
    except (bus.NoReply, bus.RemoteError):
        pass
s.close()
"""


def _free_endpoint() -> str:
    return bus.free_tcp_endpoint()


@pytest.mark.parametrize("shm", [True, False])
def test_no_shared_memory_segment_outlives_the_processes_that_made_it(shm: bool) -> None:
    """A router, a replay and a client, each its own process started by hand (no launcher
    outlives them): once all have exited, none of their segments is left, with the replay's
    shared memory on or off (at 712cf07 one of 1.3 MB was, with it on); after all of them are
    killed, the next router to start removes what they left."""
    from bher.common.bus.shm import SHM_DIR, is_orphan, zenoh_segments

    before = zenoh_segments()

    def orphans() -> list:
        return sorted(p for p in zenoh_segments() - before if is_orphan(p))

    def start() -> list[subprocess.Popen]:
        ep = _free_endpoint()
        router = subprocess.Popen([sys.executable, "-m", "bher.app.router", "--listen",
                                   ep], stdout=subprocess.DEVNULL)
        replay = subprocess.Popen([sys.executable, "-m", "bher.replay.main", "--connect", ep,
                                   "--no-multicast", "--run", "shm", "--env", "Point2DLargeEnv",
                                   "--no-persist", "--log-level", "ERROR",
                                   *([] if shm else ["--no-shm"])])
        try:
            subprocess.run([sys.executable, "-c", CLIENT, ep], timeout=120, check=True)
        except BaseException:  # no process left behind by a failing test
            stop_processes([replay, router])
            raise
        return [replay, router]

    stop_processes(start())  # the replay, then the router, stopped as an operator would
    wait_for(lambda: not orphans(), 30, "the run's segments to go")
    for proc in start():  # killed: nobody removes anything
        proc.kill()
        proc.wait(10)
    # and one segment of a process killed before it could even map it (no lock on it, as the
    # killed ones' are): so there is always an orphan for the next router to find (whether
    # Zenoh left one of its own above depends on what its killed processes had mapped)
    planted = SHM_DIR / f"{os.getpid()}9{time.monotonic_ns() % 10**9}.zenoh"
    planted.write_bytes(bytes(4096))
    assert orphans(), "no orphan to remove: the check below would prove nothing"
    again = subprocess.Popen([sys.executable, "-m", "bher.app.router", "--listen",
                              _free_endpoint()], stdout=subprocess.DEVNULL)
    try:
        wait_for(lambda: not orphans(), 30, "the next router to remove them")
    finally:
        stop_processes([again])
        planted.unlink(missing_ok=True)
