"""Time and environment steps to evaluation success >= 0.9 on FetchReach: bher against
Stable-Baselines3's SAC and DDPG with HerReplayBuffer.

Run by hand (needs the `bench` extra: pip install -c constraints.txt -e '.[bench]'):
    python bench/bench_peer.py [--seeds 3] [--budget 20000] [--jobs 1] [--quick]
    python bench/bench_peer.py --methods bher --bher-set n_batches=20 --bher-set random_init=8

What is compared, per seed (FetchReach-v4 of gymnasium-robotics, T = 50, bher's `FetchReach`):
  bher  the one-process trainer of `bher train --env FetchReach` (`SyncTrainer`), its preset
        unchanged (K = 8 heads, 5 updates of batch 64 per head per cycle, T = 9, 20 random
        warm-up episodes = 2 rounds of 8 = 800 steps) except `n_cycles = 1`: an epoch of one
        cycle. n_cycles only groups cycles into epochs (metrics rows, evaluations); the
        training is the same. A cycle is K x T = 400 env steps, so an epoch cannot be 1 000
        steps; the script instead evaluates on a step schedule through the trainer's
        `evaluator` attribute: at the end of the first cycle at or past every multiple of
        `--eval-every` (with the warm-up that is 1 200, 2 000, 3 200, 4 000, ... steps) and at
        the last cycle that fits in the budget (20 000 = 800 + 48 x 400); the other cycles skip
        the evaluation. Its figures are the env steps at which it evaluated, so bher is charged
        up to 200 steps of schedule granularity that SB3 is not.
        `--bher-set KEY=VALUE` (repeatable) changes the preset through build_config's
        overrides: KEY a TrainConfig field, nested with dots (agent.precision), VALUE read as
        int, float, true/false or else a string; the header lists them. The fields the bench
        sets itself (seed, torch_threads, n_cycles, n_test_rollouts, out, agent.device,
        env_workers 1: every simulator in the run's process, as SB3's) and
        agent.heads cannot be set. n_batches also sizes B_h and its per-cycle refill (both
        batch_size x n_batches x K unless replay.her_buffer_size / replay.refill are set).
  sac   SB3 SAC + HerReplayBuffer with rl-baselines3-zoo's FetchReach entry (hyperparams/sac.yml
        FetchReach-v1): MultiInputPolicy, net_arch [64, 64], buffer 1e6, batch 256,
        gamma 0.95, learning_rate 1e-3, learning_starts 1000, ent_coef auto, HER future with
        n_sampled_goal 4, normalize: True (VecNormalize of observations and rewards, gamma
        0.95; the evaluation env uses the training statistics, no reward normalization);
        SB3 defaults otherwise (tau 0.005, train_freq 1, gradient_steps 1).
  ddpg  SB3 DDPG + HerReplayBuffer. The zoo has no DDPG FetchReach entry (ddpg.yml has none;
        the SB2-era one in her.yml is commented out and uses SB2-only options), so DDPG takes
        the zoo's FetchReach entry that sac.yml and tqc.yml share, less SAC's ent_coef, with
        ddpg.yml's default exploration noise (normal, std 0.1); SB3 DDPG defaults otherwise.

The environment: both sides step gymnasium-robotics' MuJoCo FetchReach; bher's wrapper finds
the robot joints' addresses once (common/envs/indexed_utils.py: the library's observations to
the bit, about 1.4x its step rate here), SB3 steps the env as gym.make returns it, as its
users do.

Counting:
  - env steps include every random warm-up step (bher's 800 random-action steps, SB3's 1 000
    learning_starts steps); evaluation steps are not counted.
  - wall time runs from the call that starts training (`SyncTrainer.run`, `model.learn`), after
    the imports and after building the agent and its environments, and excludes the time spent
    in evaluations, on both sides (noted in the output as "train s"; "total s" includes them).
  - evaluation every `--eval-every` env steps on both sides, noise-free (bher: no noise, no
    random actions; SB3: deterministic=True), success = info["is_success"] at the last of the T
    steps. One evaluation plays `--eval-rollouts` R rollouts. A bher rollout is every head
    playing one episode (K = 8 episodes; bher's n_test_rollouts = R). With `--eval-match
    episodes` (the default) SB3 plays the same number of environment episodes, R x K, as R
    rounds of K envs in lock-step; with `--eval-match rollouts` SB3 plays R episodes, one per
    bher rollout. The success rate is the mean over all episodes played.
  - a run is stopped at its first evaluation >= `--target`; one that has not reached it when
    `--budget` env steps are done counts as not reached (its steps and time as infinite in
    the medians: a median is "not reached" when most seeds did not reach).
  - every run is its own fresh process with torch at 1 thread (OMP/MKL too) and the same
    seed list on every side. `--jobs 1` (the default) runs one at a time, so every run has a
    core to itself and nothing else of this script beside it; `--jobs 2` runs two at a time
    on both sides alike. Runs are ordered seed by seed, the sides interleaved, so a
    neighbour's load drifts across all sides alike; the load average is printed before and
    after.

Output: a markdown table per seed, then medians and the ratios bher/SAC and bher/DDPG of the
median train time and env steps, and whether the targets of issue 12 are met: bher's wall
time <= 0.25 x SAC's and its env steps <= SAC's.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from functools import partial
from multiprocessing import get_context
from pathlib import Path
from typing import Any

METHODS = ("bher", "sac", "ddpg")
GYM_ID = "FetchReach-v4"
HEADS = 8  # bher's K on FetchReach (the preset's agent.heads); SB3's lock-step eval envs
SB3_ZOO_FETCHREACH: dict[str, Any] = {
    "buffer_size": 1_000_000, "batch_size": 256, "gamma": 0.95, "learning_rate": 1e-3,
    "learning_starts": 1000,
}
"""rl-baselines3-zoo's FetchReach-v1 entry (sac.yml), the fields SAC and DDPG share."""
SB3_NET_ARCH = [64, 64]
SB3_HER = {"goal_selection_strategy": "future", "n_sampled_goal": 4}
DDPG_NOISE_STD = 0.1  # ddpg.yml's default: noise_type normal, noise_std 0.1


BHER_FIXED = ("seed", "torch_threads", "n_cycles", "n_test_rollouts", "out", "agent.device",
              "agent.heads", "env_workers")
"""bher fields that `--bher-set` may not change: the bench sets them (heads: HEADS)."""


@dataclass
class RunSpec:
    method: str
    seed: int
    budget: int
    eval_every: int
    eval_rollouts: int
    sb3_eval_envs: int  # SB3 plays eval_rollouts rounds of this many envs in lock-step
    target: float
    workdir: str
    bher_overrides: dict[str, Any] = field(default_factory=dict)  # nested, as build_config's


@dataclass
class RunResult:
    method: str
    seed: int
    reached: bool = False
    steps: float = math.inf  # env steps at the first evaluation >= target
    train_s: float = math.inf  # wall time to it, evaluations excluded
    total_s: float = math.inf  # ... evaluations included
    evals: list[tuple[int, float, float]] = field(default_factory=list)  # steps, success, s
    error: str = ""

    @property
    def best(self) -> float:
        return max((s for _, s, _ in self.evals), default=math.nan)


class _Clock:
    """Wall time since `start()`, less the time spent in evaluations."""

    def __init__(self) -> None:
        self.t0 = 0.0
        self.eval_s = 0.0

    def start(self) -> None:
        self.t0, self.eval_s = time.perf_counter(), 0.0

    def evaluate(self, play: Any, result: RunResult, steps: int, target: float) -> float:
        t = time.perf_counter()
        rate = float(play())
        dt = time.perf_counter() - t
        train_s, total_s = t - self.t0 - self.eval_s, t - self.t0
        self.eval_s += dt
        result.evals.append((steps, rate, round(train_s, 3)))
        if rate >= target and not result.reached:
            result.reached, result.steps = True, float(steps)
            result.train_s, result.total_s = train_s, total_s
        return rate


def _parse_value(text: str) -> Any:
    """A `--bher-set` value: true/false, else int, else float, else the string itself."""
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """["agent.precision=bfloat16", "n_batches=20"] -> {"agent": {"precision": "bfloat16"},
    "n_batches": 20}; raises ValueError on a malformed item, a fixed field or a repeated key."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        path = key.strip().split(".")
        if not sep or not all(path):
            raise ValueError(f"--bher-set {item!r}: expected KEY=VALUE (KEY may be a.b)")
        if ".".join(path) in BHER_FIXED:
            raise ValueError(f"--bher-set {item!r}: the bench sets {'.'.join(path)} itself")
        node = out
        for part in path[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"--bher-set {item!r}: {part} is already a value")
        if path[-1] in node:
            raise ValueError(f"--bher-set {item!r}: {'.'.join(path)} given twice")
        node[path[-1]] = _parse_value(text.strip())
    return out


def _flat(tree: dict[str, Any], prefix: str = "") -> list[str]:
    """{"agent": {"precision": "bfloat16"}} -> ["agent.precision=bfloat16"]."""
    items: list[str] = []
    for key, value in tree.items():
        if isinstance(value, dict):
            items += _flat(value, f"{prefix}{key}.")
        else:
            items.append(f"{prefix}{key}={value}")
    return items


def _deep_merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        both = isinstance(value, dict) and isinstance(out.get(key), dict)
        out[key] = _deep_merge(out[key], value) if both else value
    return out


def _bher_overrides(spec: RunSpec) -> dict[str, Any]:
    """The bench's own bher settings with `--bher-set`'s merged in (they never collide)."""
    return _deep_merge(spec.bher_overrides, {
        "seed": spec.seed, "torch_threads": 1, "n_cycles": 1, "n_test_rollouts": spec.eval_rollouts,
        # every simulator in the run's own process, as SB3's: one core per run on both sides
        "env_workers": 1,
        "out": str(Path(spec.workdir) / f"bher-s{spec.seed}"), "agent": {"device": "cpu"}})


def _threads() -> None:
    import torch

    torch.set_num_threads(1)


# -- bher -----------------------------------------------------------------------------------


class _ScheduledEvaluation:
    """Stands in for `SyncTrainer.evaluator`: evaluates at the end of the first cycle at or
    past each multiple of `eval_every` env steps and at the last cycle (`last` env steps),
    returns NaN (no evaluation) at the others."""

    def __init__(self, inner: Any, explorer: Any, spec: RunSpec, last: int, clock: _Clock,
                 result: RunResult) -> None:
        self.inner, self.explorer, self.spec, self.last = inner, explorer, spec, last
        self.clock, self.result = clock, result
        self.next = spec.eval_every

    @property
    def policy(self) -> Any:
        """The inner evaluator's: the trainer loads each version's weights into it."""
        return self.inner.policy

    def evaluate(self, rollouts: int) -> float:
        steps = int(self.explorer.steps)
        if steps < self.next and steps < self.last:
            return math.nan
        while self.next <= steps:
            self.next += self.spec.eval_every
        return self.clock.evaluate(partial(self.inner.evaluate, rollouts), self.result, steps,
                                   self.spec.target)

    def close(self) -> None:
        self.inner.close()


def run_bher(spec: RunSpec) -> RunResult:
    _threads()
    from bher.app.trainer import SyncTrainer
    from bher.common.config.settings import build_config

    result = RunResult(spec.method, spec.seed)
    cfg = build_config("FetchReach", overrides=_bher_overrides(spec))
    if cfg.agent.heads != HEADS:
        raise RuntimeError(f"FetchReach preset has {cfg.agent.heads} heads, the bench {HEADS}")
    trainer = SyncTrainer(cfg, progress=False, verbose=False, tensorboard=False)
    horizon, rows = trainer.spec.horizon, trainer.explorer.rows
    cycle = trainer.cfg.cycle_episodes() * horizon
    # the warm-up of SyncTrainer._random_init: max(1, random_init // rows) rounds of every row
    warm = max(1, cfg.random_init // rows) * rows * horizon if cfg.random_init else 0
    # as many one-cycle epochs as fit in the budget
    trainer.cfg.epochs = epochs = max(1, (spec.budget - warm) // cycle)
    clock = _Clock()
    trainer.evaluator = _ScheduledEvaluation(  # type: ignore[assignment]
        trainer.evaluator, trainer.explorer, spec, warm + epochs * cycle, clock, result)
    clock.start()
    trainer.run(until_success=spec.target)
    return result


# -- Stable-Baselines3 ----------------------------------------------------------------------


def run_sb3(spec: RunSpec) -> RunResult:
    _threads()
    import gymnasium as gym
    import numpy as np
    from stable_baselines3 import DDPG, SAC, HerReplayBuffer
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
    from stable_baselines3.common.vec_env import sync_envs_normalization as sync

    with contextlib.redirect_stderr(io.StringIO()):  # its notice about the Adroit envs
        import gymnasium_robotics
    gym.register_envs(gymnasium_robotics)
    result = RunResult(spec.method, spec.seed)
    make = partial(gym.make, GYM_ID)
    gamma = SB3_ZOO_FETCHREACH["gamma"]
    env = VecNormalize(DummyVecEnv([make]), gamma=gamma)
    eval_env = VecNormalize(DummyVecEnv([make] * spec.sb3_eval_envs), training=False,
                            norm_reward=False, gamma=gamma)
    eval_env.seed(spec.seed + 10_000)
    horizon = int(make().spec.max_episode_steps)
    common: dict[str, Any] = dict(
        SB3_ZOO_FETCHREACH, replay_buffer_class=HerReplayBuffer, replay_buffer_kwargs=SB3_HER,
        policy_kwargs={"net_arch": SB3_NET_ARCH}, seed=spec.seed, device="cpu", verbose=0)
    if spec.method == "sac":
        model: Any = SAC("MultiInputPolicy", env, ent_coef="auto", **common)
    else:
        act_dim = env.action_space.shape[0]
        noise = NormalActionNoise(np.zeros(act_dim), DDPG_NOISE_STD * np.ones(act_dim))
        model = DDPG("MultiInputPolicy", env, action_noise=noise, **common)

    def play() -> float:
        """R rounds of every eval env playing one noise-free episode; success at the last step
        (the envs never terminate early, so all end together and auto-reset)."""
        sync(model.get_env(), eval_env)
        obs, success = eval_env.reset(), []
        for _ in range(spec.eval_rollouts):
            for t in range(horizon):
                action, _ = model.predict(obs, deterministic=True)
                obs, _, dones, infos = eval_env.step(action)
                if dones.any() != (t == horizon - 1) or dones.any() != dones.all():
                    raise RuntimeError(f"episode ended at step {t + 1} of {horizon}")
            success += [float(info["is_success"]) for info in infos]
        return float(np.mean(success))

    clock = _Clock()

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            n = self.num_timesteps
            if n % spec.eval_every and n < spec.budget:
                return True
            return clock.evaluate(play, result, n, spec.target) < spec.target

    clock.start()
    model.learn(total_timesteps=spec.budget, callback=Evaluate())
    env.close()
    eval_env.close()
    return result


def run_one(spec: RunSpec) -> RunResult:
    """One run in this (fresh) process; an exception becomes a not-reached run."""
    try:
        return run_bher(spec) if spec.method == "bher" else run_sb3(spec)
    except Exception as exc:  # a failed run must not lose the others
        return RunResult(spec.method, spec.seed, error=f"{type(exc).__name__}: {exc}")


# -- report ---------------------------------------------------------------------------------


def _median(values: list[float]) -> float:
    """Median with not-reached runs as +inf (inf when most did not reach)."""
    return statistics.median(values) if values else math.nan


def _fmt(x: float, digits: int = 1) -> str:
    if math.isinf(x):
        return "not reached"
    if math.isnan(x):
        return "—"
    return f"{x:,.0f}" if digits == 0 else f"{x:.{digits}f}"


def _ratio(a: float, b: float) -> float:
    return a / b if math.isfinite(a) and math.isfinite(b) and b > 0 else math.nan


def report(results: list[RunResult], args: argparse.Namespace, header: list[str]) -> str:
    methods = [m for m in METHODS if m in args.methods]
    lines = [*header, "",
             f"| method | seed | reached {args.target:g} | env steps | train s | total s "
             "| evaluations | best success |",
             "|---|---|---|---|---|---|---|---|"]
    for r in sorted(results, key=lambda r: (methods.index(r.method), r.seed)):
        reached = "yes" if r.reached else ("error" if r.error else "no")
        lines.append(f"| {r.method} | {r.seed} | {reached} | {_fmt(r.steps, 0)} | "
                     f"{_fmt(r.train_s)} | {_fmt(r.total_s)} | {len(r.evals)} | "
                     f"{_fmt(r.best, 2)} |")
    med: dict[str, tuple[float, float]] = {}
    lines += ["", "| method | seeds reached | median env steps | median train s |",
              "|---|---|---|---|"]
    for m in methods:
        rs = [r for r in results if r.method == m]
        med[m] = (_median([r.steps for r in rs]), _median([r.train_s for r in rs]))
        lines.append(f"| {m} | {sum(r.reached for r in rs)}/{len(rs)} | {_fmt(med[m][0], 0)} | "
                     f"{_fmt(med[m][1])} |")
    if "bher" in med:
        peers = [p for p in ("sac", "ddpg") if p in med]
        if peers:
            lines += ["", "| ratio (medians) | train s | env steps |", "|---|---|---|"]
            for p in peers:
                lines.append(f"| bher/{p.upper()} | {_fmt(_ratio(med['bher'][1], med[p][1]), 3)} "
                             f"| {_fmt(_ratio(med['bher'][0], med[p][0]), 3)} |")
        if "sac" in med:
            t, s = _ratio(med["bher"][1], med["sac"][1]), _ratio(med["bher"][0], med["sac"][0])
            lines += ["", "Targets (issue 12):",
                      f"- bher train s <= 0.25 x SAC's: {_met(t, 0.25)} (ratio {_fmt(t, 3)})",
                      f"- bher env steps <= SAC's: {_met(s, 1.0)} (ratio {_fmt(s, 3)})"]
    errors = [f"- {r.method} seed {r.seed}: {r.error}" for r in results if r.error]
    if errors:
        lines += ["", "Errors:", *errors]
    return "\n".join(lines)


def _met(ratio: float, limit: float) -> str:
    return "n/a (a median not reached)" if math.isnan(ratio) else (
        "met" if ratio <= limit else "NOT met")


def _versions() -> str:
    from importlib.metadata import PackageNotFoundError, version

    out = []
    for name in ("torch", "stable-baselines3", "gymnasium", "gymnasium-robotics", "mujoco"):
        try:
            out.append(f"{name} {version(name)}")
        except PackageNotFoundError:
            out.append(f"{name} not installed")
    return ", ".join(out)


def _commit() -> str:
    """HEAD, and how many tracked files differ from it (the run used the files on disk)."""
    def git(*cmd: str) -> str:
        return subprocess.run(["git", *cmd], capture_output=True, text=True,
                              cwd=Path(__file__).parent, check=True).stdout.strip()

    try:
        head, dirty = git("rev-parse", "--short", "HEAD"), git("status", "--porcelain", "-uno")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    n = len(dirty.splitlines())
    return f"{head} + uncommitted changes in {n} tracked file(s)" if n else head


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n\n".join(__doc__.split("\n\n")[2:]))
    p.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 on every side (default 3)")
    p.add_argument("--budget", type=int, default=20_000,
                   help="env steps per run before it counts as not reached (default 20000)")
    p.add_argument("--eval-every", type=int, default=1000,
                   help="env steps between evaluations, both sides (default 1000)")
    p.add_argument("--eval-rollouts", type=int, default=10,
                   help="R: bher rollouts per evaluation, every head one episode each "
                   "(bher's n_test_rollouts; default 10 = 80 episodes)")
    p.add_argument("--eval-match", choices=("episodes", "rollouts"), default="episodes",
                   help="SB3 plays R x K episodes per evaluation, as many as bher (episodes, "
                   "default), or R (rollouts: one SB3 episode per bher rollout)")
    p.add_argument("--target", type=float, default=0.9, help="success rate to reach (0.9)")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS),
                   help="which sides to run (default all three)")
    p.add_argument("--bher-set", action="append", default=[], metavar="KEY=VALUE",
                   help="a bher configuration override, repeatable: n_batches=20, "
                   "agent.precision=bfloat16 (nested keys with dots; int, float, true/false "
                   "or string); default none: the FetchReach preset")
    p.add_argument("--jobs", type=int, default=1,
                   help="runs at a time, the same on every side (default 1: one at a time)")
    p.add_argument("--quick", action="store_true",
                   help="a smoke test: 1 seed, budget 3000, 2 evaluation rollouts")
    p.add_argument("--json", type=Path, help="also write every run's evaluations here")
    args = p.parse_args(argv)
    if args.quick:
        args.seeds, args.budget, args.eval_rollouts = 1, 3000, 2
    if min(args.seeds, args.budget, args.eval_every, args.eval_rollouts, args.jobs) < 1:
        p.error("--seeds, --budget, --eval-every, --eval-rollouts and --jobs must be >= 1")
    try:
        bher_overrides = parse_overrides(args.bher_set)
    except ValueError as exc:
        p.error(str(exc))
    if bher_overrides:
        if "bher" not in args.methods:
            p.error("--bher-set needs bher among --methods")
        from bher.common.config.errors import ConfigError
        from bher.common.config.settings import build_config

        try:  # reject a bad name or value here rather than in every run
            build_config("FetchReach", overrides=bher_overrides)
        except ConfigError as exc:
            p.error(f"--bher-set: {exc}")

    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"  # inherited by the run processes
    cores = os.cpu_count()
    sb3_envs = HEADS if args.eval_match == "episodes" else 1
    command = shlex.join(["python", "bench/bench_peer.py",
                          *(sys.argv[1:] if argv is None else argv)])
    header = [
        f"# bench_peer: FetchReach ({GYM_ID}), time and env steps to success >= {args.target:g}",
        "",
        f"- command: `{command}`",
        f"- commit {_commit()}; {platform.python_version()}; {_versions()}",
        f"- {cores} cores; torch 1 thread per run; {args.jobs} run(s) at a time on every side "
        f"({'one at a time' if args.jobs == 1 else 'the same concurrency on every side'}), "
        "seed by seed, the sides interleaved",
        f"- seeds 0..{args.seeds - 1}; budget {args.budget} env steps (warm-up included); "
        f"evaluation every {args.eval_every} env steps (bher: at the first cycle end at or past "
        "each multiple; a cycle is 400 steps)",
        f"- evaluation: {args.eval_rollouts} rollouts x {HEADS} heads = "
        f"{args.eval_rollouts * HEADS} episodes (bher), {args.eval_rollouts} x {sb3_envs} = "
        f"{args.eval_rollouts * sb3_envs} episodes (SB3), noise-free, success at the last step",
        "- train s: wall time from the start of training to the evaluation that reached the "
        "target, evaluations excluded; total s includes them",
    ]
    if bher_overrides:
        header.append("- bher overrides of the FetchReach preset: "
                      + ", ".join(f"`{item}`" for item in _flat(bher_overrides)))
    load_before = _load()
    print(f"load average before: {load_before}", flush=True)
    with tempfile.TemporaryDirectory(prefix="bench_peer-") as work:
        specs = [RunSpec(m, s, args.budget, args.eval_every, args.eval_rollouts,
                         sb3_envs, args.target, work, bher_overrides)
                 for s in range(args.seeds) for m in METHODS if m in args.methods]
        results: list[RunResult] = []
        t0 = time.perf_counter()
        with ProcessPoolExecutor(args.jobs, mp_context=get_context("spawn"),
                                 max_tasks_per_child=1) as pool:
            for r in pool.map(run_one, specs):
                results.append(r)
                print(f"[{time.perf_counter() - t0:6.0f} s] {r.method} seed {r.seed}: "
                      + (f"error {r.error}" if r.error else
                         f"{'reached' if r.reached else 'not reached'}, steps "
                         f"{_fmt(r.steps, 0)}, train s {_fmt(r.train_s)}, evaluations "
                         + " ".join(f"{st}:{sr:.2f}" for st, sr, _ in r.evals)), flush=True)
    header += [f"- load average (1, 5, 15 min) before {load_before}, after {_load()}",
               f"- bench wall time {time.perf_counter() - t0:.0f} s"]
    print()
    print(report(results, args, header))
    if args.json:
        args.json.write_text(json.dumps([asdict(r) for r in results], indent=1))
    if any(r.error for r in results):
        sys.exit(1)  # the report lists them; a failed run must not read as a measurement


if __name__ == "__main__":
    main()
