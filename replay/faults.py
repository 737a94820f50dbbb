"""A test-only fault hook: end the replay at a named point of its write path (crash-point tests).

`BHER_REPLAY_FAULT=<point>:<n>` makes the n-th passage through `<point>` end the process at once
with `os._exit(FAULT_EXIT)`: no flush, no cleanup, no reply, as SIGKILL leaves it;
`<point>:<n>:<file>` does so once: the hook writes `<file>` as it fires and stays unarmed
while the file exists (a supervisor that restarts the replay with the same environment).
Never set in production; unset, a point costs one comparison. docs/operations.md lists the
points and what the crash-point sweep (tests/test_crash_points.py) found at each.
"""

from __future__ import annotations

import os
from collections.abc import Callable

ENV = "BHER_REPLAY_FAULT"
FAULT_EXIT = 86
"""The exit code of a process the hook ended (a crash test tells it from a real failure)."""

POINTS = {
    "log_write": "an insert or sampled record written to the log (in the page cache), unsynced",
    "log_torn": "half of a record written: the torn write of a crash in mid-write",
    "log_synced": "the log fsynced, the acknowledged mark not yet written, nothing answered",
    "log_acked": "the acknowledged mark written and synced, nothing answered",
    "checkpoint_write": "the checkpoint's temporary file written, not yet fsynced or renamed",
    "checkpoint_renamed": "the checkpoint renamed into place, older log segments not yet dropped",
    "segment_rotate": "a new log segment created, the directory not yet fsynced",
    "refill_scored": "an asynchronous refill scored by the scorer threads, not yet in B_h",
    "refill_swapped": "an asynchronous refill swapped into B_h, no minibatch drawn from it yet",
}


def _parse(text: str) -> tuple[str, int, str] | None:
    if not text:
        return None
    point, _, rest = text.partition(":")
    count, _, once = rest.partition(":")
    if point not in POINTS or not count.isdigit() or int(count) < 1:
        raise ValueError(f"${ENV}={text!r}: expected POINT:N[:FILE] with N >= 1 and POINT one "
                         f"of {', '.join(POINTS)}")
    return point, int(count), once


_armed: tuple[str, int, str] | None = None
_passed = 0


def arm() -> None:
    """Read $BHER_REPLAY_FAULT (the replay does as it starts: a forked child has its own
    environment); ValueError for a value that names no point."""
    global _armed, _passed
    _armed, _passed = _parse(os.environ.get(ENV, "")), 0
    if _armed is not None and _armed[2] and os.path.exists(_armed[2]):
        _armed = None  # fired once already


def reached(point: str, last_words: Callable[[], object] | None = None) -> None:
    """The process passes `point`; on the armed passage, run `last_words` (e.g. write half a
    record, or push buffered bytes to the page cache as a write would have) and exit."""
    global _passed
    if _armed is None or point != _armed[0]:
        return
    _passed += 1
    if _passed >= _armed[1]:
        if last_words is not None:
            last_words()
        if _armed[2]:
            with open(_armed[2], "w") as fh:
                fh.write(point)
        os._exit(FAULT_EXIT)
