"""Zenoh shared-memory segments in /dev/shm: find and remove orphans.

Zenoh (1.10.2) names its POSIX segments /dev/shm/<n>.zenoh, and every process that created or
mapped one holds a shared flock on it. A segment nobody holds a lock on belongs to no live
process (its owner crashed, or exited while a peer still mapped it): it is an orphan and is
safe to unlink. Live segments of other programs are never touched.
"""

from __future__ import annotations

import fcntl
import os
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
