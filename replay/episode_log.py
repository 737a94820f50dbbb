"""An append-only, crash-safe log of the inserts the replay acknowledged.

Records live in segment files `seg-<n>.log`; a record is its length (uint32 LE), the CRC32 of
the payload (uint32 LE) and the payload (the insert message exactly as received). The replay
appends every accepted insert and calls `sync` (one fsync for a whole batch of inserts) before
it acknowledges them, so an acknowledged episode survives a SIGKILL or a power cut.

After each fsync the log records how far it is synced in `acked` (segment, offset and their
CRC32, fsynced): everything before that mark may have been acknowledged. A torn write can only
lie after it, so a damaged stretch at the tail past the mark is cut off on open as the torn
tail of an interrupted write (a WARNING); anything lost before the mark is damage. Segments
older than the last replay checkpoint are deleted, which bounds the log.

Damage (a flipped byte, a bad sector, a segment overwritten or cut short) costs only the
records it touches: readers resynchronize on the next intact record (a plausible length, a
msgpack map, a matching CRC32: a false match is a 1 in 4 billion event), the damaged segment is
copied aside once (`seg-<n>.log.damaged`) and kept, and the damaged stretches are reported
(`damage`) and logged as errors with the bytes lost.
"""

from __future__ import annotations

import logging
import os
import shutil
import struct
import threading
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO, NamedTuple

from bher.replay import faults

_HEADER = struct.Struct("<II")
_MARK = struct.Struct("<QQI")  # segment, offset, CRC32 of the two
MARK_FILE = "acked"
MAX_RECORD = 1 << 30
_MAP_PREFIX = frozenset([*range(0x80, 0x90), 0xDE, 0xDF])  # msgpack map headers
log = logging.getLogger("bher.replay.log")


class Damage(NamedTuple):
    """A stretch of a segment that holds no intact record, followed by intact ones."""

    segment: int
    start: int
    end: int


def _record_at(data: memoryview, pos: int) -> tuple[int, bytes] | None:
    """(end, payload) of an intact record starting at `pos`, else None."""
    if pos + _HEADER.size >= len(data):
        return None
    length, crc = _HEADER.unpack_from(data, pos)
    end = pos + _HEADER.size + length
    if length == 0 or length > MAX_RECORD or end > len(data):
        return None
    if data[pos + _HEADER.size] not in _MAP_PREFIX:
        return None
    payload = bytes(data[pos + _HEADER.size:end])
    return (end, payload) if zlib.crc32(payload) == crc else None


def _records(data: bytes, offset: int = 0) -> Iterator[tuple[int, int, bytes | None]]:
    """(start, end, payload) for every intact record from `offset`; (start, end, None) for a
    damaged stretch, which runs either to the next intact record or to the end of the data."""
    view, pos = memoryview(data), offset
    while pos < len(view):
        found = _record_at(view, pos)
        if found is not None:
            yield pos, found[0], found[1]
            pos = found[0]
            continue
        nxt = pos + 1
        while nxt < len(view) and _record_at(view, nxt) is None:
            nxt += 1
        yield pos, nxt, None
        pos = nxt


class LogPosition(NamedTuple):
    segment: int
    offset: int


class EpisodeLog:
    def __init__(self, directory: Path, segment_bytes: int = 64 << 20) -> None:
        if segment_bytes < 1:
            raise ValueError(f"log segment bytes must be >= 1, not {segment_bytes}")
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.segment_bytes = segment_bytes
        self.damage: list[Damage] = []
        segments = self.segments()
        mark_path = self.dir / MARK_FILE
        fresh = not segments and not mark_path.exists()
        self._mark_fd = os.open(mark_path, os.O_RDWR | os.O_CREAT, 0o644)
        # None: no mark (a log of an older version) or an unreadable one: all of it counts as
        # acknowledged, so that nothing acknowledged can be cut as a torn tail
        self._acked: LogPosition | None = LogPosition(0, 0) if fresh else self._read_mark()
        # records from here on were written but never synced, so never answered (None: not
        # known, all of it may have been)
        self.answered_end: LogPosition | None = self._acked
        self._segment = self._open_tail(segments)
        self._fh: BinaryIO = self._path(self._segment).open("ab")
        # held while a sync runs and while the segment file changes: a sync may run in a
        # thread beside the one that appends (`sync_to`), never beside a rotation
        self._lock = threading.Lock()
        self._write_mark(self._here())  # what the log holds now is what a restart restores
        if fresh:
            _fsync_dir(self.dir)

    def _path(self, n: int) -> Path:
        return self.dir / f"seg-{n:08d}.log"

    def segments(self) -> list[int]:
        return sorted(int(p.stem[4:]) for p in self.dir.glob("seg-*.log"))

    # -- the acknowledged mark ------------------------------------------------------------------

    def _read_mark(self) -> LogPosition | None:
        raw = os.pread(self._mark_fd, _MARK.size, 0)
        if len(raw) == _MARK.size:
            seg, offset, crc = _MARK.unpack(raw)
            if zlib.crc32(raw[:16]) == crc:
                return LogPosition(seg, offset)
        if raw:
            log.error("episode log %s: its acknowledged mark is unreadable; all of the log "
                      "counts as acknowledged", self.dir / MARK_FILE)
        return None

    def _write_mark(self, pos: LogPosition) -> None:
        """Record how far the log is synced: a restart never calls what is before it torn."""
        head = struct.pack("<QQ", *pos)
        os.pwrite(self._mark_fd, head + struct.pack("<I", zlib.crc32(head)), 0)
        os.fdatasync(self._mark_fd)
        self._acked = pos

    def _acked_end(self, seg: int, size: int) -> int:
        """How many bytes of segment `seg` were synced (and so perhaps acknowledged)."""
        if self._acked is None or seg < self._acked.segment:
            return size
        return self._acked.offset if seg == self._acked.segment else 0

    # -- reading and damage ---------------------------------------------------------------------

    def _read(self, seg: int, offset: int = 0) -> Iterator[tuple[int, bytes]]:
        """(offset of the record, payload) for every intact record, skipping damage in the
        middle of the segment (reported once per stretch)."""
        data = self._path(seg).read_bytes()
        for start, end, payload in _records(data, offset):
            if payload is not None:
                yield start, payload
            elif end < len(data) or seg != self._segment:  # older segments were synced whole
                self._report(Damage(seg, start, end))

    def _report(self, damage: Damage, acknowledged_tail: bool = False) -> None:
        if damage in self.damage:
            return
        self.damage.append(damage)
        path = self._path(damage.segment)
        aside = path.with_name(path.name + ".damaged")
        if path.exists() and not aside.exists():
            shutil.copyfile(path, aside)
        kept = f"a copy of the segment is kept as {aside.name}" if path.exists() else \
            "the segment file is gone"
        if acknowledged_tail:
            log.error("episode log %s: bytes %d-%d, synced and acknowledged, are damaged or "
                      "missing: %d bytes lost (the records there, at least one insert); %s",
                      path, damage.start, damage.end, damage.end - damage.start, kept)
        else:
            log.error("episode log %s is damaged at bytes %d-%d: %d bytes skipped (the records "
                      "there, at least one insert, are lost; the records after it are read); "
                      "%s", path, damage.start, damage.end, damage.end - damage.start, kept)

    def damaged_bytes(self) -> int:
        return sum(d.end - d.start for d in self.damage)

    def _open_tail(self, segments: list[int]) -> int:
        """The segment to append to. Before appending: cut a torn tail (past the acknowledged
        mark) off the last segment, and report anything lost before the mark."""
        acked, last = self._acked, (segments[-1] if segments else None)
        if acked is not None and acked != (0, 0) and (last is None or acked.segment > last):
            if acked.offset > 0:  # synced, yet its file is gone
                self._report(Damage(acked.segment, 0, acked.offset), acknowledged_tail=True)
            # a new segment past it: a checkpoint's log position is never ahead of new records
            return acked.segment + 1 if acked.offset else acked.segment
        if last is None:
            return 0
        path = self._path(last)
        data = path.read_bytes()
        tail = len(data)  # where the trailing damage starts, if there is any
        for start, stop, payload in _records(data):
            if payload is None and stop < len(data):
                self._report(Damage(last, start, stop))
            elif payload is None:
                tail = start
        acked_end = self._acked_end(last, len(data))
        if tail < acked_end:
            self._report(Damage(last, tail, max(acked_end, len(data))), acknowledged_tail=True)
        elif tail < len(data):
            log.warning("episode log %s: cut a torn tail of %d bytes after the last fsync (a "
                        "write the crash interrupted; it was never acknowledged)", path,
                        len(data) - tail)
        if tail < len(data):
            with path.open("r+b") as fh:
                fh.truncate(tail)
                os.fsync(fh.fileno())
        return last

    # -- writing --------------------------------------------------------------------------------

    def append(self, payload: bytes) -> None:
        if self._fh.tell() >= self.segment_bytes:
            self.rotate()
        record = _HEADER.pack(len(payload), zlib.crc32(payload)) + payload
        faults.reached("log_torn", lambda: self._write_flushed(record[: len(record) // 2]))
        self._fh.write(record)
        faults.reached("log_write", self._fh.flush)

    def _write_flushed(self, data: bytes) -> None:
        self._fh.write(data)
        self._fh.flush()

    def rotate(self) -> None:
        """Start a new segment (the checkpoint does, so that the older ones can go)."""
        with self._lock:
            self._sync_to(self.position())
            self._fh.close()
            self._segment += 1
            self._fh = self._path(self._segment).open("ab")
            faults.reached("segment_rotate")
            _fsync_dir(self.dir)

    def sync(self) -> None:
        """Make everything appended so far durable (one fsync for the batch), then move the
        acknowledged mark past it."""
        with self._lock:
            self._sync_to(self.position())

    def sync_to(self, pos: LogPosition) -> None:
        """Make the log durable up to `pos` (from `position`) and move the acknowledged mark
        to it; from any thread, also while the appending thread goes on appending (the
        replay's syncer). A position already synced (by a later sync, or by the rotation
        that closed its segment) costs nothing."""
        with self._lock:
            self._sync_to(pos)

    def _sync_to(self, pos: LogPosition) -> None:
        if self._acked is not None and pos <= self._acked:
            return
        # a position not synced yet lies in the open segment: a rotation syncs the segment
        # it closes, and moves the mark past it
        os.fsync(self._fh.fileno())
        faults.reached("log_synced")
        self._write_mark(pos)
        faults.reached("log_acked")

    def _here(self) -> LogPosition:
        return LogPosition(self._segment, self._fh.tell())

    def position(self) -> LogPosition:
        """Where the log ends, everything appended so far handed to the kernel (not yet
        durable: `sync_to` it). Called by the thread that appends."""
        self._fh.flush()
        return self._here()

    def missing_from(self, pos: LogPosition) -> list[int]:
        """Segments from `pos` on that should be here and are not: a gap between the segments
        there are, or `pos`'s own segment when none from it on is (a checkpoint is written
        after the log moved on to that segment, so it exists whenever the checkpoint does)."""
        have = [s for s in self.segments() if s >= pos.segment]
        if not have:
            return [pos.segment]
        expected = range(pos.segment, have[-1] + 1)
        return [s for s in expected if s not in set(have)]

    def report_missing(self, seg: int, why: str) -> None:
        """A segment file that is gone: counted as damage (no bytes of it can be read)."""
        damage = Damage(seg, 0, 0)
        if damage not in self.damage:
            self.damage.append(damage)
            log.error("episode log %s is missing: %s", self._path(seg), why)

    def continue_at(self, seg: int) -> None:
        """Append from segment `seg` on (past a gap, so that a restart reads what comes now);
        an empty segment this log opened below it is removed."""
        if seg <= self._segment:
            return
        with self._lock:
            self._sync_to(self.position())
            self._fh.close()
            old = self._path(self._segment)
            if old.exists() and old.stat().st_size == 0:
                old.unlink()
            self._segment = seg
            self._fh = self._path(seg).open("ab")
            self._write_mark(self._here())
            _fsync_dir(self.dir)

    def records_from(self, pos: LogPosition) -> Iterator[tuple[LogPosition, bytes]]:
        """(where, payload) of every record appended after `pos`, in order."""
        for seg in self.segments():
            if seg < pos.segment:
                continue
            start = pos.offset if seg == pos.segment else 0
            for offset, payload in self._read(seg, start):
                yield LogPosition(seg, offset), payload

    def describe(self, pos: LogPosition) -> str:
        return f"{self._path(pos.segment)} at byte {pos.offset}"

    def drop_before(self, pos: LogPosition) -> None:
        """Delete segments wholly before `pos` (a checkpoint covers them)."""
        for seg in self.segments():
            if seg < pos.segment:
                self._path(seg).unlink(missing_ok=True)

    def size_bytes(self) -> int:
        return sum(self._path(s).stat().st_size for s in self.segments())

    def close(self) -> None:
        with self._lock:
            self._sync_to(self.position())
            self._fh.close()
            os.close(self._mark_fd)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, data: bytes | Callable[[BinaryIO], object]) -> None:
    """Write to a temporary file, fsync, rename over `path`, fsync the directory. `data` is
    the bytes, or a function that writes them to the file it is given (no copy in memory)."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as fh:
        if callable(data):
            data(fh)
        else:
            fh.write(data)
        fh.flush()
        faults.reached("checkpoint_write")
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)
