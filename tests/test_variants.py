"""What distinguishes each variant: how it trains and samples, HEREBP's energy, CHER's
selection, ablations."""

import numpy as np
import pytest

from bher.common.config.settings import ConfigError, build_config, with_derived
from bher.common.config.variants import VARIANTS
from bher.common.envs.registry import goal_layout
from bher.common.types import EnvSpec, Episodes
from bher.replay import cher
from bher.replay.core import ReplayCore
from bher.replay.energy import GRAVITY, episode_probs, trajectory_energy


def _drawn(variant: str, env: str = "Point2DLargeEnv") -> tuple:
    """A minibatch per head of `variant`'s replay over the same four episodes, B_h scored by
    |o_0| as its Q variance: (config, batch)."""
    spec = EnvSpec(2, 2, 2, 1.0, 5)
    rng = np.random.default_rng(0)
    ep = Episodes(o=rng.normal(size=(4, 6, 2)).astype(np.float32),
                  ag=rng.normal(size=(4, 6, 2)).astype(np.float32),
                  g=rng.normal(size=(4, 5, 2)).astype(np.float32),
                  u=np.zeros((4, 5, 2), np.float32), success=np.zeros(4, np.float32))
    cfg = with_derived(build_config(env, overrides={"variant": variant}), 5)
    core = ReplayCore(cfg, spec, lambda a, g: -np.ones(a.shape[:-1], np.float32), 0)
    core.insert(ep)
    core.refill(lambda t: np.abs(t.o[:, 0]).astype(np.float64), n=2000)
    return cfg, core.sample(cfg.agent.heads, 256)


HER_FAMILY = ("her", "her-8x", "herebp", "cher")


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_each_variant_trains_as_it_says(variant: str) -> None:
    """The baselines train one head on 8 environments' episodes per cycle, BHER K heads on
    one each; the unprioritized ones train on unweighted minibatches; `bher-no-original*`
    trains on relabeled transitions only."""
    cfg, batch = _drawn(variant)
    heads = 1 if variant in HER_FAMILY else build_config("Point2DLargeEnv").agent.heads
    assert cfg.variant == variant and cfg.agent.heads == heads
    assert cfg.cycle_episodes() == 8  # as much data per cycle, whatever K
    assert batch.transitions.o.shape[:2] == batch.weights.shape == (heads, 256)
    unweighted = variant in (*HER_FAMILY, "bher-uniform")
    assert np.all(batch.weights == 1.0) == unweighted, variant
    if variant.startswith("bher-no-original"):
        assert batch.transitions.relabeled.all()


def test_variants_draw_low_variance_first_or_high_or_uniformly() -> None:
    """B_h is sampled low variance first (bher, eq. 2), high variance first
    (bher-high-variance) or uniformly (bher-uniform, her)."""
    score = {v: np.abs(_drawn(v)[1].transitions.o[..., 0]).mean()
             for v in ("bher", "bher-uniform", "her", "bher-high-variance",
                       "bher-no-original", "bher-no-original-high-variance")}
    assert score["bher"] < score["bher-uniform"] < score["bher-high-variance"], score
    assert score["bher"] < score["her"] < score["bher-high-variance"], score
    assert score["bher-no-original"] < score["bher-no-original-high-variance"], score


def test_a_variant_is_a_default_the_command_line_overrides() -> None:
    assert build_config("FetchReach").variant == "bher"
    assert build_config("FetchReach", overrides={"variant": "her", "agent": {"heads": 2}}) \
        .agent.heads == 2
    with pytest.raises(ConfigError, match="her"):
        build_config("FetchReach", overrides={"variant": "dqn"})


def test_her_8x_matches_bhers_updates_per_environment_step() -> None:
    """her-8x is her with 8x the preset's updates per cycle: as many gradient steps on as many
    samples per environment step as BHER's 8 heads, and a HER buffer as large."""
    for env in ("FetchReach", "HandReach"):  # n_batches 5 and 40 in the presets
        bher = build_config(env)
        her = build_config(env, overrides={"variant": "her"})
        her8 = build_config(env, overrides={"variant": "her-8x"})
        assert her8.variant == "her-8x" and her8.agent.heads == 1
        assert her8.n_batches == 8 * her.n_batches == 8 * bher.n_batches
        assert her8.n_batches * her8.batch_size == bher.n_batches * bher.batch_size * \
            bher.agent.heads
        assert her8.cycle_episodes() == bher.cycle_episodes() == 8
        assert her8.her_buffer_size() == bher.her_buffer_size()
        # all else is her's
        for field in ("agent", "replay", "random_init", "batch_size", "n_cycles"):
            assert getattr(her8, field) == getattr(her, field), field
    # the command line (and a file) still win over the factor
    assert build_config("FetchReach", overrides={"variant": "her-8x", "n_batches": 3}) \
        .n_batches == 3
    # an environment without a preset value scales TrainConfig's default
    assert build_config("FetchPush-v4", overrides={"variant": "her-8x"}).n_batches == \
        8 * build_config("FetchPush-v4", overrides={"variant": "her"}).n_batches


def test_herebp_energy_of_a_known_trajectory() -> None:
    dt = 0.5
    # a point rising 0.1 per step for 3 steps, then resting: z = 0, .1, .2, .3, .3
    z = np.array([0.0, 0.1, 0.2, 0.3, 0.3])
    ag = np.zeros((1, 5, 3))
    ag[0, :, 2] = z
    # step energies E_t (t = 0..3): potential g*(z_t - z_0) + kinetic 0.5*(dz/dt)^2
    v = np.diff(z) / dt
    e = GRAVITY * z[:-1] + 0.5 * v**2
    inc = np.clip(np.diff(e, prepend=0.0), 0, 10.0)
    np.testing.assert_allclose(trajectory_energy(ag, "points3", dt, 10.0), [inc.sum()])
    # the clip caps every step's increase
    assert trajectory_energy(ag, "points3", dt, 0.01)[0] == pytest.approx(0.01 * (inc > 0).sum())
    # a planar goal has no height: the same motion in x has kinetic energy only
    flat = np.zeros((1, 5, 2))
    flat[0, :, 0] = z
    kin = np.clip(np.diff(0.5 * v**2, prepend=0.0), 0, 10.0).sum()
    np.testing.assert_allclose(trajectory_energy(flat, "planar", dt, 10.0), [kin])
    # a still trajectory has none, yet stays drawable
    still = trajectory_energy(np.zeros((2, 5, 3)), "points3", dt, 1.0)
    assert np.all(still == 0) and np.all(episode_probs(still) == 0.5)


def test_herebp_rotational_energy_and_layouts() -> None:
    dt, angle = 1.0, 0.2  # a pen turning 0.2 rad per step about z
    quats = [[np.cos(a / 2), 0, 0, np.sin(a / 2)] for a in angle * np.arange(3)]
    ag = np.zeros((1, 3, 7))
    ag[0, :, 3:] = quats
    # E_0 = E_1 = 0.5 * 0.2^2: only the first step's increase counts
    assert trajectory_energy(ag, "pose7", dt, 10.0)[0] == pytest.approx(0.5 * angle**2)
    assert goal_layout("SawyerDoor", 1) == "vector" and goal_layout("Reacher", 2) == "planar"
    assert goal_layout("HandManipulatePenRotate", 7) == "pose7"
    assert goal_layout("FetchPush-v4", 3) == "points3"


def test_herebp_draws_energetic_episodes_more_often() -> None:
    spec = EnvSpec(3, 3, 2, 1.0, 4)
    cfg = with_derived(build_config("FetchReach", overrides={"variant": "herebp"}), 4)
    core = ReplayCore(cfg, spec, lambda a, g: -np.ones(a.shape[:-1], np.float32), 0)
    ag = np.zeros((2, 5, 3), np.float32)
    ag[1, :, 2] = np.linspace(0, 0.4, 5)  # episode 1 lifts its goal; episode 0 stays put
    o = np.concatenate([np.arange(2, dtype=np.float32)[:, None, None].repeat(5, 1),
                        np.zeros((2, 5, 2), np.float32)], axis=-1)
    core.insert(Episodes(o=o, ag=ag, g=np.zeros((2, 4, 3), np.float32),
                         u=np.zeros((2, 4, 2), np.float32), success=np.zeros(2, np.float32)))
    tr = core.refill(lambda t: np.zeros(t.r.shape[0]), n=2000)
    assert (tr.o[:, 0] == 1).mean() > 0.95


def test_cher_prefers_diverse_goals_then_proximity() -> None:
    rng = np.random.default_rng(0)
    centers = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0], [5.0, 5.0]])
    # 40 candidates near the first centre, 2 near each of the others
    goals = np.concatenate([centers[0] + 0.05 * rng.normal(size=(40, 2))] +
                           [c + 0.05 * rng.normal(size=(2, 2)) for c in centers[1:]])
    desired = np.zeros_like(goals)  # every episode wanted the origin
    picked = cher.select(goals, desired, 4, lam=0.0)
    cluster = np.argmin(np.linalg.norm(goals[picked, None] - centers[None], axis=-1), axis=1)
    assert sorted(cluster) == [0, 1, 2, 3], "diversity must cover every cluster"
    near = cher.select(goals, desired, 4, lam=100.0)
    assert np.all(np.linalg.norm(goals[near], axis=-1) < 1.0), "proximity must win late"
    assert len(set(picked)) == 4


def test_no_original_relabels_everything_and_high_variance_samples_high() -> None:
    spec = EnvSpec(2, 2, 2, 1.0, 5)
    rng = np.random.default_rng(0)
    e = 4
    ep = Episodes(o=rng.normal(size=(e, 6, 2)).astype(np.float32),
                  ag=rng.normal(size=(e, 6, 2)).astype(np.float32),
                  g=rng.normal(size=(e, 5, 2)).astype(np.float32),
                  u=np.zeros((e, 5, 2), np.float32), success=np.zeros(e, np.float32))
    for variant, want in (("bher-no-original", 1.0), ("bher", 0.8)):
        cfg = with_derived(build_config("Point2DLargeEnv", overrides={"variant": variant}), 5)
        core = ReplayCore(cfg, spec, lambda a, g: -np.ones(a.shape[:-1], np.float32), 0)
        core.insert(ep)
        tr = core.refill(lambda t: np.abs(t.o[:, 0]).astype(np.float64), n=4000)
        assert tr.relabeled.mean() == pytest.approx(want, abs=0.03)
    cfg = with_derived(build_config("Point2DLargeEnv", overrides={"variant": "bher-high-variance"}),
                  5)
    core = ReplayCore(cfg, spec, lambda a, g: -np.ones(a.shape[:-1], np.float32), 0)
    core.insert(ep)
    core.refill(lambda t: np.abs(t.o[:, 0]).astype(np.float64))
    drawn = np.abs(core.sample(2, 256).transitions.o[..., 0])
    assert drawn.mean() > np.abs(core.her.o[: core.her.size, 0]).mean()
