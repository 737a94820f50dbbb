"""bher-actor: rollout actors for one or more heads, or (--eval) the evaluator."""

from __future__ import annotations

import os
import sys
import threading
from dataclasses import dataclass, field
from typing import Annotated, Any

import tyro

from bher.actor.replica import HEAD_ENV, actor_id, head_of
from bher.common.config.flags import Flag, Sync, parse
from bher.common.process import Context, ProcessArgs, run_process

DESCRIPTION = ("A BHER actor: plays exploratory episodes for its heads with the learner's latest "
               "weights and inserts them into the replay. With --eval it is the evaluator: after "
               "each epoch it plays every head without noise, writes the success rate to the run "
               "directory (evaluations.csv, joined into metrics.csv) and publishes it.")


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
    """This actor's id (its insert key and liveliness token; the replay counts and
    deduplicates per id). Default: its heads and this host's name, h<first>-<last>.<host>
    (h<k>.<host> for one head), unique across hosts; the evaluator's default is 0."""
    whole_weights: Annotated[bool, Flag] = False
    """Fetch the whole policy (every head) with each publication, instead of its trunk and the
    heads this actor plays (weights/policy/<part>; the same numbers, fewer bytes)."""
    print_id: Annotated[bool, Flag] = False
    """Print the id this actor would use with these flags, and exit."""


def _start(ctx: Context, session: Any, stop: threading.Event) -> None:
    from bher.actor.service import ActorService, EvaluatorService, parse_heads

    args = ctx.args
    if args.eval:
        service: Any = EvaluatorService(ctx.cfg, ctx.spec, session, ctx.keys,
                                        ctx.run.run_dir, ident=args.id or "0")
    else:
        heads = parse_heads(head_of(args.head, ctx.cfg.agent.heads), ctx.cfg.agent.heads)
        ident = args.id or actor_id(heads)
        service = ActorService(ctx.cfg, ctx.spec, session, ctx.keys, heads, ident=ident,
                               sync=args.sync, whole_weights=args.whole_weights)
    try:
        service.run(stop)
    finally:
        service.close()


def _check(args: ActorArgs) -> None:
    if args.eval and args.head not in (None, os.environ.get(HEAD_ENV) or None):
        raise ValueError("--head and --eval exclude each other")
    if not args.eval and args.head is None:
        raise ValueError(f"give --head SPEC (or set ${HEAD_ENV}) for an actor, or --eval")


def parse_args(argv: list[str]) -> ActorArgs:
    return parse(ActorArgs, argv, "bher-actor", DESCRIPTION)


def _print_id(argv: list[str]) -> int | None:
    """--print-id: the id these flags give, printed without opening a session; None when
    the flag is not given."""
    if "--print-id" not in argv:
        return None
    from bher.actor.service import parse_heads
    from bher.common.config.settings import ConfigError

    try:
        args = parse_args(argv)
        _check(args)
        if args.eval:
            print(args.id or "0")
            return 0
        heads = parse_heads(head_of(args.head, args.cfg.agent.heads), args.cfg.agent.heads)
    except (ConfigError, ValueError) as exc:
        print(f"bher-actor: {exc}", file=sys.stderr)
        return 2
    print(args.id or actor_id(heads))
    return 0


def main(argv: list[str] | None = None) -> int:
    printed = _print_id(sys.argv[1:] if argv is None else argv)
    if printed is not None:
        return printed
    # Episodes go through the socket even with shared memory on: each sending session makes a
    # 16 MiB pool that the replay maps, so hundreds of actors would cost the replay gigabytes
    # of mappings and most of its insert rate (docs/scaling.md). Weights still reach the
    # actors through the learner's pool.
    return run_process("bher-actor", parse_args, argv, _start, _check, shm_send=False)


if __name__ == "__main__":
    sys.exit(main())
