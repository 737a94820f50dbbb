"""Appendix D's goal coverage: the grid's cells, their bound, and the column every run records."""

from __future__ import annotations

import numpy as np
import pytest

from bher.replay.coverage import GoalCoverage, cell_hashes


def test_cells_of_a_grid_are_counted_once() -> None:
    cov = GoalCoverage(0.5)
    # four goals in two cells of a 0.5 grid, then one goal of each again, then a new cell
    assert cov.add(np.array([[0.1, 0.1], [0.4, 0.2], [0.6, 0.1], [0.9, 0.4]])) == 2
    assert cov.add(np.array([[0.2, 0.2], [0.7, 0.3]])) == 0
    assert cov.add(np.array([[[-0.1, 0.1]]])) == 1  # episodes x steps x d: negative cells too
    assert len(cov) == 3 and not cov.saturated


def test_hashes_tell_cells_apart_and_agree_within_one() -> None:
    rng = np.random.default_rng(0)
    goals = rng.uniform(-2, 2, size=(20000, 3))
    coords = np.floor(goals / 0.05).astype(np.int64)
    want = len({tuple(c) for c in coords.tolist()})
    assert len(np.unique(cell_hashes(goals, 0.05))) == want  # no two cells share a hash here
    assert cell_hashes(np.array([[0.01, 0.02]]), 0.05)[0] == \
        cell_hashes(np.array([[0.04, 0.049]]), 0.05)[0]


def test_the_count_is_bounded_and_says_so() -> None:
    cov = GoalCoverage(1.0, max_cells=10)
    assert cov.add(np.arange(30, dtype=float)[:, None]) == 10
    assert len(cov) == 10 and cov.saturated
    assert cov.add(np.arange(100, 130, dtype=float)[:, None]) == 0 and len(cov) == 10


def test_state_round_trips_and_refuses_a_bad_cell() -> None:
    cov = GoalCoverage(0.1)
    cov.add(np.random.default_rng(1).uniform(size=(100, 2)))
    again = GoalCoverage(0.1)
    again.load_state_dict(cov.state_dict())
    assert len(again) == len(cov) and again.add(np.zeros((1, 2))) == cov.add(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="cell"):
        GoalCoverage(0.0)


def test_a_run_records_its_goal_coverage_per_epoch(tmp_path) -> None:
    """bher train writes goal_cells (cumulative, never falling) and goal_cells_new per epoch;
    warm-up episodes are not counted, policy episodes are."""
    from bher.app.trainer import SyncTrainer
    from bher.common.config.settings import build_config
    from bher.common.metrics import read_metrics

    cfg = build_config("Point2DLargeEnv", overrides={
        "epochs": 3, "n_cycles": 2, "n_batches": 2, "n_test_rollouts": 1, "seed": 3,
        "out": str(tmp_path / "run"), "agent": {"heads": 2}})
    trainer = SyncTrainer(cfg, progress=False, verbose=False, tensorboard=False)
    trainer.run()
    rows = read_metrics(tmp_path / "run" / "metrics.csv")
    cells = [r["goal_cells"] for r in rows]
    assert cells[0] > 0 and all(b >= a for a, b in zip(cells, cells[1:], strict=False))
    assert [r["goal_cells_new"] for r in rows] == [cells[0], *np.diff(cells)]
    assert cells[-1] == len(trainer.replay.core.coverage)
    # Point2DLarge's arena is [-4, 4]^2 in cells of 0.1: at most 6 400 cells
    assert cells[-1] <= 6400


def test_plot_coverage_tabulates_appendix_d(tmp_path, capsys) -> None:
    """`bher plot --coverage`: bher's runs reach more cells than her's in every epoch, so its
    P(bher > her) CI excludes 0.5 on both scores; runs without the column are left out, said."""
    from bher.app.cli import main

    cells = {"bher": [[10, 30, 50], [12, 33, 52], [11, 29, 49]],
             "her": [[5, 9, 14], [6, 10, 15], [4, 8, 16]]}
    for variant, runs in cells.items():
        for seed, curve in enumerate(runs):
            run = tmp_path / "Reacher" / variant / f"seed{seed}"
            run.mkdir(parents=True)
            (run / "config.toml").write_text(f'variant = "{variant}"\nenv = "Reacher"\n')
            rows = ["epoch,success_rate,goal_cells"] + [
                f"{e + 1},0.5,{c}" for e, c in enumerate(curve)]
            (run / "metrics.csv").write_text("\n".join(rows) + "\n")
    old = tmp_path / "Reacher" / "her" / "seed9"  # a run from before the coverage count
    old.mkdir()
    (old / "config.toml").write_text('variant = "her"\nenv = "Reacher"\n')
    (old / "metrics.csv").write_text("epoch,success_rate\n1,0.5\n")
    assert main(["plot", str(tmp_path), "--coverage", "--reps", "200",
                 "--out", str(tmp_path / "c.png")]) == 0
    text = capsys.readouterr().out
    assert (tmp_path / "c.png").exists() and "1 run(s) without a goal_cells column" in text
    row = next(line for line in text.splitlines() if "| bher vs her |" in line)
    assert row.count("bher more") == 2 and "1.00 [1.00, 1.00]" in row
    assert "| Reacher | bher | 3 | 50 [49, 52] |" in text
