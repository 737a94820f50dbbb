"""A log segment the checkpoint says follows it, gone (the log/ folder deleted, or a gap), is
damage: an ERROR naming it, counted in log_damage; --strict refuses to start; and what comes
after the restart is written where the next restart reads it."""

from __future__ import annotations

import logging
import shutil

import msgpack
import pytest

from bher.replay.durability import Durability


def rec(name: str) -> bytes:
    """A record as the log holds them: a msgpack map (anything else reads as damage)."""
    return msgpack.packb({"r": name})


def _written(tmp_path) -> None:
    d = Durability(tmp_path)
    d.append_insert(rec("before"))
    d.sync()
    assert d.checkpoint(lambda: {"core": {"inserted": 1}}) is not None
    d.append_insert(rec("after-1"))  # acknowledged after the checkpoint: only the log has it
    d.append_insert(rec("after-2"))
    d.sync()
    d.close()


def test_a_deleted_log_folder_is_damage_and_new_records_are_read_after_the_next_restart(
        tmp_path, caplog) -> None:
    _written(tmp_path)
    shutil.rmtree(tmp_path / "log")
    with caplog.at_level(logging.ERROR):
        d = Durability(tmp_path)
        state, pos = d.load_checkpoint()
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and f"seg-{pos.segment:08d}.log is missing" in errors[0]
    assert "holds 1 policy episodes" in errors[0] and "lost" in errors[0]
    assert d.stats()["log_damage"] == 1 and list(d.records_from(pos)) == []
    d.append_insert(rec("new"))  # acknowledged by the restarted replay
    d.sync()
    d.close()
    again = Durability(tmp_path)
    state, pos = again.load_checkpoint()
    assert [p for _, p in again.records_from(pos)] == [rec("new")]
    again.close()


def test_strict_refuses_to_start(tmp_path) -> None:
    _written(tmp_path)
    shutil.rmtree(tmp_path / "log")
    d = Durability(tmp_path, strict=True)
    with pytest.raises(ValueError, match="missing"):
        d.load_checkpoint()
    d.close()


def test_a_gap_between_segments_is_named(tmp_path, caplog) -> None:
    d = Durability(tmp_path, segment_bytes=1)  # every record in a segment of its own
    assert d.checkpoint(lambda: {"core": {"inserted": 0}}) is not None
    for i in range(3):
        d.append_insert(rec(str(i)))
        d.sync()
    d.close()
    segs = d.log.segments()
    (tmp_path / "log" / f"seg-{segs[1]:08d}.log").unlink()
    with caplog.at_level(logging.ERROR):
        d = Durability(tmp_path)
        _, pos = d.load_checkpoint()
    assert any(f"seg-{segs[1]:08d}.log is missing" in r.getMessage() for r in caplog.records)
    assert d.stats()["log_damage"] == 1
    d.close()
