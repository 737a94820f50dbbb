"""The episode log: torn tails are cut, damage elsewhere costs only the records it touches."""

from __future__ import annotations

import logging

import msgpack
import pytest

from bher.replay.episode_log import EpisodeLog, LogPosition


def _payload(i: int) -> bytes:
    return msgpack.packb({"v": 1, "type": "insert", "i": i, "pad": bytes(200 + i % 7)})


def _write(tmp_path, n: int = 200) -> tuple[EpisodeLog, list[int]]:
    log = EpisodeLog(tmp_path / "log")
    ends = []
    for i in range(n):
        log.append(_payload(i))
        ends.append(log.position().offset)
    log.close()
    return log, ends


def _ids(log: EpisodeLog) -> list[int]:
    return [msgpack.unpackb(p)["i"] for _, p in log.records_from(LogPosition(0, 0))]


def test_clean_log_reads_back_in_order(tmp_path) -> None:
    _write(tmp_path)
    log = EpisodeLog(tmp_path / "log")
    assert _ids(log) == list(range(200)) and log.damage == []


@pytest.mark.parametrize("where", ["payload", "length", "crc"])
def test_a_flipped_byte_mid_log_loses_one_record_and_keeps_the_file(tmp_path, caplog,
                                                                    where: str) -> None:
    _, ends = _write(tmp_path)
    seg = tmp_path / "log" / "seg-00000000.log"
    data = bytearray(seg.read_bytes())
    start = ends[79]  # record 80
    data[start + {"length": 1, "crc": 5, "payload": 60}[where]] ^= 0x5A
    seg.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        log = EpisodeLog(tmp_path / "log")
        ids = _ids(log)
    assert ids == [i for i in range(200) if i != 80]
    assert seg.stat().st_size == len(data)  # not truncated
    assert (tmp_path / "log" / "seg-00000000.log.damaged").read_bytes() == bytes(data)
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert errors and "lost" in errors[0].getMessage()
    assert len(log.damage) == 1
    log.append(_payload(999))  # the log goes on after the damage
    log.close()
    assert _ids(EpisodeLog(tmp_path / "log"))[-1] == 999


def test_torn_tail_is_cut_and_nothing_else(tmp_path, caplog) -> None:
    """A torn write can only be what was written after the last fsync (never acknowledged)."""
    _, ends = _write(tmp_path, 199)  # closed: synced, acknowledged
    seg = tmp_path / "log" / "seg-00000000.log"
    record = seg.read_bytes()[ends[197]:ends[198]]
    with seg.open("ab") as fh:  # record 199 half written, as a crash in mid-write leaves it
        fh.write(record[:30])
    with caplog.at_level(logging.WARNING):
        log = EpisodeLog(tmp_path / "log")
    assert _ids(log) == list(range(199))
    assert seg.stat().st_size == ends[198]
    assert not (tmp_path / "log" / "seg-00000000.log.damaged").exists()
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert log.damage == []


@pytest.mark.parametrize("how", ["overwritten", "cut"])
def test_acknowledged_records_lost_at_the_tail_are_damage_not_a_torn_tail(tmp_path, caplog,
                                                                          how: str) -> None:
    """A segment overwritten wholesale (or cut short) after its records were synced: they
    were acknowledged, so this is damage (ERROR, counted, the file kept aside), never a
    'torn tail' that 'was never acknowledged'."""
    log = EpisodeLog(tmp_path / "log")
    for i in range(100):
        log.append(_payload(i))
        log.sync()  # each one acknowledged
    log.close()
    seg = tmp_path / "log" / "seg-00000000.log"
    size = seg.stat().st_size
    spoiled = bytes(size) if how == "overwritten" else seg.read_bytes()[: size // 2]
    seg.write_bytes(spoiled)
    with caplog.at_level(logging.WARNING):
        log = EpisodeLog(tmp_path / "log")
        ids = _ids(log)
    assert len(ids) < 100
    messages = [r.getMessage() for r in caplog.records]
    assert not [m for m in messages if "never acknowledged" in m], messages
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert errors and "acknowledged" in errors[0], errors
    lost = size if how == "overwritten" else size - len(spoiled)
    assert log.damage and log.damaged_bytes() >= lost
    assert (tmp_path / "log" / "seg-00000000.log.damaged").read_bytes() == spoiled
    log.append(_payload(999))  # the log goes on after the damage
    log.close()
    assert _ids(EpisodeLog(tmp_path / "log"))[-1] == 999


def test_damage_in_an_older_segment_is_skipped_and_reported(tmp_path) -> None:
    log = EpisodeLog(tmp_path / "log", segment_bytes=4096)
    for i in range(100):
        log.append(_payload(i))
    log.close()
    first = tmp_path / "log" / "seg-00000000.log"
    data = bytearray(first.read_bytes())
    data[len(data) // 2] ^= 0xFF
    first.write_bytes(bytes(data))
    log = EpisodeLog(tmp_path / "log", segment_bytes=4096)
    ids = _ids(log)
    assert len(ids) == 99 and ids == sorted(ids) and log.damage
