"""`bher plot`'s statistics on a small fixture grid, checked against rliable called directly."""

import re

import numpy as np
import pytest
from rliable import library, metrics

from bher.app import stats
from bher.app.cli import main

EPOCHS = 6
# success per epoch of each run: bher reaches 0.9 at epochs 2-3, her at 4-6 or never
CURVES = {
    "bher": [[0.5, 0.9, 1.0, 1.0, 1.0, 1.0], [0.4, 0.8, 0.95, 1.0, 1.0, 1.0],
             [0.6, 0.92, 1.0, 1.0, 1.0, 1.0], [0.3, 0.7, 0.9, 1.0, 1.0, 1.0]],
    "her": [[0.0, 0.2, 0.5, 0.9, 1.0, 1.0], [0.0, 0.1, 0.3, 0.6, 0.8, 0.85],
            [0.1, 0.2, 0.4, 0.7, 0.95, 1.0], [0.0, 0.3, 0.5, 0.8, 0.85, 0.9]],
    "bher-uniform": [[0.4, 0.8, 0.9, 1.0, 1.0, 1.0], [0.5, 0.85, 1.0, 1.0, 1.0, 1.0],
                     [0.2, 0.6, 0.8, 0.95, 1.0, 1.0]],
}
REPS, SEED = 300, 3


def write_grid(root, env="Point2DLargeEnv"):
    for variant, curves in CURVES.items():
        for seed, curve in enumerate(curves):
            run = root / env / variant / f"seed{seed}"
            run.mkdir(parents=True)
            (run / "config.toml").write_text(f'variant = "{variant}"\nenv = "{env}"\n'
                                             f"epochs = {EPOCHS}\nseed = {seed}\n")
            rows = ["epoch,success_rate,her_variance_relabeled,her_variance_original"]
            rows += [f"{e + 1},{s},{0.1 + 0.01 * e},{0.2 - 0.02 * e}"
                     for e, s in enumerate(curve)]
            (run / "metrics.csv").write_text("\n".join(rows) + "\n")


def direct_aggregate(auc, epochs):
    """rliable called directly, its own metrics, on the same runs x 2 score matrix."""
    np.random.seed(SEED)
    point, ci = library.get_interval_estimates(
        {"k": np.stack([auc, epochs], axis=1).astype(float)},
        lambda m: np.array([metrics.aggregate_iqm(m[:, [0]]), metrics.aggregate_iqm(m[:, [1]]),
                            metrics.aggregate_mean(m[:, [0]]),
                            metrics.aggregate_mean(m[:, [1]])]), reps=REPS)
    return point["k"], ci["k"]


def direct_improvement(x, y):
    """rliable called directly: P(X > Y) of mean success, P(X sooner) as P(-X > -Y)."""
    np.random.seed(SEED)
    mx = np.stack([x["auc"], -np.asarray(x["epochs"], float)], axis=1)
    my = np.stack([y["auc"], -np.asarray(y["epochs"], float)], axis=1)
    point, ci = library.get_interval_estimates(
        {"k": [mx, my]},
        lambda a, b: np.array([metrics.probability_of_improvement(a[:, [i]], b[:, [i]])
                               for i in (0, 1)]), reps=REPS)
    return point["k"], ci["k"]


def test_fast_metrics_equal_rliables() -> None:
    rng = np.random.default_rng(0)
    for n, m in ((1, 1), (3, 5), (5, 5), (10, 4), (7, 7)):
        x = rng.integers(0, 4, size=(n, 1)).astype(float)  # ties on purpose
        y = rng.integers(0, 4, size=(m, 1)).astype(float)
        assert stats.iqm(x) == pytest.approx(metrics.aggregate_iqm(x), abs=1e-12)
        assert stats.improvement_probability(x, y)[0] == pytest.approx(
            metrics.probability_of_improvement(x, y), abs=1e-12)
        assert stats.improvement_probability(x, x)[0] == 0.5
        z = rng.random((n, 2))
        assert stats.iqm(z, axis=0) == pytest.approx(
            [metrics.aggregate_iqm(z[:, [0]]), metrics.aggregate_iqm(z[:, [1]])], abs=1e-12)


def row(text, first_cells):
    prefix = "| " + " | ".join(first_cells) + " |"
    lines = [line for line in text.splitlines() if line.startswith(prefix)]
    assert len(lines) == 1, (prefix, text)
    return [c.strip() for c in lines[0].strip("|").split("|")]


def ci(cell):
    m = re.fullmatch(r"(-?[\d.]+) \[(-?[\d.]+), (-?[\d.]+)\]", cell)
    assert m, cell
    return [float(v) for v in m.groups()]


def test_run_scores_count_a_run_that_never_gets_there_at_budget_plus_one() -> None:
    s = stats.run_scores([0.1, 0.95, 0.5], 0.9)
    assert (s.epochs, s.reached, s.budget) == (2, True, 3) and s.auc == pytest.approx(1.55 / 3)
    never = stats.run_scores([0.0, 0.2, 0.85, 0.89], 0.9)
    assert (never.epochs, never.reached) == (5, False)


def test_plot_tables_match_rliable_called_directly(tmp_path, capsys) -> None:
    write_grid(tmp_path / "grid")
    tables = tmp_path / "t.md"
    assert main(["plot", str(tmp_path / "grid"), "--out", str(tmp_path / "s.png"),
                 "--tables", str(tables), "--reps", str(REPS), "--seed", str(SEED)]) == 0
    text = tables.read_text()
    assert text.strip() in capsys.readouterr().out
    assert (tmp_path / "s.png").stat().st_size > 1000
    scores = {v: [stats.run_scores(c, 0.9) for c in curves] for v, curves in CURVES.items()}
    assert [s.epochs for s in scores["her"]] == [4, 7, 5, 6]  # seed 1 never: budget 6 + 1
    by = {v: {"auc": [s.auc for s in scores[v]], "epochs": [s.epochs for s in scores[v]]}
          for v in CURVES}
    for variant in CURVES:
        cells = row(text, ["Point2DLargeEnv", variant])
        assert cells[2:4] == [str(len(CURVES[variant])), str(EPOCHS)]
        point, interval = direct_aggregate(by[variant]["auc"], by[variant]["epochs"])
        # columns: IQM auc, mean auc, IQM epochs, mean epochs; rliable's order [iqm a, iqm e,
        # mean a, mean e]
        for col, k, fmt in ((4, 0, 3), (5, 2, 3), (6, 1, 1), (7, 3, 1)):
            assert ci(cells[col]) == pytest.approx(
                [round(point[k], fmt), round(interval[0, k], fmt), round(interval[1, k], fmt)],
                abs=10.0 ** -fmt / 2 + 1e-9), (variant, col)
    # the comparisons the paper makes among these labels: Fig. 4 and Fig. 5's first
    pairs = [line for line in text.splitlines() if line.startswith("| Fig.")]
    assert len(pairs) == 2
    for fig, x, y in (("Fig. 4", "bher", "her"), ("Fig. 5", "bher", "bher-uniform")):
        cells = row(text, [fig, "Point2DLargeEnv", f"{x} vs {y}"])
        point, interval = direct_improvement(by[x], by[y])
        for col, k in ((3, 0), (5, 1)):
            assert ci(cells[col]) == pytest.approx(
                [round(point[k], 2), round(interval[0, k], 2), round(interval[1, k], 2)],
                abs=0.0051), (fig, col)
    # bher is ahead of her on every seed pair: P = 1, its CI excludes 0.5
    assert row(text, ["Fig. 4", "Point2DLargeEnv", "bher vs her"])[4] == "bher higher"
    assert row(text, ["Fig. 4", "Point2DLargeEnv", "bher vs her"])[6] == "bher sooner"


def test_compare_flag_and_bad_options(tmp_path, capsys) -> None:
    write_grid(tmp_path / "grid")
    args = ["plot", str(tmp_path / "grid"), "--out", str(tmp_path / "s.png"), "--reps", "50"]
    assert main([*args, "--compare", "her:bher-uniform"]) == 0
    text = (tmp_path / "s.md").read_text()
    assert "| given | Point2DLargeEnv | her vs bher-uniform |" in text and "Fig. 4" not in text
    capsys.readouterr()
    assert main([*args, "--compare", "bher:nope"]) == 2
    assert "nope" in capsys.readouterr().err
    assert main([*args, "--compare", "bher-her"]) == 2
    assert main([*args, "--compare", "bher:her@FetchReach"]) == 2
    assert main([*args, "--reps", "0"]) == 2
    assert main([*args, "--threshold", "1.5"]) == 2


def test_the_same_label_from_two_grids_is_not_pooled(tmp_path) -> None:
    write_grid(tmp_path / "a")
    write_grid(tmp_path / "b")
    out = tmp_path / "s.png"
    assert main(["plot", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out),
                 "--reps", "50", "--compare", "a/bher:b/her"]) == 0
    text = out.with_suffix(".md").read_text()
    assert row(text, ["Point2DLargeEnv", "a/bher"])[2] == "4"
    assert row(text, ["Point2DLargeEnv", "b/her"])[2] == "4"
    assert row(text, ["given", "Point2DLargeEnv", "a/bher vs b/her"])[4] == "a/bher higher"


def test_variance_plot_counts_the_premise(tmp_path) -> None:
    write_grid(tmp_path / "grid")
    out = tmp_path / "v.png"
    assert main(["plot", "--variance", str(tmp_path / "grid"), "--out", str(out),
                 "--reps", "50"]) == 0
    text = out.with_suffix(".md").read_text()
    # hindsight 0.10 + 0.01 e against original 0.20 - 0.02 e: lower for e = 0..3 of 0..5
    assert "| Point2DLargeEnv | bher | 4 | 16 of 24 |" in text
    assert out.stat().st_size > 1000


def test_temperature_sweep_pairs_against_the_table_1_temperature() -> None:
    pairs = stats.paper_pairs({"Reacher": ["bher-T1", "bher-T9", "bher-T5"]}, lambda env: 9.0)
    assert [(p.figure, p.x, p.y) for p in pairs] == [("Fig. 6", "bher-T9", "bher-T1"),
                                                      ("Fig. 6", "bher-T9", "bher-T5")]


def test_final_success_tables_match_rliable_and_leave_the_two_scores_alone(tmp_path) -> None:
    write_grid(tmp_path / "grid")
    args = ["plot", str(tmp_path / "grid"), "--reps", str(REPS), "--seed", str(SEED)]
    assert main([*args, "--out", str(tmp_path / "a.png")]) == 0
    assert main([*args, "--out", str(tmp_path / "b.png"), "--final", "2"]) == 0
    plain, text = (tmp_path / "a.md").read_text(), (tmp_path / "b.md").read_text()
    assert text.startswith(plain.split("\n", 1)[0])  # the legend, then the same two-score tables
    assert plain.split("\n", 1)[1].strip() in text
    finals = text[text.index("| env | variant | runs | final success"):]
    final = {v: [float(np.mean(c[-2:])) for c in curves] for v, curves in CURVES.items()}
    assert final["her"] == pytest.approx([1.0, 0.825, 0.975, 0.875])
    for variant, scores in final.items():
        np.random.seed(SEED)
        point, interval = library.get_interval_estimates(
            {"k": np.asarray(scores)[:, None]},
            lambda m: np.array([metrics.aggregate_iqm(m), metrics.aggregate_mean(m)]), reps=REPS)
        cells = row(finals, ["Point2DLargeEnv", variant])
        assert len(cells) == 5
        for col, k in ((3, 0), (4, 1)):
            assert ci(cells[col]) == pytest.approx(
                [round(point["k"][k], 3), round(interval["k"][0, k], 3),
                 round(interval["k"][1, k], 3)], abs=0.0005 + 1e-9), (variant, col)
    np.random.seed(SEED)
    point, interval = library.get_interval_estimates(
        {"k": [np.asarray(final["bher"])[:, None], np.asarray(final["her"])[:, None]]},
        lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), reps=REPS)
    final_row = row(finals, ["Fig. 4", "Point2DLargeEnv", "bher vs her"])
    assert len(final_row) == 5
    assert ci(final_row[3]) == pytest.approx(
        [round(point["k"][0], 2), round(interval["k"][0, 0], 2), round(interval["k"][1, 0], 2)],
        abs=0.0051)
    # bher's last two epochs are 1.0 on every seed, her's below on 3 of 4: P = 7/8
    assert final_row[3].startswith("0.88 ") and final_row[4] == "bher higher"
    assert main([*args, "--out", str(tmp_path / "c.png"), "--final", "-1"]) == 2
    assert stats.final_score([0.2, 0.4, 0.9], 5) == pytest.approx(0.5)
    with pytest.raises(ValueError):
        stats.final_score([], 2)


def test_a_verdict_that_flips_with_the_bootstrap_seed_is_marked_borderline() -> None:
    """Of 10 bootstrap seeds, `kept` counts those whose CI lies on the main seed's side of 0.5
    (each recomputed on its own here), and the verdict says so where not all do."""
    x = [0.5, 0.6, 0.7, 0.8, 0.9]
    seen = set()
    for shift in (0.2, 0.25, 0.3):
        y = [v - shift for v in x]
        e = stats.final_improvement(x, y, REPS, SEED)
        sides = [stats.final_improvement(x, y, REPS, SEED + i, seeds=1).side for i in range(10)]
        assert e.of == 10 and e.kept == sum(s == sides[0] for s in sides)
        said = stats.verdict(e, "x higher", "y higher")
        assert ("borderline" in said) == (e.kept < 10)
        assert said.startswith({1: "x higher", 0: "not separable", -1: "y higher"}[sides[0]])
        seen.add(e.borderline)
    assert seen == {True, False}  # the shifts above give both kinds



def test_the_default_resamples_hold_ci_ends_to_a_hundredth() -> None:
    """At the default `--reps` each CI end of P(X > Y) stays within 0.01 (one step of P with 10
    runs a side) across bootstrap seeds 0-9, on committed runs: Reacher bher against her-8x, 10
    seeds each, the three scores of the tables. At the old default, 2 000, the high end of
    mean success moved by 0.04."""
    import csv
    from pathlib import Path

    grid = Path(__file__).resolve().parents[1] / "docs" / "results" / "paper" / "Reacher"

    def scores(variant: str) -> tuple[dict[stats.Score, list[float]], list[float]]:
        runs = [[float(r["success_rate"]) for r in csv.DictReader(f.open())]
                for f in sorted((grid / variant).glob("seed*/metrics.csv"))]
        assert len(runs) == 10
        per = [stats.run_scores(r, 0.9) for r in runs]
        return ({"auc": [p.auc for p in per], "epochs": [float(p.epochs) for p in per]},
                [stats.final_score(r, 10) for r in runs])

    (x, fx), (y, fy) = scores("bher"), scores("her-8x")
    ends: dict[str, list[stats.Estimate]] = {"auc": [], "epochs": [], "final": []}
    for seed in range(10):
        both = stats.improvement(x, y, stats.REPS, seed, seeds=1)
        ends["auc"].append(both["auc"])
        ends["epochs"].append(both["epochs"])
        ends["final"].append(stats.final_improvement(fx, fy, stats.REPS, seed, seeds=1))
    for score, es in ends.items():
        for end in ("low", "high"):
            values = [getattr(e, end) for e in es]
            assert max(values) - min(values) <= 0.01 + 1e-9, (score, end, values)
