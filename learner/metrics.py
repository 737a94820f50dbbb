"""The run directory's per-epoch metrics: metrics.csv and, where available, TensorBoard events."""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

METRIC_COLUMNS = [
    "epoch", "env_steps", "updates", "success_rate", "wall_s", "train_success_rate",
    "critic_loss", "actor_loss", "q_mean", "her_variance_relabeled", "her_variance_original",
    "env_steps_per_s", "updates_per_s", "goal_cells", "goal_cells_new",
]


_LINE_FIELDS = (("env_steps", "env steps {:.0f}"), ("updates", "updates {:.0f}"),
                ("env_steps_per_s", "{:.0f} steps/s"), ("updates_per_s", "{:.1f} updates/s"))


def epoch_line(row: Mapping[str, Any], *extra: str) -> str:
    """The one line every runner prints when an epoch's row has its evaluation (`bher train`,
    the learner's log, `bher run`): its epoch and success, then those of its counters and
    rates it has, then `extra` (what only that runner knows, e.g. `bher run`'s CPU shares)."""
    parts = [f"epoch {int(row['epoch'])}: success {float(row['success_rate']):.3f}"]
    parts += [fmt.format(row[key]) for key, fmt in _LINE_FIELDS if key in row]
    return "  ".join([*parts, *(e for e in extra if e)])


class MetricsLog:
    def __init__(self, run_dir: Path, tensorboard: bool = True, append: bool = False) -> None:
        run_dir.mkdir(parents=True, exist_ok=True)
        self.path = run_dir / "metrics.csv"
        # an empty file is new too: a learner killed before its first row left one (its header
        # still in the buffer), and the resumed learner then appended rows under no header
        new = not (append and self.path.exists() and self.path.stat().st_size > 0)
        self._fh = self.path.open("w" if new else "a", newline="")
        self._csv = csv.DictWriter(self._fh, fieldnames=METRIC_COLUMNS, extrasaction="ignore")
        if new:
            self._csv.writeheader()
            self._fh.flush()
        self._tb: Any = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard not installed: CSV only
                pass
            else:
                self._tb = SummaryWriter(str(run_dir / "tensorboard"))

    def write(self, row: dict[str, Any]) -> None:
        row = {k: round(v, 6) if isinstance(v, float) else v for k, v in row.items()}
        self._csv.writerow(row)
        self._fh.flush()
        if self._tb is not None:
            step = int(row["epoch"])
            for key, value in row.items():
                if key != "epoch" and isinstance(value, int | float) and math.isfinite(value):
                    self._tb.add_scalar(key, value, step)
            self._tb.flush()

    def close(self) -> None:
        self._fh.close()
        if self._tb is not None:
            self._tb.close()


def read_metrics(path: Path) -> list[dict[str, float]]:
    with path.open() as fh:
        return [{k: float(v) if v not in ("", None) else math.nan for k, v in row.items()}
                for row in csv.DictReader(fh)]
