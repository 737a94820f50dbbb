"""Typed run configuration: dataclasses, the precedence of its sources, TOML load/save (the
per-environment presets are `presets.py`; a run's resolved pieces, `run.py`).

Every field carries a docstring right below it, which tyro shows as its `--help` text
(`bher.common.config.flags` builds the command lines). Precedence: dataclass default <
environment preset < variant < TOML file < command line.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, get_args, get_origin, get_type_hints

import tomli_w
import tyro

from bher.common.config.errors import ConfigError
from bher.common.config.presets import preset_for
from bher.common.config.variants import Variant, variant_settings
from bher.common.envs.registry import canonical_name

RECORD_SECTIONS = ("versions", "code")
"""Sections of a run's config.toml that record the run and configure nothing."""

Priority = Literal["low-variance", "high-variance", "uniform"]
UpdateMode = Literal["batched", "sequential", "summed"]
EpisodePriority = Literal["uniform", "energy"]
MinibatchSelection = Literal["priority", "cher"]
GoalSelection = Literal["future", "final", "episode"]
Precision = Literal["float32", "bfloat16"]
Trunk = Literal["authors", "relu"]
Init = Literal["xavier", "torch"]
Device = Literal["auto", "cpu", "cuda"]


@dataclass
class AgentConfig:
    """Multi-head DDPG (bootstrapped actor and critic)."""

    heads: Annotated[int, tyro.conf.arg(aliases=("--heads",))] = 8
    """K, the number of bootstrapped heads of the actor and of the critic (paper: 8)."""
    hidden: int = 256
    """Width of every hidden layer (authors: 256)."""
    shared_layers: int = 2
    """Hidden layers in the trunk shared by all heads; each head adds one more and its output."""
    trunk: Trunk = "authors"
    """Trunk activations: authors (no ReLU after the last shared layer: the critic's trunk
    ends linear, the actor's in a tanh) or relu (a ReLU after every trunk layer)."""
    init: Init = "xavier"
    """Weight init: xavier (Xavier-uniform weights, zero biases, the authors') or torch
    (nn.Linear's default)."""
    update: UpdateMode = "batched"
    """Optimizer step: batched (one Adam per head over trunk + head, so the trunk takes K
    steps per update, computed in one batched pass), sequential (the authors' loop: head k's
    critic step then its actor step, k = 0..K-1; the reference) or summed (the K losses
    summed into one Adam step: the trunk takes one step)."""
    target_trunk_per_head: bool = True
    """Polyak-average the shared target trunk once per head (K times per cycle), as the
    authors' per-head target updates do; false: once per cycle."""
    gamma: float = 0.0
    """Discount; 0 means 1 - 1/T from the episode length (0.98 for T = 50)."""
    polyak: float = 0.95
    """Target networks: target <- polyak * target + (1 - polyak) * main, once per cycle."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic."""
    action_l2: float = 1.0
    """Weight of the L2 penalty on the actor's actions (in units of max_u)."""
    clip_obs: float = 200.0
    """Observations and goals are clipped to +-clip_obs before normalization."""
    norm_eps: float = 0.01
    """Smallest standard deviation the normalizer divides by."""
    norm_clip: float = 5.0
    """Normalized inputs are clipped to +-norm_clip."""
    noise_eps: float = 0.2
    """Gaussian exploration noise, as a fraction of max_u."""
    random_eps: float = 0.3
    """Probability of a uniformly random action during exploration."""
    device: Annotated[Device, tyro.conf.arg(aliases=("--device",))] = "auto"
    """Torch device of the learner: auto (cuda when present), cpu or cuda."""
    precision: Precision = "float32"
    """Matmuls of the learner's update and of the Q-variance scoring: float32, or bfloat16
    (torch.autocast: the trunk's and hidden layers' matmuls in bfloat16 with float32
    accumulation; output layers, parameters, Adam state and losses in float32), several
    times the float32 rate on CPUs with AMX and on recent GPUs. Acting stays float32 (what
    was measured of the two: docs/results.md)."""


@dataclass
class ReplayConfig:
    """Original buffer, hindsight relabeling and the prioritized HER buffer."""

    buffer_size: int = 1_000_000
    """Capacity of the original buffer B_o in transitions (whole episodes, FIFO)."""
    replay_k: int = 4
    """HER 'future' ratio: a sampled transition is relabeled with probability 1 - 1/(1 + k)."""
    priority: Annotated[Priority, tyro.conf.arg(aliases=("--priority",))] = "low-variance"
    """Sampling from B_h: low-variance (paper eq. 2), high-variance or uniform."""
    temperature: Annotated[float, tyro.conf.arg(aliases=("--temperature",))] = 9.0
    """T of eq. 2, the sharpness of the priority distribution (paper Table 1)."""
    priority_eps: float = 1e-6
    """epsilon of eq. 2."""
    her_buffer_size: int = 0
    """Capacity of B_h in transitions; 0 means batch_size * n_batches * heads (the authors')."""
    refill: int = 0
    """Relabeled transitions scored and pushed into B_h per cycle; 0 means her_buffer_size."""
    weight_by_priority: bool = True
    """Weight each sample's losses by its priority, normalized to mean 1 in its minibatch."""
    relabel_all: bool = False
    """Relabel every transition drawn from B_o (the 'BHER w/o original data' ablation)."""
    goal_selection: GoalSelection = "future"
    """Which achieved goal relabels a transition (Andrychowicz et al. 2017): future (of a
    later step of its episode, the paper's), final (the episode's last) or episode (of any
    step of its episode)."""
    episode_priority: EpisodePriority = "uniform"
    """How episodes are drawn from B_o: uniform, or energy (HEREBP, Zhao & Tresp 2018)."""
    energy_dt: float = 0.04
    """HEREBP: seconds per environment step, for velocities (Fetch: 0.04)."""
    energy_clip: float = 0.5
    """HEREBP: each step's energy increase is clipped to [0, energy_clip]."""
    minibatch: MinibatchSelection = "priority"
    """How a head's minibatch is chosen: priority (from B_h, eq. 2 or its ablations) or cher
    (curriculum selection of Fang et al. 2019 from relabeled candidates of B_o)."""
    cher_candidates: int = 3
    """CHER: candidates per selected transition (the candidate set is this times the batch)."""
    cher_lambda0: float = 1.0
    """CHER: initial weight of the proximity term against diversity."""
    cher_lambda_growth: float = 0.01
    """CHER: the proximity weight grows as lambda0 * (1 + growth) ** cycles."""


@dataclass
class TrainConfig:
    """One training run of Algorithm 2."""

    variant: Variant = "bher"
    """Algorithm: BHER, its ablations, or a baseline (her-8x: her with 8x the updates per
    cycle); each is a set of the options below (bher.common.config.variants)."""
    env: str = "Point2DLargeEnv"
    """Environment: a paper name (Point2DLargeEnv, Reacher, FetchReach, SawyerReach, SawyerDoor,
    HandReach, HandManipulatePenRotate), Meta-World's reach-v3 / door-open-v3, or any
    gymnasium goal-env id, also as module:EnvId."""
    env_packages: str = ""
    """Comma-separated Python packages to import before making the environment: those that
    register goal envs with gymnasium when imported (like rl-zoo's --gym-packages)."""
    epochs: int = 30
    """Training epochs M (paper: 30 for goal reaching, 100 for robotics)."""
    n_cycles: int = 1
    """Cycles N per epoch; a cycle is one episode per head, then n_batches updates."""
    batch_size: int = 64
    """Minibatch size of each head."""
    n_batches: int = 5
    """Updates per cycle (each update steps every head on its own minibatch)."""
    rollouts_per_cycle: int = 0
    """Episodes per cycle; 0 means one per head (K). HER-style baselines play 8 with one head."""
    random_init: int = 20
    """Episodes of uniformly random actions stored before training (the authors' 20, split
    over the heads: random_init // K per head, at least one each); 0 for none. In bher run
    each actor plays its heads' share before its first policy episode; the replay stores them
    outside the rate limiter's count, as bher train does."""
    n_test_rollouts: int = 10
    """Evaluation rollouts per epoch; in each rollout every head plays one noise-free episode."""
    seed: int = 0
    """Seed of numpy, torch and the environments; same seed, same numbers."""
    out: str = ""
    """Run directory; empty means runs/<env>-<variant>-s<seed> (bher train; bher run and the
    learner default to runs/<run name>)."""
    torch_threads: Annotated[int, tyro.conf.arg(aliases=("--threads",))] = 0
    """torch intra-op threads; 0 means torch's default (one per physical core) in bher train
    and 1 in each process of a distributed run (many processes share few cores). For several
    bher train runs on one machine at once, give each 1 (bher experiment does)."""
    env_workers: int = 0
    """Processes that step the rollout environments of bher train (its exploring ones and its
    evaluating ones, each) and of bher run's evaluator: 1 steps them in that process; n > 1
    keeps a share of the rows there and puts the others in n - 1 worker processes (at most
    one per row), so that the simulators run on n cores while the policy runs in the
    process: the same episodes. 0 picks 2 (or the cores, if fewer), and 1 for
    Point2DLargeEnv, whose step costs less than a message. bher run's actors step their
    environments in their own processes."""
    agent: AgentConfig = field(default_factory=AgentConfig)
    """Network and DDPG settings."""
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    """Buffer and priority settings."""

    def cycle_episodes(self) -> int:
        return self.rollouts_per_cycle or self.agent.heads

    def her_buffer_size(self) -> int:
        return self.replay.her_buffer_size or self.batch_size * self.n_batches * self.agent.heads

    def refill(self) -> int:
        return self.replay.refill or self.her_buffer_size()

    def warmup_rounds(self) -> int:
        """Rounds of random-action episodes before training (the authors' random_init): each
        round is one episode per row of a cycle (cycle_episodes in all), at least one round
        when random_init > 0."""
        return max(1, self.random_init // self.cycle_episodes()) if self.random_init else 0

    def env_workers_for(self, rows: int) -> int:
        """The processes that step a rollout of `rows` rows (env_workers, 0 resolved)."""
        if self.env_workers:
            return min(self.env_workers, rows)
        if canonical_name(self.env) == "Point2DLargeEnv":
            return 1
        return max(1, min(2, len(os.sched_getaffinity(0)), rows))

    def gamma(self, episode_steps: int) -> float:
        return self.agent.gamma or 1.0 - 1.0 / episode_steps

    def run_dir(self) -> Path:
        return Path(self.out or f"runs/{self.env}-{self.variant}-s{self.seed}")


def _merge(obj: Any, values: dict[str, Any], where: str) -> None:
    """Set dataclass fields from a nested dict, checking names and types."""
    hints = get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    for key, value in values.items():
        if key not in names:
            raise ConfigError(f"unknown option {where}{key!r}; known: {', '.join(sorted(names))}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}{key} must be a table")
            _merge(current, value, f"{where}{key}.")
            continue
        setattr(obj, key, _coerce(value, hints[key], f"{where}{key}"))


def _coerce(value: Any, kind: Any, name: str) -> Any:
    if get_origin(kind) is Literal:  # a choice: one of its values, as written
        choices = get_args(kind)
        if value not in choices:
            raise ConfigError(f"{name}: {value!r} is not one of {', '.join(choices)}")
        return value
    try:
        if kind is bool:
            if isinstance(value, str):
                if value.lower() in ("1", "true", "yes", "on"):
                    return True
                if value.lower() in ("0", "false", "no", "off"):
                    return False
                raise ValueError(value)
            if not isinstance(value, bool):
                raise ValueError(value)
            return value
        if kind is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError(value)
            return int(value)
        if kind is float:
            if isinstance(value, bool):
                raise ValueError(value)
            return float(value)
        return str(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: {value!r} is not a valid {kind.__name__}") from None


def _check_choices(obj: Any, where: str) -> None:
    """Every Literal-typed field holds one of its choices (a config built in Python, not
    parsed, is checked too)."""
    hints = get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            _check_choices(value, f"{where}{f.name}.")
            continue
        kind = hints[f.name]
        if get_origin(kind) is Annotated:
            kind = get_args(kind)[0]
        if get_origin(kind) is Literal and value not in get_args(kind):
            raise ConfigError(f"{where}{f.name} must be one of {', '.join(get_args(kind))}, "
                              f"not {value!r}")


def validate(cfg: TrainConfig) -> TrainConfig:
    """Reject values that cannot train, with a message naming the option."""
    _check_choices(cfg, "")
    checks = [
        (cfg.epochs >= 1, "epochs must be >= 1"),
        (cfg.n_cycles >= 1, "n_cycles must be >= 1"),
        (cfg.batch_size >= 1, "batch_size must be >= 1"),
        (cfg.n_batches >= 1, "n_batches must be >= 1"),
        (cfg.agent.actor_lr >= 0 and cfg.agent.critic_lr >= 0, "learning rates must be >= 0"),
        (cfg.n_test_rollouts >= 1, "n_test_rollouts must be >= 1"),
        (cfg.agent.heads >= 1, "agent.heads must be >= 1"),
        (cfg.agent.hidden >= 1, "agent.hidden must be >= 1"),
        (cfg.agent.shared_layers >= 0, "agent.shared_layers must be >= 0"),
        (0.0 <= cfg.agent.gamma < 1.0, "agent.gamma must be in [0, 1)"),
        (0.0 <= cfg.agent.polyak <= 1.0, "agent.polyak must be in [0, 1]"),
        (cfg.random_init >= 0, "random_init must be >= 0"),
        (cfg.replay.temperature > 0, "replay.temperature must be > 0"),
        (cfg.replay.priority_eps > 0, "replay.priority_eps must be > 0"),
        (cfg.replay.replay_k >= 0, "replay.replay_k must be >= 0"),
        (cfg.replay.buffer_size >= 1, "replay.buffer_size must be >= 1"),
        (cfg.replay.her_buffer_size >= 0, "replay.her_buffer_size must be >= 0"),
        (cfg.replay.refill >= 0, "replay.refill must be >= 0"),
        (cfg.torch_threads >= 0, "torch_threads must be >= 0"),
        (cfg.env_workers >= 0, "env_workers must be >= 0"),
        (cfg.rollouts_per_cycle >= 0, "rollouts_per_cycle must be >= 0"),
        (cfg.agent.heads < 1 or cfg.cycle_episodes() % cfg.agent.heads == 0,
         "rollouts_per_cycle must be a multiple of agent.heads (every head plays alike)"),
        (cfg.replay.cher_candidates >= 1, "replay.cher_candidates must be >= 1"),
        (cfg.replay.energy_dt > 0 and cfg.replay.energy_clip > 0,
         "replay.energy_dt and replay.energy_clip must be > 0"),
    ]
    for ok, message in checks:
        if not ok:
            raise ConfigError(message)
    return cfg


def build_config(
    env: str | None = None,
    file: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> TrainConfig:
    """Build a configuration: defaults, then the env preset, the TOML file, the overrides.

    `overrides` is nested like the TOML file ({"agent": {"heads": 4}}).
    """
    from_file: dict[str, Any] = {}
    if file is not None:
        try:
            from_file = tomllib.loads(Path(file).read_text())
            for record in RECORD_SECTIONS:  # written into run directories for the record
                from_file.pop(record, None)
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"cannot read config file {file}: {exc}") from exc
    overrides = overrides or {}
    name = overrides.get("env") or env or from_file.get("env") or TrainConfig.env
    variant = overrides.get("variant") or from_file.get("variant") or TrainConfig.variant
    cfg = TrainConfig()
    preset = preset_for(name)
    _merge(cfg, preset, "preset.")
    _merge(cfg, variant_settings(variant, preset, TrainConfig.n_batches), "variant.")
    _merge(cfg, from_file, "")
    _merge(cfg, overrides, "")
    cfg.env = name
    return validate(cfg)


def to_dict(cfg: TrainConfig) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def from_dict(values: dict[str, Any]) -> TrainConfig:
    cfg = TrainConfig()
    _merge(cfg, values, "")
    return validate(cfg)


def save_toml(cfg: TrainConfig, path: Path, extra: dict[str, Any] | None = None) -> None:
    data = to_dict(cfg)
    if extra:
        data = {**data, **extra}
    path.write_text(tomli_w.dumps(data))


def load_toml(path: Path) -> TrainConfig:
    data = tomllib.loads(path.read_text())
    for record in RECORD_SECTIONS:
        data.pop(record, None)
    return from_dict(data)


def rows_for(heads: list[int], cfg: TrainConfig) -> list[int]:
    """The head of each environment row: every head `cycle_episodes / K` times."""
    per_head = cfg.cycle_episodes() // cfg.agent.heads
    return [h for h in heads for _ in range(per_head)]


def with_derived(cfg: TrainConfig, horizon: int) -> TrainConfig:
    """A copy of `cfg` whose 'derived' zeros (gamma, B_h size, refill) are the values used, as
    a run records them; `cfg` itself is left as it is. A run gets it from
    `bher.common.config.run.resolve_run`; this is its part that needs no environment."""
    cfg = copy.deepcopy(cfg)
    cfg.agent.gamma = cfg.gamma(horizon)
    cfg.replay.her_buffer_size = cfg.her_buffer_size()
    cfg.replay.refill = cfg.refill()
    return cfg
