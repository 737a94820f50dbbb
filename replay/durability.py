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
import threading
import time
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
                 segment_bytes: int = 64 << 20, strict: bool = False) -> None:
        """`strict`: refuse to start on a log segment the checkpoint names and that is gone
        (else an ERROR, counted as damage, and what is left is served)."""
        self.data_dir = Path(data_dir)
        self.strict = strict
        self.path = self.data_dir / CHECKPOINT
        self.log = EpisodeLog(self.data_dir / "log", segment_bytes)
        self.min_free_bytes = min_free_bytes
        self._disk_full = False
        # a checkpoint written beside the serve thread: its writer, log position and outcome
        self._writer: threading.Thread | None = None
        self._writing: tuple[LogPosition, float] | None = None
        self._written: int | OSError | None = None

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

    def flushed(self) -> LogPosition:
        """Where the log ends now, everything up to it handed to the kernel: what a
        `sync_to` of it (in the replay's syncer thread) makes durable."""
        return self.log.position()

    def sync_to(self, pos: LogPosition) -> None:
        self.log.sync_to(pos)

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

    def begin_checkpoint(self, state: dict[str, Any]) -> bool:
        """Write `state` (taken now by the caller) in a thread of its own, covering the log up
        to here: the log restarts in a new segment now, and the older ones go once the file
        is in place (`finish_checkpoint`). False if one is still being written.

        `state` may hold B_o's arrays as they live (no copy of hundreds of MB on the serve
        thread): the slots that inserts overwrite while the writer reads them are exactly
        the slots that replaying the log past this checkpoint writes again, in the same order,
        so a restore ends in the state that was acknowledged. Everything else in `state` must
        be the caller's copy."""
        if self._writer is not None:
            return False
        self.log.rotate()  # syncs first: the checkpoint never covers an unsynced record
        pos = self.log.position()
        full = {**state, "log_segment": pos.segment, "log_offset": pos.offset}
        self._writing, self._written = (pos, time.monotonic()), None
        self._writer = threading.Thread(target=self._write, args=(full,),
                                        name="bher-checkpoint", daemon=True)
        self._writer.start()
        return True

    def _write(self, full: dict[str, Any]) -> None:
        try:
            self._written = snapshot.save(self.path, full)
            faults.reached("checkpoint_renamed")
        except OSError as exc:
            self._written = exc

    def finish_checkpoint(self, wait: bool = False) -> tuple[int, float] | None:
        """Once the writer is done (with `wait`, after waiting for it): drop the log segments
        the checkpoint covers; its size and seconds, None while it is written, when none was
        begun, or when it failed (said in the log: the episode log still holds everything)."""
        if self._writer is None or (not wait and self._writer.is_alive()):
            return None
        self._writer.join()
        self._writer = None
        assert self._writing is not None
        pos, t0 = self._writing
        self._writing, written = None, self._written
        if isinstance(written, OSError) or written is None:
            log.error("checkpoint failed (%s); the episode log keeps everything, retrying at the "
                      "next checkpoint", written)
            self.path.with_name(self.path.name + ".tmp").unlink(missing_ok=True)
            return None
        self.log.drop_before(pos)
        return written, time.monotonic() - t0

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
        self._check_log(state, pos)
        return state, pos

    def _check_log(self, state: dict[str, Any], pos: LogPosition) -> None:
        """The log segments the checkpoint says follow it must be there: one that is gone
        (or the whole log/ folder) is damage, an ERROR naming it and counted in `log_damage`;
        with `strict` the replay refuses to start instead."""
        missing = self.log.missing_from(pos)
        if not missing:
            return
        held = state.get("core", {}).get("inserted", "?")
        tail_gone = all(s < pos.segment for s in self.log.segments())
        gone = "the log/ folder is empty or gone" if tail_gone else "a gap between its segments"
        why = (f"{self.path} (which holds {held} policy episodes) says the log goes on in "
               f"segment {pos.segment}; {gone}. Every insert acknowledged after that "
               "checkpoint and held there is lost (how many is recorded only in the log)")
        if self.strict:
            raise ValueError(f"cannot restore the replay: episode log segment(s) "
                             f"{', '.join(map(str, missing))} missing: {why}; start without "
                             "--strict to serve what is left")
        for seg in missing:
            self.log.report_missing(seg, why)
        if tail_gone:  # what comes now goes past the checkpoint's position, where it is read
            self.log.continue_at(pos.segment + 1)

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
        self.finish_checkpoint(wait=True)
        self.log.close()
