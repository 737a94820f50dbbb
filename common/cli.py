"""The `bher` command: subcommands dispatch lazily so `bher --help` stays fast."""

from __future__ import annotations

import argparse
import sys

from bher.common.config import ConfigError, add_arguments, build_config, overrides_from_args
from bher.common.envs import UnknownEnvironmentError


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
    p.add_argument("--config", metavar="FILE", default=None, help="TOML configuration file")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_arguments(p)
    p.set_defaults(func=_train)


def _train(args: argparse.Namespace) -> int:
    cfg = build_config(file=args.config, overrides=overrides_from_args(args))
    from bher.learner.trainer import train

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
    p.add_argument("--config", metavar="FILE", default=None, help="TOML configuration file")
    p.add_argument("--actors", type=int, default=2,
                   help="actor processes; the K heads are split among them")
    p.add_argument("--sync", action="store_true",
                   help="lock-step Algorithm 2 (rate tolerance 0, actors wait for each cycle's "
                   "weights)")
    p.add_argument("--tolerance", type=float, default=1.0,
                   help="without --sync: cycles either side may run ahead of the other")
    p.add_argument("--no-shm", action="store_true", help="disable Zenoh shared memory")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_arguments(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    cfg = build_config(file=args.config, overrides=overrides_from_args(args))
    if args.actors < 1:
        raise ConfigError("--actors must be >= 1")
    if args.tolerance < 0:
        raise ConfigError("--tolerance must be >= 0")
    from bher.common.launch import Launcher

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


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bher",
        description="Bootstrapped Hindsight Experience Replay with Counterintuitive "
        "Prioritization.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _train_parser(sub)
    _run_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    try:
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
