"""The run directory's per-epoch metrics: metrics.csv, and where available TensorBoard events.

`bher train` evaluates in line and writes metrics.csv itself (`MetricsLog`). In the service an
epoch's row is made in two places, and each part is written where it is made, without either
process waiting for the other:

- the learner writes its part (env steps, losses, rates) to learner.csv when it closes the
  epoch (`LEARNER_COLUMNS`, with the learner process's `instance`);
- the evaluator writes the success rate to evaluations.csv when it has played the epoch's
  weights (`EVALUATION_COLUMNS`, with the `instance` of the learner whose weights they were);
- metrics.csv is their join by epoch (`join_metrics`), rewritten whole by whichever of the two
  wrote last: every learner row in epoch order, with the success rate of the evaluation of
  that epoch's weights by that same learner process, or empty (NaN) until it is in. An
  evaluation of weights that a learner restart undid (trained after its checkpoint, trained
  again by the resumed process) belongs to another instance and is not joined.

Every file is whole on disk after every row: rows are flushed one by one (a row cut short by a
crash is dropped when the file is opened again) and metrics.csv is replaced by renaming a
complete temporary file, under a lock, so neither a reader nor a crash sees half of it.
"""

from __future__ import annotations

import csv
import fcntl
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

METRIC_COLUMNS = [
    "epoch", "env_steps", "updates", "success_rate", "wall_s", "train_success_rate",
    "critic_loss", "actor_loss", "q_mean", "her_variance_relabeled", "her_variance_original",
    "env_steps_per_s", "updates_per_s", "goal_cells", "goal_cells_new",
]
LEARNER_COLUMNS = [c for c in METRIC_COLUMNS if c != "success_rate"] + ["instance"]
EVALUATION_COLUMNS = ["epoch", "success_rate", "version", "instance", "eval_s"]

METRICS_CSV, LEARNER_CSV, EVALUATIONS_CSV = "metrics.csv", "learner.csv", "evaluations.csv"

_LINE_FIELDS = (("env_steps", "env steps {:.0f}"), ("updates", "updates {:.0f}"),
                ("env_steps_per_s", "{:.0f} steps/s"), ("updates_per_s", "{:.1f} updates/s"))


def epoch_line(row: Mapping[str, Any], *extra: str) -> str:
    """The one line every runner prints for an epoch's row (`bher train`, the learner's and
    the evaluator's logs, `bher run`): its epoch and success (where the row has it), then
    those of its counters and rates it has, then `extra` (what only that runner knows, e.g.
    `bher run`'s CPU shares)."""
    head = f"epoch {int(row['epoch'])}"
    if "success_rate" in row:
        head += f": success {float(row['success_rate']):.3f}"
    parts = [head, *(fmt.format(row[key]) for key, fmt in _LINE_FIELDS if key in row)]
    return "  ".join([*parts, *(e for e in extra if e)])


def _rounded(row: Mapping[str, Any]) -> dict[str, Any]:
    return {k: round(v, 6) if isinstance(v, float) else v for k, v in row.items()}


class CsvLog:
    """Rows appended to one CSV file, each flushed as it is written. The header is on disk
    before any row; `append` keeps the rows already there (a file left empty, or with its last
    row cut short by a crash, is repaired first)."""

    def __init__(self, path: Path, columns: list[str], append: bool = False) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        # an empty file is new too: a process killed before its first row left one (its header
        # still in the buffer), and the resumed one would have appended rows under no header
        new = not (append and path.exists() and path.stat().st_size > 0)
        if not new:
            _drop_torn_line(path)
        self._fh = path.open("w" if new else "a", newline="")
        self._csv = csv.DictWriter(self._fh, fieldnames=columns, extrasaction="ignore")
        if new:
            self._csv.writeheader()
            self._fh.flush()

    def write(self, row: Mapping[str, Any]) -> None:
        self._csv.writerow(_rounded(row))
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


def _drop_torn_line(path: Path) -> None:
    """Cut a last line that a crash left without its newline."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with path.open("r+b") as fh:
            fh.truncate(data.rfind(b"\n") + 1)


class Scalars:
    """An epoch's numbers as TensorBoard scalars, where tensorboard is installed."""

    def __init__(self, run_dir: Path, enabled: bool = True) -> None:
        self._tb: Any = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard not installed: CSV only
                return
            self._tb = SummaryWriter(str(run_dir / "tensorboard"))

    def add(self, row: Mapping[str, Any]) -> None:
        if self._tb is None:
            return
        step = int(row["epoch"])
        for key, value in row.items():
            if key != "epoch" and isinstance(value, int | float) and math.isfinite(value):
                self._tb.add_scalar(key, value, step)
        self._tb.flush()

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


class MetricsLog:
    """metrics.csv written row by row, by a runner that has each row whole (`bher train`)."""

    def __init__(self, run_dir: Path, tensorboard: bool = True, append: bool = False) -> None:
        self.path = run_dir / METRICS_CSV
        self._csv = CsvLog(self.path, METRIC_COLUMNS, append)
        self._scalars = Scalars(run_dir, tensorboard)

    def write(self, row: dict[str, Any]) -> None:
        self._csv.write(row)
        self._scalars.add(_rounded(row))

    def close(self) -> None:
        self._csv.close()
        self._scalars.close()


class PartLog:
    """One side's part of the epoch rows (learner.csv or evaluations.csv), each row followed by
    a new metrics.csv (`join_metrics`) and its numbers in TensorBoard."""

    def __init__(self, run_dir: Path, name: str, columns: list[str], tensorboard: bool = True,
                 append: bool = True) -> None:
        self.run_dir = run_dir
        self._csv = CsvLog(run_dir / name, columns, append)
        self._scalars = Scalars(run_dir, tensorboard)
        self._columns = columns

    def write(self, row: Mapping[str, Any]) -> None:
        self._csv.write(row)
        self._scalars.add({k: v for k, v in row.items() if k in self._columns})
        join_metrics(self.run_dir)

    def close(self) -> None:
        self._csv.close()
        self._scalars.close()


def read_rows(path: Path) -> list[dict[str, str]]:
    """The complete rows of a CSV file written by `CsvLog` (none if it is absent)."""
    if not path.exists():
        return []
    with path.open(newline="") as fh:
        text = fh.read()
    if text and not text.endswith("\n"):  # a row being written, or cut short by a crash
        text = text[:text.rfind("\n") + 1]
    return [r for r in csv.DictReader(text.splitlines()) if None not in r.values()]


def _epoch(row: Mapping[str, str]) -> int | None:
    value = row.get("epoch") or ""
    return int(value) if value.isdigit() else None


def join_metrics(run_dir: Path) -> int:
    """Rewrite metrics.csv from learner.csv and evaluations.csv (module docstring). Returns
    the number of its rows that have a success rate."""
    with (run_dir / "metrics.lock").open("a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # the learner and the evaluator may join at once
        rows: dict[int, dict[str, str]] = {}
        for row in read_rows(run_dir / LEARNER_CSV):  # a resumed learner's rows come later
            if (epoch := _epoch(row)) is not None:
                rows[epoch] = row
        rates: dict[tuple[int, str], str] = {}
        for row in read_rows(run_dir / EVALUATIONS_CSV):
            if (epoch := _epoch(row)) is not None:
                rates[(epoch, row.get("instance") or "")] = row.get("success_rate") or ""
        tmp = run_dir / (METRICS_CSV + ".tmp")
        rated = 0
        with tmp.open("w", newline="") as fh:
            out = csv.DictWriter(fh, fieldnames=METRIC_COLUMNS, extrasaction="ignore")
            out.writeheader()
            for epoch in sorted(rows):
                rate = rates.get((epoch, rows[epoch].get("instance") or ""), "")
                rated += rate != ""
                out.writerow({**rows[epoch], "success_rate": rate})
            fh.flush()
            os.fsync(fh.fileno())
        tmp.replace(run_dir / METRICS_CSV)
    return rated


def keep_rows_through(path: Path, epoch: int) -> None:
    """A resumed learner's learner.csv may be ahead of its checkpoint (rows written after it was
    saved): keep the rows up to the checkpoint's `epoch`, which will not be trained again, and
    drop those of later epochs, which will."""
    if not path.exists():
        return
    _drop_torn_line(path)  # a row cut short by a crash
    lines = path.read_text().splitlines(keepends=True)
    header, rows = lines[:1], lines[1:]
    kept = [r for r in rows if r.split(",", 1)[0].isdigit() and int(r.split(",", 1)[0]) <= epoch]
    if len(kept) != len(rows):
        tmp = path.with_suffix(".tmp")
        tmp.write_text("".join(header + kept))
        tmp.replace(path)


def read_metrics(path: Path) -> list[dict[str, float]]:
    with path.open() as fh:
        return [{k: float(v) if v not in ("", None) else math.nan for k, v in row.items()}
                for row in csv.DictReader(fh)]
