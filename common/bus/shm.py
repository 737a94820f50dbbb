"""Zenoh shared-memory segments in /dev/shm: find and remove orphans.

Zenoh (1.10.2) names its POSIX segments /dev/shm/<n>.zenoh, and every process that created or
mapped one holds a shared flock on it. A segment nobody holds a lock on belongs to no live
process (its owner crashed, or exited while a peer still mapped it): it is an orphan and is
safe to unlink. Live segments of other programs are never touched.

A process holds its locks until it exits, so only a process that outlives the last one of a
run can remove the run's segments: `python -m bher.common.bus.shm --after PID` waits for PID
to exit (at most `--timeout` seconds), then prunes.
"""

from __future__ import annotations

import fcntl
import os
import select
import subprocess
import sys
import time
from pathlib import Path

SHM_DIR = Path("/dev/shm")


def is_orphan(path: Path) -> bool:
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    else:
        return True
    finally:
        os.close(fd)


def zenoh_segments() -> set[Path]:
    return set(SHM_DIR.glob("*.zenoh")) if SHM_DIR.is_dir() else set()


def prune_orphans() -> list[Path]:
    """Unlink every orphaned Zenoh segment; returns what was removed."""
    removed = []
    for path in zenoh_segments():
        if is_orphan(path):
            try:
                path.unlink()
                removed.append(path)
            except OSError:
                pass
    return removed


def _exited(pid: int, pidfd: int | None) -> bool:
    if pidfd is not None:  # readable once the process has exited, zombie or not
        return bool(select.select([pidfd], [], [], 0.0)[0])
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True
    return state in ("Z", "X")


def prune_after(pid: int, timeout: float = 60.0) -> list[Path]:
    """Wait (bounded) for `pid` to exit, then prune."""
    try:
        pidfd: int | None = os.pidfd_open(pid)
    except (AttributeError, OSError):
        pidfd = None
    deadline = time.monotonic() + timeout
    while not _exited(pid, pidfd) and time.monotonic() < deadline:
        time.sleep(0.1)
    if pidfd is not None:
        os.close(pidfd)
    return prune_orphans()


def prune_after_exit() -> None:
    """Start a detached process that prunes once this one has exited (this one still holds
    its own segments' locks)."""
    subprocess.Popen([sys.executable, "-m", "bher.common.bus.shm", "--after", str(os.getpid())],
                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                     stderr=subprocess.DEVNULL, start_new_session=True, close_fds=True)


def main(argv: list[str]) -> int:
    if len(argv) not in (2, 4) or argv[0] != "--after" or not argv[1].isdigit() or (
            len(argv) == 4 and argv[2] != "--timeout"):
        print("usage: python -m bher.common.bus.shm --after PID [--timeout SECONDS]",
              file=sys.stderr)
        return 2
    prune_after(int(argv[1]), float(argv[3]) if len(argv) == 4 else 60.0)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
