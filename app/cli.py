"""The `bher` command: subcommands dispatch lazily so `bher --help` stays fast."""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from bher.app.experiment import SlurmOptions
from bher.app.openmp import default_openmp_spin
from bher.app.stats import REPS
from bher.common.config.flags import (
    DEFAULT_PREFETCH,
    Config,
    ConfigFile,
    Flag,
    NoProgress,
    NoShm,
    Prefetch,
    PublishEvery,
    Sync,
    Tolerance,
    parse,
)
from bher.common.config.settings import ConfigError
from bher.common.envs.base import UnknownEnvironmentError


@dataclass
class TrainArgs:
    cfg: Config
    config: ConfigFile = None
    no_progress: NoProgress = False


TRAIN = ("Train BHER in one process (paper Algorithm 2): every head plays an episode per cycle, "
         "Algorithm 1 fills the HER buffer with variance-scored hindsight transitions, every "
         "head is updated on its own prioritized minibatch, and every head is evaluated without "
         "noise after each epoch. Writes config.toml, metrics.csv and checkpoint.pt to the run "
         "directory. The defaults shown are those of --env (and --variant, --config) as given; "
         "--config FILE (TOML) overrides the env preset and the options given override the file.")


def precision_note(precision: str, device_type: str, batch_size: int,
                   flags: set[str]) -> str | None:
    """A one-line hint for a float32 run of a robotics-sized preset on a CPU with bfloat16
    matrix units (AMX), where the update's matmuls are most of an epoch."""
    if precision != "float32" or device_type != "cpu" or batch_size < 256:
        return None
    if "amx_bf16" not in flags:
        return None
    return ("note: this CPU has bfloat16 matrix units (AMX); --agent.precision bfloat16 runs "
            "the update's and the scoring's matmuls in bfloat16, much faster on it "
            "(docs/benchmarks.md); float32 is the paper's (the two compared: docs/results.md)")


def _train(argv: list[str]) -> int:
    args = parse(TrainArgs, argv, "bher train", TRAIN)
    cfg = args.cfg
    from bher.app.trainer import train

    print(f"bher train: env {cfg.env}, {cfg.agent.heads} heads, {cfg.epochs} epochs x "
          f"{cfg.n_cycles} cycles x {cfg.n_batches} updates (batch {cfg.batch_size}), priority "
          f"{cfg.replay.priority} T={cfg.replay.temperature:g}, run dir {cfg.run_dir()}",
          flush=True)
    from bher.common.config.run import resolve_device
    from bher.common.nets.device import cpu_flags

    try:
        device_type = resolve_device(cfg.agent.device).type
    except ConfigError:
        device_type = ""  # e.g. cuda without a GPU: train() reports it
    note = precision_note(cfg.agent.precision, device_type, cfg.batch_size, cpu_flags())
    if note:
        print(note, flush=True)
    result = train(cfg, progress=not args.no_progress)
    print(f"final success rate {result.success_rates[-1]:.3f}; run directory {result.run_dir}")
    return 0


@dataclass
class RunArgs:
    cfg: Config
    config: ConfigFile = None
    actors: int = 2
    """Actor processes; the K heads are split among them."""
    sync: Sync = False
    tolerance: Tolerance = 1.0
    publish_every: PublishEvery = 0.0
    prefetch: Prefetch = DEFAULT_PREFETCH
    no_shm: NoShm = False
    no_progress: NoProgress = False
    no_preload: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False
    """Start each process in its own interpreter instead of forking it from a process that
    imported torch, Zenoh and the simulator once (Linux); slower to start."""
    training_nice: Annotated[int, tyro.conf.arg(metavar="N")] = 10
    """CPU priority of the replay, the learner and the actors, N below the evaluator's, from
    zero (the same priority) to 19. Nothing waits for the evaluation: on shared cores,
    training at the same priority takes the CPU it needs, and the success rates trail it."""
    publish_process: Annotated[bool, Flag] = False
    """The learner encodes and puts its weights from a process of its own (bher-learner
    --publish-process), not from a thread beside its update loop."""
    learner_cpus: Annotated[tuple[int, ...], tyro.conf.arg(
        metavar="CPU", help_behavior_hint="(default: none, every process on any core)")] = ()
    """The learner on these cores of its own, and the replay, the actors, the evaluator, this
    launcher's router and a --publish-process publisher on the others (bher-* --cpus), so
    that nothing takes the update loop's cores."""


RUN = ("Run BHER as a distributed service on this machine: an in-process Zenoh router on a free "
       "loopback port, and the replay, the learner, the actors and the evaluator as separate "
       "processes connected to it. Shows progress, writes the run directory (config.toml, "
       "metrics.csv, TensorBoard events, checkpoint.pt, success_rate.png, logs/) and stops every "
       "process at the end or on Ctrl-C. Defaults as in bher train.")


def _run_in_child(raw: list[str]) -> int:
    """Run `bher run` in a child process and prune Zenoh's orphaned shared-memory segments
    once it has exited: a process holds locks on the segments it mapped until it exits, so
    only a process that outlives it can remove them."""
    import os
    import signal
    import subprocess

    from bher.common.bus.parent import PARENT_ENV
    from bher.common.bus.shm import prune_orphans

    env = {**os.environ, "BHER_RUN_CHILD": "1", PARENT_ENV: str(os.getpid())}
    # the launcher's descendants become ours if it dies (kill -9): then we can wait for them
    # to exit, and only then are their segments orphans
    subreaper = _become_subreaper()
    child = subprocess.Popen([sys.executable, "-m", "bher.app.cli", *raw], env=env)

    def forward(signum: int, _frame: object) -> None:
        child.send_signal(signum)  # Ctrl-C and SIGTERM go to the launcher, which stops cleanly

    signal.signal(signal.SIGINT, forward)
    signal.signal(signal.SIGTERM, forward)
    code = child.wait()
    if subreaper and code < 0:  # killed: what it started may still be stopping (else it waited)
        _reap_descendants(timeout=30.0)
    prune_orphans()
    return code


def _become_subreaper() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    pr_set_child_subreaper = 36
    return ctypes.CDLL(None, use_errno=True).prctl(pr_set_child_subreaper, 1, 0, 0, 0) == 0


def _reap_descendants(timeout: float) -> None:
    """Wait (bounded) until no process of the run is left under us."""
    import os
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return  # none left
        if pid == 0:
            time.sleep(0.1)


def _run(argv: list[str]) -> int:
    import os

    args = parse(RunArgs, argv, "bher run", RUN)  # errors and --help before any process
    if os.environ.get("BHER_RUN_CHILD") != "1":
        return _run_in_child(["run", *argv])
    import signal

    from bher.common.bus.parent import watch_parent

    watch_parent(signal.SIGINT)  # `bher run` killed: stop as on Ctrl-C, children included
    import atexit

    from bher.common.bus.parent import PARENT_ENV
    from bher.common.bus.shm import prune_after_exit

    def prune_if_orphaned() -> None:
        if str(os.getppid()) != os.environ.get(PARENT_ENV):  # `bher run` is gone: no one
            prune_after_exit()  # else outlives us to remove our segments

    atexit.register(prune_if_orphaned)
    cfg = args.cfg
    if args.actors < 1:
        raise ConfigError("--actors must be >= 1")
    if args.tolerance < 0:
        raise ConfigError("--tolerance must be >= 0")
    if args.prefetch < 1:
        raise ConfigError(f"--prefetch must be >= 1, got {args.prefetch}")
    if not 0 <= args.training_nice <= 19:
        raise ConfigError(f"--training-nice must be in [0, 19], got {args.training_nice}")
    if args.publish_every < 0 or (args.sync and args.publish_every > 0):
        raise ConfigError("--publish-every must be >= 0, and 0 with --sync (lock-step waits "
                          "for every version's weights)")
    if args.learner_cpus:
        from bher.common.cores import split_cpus

        try:
            split_cpus(args.learner_cpus)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    from bher.app.launch import Launcher

    print(f"bher run: env {cfg.env}, {cfg.agent.heads} heads on {args.actors} actor processes, "
          f"{cfg.epochs} epochs, priority {cfg.replay.priority}, "
          f"{'lock-step' if args.sync else f'tolerance {args.tolerance:g} cycles'}, "
          + (f"the learner on cores {' '.join(map(str, sorted(set(args.learner_cpus))))} and "
             "the rest on the others, " if args.learner_cpus else "")
          + f"run dir {cfg.run_dir()}", flush=True)
    launcher = Launcher(cfg, actors=args.actors, sync=args.sync, tolerance=args.tolerance,
                        publish_every=args.publish_every, shm=not args.no_shm,
                        prefetch=args.prefetch, training_nice=args.training_nice,
                        progress=not args.no_progress, preload=not args.no_preload,
                        publish_process=args.publish_process,
                        learner_cpus=args.learner_cpus)
    try:
        outcome = launcher.run()
    except RuntimeError as exc:
        print(f"bher run: {exc}", file=sys.stderr)
        return 1
    if outcome.interrupted:
        print(f"bher run: interrupted; run directory {outcome.run_dir}", file=sys.stderr)
        return 130
    final = outcome.success_rates[-1] if outcome.success_rates else float("nan")
    if outcome.cpu_s:
        print("CPU seconds by process: " + ", ".join(
            f"{name} {sec:.1f}" for name, sec in outcome.cpu_s.items()))
    print(f"final success rate {final:.3f}; run directory {outcome.run_dir}")
    return 0


@dataclass
class ExperimentArgs:
    envs: Annotated[list[str], tyro.conf.arg(name="env", help="environment names")]
    out: str
    """Grid directory."""
    variants: str = "bher,her"
    """Comma-separated variants (see the description)."""
    seeds: int = 5
    """Seeds per (env, variant)."""
    first_seed: int = 0
    """The first seed; the seeds are first_seed .. first_seed + seeds - 1."""
    temperatures: tuple[float, ...] = ()
    """Run each variant at each temperature, e.g. 1 3 5 7 9 (Appendix B); none: the preset's."""
    jobs: int = 1
    """Runs at a time (at most the cores)."""
    runner: Literal["train", "run"] = "train"
    """What runs each cell: train (`bher train`, Algorithm 2 in one process) or run (`bher run`,
    the distributed service; its flags such as --actors, --sync or --tolerance follow)."""
    launcher: Literal["local", "slurm"] = "local"
    """Where the cells run: local (on this machine, --jobs at a time) or slurm (each cell not
    DONE a task of one Slurm job array, submitted through submitit with the --slurm.* options;
    rerun the same command to resubmit what did not finish)."""
    dry_run: Annotated[bool, Flag] = False
    """Print what would run (with --launcher slurm: the job array's parameters and each task's
    command) and run nothing."""
    slurm: SlurmOptions = dataclasses.field(default_factory=SlurmOptions)
    """With --launcher slurm: each array task's resources."""


def _experiment(argv: list[str]) -> int:
    import os

    from bher.common.config.settings import build_config
    from bher.common.config.variants import VARIANTS

    args, extra = tyro.cli(
        ExperimentArgs, args=argv, prog="bher experiment", return_unknown_args=True,
        description="Run `bher train` (or `bher run`: --runner run) for every environment, "
        "variant, seed (and temperature), "
        "JOBS at a time with one torch thread each, into OUT/<env>/<variant>/seed<k>/. Runs "
        "already finished (a DONE marker) are kept, so an interrupted grid resumes. Other "
        "configuration flags (those of bher train, e.g. --epochs, --n-test-rollouts) apply to "
        "every run. With --launcher slurm every cell not DONE is a task of one Slurm job "
        "array (submitit; --slurm.partition, --slurm.time, --slurm.cpus-per-task, "
        "--slurm.gpus-per-node, ...), resumable alike; --dry-run prints what would run. "
        "Variants: " + ", ".join(VARIANTS) + ".")
    if extra:  # unknown or malformed flags fail here, before any run
        if args.runner == "run":
            parse(RunArgs, extra, "bher experiment", "")
        else:
            parse(TrainArgs, extra, "bher experiment", "")
    from bher.app.experiment import (
        DONE,
        check_slurm_options,
        command,
        describe_array,
        grid,
        run_grid,
        run_slurm,
    )

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ConfigError(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    if args.seeds < 1 or args.jobs < 1:
        raise ConfigError("--seeds and --jobs must be >= 1")
    for env in args.envs:  # fail before starting anything
        cfg = build_config(env, overrides={"variant": variants[0]})
        from bher.common.envs.registry import make_env

        make_env(env, packages=cfg.env_packages).close()
    runs = grid(args.envs, variants, args.seeds, Path(args.out),
                list(args.temperatures) or None, args.first_seed)
    if args.launcher == "slurm":
        check_slurm_options(args.slurm)
        folder = Path(args.slurm.folder or Path(args.out) / "slurm")
        if args.dry_run:
            print(describe_array(runs, extra, args.runner, args.slurm, folder))
            return 0
        counts = run_slurm(runs, extra, args.runner, args.slurm, folder)
        if not args.slurm.wait:
            print(f"bher experiment: {counts['submitted']} submitted, {counts['kept']} kept; "
                  f"when the array has ended, rerun this command to resubmit what did not "
                  f"finish, and plot with: bher plot {args.out}")
            return 0
    else:
        jobs = min(args.jobs, os.cpu_count() or 1)
        if args.dry_run:
            import shlex

            todo = [r for r in runs if not (r.out / DONE).exists()]
            print(f"bher experiment: {len(runs)} runs, {len(runs) - len(todo)} already done; "
                  f"would run {len(todo)}, {jobs} at a time:")
            for r in todo:
                print("  " + shlex.join(command(r, extra, args.runner)))
            return 0
        counts = run_grid(runs, jobs, extra, args.runner)
    print(f"bher experiment: {counts['done']} done, {counts['kept']} kept, "
          f"{counts['failed']} failed; plot with: bher plot {args.out}")
    return 1 if counts["failed"] else 0


@dataclass
class PlotArgs:
    dirs: Annotated[list[str], tyro.conf.Positional,
                    tyro.conf.arg(help="run or grid directories (searched recursively)")]
    out: Annotated[str | None, tyro.conf.arg(metavar="FILE.png")] = None
    """PNG file (default: success.png or variance.png in the first directory)."""
    tables: Annotated[str | None, tyro.conf.arg(metavar="FILE.md")] = None
    """Markdown file for the tables (default: the figure's path with .md); they are also
    printed."""
    variance: Annotated[bool, Flag] = False
    """Draw Fig. 2 instead, and tabulate in how many epochs hindsight transitions had the lower
    Q variance."""
    coverage: Annotated[bool, Flag] = False
    """Draw the goal coverage instead (Appendix D, Fig. 8): the cells of a grid over the
    achieved-goal space that the exploration episodes reached by each epoch, and tabulate it
    (IQM, CIs, P(X > Y) of bher, bher-uniform and her, or the --compare pairs)."""
    threshold: float = 0.9
    """Success rate whose first epoch is a run's second score."""
    compare: tuple[str, ...] = ()
    """Pairs to compare, X:Y (on every environment with both) or X:Y@ENV, labels as in the
    tables (e.g. bher:her-8x bher-T9:bher-T1@Reacher); none: the paper's comparisons among the
    groups present (Fig. 4, Fig. 5, Appendix C, Fig. 6)."""
    epochs: int = 0
    """Draw and score only each run's first EPOCHS epochs (its budget then EPOCHS), to compare
    grids of different lengths alike; 0: all."""
    final: int = 0
    """Also score each run's final success, its mean success over its last FINAL epochs (a run
    that gets there and stays against one that falls back), in tables of their own: IQM and
    mean with CIs, and P(X > Y) for the same pairs; 0: not."""
    no_stats: Annotated[bool, Flag] = False
    """Draw the figure only: no tables (the statistics take a while on a large grid)."""
    reps: int = REPS
    """Bootstrap resamples of every confidence interval (with 10 runs a side the CI ends move
    by at most 0.01 across bootstrap seeds at 10 000; fewer resamples run faster)."""
    seed: int = 0
    """numpy seed of the bootstraps (the same seed, the same tables)."""
    robust_seeds: Annotated[int, tyro.conf.arg(metavar="N")] = 10
    """Bootstrap every P(X > Y) with the seeds SEED .. SEED + N - 1 too, and mark a verdict
    that they do not all give as borderline (with how many keep it); 1: the one seed only."""


PLOT = ("Success rate per epoch, one line per variant (the mean over seeds, with its 95% "
        "stratified bootstrap confidence band), one panel per environment, and the statistics "
        "of Agarwal et al. 2021 computed with rliable: per run the mean success over all "
        "epochs (area under the learning curve) and the epoch to --threshold (a run that never "
        "gets there counted at its budget + 1); per variant their IQM and mean with 95% "
        "stratified bootstrap CIs; for each comparison the paper makes among the variants "
        "present (or --compare) the probability of improvement with its CI (--final N adds a "
        "third score, the mean success over the last N epochs). The tables are "
        "markdown, printed and written to --tables. With --variance: the Q variance of "
        "hindsight and of original transitions in the HER buffer per epoch (paper Fig. 2).")


def _plot(argv: list[str]) -> int:
    args = tyro.cli(PlotArgs, args=argv, prog="bher plot", description=PLOT)
    from bher.app.plotting import (
        coverage_statistics,
        find_runs,
        plot_runs,
        premise_table,
        statistics,
    )

    if not args.dirs:
        print("bher plot: give one or more run or grid directories (bher plot --help)",
              file=sys.stderr)
        return 2
    if args.reps < 1:
        raise ConfigError("--reps must be >= 1")
    if args.robust_seeds < 1:
        raise ConfigError("--robust-seeds must be >= 1")
    if not 0.0 < args.threshold <= 1.0:
        raise ConfigError("--threshold must be in (0, 1]")
    if args.epochs < 0:
        raise ConfigError("--epochs must be >= 0")
    if args.final < 0:
        raise ConfigError("--final must be >= 0")
    runs = find_runs([Path(d) for d in args.dirs])
    if args.epochs:
        for r in runs:
            r.rows = r.rows[: args.epochs]
    if not runs:
        print(f"bher plot: no run directories (config.toml + metrics.csv) under {args.dirs}",
              file=sys.stderr)
        return 2
    if args.variance and args.coverage:
        raise ConfigError("--variance and --coverage draw different figures: give one")
    out = Path(args.out or Path(args.dirs[0]) / ("variance.png" if args.variance else
                                                 "coverage.png" if args.coverage
                                                 else "success.png"))
    if args.no_stats:
        text = ""
    elif args.variance:
        text = premise_table(runs)
    elif args.coverage:
        try:
            text = coverage_statistics(runs, args.reps, args.seed, list(args.compare),
                                       args.robust_seeds)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    else:
        try:
            text = statistics(runs, args.threshold, args.reps, args.seed, list(args.compare),
                              args.final, args.robust_seeds)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    plot_runs(runs, out, variance=args.variance, reps=args.reps, seed=args.seed,
              coverage=args.coverage)
    if not text:
        print(f"figure: {out}")
        return 0
    tables = Path(args.tables) if args.tables else out.with_suffix(".md")
    tables.write_text(text + "\n")
    print(text)
    print(f"\nfigure: {out}\ntables: {tables}")
    return 0


COMMANDS = {
    "train": ("run Algorithm 2 synchronously in this process", _train),
    "run": ("the embedded default: replay, learner, actors and evaluator as processes", _run),
    "experiment": ("run a grid of environments x variants x seeds (resumable)", _experiment),
    "plot": ("figures with CI bands and statistics tables (rliable) from run directories", _plot),
}


def usage() -> str:
    lines = ["usage: bher COMMAND [OPTIONS]   (bher COMMAND --help for its options)", "",
             "Bootstrapped Hindsight Experience Replay with Counterintuitive Prioritization.",
             "", "commands:"]
    lines += [f"  {name:<11} {text}" for name, (text, _) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    default_openmp_spin()  # before any command imports torch
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"{usage()}\n\nbher: unknown command {name!r}", file=sys.stderr)
        return 2
    try:
        return int(COMMANDS[name][1](rest) or 0)
    except ConfigError as exc:
        print(f"bher: configuration error: {exc}", file=sys.stderr)
        return 2
    except UnknownEnvironmentError as exc:
        print(f"bher: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("bher: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
