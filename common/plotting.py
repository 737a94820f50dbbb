"""Success-rate figures from run directories' metrics.csv (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def plot_success(metrics_csv: Path, out: Path, title: str = "") -> Path:
    from bher.learner.metrics import read_metrics

    rows = read_metrics(metrics_csv)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([r["epoch"] for r in rows], [r["success_rate"] for r in rows], marker="o")
    ax.set_xlabel("epoch")
    ax.set_ylabel("evaluation success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
