"""bher-actor: rollout actors for one or more heads, or (--eval) the evaluator."""

from __future__ import annotations

import os
import sys
import threading
from dataclasses import dataclass, field
from typing import Annotated, Any

import tyro

from bher.actor.replica import HEAD_ENV, head_of
from bher.common.config.flags import Flag, Sync, parse
from bher.common.process import Context, ProcessArgs, run_process

DESCRIPTION = ("A BHER actor: plays exploratory episodes for its heads with the learner's latest "
               "weights and inserts them into the replay. With --eval it is the evaluator: after "
               "each epoch it plays every head without noise and publishes the success rate.")


@dataclass
class ActorArgs(ProcessArgs):
    head: Annotated[str | None, tyro.conf.arg(metavar="SPEC")] = field(
        default_factory=lambda: os.environ.get(HEAD_ENV) or None)
    """The heads this actor plays: N, N-M or a comma list of them (0-3, 0,2,4); or 'replica'
    for (the docker compose replica index - 1) mod K, read from this container's name by a
    reverse DNS lookup, or 'replica+M' for (index - 1 + M) mod K (deploy/README.md). Default
    $BHER_HEAD. K itself is --heads."""
    eval: Annotated[bool, Flag] = False
    """Run the evaluator instead of an actor."""
    sync: Sync = False
    id: Annotated[str | None, tyro.conf.arg(metavar="ID")] = None
    """Id in liveliness tokens (default: from the heads)."""


def _start(ctx: Context, session: Any, stop: threading.Event) -> None:
    from bher.actor.service import ActorServer, EvaluatorServer, parse_heads

    args = ctx.args
    if args.eval:
        server: Any = EvaluatorServer(ctx.cfg, ctx.spec, session, ctx.keys,
                                      ident=args.id or "0")
    else:
        heads = parse_heads(head_of(args.head, ctx.cfg.agent.heads), ctx.cfg.agent.heads)
        ident = args.id or (f"h{heads[0]}" if len(heads) == 1 else f"h{heads[0]}-{heads[-1]}")
        server = ActorServer(ctx.cfg, ctx.spec, session, ctx.keys, heads, ident=ident,
                             sync=args.sync)
    try:
        server.run(stop)
    finally:
        server.close()


def _check(args: ActorArgs) -> None:
    if args.eval and args.head not in (None, os.environ.get(HEAD_ENV) or None):
        raise ValueError("--head and --eval exclude each other")
    if not args.eval and args.head is None:
        raise ValueError(f"give --head SPEC (or set ${HEAD_ENV}) for an actor, or --eval")


def parse_args(argv: list[str]) -> ActorArgs:
    return parse(ActorArgs, argv, "bher-actor", DESCRIPTION)


def main(argv: list[str] | None = None) -> int:
    # Episodes go through the socket even with shared memory on: each sending session makes a
    # 16 MiB pool that the replay maps, and at 256 actors the replay held 3 GB of them and
    # stored 40 episodes/s instead of 830 (bench/bench_scale.py, docs/scaling.md). Weights
    # still reach the actors through the learner's pool.
    return run_process("bher-actor", parse_args, argv, _start, _check, shm_send=False)


if __name__ == "__main__":
    sys.exit(main())
