"""The replay's variant parts, picked once from the config: what each variant builds, and that
a checkpoint carries each part's state (the next draws after a restore are the same)."""

import numpy as np
import pytest

from bher.common.config.settings import build_config, with_derived
from bher.common.types import EnvSpec, Episodes
from bher.replay.core import ReplayCore

SPEC = EnvSpec(obs_dim=3, goal_dim=3, act_dim=2, max_u=1.0, horizon=5)


def reward(ag: np.ndarray, g: np.ndarray) -> np.ndarray:
    return -(np.linalg.norm(ag - g, axis=-1) > 0.05).astype(np.float32)


def episodes(seed: int, n: int = 6) -> Episodes:
    rng = np.random.default_rng(seed)
    t = SPEC.horizon
    ag = np.cumsum(rng.normal(size=(n, t + 1, 3)), axis=1).astype(np.float32)
    return Episodes(o=ag.copy(), ag=ag, g=rng.normal(size=(n, t, 3)).astype(np.float32),
                    u=rng.normal(size=(n, t, 2)).astype(np.float32),
                    success=np.zeros(n, np.float32))


def core_for(variant: str, **replay: object) -> ReplayCore:
    cfg = with_derived(build_config("FetchReach", overrides={
        "variant": variant, "batch_size": 8, "n_batches": 2,
        "replay": {"buffer_size": 200, **replay}}), SPEC.horizon)
    return ReplayCore(cfg, SPEC, reward, seed=3)


@pytest.mark.parametrize("variant", ["bher", "bher-uniform", "herebp", "cher",
                                     "bher-no-original-high-variance"])
def test_a_restored_core_draws_what_the_original_draws_next(variant: str) -> None:
    def score(tr) -> np.ndarray:
        return np.abs(tr.o[:, 0]).astype(np.float64)

    core = core_for(variant)
    core.insert(episodes(0))
    core.refill(score)
    core.sample(core.cfg.agent.heads, core.cfg.batch_size)  # CHER's clock moves
    twin = core_for(variant)
    twin.load_state_dict(core.state_dict())
    for c in (core, twin):
        c.insert(episodes(1))
        c.refill(score)
    a = core.sample(core.cfg.agent.heads, core.cfg.batch_size)
    b = twin.sample(twin.cfg.agent.heads, twin.cfg.batch_size)
    for x, y in zip(a.transitions, b.transitions, strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.weights, b.weights)


def test_energy_and_cher_state_travel_in_the_checkpoint() -> None:
    herebp = core_for("herebp")
    herebp.insert(episodes(0))
    energy = herebp.state_dict()["episodes"]["energy"]
    assert energy.shape == (6,) and (energy > 0).all()
    cher = core_for("cher")
    cher.insert(episodes(0))
    for _ in range(3):
        cher.sample(1, 4)
    assert cher.state_dict()["minibatches"] == {"drawn": 3}
    bad = herebp.state_dict()
    bad["episodes"] = {"energy": np.zeros(5)}
    with pytest.raises(ValueError, match="energies"):
        core_for("herebp").load_state_dict(bad)


@pytest.mark.parametrize("strategy", ["future", "final", "episode"])
def test_goal_selection_reaches_the_refill(strategy: str) -> None:
    """`--replay.goal-selection` picks the achieved goal a relabeled transition gets."""
    core = core_for("bher", goal_selection=strategy)
    eps = episodes(0)
    core.insert(eps)
    tr = core.draw(3000)
    rel = tr.relabeled
    # o is the achieved goal in these episodes: find each transition's episode and step
    stored = core.original.o[: core.original.size, : SPEC.horizon]
    where = {row.tobytes(): (e, t) for e, rows in enumerate(stored) for t, row in enumerate(rows)}
    steps = np.array([where[o.tobytes()] for o in tr.o[rel]])
    assert len(steps) > 2000
    goal_t = np.array([
        next(t for t in range(SPEC.horizon + 1)
             if np.array_equal(core.original.ag[e, t], g))
        for (e, _), g in zip(steps, tr.g[rel], strict=True)])
    t = steps[:, 1]
    if strategy == "future":
        assert (goal_t > t).all()
    elif strategy == "final":
        assert (goal_t == SPEC.horizon).all()
    else:
        assert (goal_t <= t).any() and (goal_t >= 1).all()
