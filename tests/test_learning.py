"""Learning tests: BHER must solve the tasks within a budget that a broken learner cannot meet."""

import pytest

from bher.app.trainer import SyncTrainer
from bher.common.config.settings import build_config


def _train(env: str, tmp_path, until: float | None = 0.9, **overrides) -> list[float]:
    cfg = build_config(env, overrides={"out": str(tmp_path / env), **overrides})
    return SyncTrainer(cfg, progress=False, verbose=True).run(until_success=until).success_rates


@pytest.mark.slow
def test_bher_solves_point2d_within_30_epochs(tmp_path) -> None:
    # Seeds 0-4 reach 0.9 after 9-15 epochs on this machine; the paper's budget is 30.
    rates = _train("Point2DLargeEnv", tmp_path, epochs=30, seed=0)
    assert max(rates) >= 0.9, rates


@pytest.mark.slow
def test_heads_that_never_update_cannot_meet_the_point2d_budget(tmp_path) -> None:
    frozen = {"actor_lr": 0.0, "critic_lr": 0.0}
    rates = _train("Point2DLargeEnv", tmp_path, until=None, epochs=30, seed=0, agent=frozen)
    assert max(rates) < 0.5, rates


@pytest.mark.slow
def test_bher_solves_fetch_reach_within_10_epochs(tmp_path) -> None:
    # A random or frozen policy succeeds in ~3% of FetchReach episodes.
    rates = _train("FetchReach", tmp_path, epochs=10, seed=0, n_test_rollouts=5)
    assert max(rates) >= 0.9, rates


@pytest.mark.slow
def test_bher_solves_reacher_within_20_epochs(tmp_path) -> None:
    # With the authors' per-head optimizers, network and observation, seeds 0-4 reach 0.9 after
    # 12-16 epochs here; the summed one-step learner with ReLU trunk stays far below in 20
    # (docs/results.md, "Which of the authors' details matter").
    rates = _train("Reacher", tmp_path, epochs=20, seed=0)
    assert max(rates) >= 0.9, rates


@pytest.mark.slow
def test_bher_solves_sawyer_reach_within_10_epochs(tmp_path) -> None:
    # Random actions end within 0.06 of the goal in ~20% of episodes; the old Meta-World task
    # under this name was never solved.
    rates = _train("SawyerReach", tmp_path, epochs=10, seed=0)
    assert max(rates) >= 0.9, rates
