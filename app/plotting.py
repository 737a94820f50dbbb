"""Paper-style figures and tables from run directories (matplotlib, headless).

A run directory holds config.toml and metrics.csv. Runs are grouped by environment and label
(the grid's variant directory name, else the configured variant); each group is drawn as the
mean success rate per epoch over its seeds with a 95% stratified bootstrap confidence band, and
tabulated with the statistics of `bher.app.stats` (rliable).
"""

from __future__ import annotations

import tomllib
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from bher.app.stats import REPS  # noqa: E402


@dataclass
class RunData:
    path: Path
    env: str
    label: str
    rows: list[dict[str, float]]


def find_runs(dirs: list[Path]) -> list[RunData]:
    """The runs under `dirs`, labelled by their variant directory. Where one (env, label) comes
    from more than one grid (OUT of OUT/<env>/<label>/seed<k>), each grid's runs are labelled
    GRID/label, so that they are not pooled."""
    from bher.common.envs.registry import canonical_name
    from bher.common.metrics import read_metrics

    out: list[RunData] = []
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
    grids: dict[tuple[str, str], set[Path]] = defaultdict(set)
    for r in out:
        grids[(r.env, r.label)].add(_grid_of(r.path))
    for r in out:
        if len(grids[(r.env, r.label)]) > 1:
            r.label = f"{_grid_of(r.path).name}/{r.label}"
    return out


def _grid_of(run: Path) -> Path:
    return run.parents[2] if len(run.parents) > 2 else run.parent


def _band(runs: list[RunData], column: str, reps: int,
          seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Epochs, mean over runs and its 95% stratified bootstrap CI (rliable) per epoch of
    `column`; where runs differ in length, each stretch of epochs over the runs that have it.
    Runs with a missing value (NaN) in the column are left out; None if none is left."""
    from bher.app.stats import curve_band

    values = [np.array([row.get(column, np.nan) for row in r.rows], dtype=float) for r in runs]
    values = [v for v in values if v.size and np.all(np.isfinite(v))]
    if not values:
        return None
    n = max(v.size for v in values)
    mean, low, high = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    start = 0
    for end in sorted({v.size for v in values}):
        if end <= start:
            continue
        data = np.stack([v[start:end] for v in values if v.size >= end])
        mean[start:end], low[start:end], high[start:end] = curve_band(data, reps, seed)
        start = end
    return np.arange(1, n + 1), mean, low, high


def _groups(runs: list[RunData]) -> dict[str, dict[str, list[RunData]]]:
    groups: dict[str, dict[str, list[RunData]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        groups[r.env][r.label].append(r)
    return groups


BAND = "shaded: 95% CI of the mean\n(stratified bootstrap, rliable)"


def plot_runs(runs: list[RunData], out: Path, variance: bool = False, reps: int = REPS,
              seed: int = 0, coverage: bool = False) -> Path:
    """One panel per environment, one line per label: the mean over seeds per epoch with a
    shaded 95% CI band, of the success rate (or, with `variance`, B_h's Q variance by origin;
    with `coverage`, the goal cells the exploration episodes reached)."""
    groups = _groups(runs)
    envs = sorted(groups)
    fig, axes = plt.subplots(1, len(envs), figsize=(5 * len(envs), 4.4), squeeze=False)
    for ax, env in zip(axes[0], envs, strict=True):
        for label in sorted(groups[env]):
            members = groups[env][label]
            columns = (("her_variance_relabeled", "-", "hindsight"),
                       ("her_variance_original", "--", "original")) if variance \
                else (("goal_cells", "-", ""),) if coverage else (("success_rate", "-", ""),)
            for column, style, kind in columns:
                band = _band(members, column, reps, seed)
                if band is None:
                    continue
                x, mean, low, high = band
                name = f"{label}: {kind}" if kind else label
                (line,) = ax.plot(x, mean, style, label=f"{name} (n={len(members)})")
                ax.fill_between(x, low, high, alpha=0.2, color=line.get_color())
        ax.set_title(env)
        ax.set_xlabel("epoch")
        ax.set_ylabel("Q variance across heads in B_h" if variance else
                      "goal cells reached by exploration (cumulative)" if coverage else
                      "success rate (mean)")
        if not (variance or coverage):
            ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        handles, names = ax.get_legend_handles_labels()
        handles.append(Patch(color="grey", alpha=0.3))
        names.append(BAND)
        ax.legend(handles, names, fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def statistics(runs: list[RunData], threshold: float = 0.9, reps: int = REPS, seed: int = 0,
               compare: list[str] | None = None, final: int = 0,
               seeds: int | None = None) -> str:
    """Markdown: the per-group scores (IQM and mean with CIs) and the paper's comparisons (or
    the `compare` pairs, X:Y or ENV/X:Y) as probabilities of improvement with CIs; with
    `final` > 0 also the final success (mean over the last `final` epochs), in tables of its
    own."""
    from bher.app import stats
    from bher.common.config.settings import build_config

    seeds = stats.ROBUST_SEEDS if seeds is None else seeds
    groups = _groups(runs)
    by_key: dict[tuple[str, str], stats.GroupStats] = {}
    curves: dict[tuple[str, str], list[list[float]]] = {}
    for env in sorted(groups):
        for label in sorted(groups[env]):
            key = (env, label)
            curves[key] = [[row["success_rate"] for row in r.rows] for r in groups[env][label]]
            by_key[key] = stats.group_stats(env, label, curves[key], threshold, reps, seed)
    labels = {env: sorted(groups[env]) for env in groups}
    if compare:
        pairs = []
        for text in compare:
            wanted = stats.parse_pair(text, sorted(groups))
            found = [p for p in wanted if (p.env, p.x) in by_key and (p.env, p.y) in by_key]
            if not found:
                raise ValueError(f"--compare {text}: no environment has runs of both sides "
                                 f"(labels: {', '.join(sorted({k[1] for k in by_key}))})")
            pairs += found
    else:
        pairs = stats.paper_pairs(labels, lambda env: build_config(env).replay.temperature)
    compared = [stats.pair_stats(p, by_key, reps, seed, seeds) for p in pairs]
    parts = [stats.legend(threshold, reps, seed, final, seeds), "",
             stats.summary_table(list(by_key.values()), threshold)]
    if compared:
        parts += ["", stats.comparison_table(compared, threshold)]
    if final:
        finals = {key: stats.final_stats(*key, curves[key], final, reps, seed) for key in by_key}
        judged = [(p, stats.final_improvement(finals[(p.env, p.x)].scores,
                                              finals[(p.env, p.y)].scores, reps, seed, seeds))
                  for p in pairs]
        parts += ["", stats.final_tables(list(finals.values()), judged, final)]
    return "\n".join(parts)


def coverage_statistics(runs: list[RunData], reps: int = REPS, seed: int = 0,
                        compare: list[str] | None = None, seeds: int | None = None) -> str:
    """Markdown for Appendix D (`stats.coverage_tables`) over the runs that recorded their goal
    coverage (runs from before it have no goal_cells column and are left out, and said so);
    the pairs are `compare`'s, else bher, bher-uniform and her against each other."""
    from bher.app import stats

    curves: dict[tuple[str, str], list[list[float]]] = defaultdict(list)
    skipped = 0
    for r in runs:
        cells = [row.get("goal_cells", float("nan")) for row in r.rows]
        if not cells or not np.all(np.isfinite(cells)):
            skipped += 1
            continue
        curves[(r.env, r.label)].append(cells)
    if not curves:
        raise ValueError("no run has a goal_cells column (runs from before the coverage count)")
    envs = sorted({env for env, _ in curves})
    if compare:
        pairs = [p for text in compare for p in stats.parse_pair(text, envs)]
    else:
        pairs = [stats.Pair("App. D", env, x, y) for env in envs
                 for x, y in stats.COVERAGE_PAIRS]
    pairs = [p for p in pairs if (p.env, p.x) in curves and (p.env, p.y) in curves]
    note = (f"Goal coverage: the cells of a grid over the achieved-goal space (cell: a tenth "
            f"of the task's success distance) that a run's exploration episodes (warm-up not "
            f"counted) reached by each epoch, cumulative. IQM and mean over runs with 95% "
            f"stratified bootstrap CIs (rliable, {reps} resamples, numpy seed {seed}); "
            f"P(X > Y): the probability of improvement, a verdict only where its CI excludes "
            f"0.5.")
    if skipped:
        note += f" {skipped} run(s) without a goal_cells column left out."
    seeds = stats.ROBUST_SEEDS if seeds is None else seeds
    return note + "\n\n" + stats.coverage_tables(dict(curves), pairs, reps, seed, seeds)


def premise_table(runs: list[RunData]) -> str:
    """Markdown for Fig. 2: per group, the epochs whose hindsight transitions in B_h had the
    lower mean Q variance across heads, and the median ratio original / hindsight."""
    lines = ["| env | variant | runs | epochs with hindsight variance < original | "
             "median ratio original / hindsight |", "|---|---|---|---|---|"]
    groups = _groups(runs)
    for env in sorted(groups):
        for label in sorted(groups[env]):
            rel = np.array([row["her_variance_relabeled"] for r in groups[env][label]
                            for row in r.rows], dtype=float)
            orig = np.array([row["her_variance_original"] for r in groups[env][label]
                             for row in r.rows], dtype=float)
            ok = np.isfinite(rel) & np.isfinite(orig) & (rel > 0)
            if not ok.any():
                continue
            lines.append(f"| {env} | {label} | {len(groups[env][label])} | "
                         f"{int((rel[ok] < orig[ok]).sum())} of {int(ok.sum())} | "
                         f"{np.median(orig[ok] / rel[ok]):.2f} |")
    return "\n".join(lines)


def plot_success(metrics_csv: Path, out: Path, title: str = "") -> Path:
    from bher.common.metrics import read_metrics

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


