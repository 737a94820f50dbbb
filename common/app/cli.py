"""The `bher` command: subcommands dispatch lazily so `bher --help` stays fast."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bher.common.config.flags import add_config_file, add_no_progress, add_no_shm, add_pacing
from bher.common.config.settings import (
    ConfigError,
    add_arguments,
    build_config,
    overrides_from_args,
)
from bher.common.envs.base import UnknownEnvironmentError


def _train_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="run Algorithm 2 synchronously in this process",
        description="Train BHER in one process (paper Algorithm 2): every head plays an episode "
        "per cycle, Algorithm 1 fills the HER buffer with variance-scored hindsight transitions, "
        "every head is updated on its own prioritized minibatch, and every head is evaluated "
        "without noise after each epoch. Writes config.toml, metrics.csv and checkpoint.pt to "
        "the run directory. Options default to the environment's preset; --config FILE (TOML) "
        "overrides the preset and options given here override the file.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_config_file(p)
    add_no_progress(p)
    add_arguments(p)
    p.set_defaults(func=_train)


def _train(args: argparse.Namespace) -> int:
    cfg = build_config(file=args.config, overrides=overrides_from_args(args))
    from bher.common.app.trainer import train

    print(f"bher train: env {cfg.env}, {cfg.agent.heads} heads, {cfg.epochs} epochs x "
          f"{cfg.n_cycles} cycles x {cfg.n_batches} updates (batch {cfg.batch_size}), priority "
          f"{cfg.replay.priority} T={cfg.replay.temperature:g}, run dir {cfg.run_dir()}",
          flush=True)
    result = train(cfg, progress=not args.no_progress)
    print(f"final success rate {result.success_rates[-1]:.3f}; run directory {result.run_dir}")
    return 0


def _run_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="the embedded default: replay, learner, actors and evaluator as processes",
        description="Run BHER as a distributed service on this machine: an in-process Zenoh "
        "router on a free loopback port, and the replay, the learner, the actors and the "
        "evaluator as separate processes connected to it. Shows progress, writes the run "
        "directory (config.toml, metrics.csv, TensorBoard events, checkpoint.pt, "
        "success_rate.png, logs/) and stops every process at the end or on Ctrl-C.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_config_file(p)
    p.add_argument("--actors", type=int, default=2,
                   help="actor processes; the K heads are split among them")
    add_pacing(p)
    add_no_shm(p)
    add_no_progress(p)
    add_arguments(p)
    p.set_defaults(func=_run)


def _run_in_child(raw: list[str]) -> int:
    """Run `bher run` in a child process and prune Zenoh's orphaned shared-memory segments
    once it has exited: a process holds locks on the segments it mapped until it exits, so
    only a process that outlives it can remove them."""
    import os
    import signal
    import subprocess

    from bher.common.bus.process import PARENT_ENV
    from bher.common.bus.shm import prune_orphans

    env = {**os.environ, "BHER_RUN_CHILD": "1", PARENT_ENV: str(os.getpid())}
    child = subprocess.Popen([sys.executable, "-m", "bher.common.app.cli", *raw], env=env)

    def forward(signum: int, _frame: object) -> None:
        child.send_signal(signum)  # Ctrl-C and SIGTERM go to the launcher, which stops cleanly

    signal.signal(signal.SIGINT, forward)
    signal.signal(signal.SIGTERM, forward)
    code = child.wait()
    prune_orphans()
    return code


def _run(args: argparse.Namespace) -> int:
    import os

    if os.environ.get("BHER_RUN_CHILD") != "1":
        return _run_in_child(args.raw_argv)
    import signal

    from bher.common.bus.process import watch_parent

    watch_parent(signal.SIGINT)  # `bher run` killed: stop as on Ctrl-C, children included
    cfg = build_config(file=args.config, overrides=overrides_from_args(args))
    if args.actors < 1:
        raise ConfigError("--actors must be >= 1")
    if args.tolerance < 0:
        raise ConfigError("--tolerance must be >= 0")
    from bher.common.app.launch import Launcher

    print(f"bher run: env {cfg.env}, {cfg.agent.heads} heads on {args.actors} actor processes, "
          f"{cfg.epochs} epochs, priority {cfg.replay.priority}, "
          f"{'lock-step' if args.sync else f'tolerance {args.tolerance:g} cycles'}, "
          f"run dir {cfg.run_dir()}", flush=True)
    launcher = Launcher(cfg, actors=args.actors, sync=args.sync, tolerance=args.tolerance,
                        shm=not args.no_shm, progress=not args.no_progress)
    try:
        outcome = launcher.run()
    except RuntimeError as exc:
        print(f"bher run: {exc}", file=sys.stderr)
        return 1
    if outcome.interrupted:
        print(f"bher run: interrupted; run directory {outcome.run_dir}", file=sys.stderr)
        return 130
    final = outcome.success_rates[-1] if outcome.success_rates else float("nan")
    print(f"final success rate {final:.3f}; run directory {outcome.run_dir}")
    return 0


def _experiment_parser(sub: argparse._SubParsersAction) -> None:
    from bher.common.config.variants import VARIANTS

    p = sub.add_parser(
        "experiment", help="run a grid of environments x variants x seeds (resumable)",
        description="Run `bher train` for every environment, variant, seed (and temperature), "
        "JOBS at a time with one torch thread each, into OUT/<env>/<variant>/seed<k>/. Runs "
        "already finished (a DONE marker) are kept, so an interrupted grid resumes. Other "
        "configuration flags (e.g. --epochs, --n-test-rollouts) apply to every run. Variants: "
        + ", ".join(VARIANTS) + ".",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--env", nargs="+", required=True, dest="envs", help="environment names")
    p.add_argument("--variants", default="bher,her",
                   help="comma-separated variants: " + ", ".join(VARIANTS))
    p.add_argument("--seeds", type=int, default=5, help="seeds per (env, variant)")
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--temperatures", type=float, nargs="+", default=None,
                   help="run each variant at each temperature, e.g. 1 3 5 7 9 (Appendix B)")
    p.add_argument("--jobs", type=int, default=1, help="runs at a time (at most the cores)")
    p.add_argument("--out", required=True, help="grid directory")
    p.set_defaults(func=_experiment)


def _experiment(args: argparse.Namespace, extra: list[str]) -> int:
    import os

    from bher.common.app.experiment import grid, run_grid
    from bher.common.config.variants import VARIANTS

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
    jobs = min(args.jobs, os.cpu_count() or 1)
    runs = grid(args.envs, variants, args.seeds, Path(args.out), args.temperatures,
                args.first_seed)
    counts = run_grid(runs, jobs, extra)
    print(f"bher experiment: {counts['done']} done, {counts['kept']} kept, "
          f"{counts['failed']} failed; plot with: bher plot {args.out}")
    return 1 if counts["failed"] else 0


def _plot_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plot", help="paper-style figures and a table from run directories",
        description="Success rate per epoch (mean line, +-1 std band over seeds), one line per "
        "variant, one panel per environment; prints a markdown table of final success and the "
        "epoch at which 0.9 was first reached. With --variance: the Q variance of hindsight "
        "and of original transitions in the HER buffer per epoch (paper Fig. 2).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("dirs", nargs="+", help="run or grid directories (searched recursively)")
    p.add_argument("--out", default=None, help="PNG file (default: success.png or variance.png "
                   "in the first directory)")
    p.add_argument("--variance", action="store_true", help="draw Fig. 2 instead")
    p.set_defaults(func=_plot)


def _plot(args: argparse.Namespace) -> int:
    from bher.common.app.plotting import find_runs, plot_runs, table

    runs = find_runs([Path(d) for d in args.dirs])
    if not runs:
        print(f"bher plot: no run directories (config.toml + metrics.csv) under {args.dirs}",
              file=sys.stderr)
        return 2
    out = Path(args.out or Path(args.dirs[0]) / ("variance.png" if args.variance
                                                 else "success.png"))
    plot_runs(runs, out, variance=args.variance)
    print(table(runs))
    print(f"\nfigure: {out}")
    return 0


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bher",
        description="Bootstrapped Hindsight Experience Replay with Counterintuitive "
        "Prioritization.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _train_parser(sub)
    _run_parser(sub)
    _experiment_parser(sub)
    _plot_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = make_parser()
    args, extra = parser.parse_known_args(argv)
    args.raw_argv = list(sys.argv[1:] if argv is None else argv)
    if args.command == "experiment":  # the rest are configuration flags for every run
        if extra:
            check = argparse.ArgumentParser(prog="bher experiment", add_help=False)
            add_arguments(check)
            check.parse_args(extra)  # unknown or malformed flags fail here, before any run
    elif extra:
        parser.parse_args(argv)  # reports the unknown arguments and exits
    try:
        if args.command == "experiment":
            return int(args.func(args, extra) or 0)
        return int(args.func(args) or 0)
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
