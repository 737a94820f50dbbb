"""The learner's epoch rows and the evaluations that complete them, apart from the bus.

An epoch's row (env steps, losses, ...) is ready when the learner closes the epoch; its
success rate comes later from the evaluator. The book holds the rows that wait, takes results
as they arrive (published, or fetched after a restart), and hands the rows out in epoch order
once each has its result. `reconcile_metrics` squares a resumed run's metrics.csv with its
checkpoint.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

log = logging.getLogger("bher.learner")

Row = dict[str, Any]


class EvaluationBook:
    """Rows of closed epochs waiting for their success rate, and the rates already in (the
    learner's one thread records the results and writes the rows)."""

    def __init__(self, instance: str) -> None:
        self.instance = instance  # this learner process: results for its weights count
        self.pending: dict[int, Row] = {}
        self.results: dict[int, float] = {}

    def close_epoch(self, epoch: int, row: Row) -> None:
        self.pending[epoch] = row

    def record(self, epoch: int, success_rate: float) -> None:
        """A result the evaluator published (its epoch already checked against the run's)."""
        self.results[epoch] = success_rate

    def take(self, results: dict[int, tuple[float, str]]) -> None:
        """Results the evaluator answered with (epoch: (rate, learner instance)). One counts
        for an epoch this learner will not train again (its row waits here: closed before the
        checkpoint) or for weights of this learner process; the others are results of
        training that a restart undid."""
        for epoch, (rate, instance) in results.items():
            if epoch not in self.results and (epoch in self.pending
                                              or instance == self.instance):
                self.results[epoch] = rate

    def missing(self) -> set[int]:
        """Epochs whose row waits without a result."""
        return set(self.pending) - set(self.results)

    def late(self, epoch: int, lag: int) -> list[int]:
        """Rows more than `lag` epochs behind `epoch` still without a result."""
        return [e for e in self.pending if e <= epoch - lag and e not in self.results]

    def ready_rows(self, final: bool = False) -> list[Row]:
        """The rows, in epoch order, whose result is in, each with its `success_rate`; with
        `final`, every row (NaN where no result came). A row without a result stops the
        rest: metrics.csv is written in order."""
        out = []
        while self.pending:
            epoch = min(self.pending)
            success = self.results.get(epoch)
            if success is None and not final:
                break
            row = self.pending.pop(epoch)
            row["success_rate"] = math.nan if success is None else success
            out.append(row)
        return out

    def state(self) -> tuple[dict[int, Row], dict[int, float]]:
        """What a checkpoint keeps: the waiting rows and the results."""
        return dict(self.pending), dict(self.results)

    def load(self, pending: dict[int, Row], results: dict[int, float]) -> None:
        self.pending = dict(pending)
        self.results.update(results)


def reconcile_metrics(path: Path, epoch: int, pending: dict[int, Row]) -> dict[int, Row]:
    """metrics.csv may be ahead of the checkpoint (rows written after it was saved): keep the
    rows up to the checkpoint's `epoch`, which will not be trained again, and drop those of
    later epochs, which will. Returns `pending` without the rows the file already has."""
    if not path.exists():
        return pending
    lines = path.read_text().splitlines(keepends=True)
    header, rows = lines[:1], lines[1:]
    kept = [r for r in rows if r.split(",", 1)[0].isdigit()
            and int(r.split(",", 1)[0]) <= epoch]
    written = {int(r.split(",", 1)[0]) for r in kept}
    if len(kept) != len(rows):
        tmp = path.with_suffix(".tmp")
        tmp.write_text("".join(header + kept))
        tmp.replace(path)
        log.info("metrics.csv: dropped %d rows of epochs after the checkpoint",
                 len(rows) - len(kept))
    return {e: row for e, row in pending.items() if e not in written}
