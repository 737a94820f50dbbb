"""Group commit beside the serve loop: the log's fsync up to a position, then the replies that
waited for it (replay/syncer.py), and the log's `sync_to` it relies on."""

from __future__ import annotations

import threading
import time

import msgpack
import pytest

from bher.replay.episode_log import EpisodeLog, LogPosition
from bher.replay.syncer import Syncer


def _payload(i: int) -> bytes:
    return msgpack.packb({"v": 1, "type": "insert", "i": i, "pad": bytes(100)})


def test_sync_to_marks_what_was_flushed_not_what_came_after(tmp_path) -> None:
    log = EpisodeLog(tmp_path / "log")
    for i in range(5):
        log.append(_payload(i))
    pos = log.position()
    for i in range(5, 8):  # appended while the sync runs elsewhere: not claimed by it
        log.append(_payload(i))
    log.sync_to(pos)
    assert log._acked == pos
    log.sync_to(LogPosition(0, 1))  # an older position: already durable, the mark stays
    assert log._acked == pos
    end = log.position()
    log.close()
    again = EpisodeLog(tmp_path / "log")
    # the restart knows which records could have been answered: those before the mark
    # (close synced the rest, so the mark is now at the end)
    assert again.answered_end == end and again.damage == []
    assert [msgpack.unpackb(p)["i"] for _, p in again.records_from(LogPosition(0, 0))] == \
        list(range(8))
    again.close()


def test_a_position_in_a_rotated_segment_was_synced_by_the_rotation(tmp_path) -> None:
    log = EpisodeLog(tmp_path / "log")
    log.append(_payload(0))
    pos = log.position()
    log.rotate()  # a checkpoint's: syncs the segment it closes
    assert log._acked is not None and log._acked >= pos
    log.append(_payload(1))
    log.sync_to(pos)  # nothing to do, and no fsync of the new segment's file by mistake
    assert log._acked < log.position()
    log.sync_to(log.position())
    assert log._acked == log.position()
    log.close()


def test_replies_wait_for_their_sync_and_keep_their_order() -> None:
    release, synced, sent = threading.Event(), [], []

    def sync_to(pos: LogPosition) -> None:
        release.wait(10)
        synced.append(pos)

    syncer = Syncer(sync_to, lambda q, payload: sent.append((q, payload)))
    try:
        t0 = time.monotonic()
        syncer.submit(LogPosition(0, 10), [("a", b"1"), ("b", b"2")])
        syncer.submit(LogPosition(0, 20), [("c", b"3")])
        assert time.monotonic() - t0 < 0.5  # the serve loop goes on at once
        time.sleep(0.2)
        assert sent == [] and len(syncer) >= 1  # nothing answered before its fsync
        release.set()
        assert syncer.flush(10)
        assert sent == [("a", b"1"), ("b", b"2"), ("c", b"3")]
        # the second turn queued behind the first one's fsync, or was covered by its own:
        # either way every reply came after a sync that reached its position
        assert synced[-1] == LogPosition(0, 20) and len(synced) <= 2
        syncer.submit(LogPosition(0, 30), [("d", b"4")])
    finally:
        syncer.close()
    assert sent[-1] == ("d", b"4") and synced[-1] == LogPosition(0, 30)  # close answers it
    with pytest.raises(RuntimeError, match="closed"):
        syncer.submit(LogPosition(0, 40), [])


def test_a_failed_sync_answers_nothing_and_is_kept() -> None:
    sent: list[object] = []

    def sync_to(pos: LogPosition) -> None:
        raise OSError(5, "Input/output error")

    syncer = Syncer(sync_to, lambda q, payload: sent.append(q))
    try:
        syncer.submit(LogPosition(0, 10), [("a", b"1")])
        assert syncer.flush(10)
        syncer.submit(LogPosition(0, 20), [("b", b"2")])  # nor anything after it
        assert syncer.flush(10)
    finally:
        syncer.close()
    assert sent == [] and isinstance(syncer.error, OSError)
