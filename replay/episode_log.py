"""An append-only, crash-safe log of the inserts the replay acknowledged.

Records live in segment files `seg-<n>.log`; a record is its length (uint32 LE), the CRC32 of
the payload (uint32 LE) and the payload (the insert message exactly as received). The replay
appends every accepted insert and calls `sync` (one fsync for a whole batch of inserts) before
it acknowledges them, so an acknowledged episode survives a SIGKILL or a power cut. A torn
record at the tail (a crash in the middle of a write) is detected by its length or CRC and cut
off on open. Segments older than the last replay checkpoint are deleted, which bounds the log.

Damage anywhere else (a flipped byte, a bad sector) costs only the records it touches: readers
resynchronize on the next intact record (a plausible length, a msgpack map, a matching CRC32:
a false match is a 1 in 4 billion event), the damaged segment is copied aside once
(`seg-<n>.log.damaged`) and kept, and the damaged stretches are reported (`damage`) and logged
as errors with the bytes skipped.
"""

from __future__ import annotations

import logging
import os
import shutil
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

_HEADER = struct.Struct("<II")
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
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.segment_bytes = segment_bytes
        self.damage: list[Damage] = []
        segments = self.segments()
        self._segment = segments[-1] if segments else 0
        path = self._path(self._segment)
        self._truncate_torn_tail(self._segment)
        self._fh = path.open("ab")
        self._dirty = False

    def _path(self, n: int) -> Path:
        return self.dir / f"seg-{n:08d}.log"

    def segments(self) -> list[int]:
        return sorted(int(p.stem[4:]) for p in self.dir.glob("seg-*.log"))

    def _read(self, seg: int, offset: int = 0) -> Iterator[tuple[int, bytes]]:
        """(offset after the record, payload) for every intact record, skipping damage in
        the middle of the segment (reported once per stretch)."""
        path = self._path(seg)
        data = path.read_bytes()
        for start, end, payload in _records(data, offset):
            if payload is not None:
                yield end, payload
            elif end < len(data) or seg != self._segment:  # older segments were synced whole
                self._report(Damage(seg, start, end))

    def _report(self, damage: Damage) -> None:
        if damage in self.damage:
            return
        self.damage.append(damage)
        path = self._path(damage.segment)
        aside = path.with_name(path.name + ".damaged")
        if not aside.exists():
            shutil.copyfile(path, aside)
        log.error("episode log %s is damaged at bytes %d-%d: %d bytes skipped (the records "
                  "there, at least one insert, are lost; the records after it are read); a "
                  "copy of the segment is kept as %s", path, damage.start, damage.end,
                  damage.end - damage.start, aside.name)

    def _truncate_torn_tail(self, seg: int) -> None:
        path = self._path(seg)
        if not path.exists():
            return
        data = path.read_bytes()
        end = 0
        for start, stop, payload in _records(data):
            if payload is not None:
                end = stop
            elif stop < len(data):
                self._report(Damage(seg, start, stop))
            else:
                end = start  # damage up to the end: the torn tail of an interrupted write
        if len(data) != end:
            log.warning("episode log %s: cut a torn tail of %d bytes (a write the crash "
                        "interrupted; it was never acknowledged)", path, len(data) - end)
            with path.open("r+b") as fh:
                fh.truncate(end)

    def append(self, payload: bytes) -> None:
        if self._fh.tell() >= self.segment_bytes:
            self._rotate()
        self._fh.write(_HEADER.pack(len(payload), zlib.crc32(payload)))
        self._fh.write(payload)
        self._dirty = True

    def _rotate(self) -> None:
        self.sync()
        self._fh.close()
        self._segment += 1
        self._fh = self._path(self._segment).open("ab")
        _fsync_dir(self.dir)

    def sync(self) -> None:
        """Make everything appended so far durable (one fsync for the batch)."""
        if self._dirty:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._dirty = False

    def position(self) -> LogPosition:
        self._fh.flush()
        return LogPosition(self._segment, self._fh.tell())

    def read_from(self, pos: LogPosition) -> Iterator[bytes]:
        """Every payload appended after `pos`, in order."""
        for seg in self.segments():
            if seg < pos.segment:
                continue
            start = pos.offset if seg == pos.segment else 0
            for _, payload in self._read(seg, start):
                yield payload

    def drop_before(self, pos: LogPosition) -> None:
        """Delete segments wholly before `pos` (a checkpoint covers them)."""
        for seg in self.segments():
            if seg < pos.segment:
                self._path(seg).unlink(missing_ok=True)

    def size_bytes(self) -> int:
        return sum(self._path(s).stat().st_size for s in self.segments())

    def close(self) -> None:
        self.sync()
        self._fh.close()


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, data: bytes) -> None:
    """Write to a temporary file, fsync, rename over `path`, fsync the directory."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)
