"""An append-only, crash-safe log of the inserts the replay acknowledged.

Records live in segment files `seg-<n>.log`; a record is its length (uint32 LE), the CRC32 of
the payload (uint32 LE) and the payload (the insert message exactly as received). The replay
appends every accepted insert and calls `sync` (one fsync for a whole batch of inserts) before
it acknowledges them, so an acknowledged episode survives a SIGKILL or a power cut. A torn
record at the tail (a crash in the middle of a write) is detected by its length or CRC and cut
off on open. Segments older than the last replay checkpoint are deleted, which bounds the log.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

_HEADER = struct.Struct("<II")
MAX_RECORD = 1 << 30


class LogPosition(NamedTuple):
    segment: int
    offset: int


class EpisodeLog:
    def __init__(self, directory: Path, segment_bytes: int = 64 << 20) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.segment_bytes = segment_bytes
        segments = self.segments()
        self._segment = segments[-1] if segments else 0
        path = self._path(self._segment)
        self._truncate_torn_tail(path)
        self._fh = path.open("ab")
        self._dirty = False

    def _path(self, n: int) -> Path:
        return self.dir / f"seg-{n:08d}.log"

    def segments(self) -> list[int]:
        return sorted(int(p.stem[4:]) for p in self.dir.glob("seg-*.log"))

    @staticmethod
    def _read(path: Path, offset: int = 0) -> Iterator[tuple[int, bytes]]:
        """(offset after the record, payload) for every whole, intact record."""
        with path.open("rb") as fh:
            fh.seek(offset)
            pos = offset
            while True:
                head = fh.read(_HEADER.size)
                if len(head) < _HEADER.size:
                    return
                length, crc = _HEADER.unpack(head)
                if length > MAX_RECORD:
                    return
                payload = fh.read(length)
                if len(payload) < length or zlib.crc32(payload) != crc:
                    return
                pos += _HEADER.size + length
                yield pos, payload

    def _truncate_torn_tail(self, path: Path) -> None:
        if not path.exists():
            return
        end = 0
        for offset, _ in self._read(path):
            end = offset
        if path.stat().st_size != end:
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
            for _, payload in self._read(self._path(seg), start):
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
