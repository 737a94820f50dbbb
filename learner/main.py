"""bher-learner: the learner process."""

from __future__ import annotations

import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro

from bher.common.config.errors import ConfigError
from bher.common.config.flags import DEFAULT_PREFETCH, Flag, Prefetch, PublishEvery, parse
from bher.common.cores import check_cpus
from bher.common.process import Context, ProcessArgs, bus_options, run_process

DESCRIPTION = ("The BHER learner: asks the replay for one prioritized minibatch per head, "
               "updates all K heads in one batched step, publishes weights every cycle, owns "
               "epochs, writes its part of metrics.csv and checkpoints.")


@dataclass
class LearnerArgs(ProcessArgs):
    id: str = "0"
    """This learner's id in liveliness tokens."""
    no_tensorboard: Annotated[bool, Flag] = False
    """metrics.csv only."""
    resume: Annotated[bool, Flag] = False
    """Continue from the run directory's checkpoint.pt (if there is one)."""
    publish_every: PublishEvery = 0.0
    prefetch: Prefetch = DEFAULT_PREFETCH
    checkpoint_every: Annotated[int, tyro.conf.arg(metavar="UPDATES")] = 1000
    """Also checkpoint every this many updates (always at each epoch's end and on
    SIGTERM/SIGINT)."""
    publish_process: Annotated[bool, Flag] = False
    """Encode and put the weights in a process of its own (the learner's credentials, the
    weights through shared memory), so that the encoding never holds this process's GIL;
    without it, from a thread of the learner's process."""
    publish_cpus: Annotated[tuple[int, ...], tyro.conf.arg(
        metavar="CPU", help_behavior_hint="(default: the learner's)")] = ()
    """With --publish-process: that process's cores, e.g. cores other than the learner's
    --cpus, so that the encoding does not take the update loop's core."""


def _start(ctx: Context, session: Any, stop: threading.Event) -> None:
    from bher.common.config.record import prepare_run_dir
    from bher.learner.service import LearnerService

    args = ctx.args
    if args.prefetch < 1:
        raise ConfigError(f"--prefetch must be >= 1 (requests in flight), got {args.prefetch}")
    run_dir = ctx.run.run_dir
    # a resumed run keeps its record, and so does a run whose launcher wrote the config file
    # this learner reads (bher run)
    own = args.config is not None and Path(args.config).resolve() == (
        run_dir / "config.toml").resolve()
    prepare_run_dir(ctx.cfg, run_dir, keep=args.resume or own)
    service = LearnerService(ctx.cfg, ctx.spec, session, ctx.keys, run_dir, ident=args.id,
                             device=str(ctx.run.device), tensorboard=not args.no_tensorboard,
                             checkpoint_every=args.checkpoint_every,
                             publish_every_s=args.publish_every, prefetch=args.prefetch,
                             publish_bus=bus_options(args.bus, max_message_bytes=1 << 20)
                             if args.publish_process else None,
                             publish_cpus=set(args.publish_cpus) or None)
    checkpoint = run_dir / "checkpoint.pt"
    if args.resume and checkpoint.exists():
        service.load_checkpoint(checkpoint)
    try:
        service.run(stop)
        if not stop.is_set():
            service.announce_stop()  # training is over: actors, evaluator and replay may go
    finally:
        service.close()


def parse_args(argv: list[str]) -> LearnerArgs:
    return parse(LearnerArgs, argv, "bher-learner", DESCRIPTION)


def max_message(ctx: Context) -> int:
    """The largest message the learner takes: a minibatch reply (its queries and the control
    word are small)."""
    from bher.common.bus.messages import batch_bytes_bound

    return batch_bytes_bound(ctx.spec, ctx.cfg.agent.heads, ctx.cfg.batch_size)


def check(args: LearnerArgs) -> None:
    """What can be told from the options alone, before anything starts."""
    if args.publish_cpus:
        if not args.publish_process:
            raise ValueError("--publish-cpus is for --publish-process (the publisher's own "
                             "process); without it the weights go from a thread of this one")
        check_cpus(args.publish_cpus, "--publish-cpus")


def main(argv: list[str] | None = None) -> int:
    return run_process("bher-learner", parse_args, argv, _start, check=check,
                       max_message=max_message)


if __name__ == "__main__":
    sys.exit(main())
