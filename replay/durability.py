"""What the replay keeps on disk: the episode log and its group commit, checkpoints, the
restore, and the room left on the data directory's disk.

Every accepted insert is appended to the episode log and the log is fsynced once per batch of
requests *before* they are answered; a checkpoint (`replay.npz`) of the replay's state is
written every `checkpoint_s` and at shutdown, after which the log moves to a new segment and
the older ones go. A restart loads the checkpoint and replays the log past it, so nothing
acknowledged is lost, even to SIGKILL. The crash points of this write path are named in
`faults` (tests/test_crash_points.py ends the replay at each).
"""

from __future__ import annotations

import logging
import os
import zipfile
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from bher.common.bus.codec import encode
from bher.replay import faults, snapshot
from bher.replay.episode_log import EpisodeLog, LogPosition

log = logging.getLogger("bher.replay")

SAMPLED_RECORD = encode("sampled", {})
"""Episode-log record of one minibatch served: replayed on restart, it restores the rate
limiter's sample count exactly (the batch's contents are not needed again)."""

CHECKPOINT = "replay.npz"


class Durability:
    def __init__(self, data_dir: Path, *, min_free_bytes: int = 16 << 20,
                 segment_bytes: int = 64 << 20) -> None:
        self.data_dir = Path(data_dir)
        self.path = self.data_dir / CHECKPOINT
        self.log = EpisodeLog(self.data_dir / "log", segment_bytes)
        self.min_free_bytes = min_free_bytes
        self._disk_full = False

    # -- the write path -----------------------------------------------------------------------

    def has_room(self, n_bytes: int) -> bool:
        """Room on the data directory's disk for n_bytes more of log, with a reserve: inserts
        are refused (not crashed on) while the disk is full, and taken again after."""
        st = os.statvfs(self.data_dir)
        ok = st.f_bavail * st.f_frsize >= n_bytes + self.min_free_bytes
        if ok == self._disk_full:  # a change: say it once
            self._disk_full = not ok
            (log.error if not ok else log.info)(
                "data directory %s: %s", self.data_dir,
                "disk full, refusing inserts (samples are still served)" if not ok
                else "room again, taking inserts")
        return ok

    def append_insert(self, raw: bytes) -> None:
        self.log.append(raw)  # durable at the next `sync`, before the acknowledgement

    def append_sampled(self) -> None:
        self.log.append(SAMPLED_RECORD)

    def sync(self) -> None:
        """Group commit: one fsync for everything appended since the last one."""
        self.log.sync()

    def checkpoint(self, state: Callable[[], dict[str, Any]]) -> int | None:
        """Write `state()` and the log position it covers; the log restarts in a new segment
        and older ones go. Returns the checkpoint's size, None if it could not be written."""
        self.log.rotate()  # syncs first: the checkpoint never covers an unsynced record
        pos = self.log.position()
        full = {**state(), "log_segment": pos.segment, "log_offset": pos.offset}
        try:
            size = snapshot.save(self.path, full)
        except OSError as exc:  # e.g. a full disk: the log still holds every acknowledged insert
            log.error("checkpoint failed (%s); the episode log keeps everything, retrying at the "
                      "next checkpoint", exc)
            self.path.with_name(self.path.name + ".tmp").unlink(missing_ok=True)
            return None
        faults.reached("checkpoint_renamed")
        self.log.drop_before(pos)
        return size

    # -- the restore --------------------------------------------------------------------------

    def load_checkpoint(self) -> tuple[dict[str, Any] | None, LogPosition]:
        """The checkpoint (None if there is none) and the log position it covers. Raises
        ValueError, naming the file, for one that cannot be read."""
        if not self.path.exists():
            segments = self.log.segments()
            if segments and segments[0] > 0:
                log.error("%s is missing but the episode log starts at segment %d: the inserts "
                          "of the earlier segments, which only that checkpoint held, are lost; "
                          "restoring what the log has", self.path, segments[0])
            return None, LogPosition(0, 0)
        try:
            state = snapshot.load(self.path)
            pos = LogPosition(int(state["log_segment"]), int(state["log_offset"]))
        except (KeyError, ValueError, TypeError, OSError, EOFError, zipfile.BadZipFile,
                zlib.error) as exc:
            raise self.unreadable(exc) from None
        return state, pos

    def unreadable(self, exc: BaseException) -> ValueError:
        return ValueError(f"cannot restore the replay from {self.path}: {type(exc).__name__}: "
                          f"{exc} (damaged, or a checkpoint of another configuration? move the "
                          "data directory away to start afresh)")

    def records_from(self, pos: LogPosition) -> Iterator[tuple[LogPosition, bytes]]:
        return self.log.records_from(pos)

    def describe(self, pos: LogPosition) -> str:
        return self.log.describe(pos)

    # -- figures ------------------------------------------------------------------------------

    def stats(self) -> dict[str, int]:
        return {"log_bytes": self.log.size_bytes(), "log_damage": len(self.log.damage),
                "log_damaged_bytes": self.log.damaged_bytes()}

    def close(self) -> None:
        self.log.close()
