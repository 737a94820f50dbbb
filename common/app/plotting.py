"""Paper-style figures and tables from run directories (matplotlib, headless).

A run directory holds config.toml and metrics.csv. Runs are grouped by environment and label
(the grid's variant directory name, else the configured variant); each group is drawn as the
mean success rate per epoch with a +-1 std band over its seeds.
"""

from __future__ import annotations

import tomllib
import warnings
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


@dataclass
class RunData:
    path: Path
    env: str
    label: str
    rows: list[dict[str, float]]


def find_runs(dirs: list[Path]) -> list[RunData]:
    from bher.common.envs.registry import canonical_name
    from bher.learner.metrics import read_metrics

    out = []
    for d in dirs:
        for metrics in sorted(Path(d).rglob("metrics.csv")):
            run = metrics.parent
            cfg_path = run / "config.toml"
            if not cfg_path.exists():
                continue
            cfg = tomllib.loads(cfg_path.read_text())
            variant = cfg.get("variant", "bher")
            parent = run.parent.name
            label = parent if parent.startswith(variant) else variant
            rows = read_metrics(metrics)
            if rows:
                out.append(RunData(run, canonical_name(cfg["env"]), label, rows))
    return out


def _curves(runs: list[RunData], column: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = max(len(r.rows) for r in runs)
    data = np.full((len(runs), n), np.nan)
    for i, r in enumerate(runs):
        data[i, : len(r.rows)] = [row[column] for row in r.rows]
    with warnings.catch_warnings():  # epochs where every seed is NaN stay NaN, silently
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.arange(1, n + 1), np.nanmean(data, axis=0), np.nanstd(data, axis=0)


def _groups(runs: list[RunData]) -> dict[str, dict[str, list[RunData]]]:
    groups: dict[str, dict[str, list[RunData]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        groups[r.env][r.label].append(r)
    return groups


def plot_runs(runs: list[RunData], out: Path, variance: bool = False) -> Path:
    groups = _groups(runs)
    envs = sorted(groups)
    fig, axes = plt.subplots(1, len(envs), figsize=(5 * len(envs), 4), squeeze=False)
    for ax, env in zip(axes[0], envs, strict=True):
        for label in sorted(groups[env]):
            members = groups[env][label]
            if variance:
                for column, style in (("her_variance_relabeled", "-"),
                                      ("her_variance_original", "--")):
                    x, mean, std = _curves(members, column)
                    kind = "hindsight" if "relabeled" in column else "original"
                    ax.plot(x, mean, style, label=f"{label}: {kind}")
                    ax.fill_between(x, mean - std, mean + std, alpha=0.15)
            else:
                x, mean, std = _curves(members, "success_rate")
                ax.plot(x, mean, label=f"{label} (n={len(members)})")
                ax.fill_between(x, np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1),
                                alpha=0.2)
        ax.set_title(env)
        ax.set_xlabel("epoch")
        ax.set_ylabel("Q variance across heads in B_h" if variance else "success rate")
        if not variance:
            ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def table(runs: list[RunData], threshold: float = 0.9) -> str:
    """Markdown: final success mean +- std, and the first epoch reaching `threshold`."""
    lines = ["| env | variant | seeds | final success | epoch to 0.9 (reached) |",
             "|---|---|---|---|---|"]
    groups = _groups(runs)
    for env in sorted(groups):
        for label in sorted(groups[env]):
            members = groups[env][label]
            finals = np.array([r.rows[-1]["success_rate"] for r in members])
            firsts = [next((int(row["epoch"]) for row in r.rows
                            if row["success_rate"] >= threshold), None) for r in members]
            hit = [f for f in firsts if f is not None]
            reach = (f"{np.mean(hit):.1f} ± {np.std(hit):.1f} ({len(hit)}/{len(members)})"
                     if hit else f"— (0/{len(members)})")
            lines.append(f"| {env} | {label} | {len(members)} | "
                         f"{np.nanmean(finals):.3f} ± {np.nanstd(finals):.3f} | {reach} |")
    return "\n".join(lines)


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


