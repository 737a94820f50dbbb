"""The statistics `bher plot` reports, as the field now reports them (Agarwal et al. 2021, "Deep
Reinforcement Learning at the Edge of the Statistical Precipice"), computed with their `rliable`
package: no bootstrap here is our own.

Per run, two scalar scores:
- `auc`: the mean evaluation success over all the epochs the run evaluated, i.e. the area under
  its learning curve divided by its length (higher is better);
- `epochs`: the first epoch whose evaluation reached the threshold (0.9), a run that never did
  counted at its budget + 1, the budget being the epochs it evaluated (lower is better).
On request a third, in tables of its own (so the first two's tables are the same with or
without it): `final`, the mean success over the run's last N epochs (higher is better), which
tells a run that gets there and stays from one that gets there and falls back.

Across the seeds of one (environment, label) group: the interquartile mean (IQM) and the mean of
each score with 95% stratified bootstrap confidence intervals (`rliable.library.
get_interval_estimates`, percentile method; the two scores are its two "tasks", each resampled
over the runs). For a pair of groups X, Y of one environment: the probability of improvement
P(X > Y) (the Mann-Whitney U statistic over the seed pairs, a tie counting one half) with its CI
from rliable's independent stratified bootstrap, for `epochs` on the negated scores (P(X reaches
the threshold sooner)). A comparison is called separable when its CI excludes 0.5. The IQM and
the probability of improvement inside the bootstraps are numpy forms of rliable's
`metrics.aggregate_iqm` and `metrics.probability_of_improvement` (the same numbers, tested),
since scipy's per-call overhead made the tables take minutes.

rliable's bootstraps draw from numpy's global random generator; each interval here seeds it with
`seed` first (and restores its state after), so a table is the same on every run and equal to
rliable called directly after `numpy.random.seed(seed)`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

Score = Literal["auc", "epochs"]
SCORES: tuple[Score, ...] = ("auc", "epochs")
CI_SIZE = 0.95
REPS = 10_000
"""Bootstrap resamples of every CI. Measured on the 10-seed grid: with 10 runs a side a CI end
moves by at most 0.01 across bootstrap seeds at 10 000 resamples, by up to 0.04 at 2 000."""


@dataclass(frozen=True)
class RunScores:
    auc: float
    """Mean evaluation success over the run's epochs."""
    epochs: int
    """First epoch reaching the threshold, budget + 1 where none did."""
    reached: bool
    budget: int
    """Epochs the run evaluated."""


def run_scores(success: Sequence[float], threshold: float) -> RunScores:
    """The two scores of one run from its success rate per epoch (epoch 1 first)."""
    rates = np.asarray(success, dtype=float)
    if rates.size == 0:
        raise ValueError("a run with no evaluated epoch has no score")
    hits = np.flatnonzero(rates >= threshold)
    budget = int(rates.size)
    first = int(hits[0]) + 1 if hits.size else budget + 1
    return RunScores(float(np.nanmean(rates)), first, bool(hits.size), budget)


@contextlib.contextmanager
def _seeded(seed: int) -> Iterator[None]:
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


@dataclass(frozen=True)
class Estimate:
    """A point estimate with its 95% bootstrap confidence interval; for a probability of
    improvement also how many of `of` bootstrap seeds put the CI on the same side of 0.5 as
    this one (`robust`; `of` 0: not checked)."""

    value: float
    low: float
    high: float
    kept: int = 0
    of: int = 0

    def excludes(self, x: float) -> bool:
        return self.low > x or self.high < x

    @property
    def side(self) -> int:
        """1: the CI is above 0.5, -1: below, 0: it holds 0.5 (not separable)."""
        return 1 if self.low > 0.5 else -1 if self.high < 0.5 else 0

    @property
    def borderline(self) -> bool:
        """The verdict changes with the bootstrap's seed."""
        return self.of > 0 and self.kept < self.of


ROBUST_SEEDS = 10
"""Bootstrap seeds each probability of improvement is recomputed with (seed, seed + 1, ...):
a verdict that they do not all give is marked borderline, with how many keep it."""


def robust(compute: Callable[[int], Estimate], seed: int,
           seeds: int = ROBUST_SEEDS) -> Estimate:
    """`compute(seed)`, with how many of `seeds` bootstrap seeds give its side of 0.5."""
    main = compute(seed)
    if seeds <= 1:
        return main
    kept = 1 + sum(compute(seed + i).side == main.side for i in range(1, seeds))
    return dataclasses.replace(main, kept=kept, of=seeds)


def iqm(scores: np.ndarray, axis: int | None = None) -> np.ndarray:
    """The interquartile mean, as rliable's metrics.aggregate_iqm (scipy's trim_mean with
    proportion 0.25: int(n / 4) scores cut at each end), without scipy's per-call overhead
    (the bootstraps call it thousands of times); along `axis`, or of all scores."""
    x = np.asarray(scores, dtype=float)
    if axis is None:
        x, axis = x.reshape(-1), 0
    x = np.sort(x, axis=axis)
    n = x.shape[axis]
    cut = int(0.25 * n)
    return np.mean(np.take(x, np.arange(cut, n - cut), axis=axis), axis=axis)


def improvement_probability(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) per column (task) of two (runs x tasks) matrices, ties counted one half: the
    Mann-Whitney U statistic over n_x * n_y, what rliable's metrics.probability_of_improvement
    computes for one task with scipy (identical columns: 0.5 there, and here)."""
    gt = (x[:, None, :] > y[None, :, :]).mean(axis=(0, 1))
    eq = (x[:, None, :] == y[None, :, :]).mean(axis=(0, 1))
    return gt + 0.5 * eq


def _scores_matrix(scores: dict[Score, Sequence[float]], sign: dict[Score, float]) -> np.ndarray:
    """runs x 2: the two scores as rliable's two tasks (each resampled over runs on its own)."""
    return np.stack([sign[k] * np.asarray(scores[k], dtype=float) for k in SCORES], axis=1)


def aggregate(scores: dict[Score, Sequence[float]], reps: int,
              seed: int) -> tuple[dict[Score, Estimate], dict[Score, Estimate]]:
    """IQM and mean of each score over one group's runs, each with its 95% stratified
    bootstrap CI (rliable.library.get_interval_estimates on the runs x 2 score matrix)."""
    matrix = _scores_matrix(scores, {k: 1.0 for k in SCORES})
    p, c = _iqm_and_mean(matrix, reps, seed)
    k = len(SCORES)
    iqms = {name: _estimate(p, c, i) for i, name in enumerate(SCORES)}
    means = {name: _estimate(p, c, k + i) for i, name in enumerate(SCORES)}
    return iqms, means


def _estimate(point: np.ndarray, ci: np.ndarray, i: int) -> Estimate:
    """Entry i of a point vector and its 2 x n CI array."""
    return Estimate(float(point[i]), float(ci[0, i]), float(ci[1, i]))


def _iqm_and_mean(matrix: np.ndarray, reps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """[IQM of each column, mean of each column] of a runs x scores matrix, point and 2 x CI
    (rliable.library.get_interval_estimates, each column resampled over the runs)."""
    from rliable import library

    def iqm_and_mean(m: np.ndarray) -> np.ndarray:
        return np.concatenate([iqm(m, axis=0), np.mean(m, axis=0)])

    with _seeded(seed):
        point, ci = library.get_interval_estimates({"x": matrix}, iqm_and_mean, reps=reps,
                                                   confidence_interval_size=CI_SIZE)
    return point["x"], ci["x"]


def _improvement(mx: np.ndarray, my: np.ndarray, reps: int,
                 seed: int) -> tuple[np.ndarray, np.ndarray]:
    """P(X > Y) of each column of two runs x scores matrices, point and 2 x CI (rliable's
    independent stratified bootstrap of the two groups' runs)."""
    from rliable import library

    with _seeded(seed):
        point, ci = library.get_interval_estimates({"x,y": [mx, my]}, improvement_probability,
                                                   reps=reps, confidence_interval_size=CI_SIZE)
    return point["x,y"], ci["x,y"]


LOWER_IS_BETTER: dict[Score, bool] = {"auc": False, "epochs": True}


def improvement(x: dict[Score, Sequence[float]], y: dict[Score, Sequence[float]], reps: int,
                seed: int, seeds: int = ROBUST_SEEDS) -> dict[Score, Estimate]:
    """P(X better than Y) for each score (higher mean success; fewer epochs to the threshold)
    with its CI (rliable's independent stratified bootstrap of the two groups' runs)."""
    sign = {k: -1.0 if LOWER_IS_BETTER[k] else 1.0 for k in SCORES}
    mx, my = _scores_matrix(x, sign), _scores_matrix(y, sign)
    runs: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def at(i: int, s: int) -> Estimate:
        if s not in runs:  # both scores come from one bootstrap per seed
            runs[s] = _improvement(mx, my, reps, s)
        return _estimate(*runs[s], i)

    return {name: robust(lambda s, i=i: at(i, s), seed, seeds)
            for i, name in enumerate(SCORES)}


def final_score(success: Sequence[float], last: int) -> float:
    """The mean success over a run's last `last` epochs (all of them where it has fewer)."""
    rates = np.asarray(success, dtype=float)
    if rates.size == 0:
        raise ValueError("a run with no evaluated epoch has no score")
    if last < 1:
        raise ValueError("the final score needs at least 1 epoch")
    return float(np.nanmean(rates[-last:]))


@dataclass(frozen=True)
class FinalStats:
    """One group's final success: IQM and mean over its runs, each with its 95% CI."""

    env: str
    label: str
    runs: int
    iqm: Estimate
    mean: Estimate
    scores: tuple[float, ...]


def final_stats(env: str, label: str, success: Sequence[Sequence[float]], last: int,
                reps: int, seed: int) -> FinalStats:
    scores = tuple(final_score(s, last) for s in success)
    p, c = _iqm_and_mean(np.asarray(scores, dtype=float)[:, None], reps, seed)
    return FinalStats(env, label, len(scores), _estimate(p, c, 0), _estimate(p, c, 1), scores)


def final_improvement(x: Sequence[float], y: Sequence[float], reps: int, seed: int,
                      seeds: int = ROBUST_SEEDS) -> Estimate:
    """P(X's final success > Y's) with its CI (and how many of `seeds` bootstrap seeds keep
    its verdict)."""
    mx, my = np.asarray(x, dtype=float)[:, None], np.asarray(y, dtype=float)[:, None]
    return robust(lambda s: _estimate(*_improvement(mx, my, reps, s), 0), seed, seeds)


def curve_band(curves: np.ndarray, reps: int, seed: int) -> tuple[np.ndarray, np.ndarray,
                                                                   np.ndarray]:
    """Mean over runs per epoch of a (runs x epochs) array with its 95% stratified bootstrap CI
    (the epochs as rliable's trailing axis); returns mean, low, high per epoch."""
    from rliable import library

    data = np.asarray(curves, dtype=float)[:, None, :]  # runs x 1 task x epochs

    def mean_per_epoch(scores: np.ndarray) -> np.ndarray:
        return np.mean(scores, axis=(0, 1))

    with _seeded(seed):
        point, ci = library.get_interval_estimates({"x": data}, mean_per_epoch, reps=reps,
                                                   confidence_interval_size=CI_SIZE)
    return point["x"], ci["x"][0], ci["x"][1]


@dataclass(frozen=True)
class GroupStats:
    env: str
    label: str
    runs: int
    budgets: tuple[int, ...]
    reached: int
    iqm: dict[Score, Estimate]
    mean: dict[Score, Estimate]
    scores: dict[Score, tuple[float, ...]]


def group_stats(env: str, label: str, success: Sequence[Sequence[float]], threshold: float,
                reps: int, seed: int) -> GroupStats:
    per_run = [run_scores(s, threshold) for s in success]
    scores = {name: tuple(float(getattr(r, name)) for r in per_run) for name in SCORES}
    iqms, means = aggregate(scores, reps, seed)
    return GroupStats(env, label, len(per_run), tuple(sorted({r.budget for r in per_run})),
                      sum(r.reached for r in per_run), iqms, means, scores)


@dataclass(frozen=True)
class Pair:
    """A comparison the paper makes: X against Y on one environment."""

    figure: str
    env: str
    x: str
    y: str


@dataclass(frozen=True)
class PairStats:
    pair: Pair
    runs: tuple[int, int]
    """Runs of X and of Y."""
    auc: Estimate
    """P(X's mean success over the epochs > Y's)."""
    epochs: Estimate
    """P(X reaches the threshold in fewer epochs than Y)."""


FIG4_BASELINES = ("her", "her-8x", "herebp", "cher")
_T_LABEL = re.compile(r"^(?P<variant>.+)-T(?P<t>[0-9.]+)$")


def paper_pairs(labels_by_env: dict[str, Sequence[str]],
                table_temperature: Callable[[str], float]) -> list[Pair]:
    """The paper's comparisons among the groups present: Fig. 4 (bher against each baseline),
    Fig. 5 (low-variance first against uniform, uniform against high-variance first, and
    low-variance against high-variance), Appendix C (bher against bher-no-original), Fig. 7
    (without original data: low against high variance first) and Fig. 6
    (in a temperature grid, the Table 1 temperature `table_temperature(env)` against each
    other)."""
    pairs = []
    for env in sorted(labels_by_env):
        have = set(labels_by_env[env])
        wanted = [("Fig. 4", "bher", b) for b in FIG4_BASELINES]
        wanted += [("Fig. 5", "bher", "bher-uniform"),
                   ("Fig. 5", "bher-uniform", "bher-high-variance"),
                   ("Fig. 5", "bher", "bher-high-variance"),
                   ("App. C", "bher", "bher-no-original"),
                   ("Fig. 7", "bher-no-original", "bher-no-original-high-variance")]
        pairs += [Pair(f, env, x, y) for f, x, y in wanted if x in have and y in have]
        sweeps: dict[str, dict[float, str]] = {}
        for label in have:
            m = _T_LABEL.match(label)
            if m:
                sweeps.setdefault(m["variant"], {})[float(m["t"])] = label
        for temps in sweeps.values():
            best = table_temperature(env)
            if best in temps:
                pairs += [Pair("Fig. 6", env, temps[best], temps[t])
                          for t in sorted(temps) if t != best]
    return pairs


def parse_pair(text: str, envs: Sequence[str]) -> list[Pair]:
    """`X:Y` (on every environment that has both) or `X:Y@ENV`, from --compare."""
    rest, _, env = text.partition("@")
    x, sep, y = rest.partition(":")
    if not sep or not x or not y or ":" in y:
        raise ValueError(f"--compare {text!r}: give X:Y or X:Y@ENV (labels as in the tables)")
    return [Pair("given", e, x, y) for e in (envs if not env else [env])]


def pair_stats(pair: Pair, groups: dict[tuple[str, str], GroupStats], reps: int,
               seed: int, seeds: int = ROBUST_SEEDS) -> PairStats:
    gx, gy = groups[(pair.env, pair.x)], groups[(pair.env, pair.y)]
    p = improvement(gx.scores, gy.scores, reps, seed, seeds)
    return PairStats(pair, (gx.runs, gy.runs), p["auc"], p["epochs"])


def verdict(p: Estimate, x_wins: str, y_wins: str) -> str:
    """`x_wins` / `y_wins` when the CI of P(X > Y) excludes 0.5 above / below, else "not
    separable"; "borderline" with how many bootstrap seeds keep it where not all do."""
    said = x_wins if p.side > 0 else y_wins if p.side < 0 else "not separable"
    if p.borderline:
        said += f" (borderline: {p.kept} of {p.of} bootstrap seeds)"
    return said


def _ci(e: Estimate, fmt: str) -> str:
    return f"{e.value:{fmt}} [{e.low:{fmt}}, {e.high:{fmt}}]"


def summary_table(stats: Sequence[GroupStats], threshold: float) -> str:
    lines = [f"| env | variant | runs | epochs | mean success over epochs: IQM [95% CI] | "
             f"mean [95% CI] | epoch to {threshold:g}: IQM [95% CI] | mean [95% CI] | "
             f"reached {threshold:g} |",
             "|---|---|---|---|---|---|---|---|---|"]
    for g in stats:
        budget = "-".join(str(b) for b in (g.budgets[0], g.budgets[-1])) \
            if len(g.budgets) > 1 else str(g.budgets[0])
        lines.append(f"| {g.env} | {g.label} | {g.runs} | {budget} | {_ci(g.iqm['auc'], '.3f')} "
                     f"| {_ci(g.mean['auc'], '.3f')} | {_ci(g.iqm['epochs'], '.1f')} | "
                     f"{_ci(g.mean['epochs'], '.1f')} | {g.reached}/{g.runs} |")
    return "\n".join(lines)


MIN_RUNS = 2
"""Runs each side needs before a verdict names it: one run has no spread to bootstrap."""


def comparison_table(pairs: Sequence[PairStats], threshold: float) -> str:
    lines = [f"| figure | env | X vs Y | P(X > Y), mean success over epochs [95% CI] | "
             f"verdict | P(X reaches {threshold:g} sooner) [95% CI] | verdict |",
             "|---|---|---|---|---|---|---|"]
    for s in pairs:
        p = s.pair
        few = min(s.runs) < MIN_RUNS
        auc = "too few runs" if few else verdict(s.auc, f"{p.x} higher", f"{p.y} higher")
        sooner = "too few runs" if few else verdict(s.epochs, f"{p.x} sooner", f"{p.y} sooner")
        lines.append(f"| {p.figure} | {p.env} | {p.x} vs {p.y} | {_ci(s.auc, '.2f')} | {auc} | "
                     f"{_ci(s.epochs, '.2f')} | {sooner} |")
    return "\n".join(lines)


def final_tables(groups: Sequence[FinalStats], pairs: Sequence[tuple[Pair, Estimate]],
                 last: int) -> str:
    """Markdown: each group's final success (IQM and mean with CIs), then P(X > Y) of it for
    each pair with its verdict."""
    lines = [f"| env | variant | runs | final success (mean over the last {last} epochs): "
             f"IQM [95% CI] | mean [95% CI] |", "|---|---|---|---|---|"]
    runs = {}
    for g in groups:
        runs[(g.env, g.label)] = g.runs
        lines.append(f"| {g.env} | {g.label} | {g.runs} | {_ci(g.iqm, '.3f')} | "
                     f"{_ci(g.mean, '.3f')} |")
    if pairs:
        lines += ["", f"| figure | env | X vs Y | P(X > Y), final success (last {last} epochs) "
                      f"[95% CI] | verdict |", "|---|---|---|---|---|"]
    for p, e in pairs:
        few = min(runs[(p.env, p.x)], runs[(p.env, p.y)]) < MIN_RUNS
        v = "too few runs" if few else verdict(e, f"{p.x} higher", f"{p.y} higher")
        lines.append(f"| {p.figure} | {p.env} | {p.x} vs {p.y} | {_ci(e, '.2f')} | {v} |")
    return "\n".join(lines)


COVERAGE_PAIRS = (("bher", "her"), ("bher", "bher-uniform"), ("bher-uniform", "her"))
"""Appendix D's comparisons: BHER, BHER without prioritization and HER."""


def coverage_tables(curves: dict[tuple[str, str], list[list[float]]], pairs: Sequence[Pair],
                    reps: int, seed: int, seeds: int = ROBUST_SEEDS) -> str:
    """Markdown for Appendix D: per group, its runs' cumulative goal cells at their last epoch
    and averaged over their epochs (the area under the coverage curve: more cells sooner is
    more), IQM and mean with CIs; then P(X > Y) of each for `pairs`, with its verdict."""
    lines = ["| env | variant | runs | goal cells at the last epoch: IQM [95% CI] | mean "
             "[95% CI] | goal cells averaged over the epochs: IQM [95% CI] | mean [95% CI] |",
             "|---|---|---|---|---|---|---|"]
    last: dict[tuple[str, str], FinalStats] = {}
    area: dict[tuple[str, str], FinalStats] = {}
    for key in sorted(curves):
        n = max(len(c) for c in curves[key])
        last[key] = final_stats(*key, curves[key], 1, reps, seed)
        area[key] = final_stats(*key, curves[key], n, reps, seed)
        lines.append(f"| {key[0]} | {key[1]} | {last[key].runs} | {_ci(last[key].iqm, '.0f')} | "
                     f"{_ci(last[key].mean, '.0f')} | {_ci(area[key].iqm, '.0f')} | "
                     f"{_ci(area[key].mean, '.0f')} |")
    if pairs:
        lines += ["", "| env | X vs Y | P(X > Y), cells at the last epoch [95% CI] | verdict | "
                      "P(X > Y), cells averaged over the epochs [95% CI] | verdict |",
                  "|---|---|---|---|---|---|"]
    for p in pairs:
        x, y = (p.env, p.x), (p.env, p.y)
        few = min(last[x].runs, last[y].runs) < MIN_RUNS
        cells = []
        for table in (last, area):
            e = final_improvement(table[x].scores, table[y].scores, reps, seed, seeds)
            v = "too few runs" if few else verdict(e, f"{p.x} more", f"{p.y} more")
            cells += [_ci(e, ".2f"), v]
        lines.append(f"| {p.env} | {p.x} vs {p.y} | {' | '.join(cells)} |")
    return "\n".join(lines)


def legend(threshold: float, reps: int, seed: int, final: int = 0,
           seeds: int = ROBUST_SEEDS) -> str:
    last = (f" Final success (its own tables): a run's mean success over its last {final} "
            f"epochs (all of them where it has fewer).") if final else ""
    return (f"Per run: mean success over its epochs (the area under its learning curve over "
            f"its length) and the first epoch reaching {threshold:g}, a run that never did "
            f"counted at its budget + 1 (the budget is the 'epochs' column). Across runs: "
            f"interquartile mean (IQM) and mean, 95% stratified bootstrap confidence "
            f"intervals (rliable, percentile, {reps} resamples, numpy seed {seed}). P(X > Y): "
            f"rliable's probability of improvement over the run pairs, ties counted one half; "
            f"a verdict names a side only where the CI excludes 0.5 (and each side has at "
            f"least {MIN_RUNS} runs)"
            + (f"; each P(X > Y) is bootstrapped again with numpy seeds {seed}-{seed + seeds - 1}"
               f", and a verdict that not all {seeds} give is marked borderline, with how many "
               f"keep it" if seeds > 1 else "") + f".{last}")
