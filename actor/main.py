"""bher-actor: rollout actors for one or more heads, or (--eval) the evaluator."""

from __future__ import annotations

import os
import sys
import threading
from typing import Any

from bher.actor.replica import HEAD_ENV, head_of
from bher.common.bus.process import (
    Context,
    add_config_arguments,
    base_parser,
    run_process,
)
from bher.common.config.flags import add_pacing


def make_parser():
    p = base_parser("bher-actor", "A BHER actor: plays exploratory episodes for its heads with "
                    "the learner's latest weights and inserts them into the replay. With --eval "
                    "it is the evaluator: after each epoch it plays every head without noise and "
                    "publishes the success rate.")
    from_env = os.environ.get(HEAD_ENV) or None
    # with $BHER_HEAD set, --head has a default and none of the three is required
    which = p.add_mutually_exclusive_group(required=from_env is None)
    which.add_argument("--head", default=from_env,
                       help="the head this actor plays: N, or 'replica' for (the docker compose "
                       "replica index - 1) mod K, read from this container's name by a reverse "
                       "DNS lookup, or 'replica+M' for (index - 1 + M) mod K (deploy/README.md); "
                       f"default ${HEAD_ENV}")
    which.add_argument("--heads", dest="host_heads",
                       help="several heads in one process, e.g. 0-7 or 0,2,4 (K itself is "
                       "--agent.heads)")
    which.add_argument("--eval", action="store_true", help="run the evaluator")
    add_pacing(p, tolerance=False)
    p.add_argument("--id", default=None, help="id in liveliness tokens (default: from heads)")
    add_config_arguments(p, no_alias=("agent.heads",))
    return p


def _start(ctx: Context, session: Any, stop: threading.Event) -> None:
    from bher.actor.service import ActorServer, EvaluatorServer, parse_heads

    args = ctx.args
    if args.eval:
        server: Any = EvaluatorServer(ctx.cfg, ctx.spec, session, ctx.keys,
                                      ident=args.id or "0")
    else:
        spec = (args.host_heads if args.host_heads is not None
                else head_of(str(args.head), ctx.cfg.agent.heads))
        heads = parse_heads(spec, ctx.cfg.agent.heads)
        ident = args.id or (f"h{heads[0]}" if len(heads) == 1 else f"h{heads[0]}-{heads[-1]}")
        server = ActorServer(ctx.cfg, ctx.spec, session, ctx.keys, heads, ident=ident,
                             sync=args.sync)
    try:
        server.run(stop)
    finally:
        server.close()


def main(argv: list[str] | None = None) -> int:
    return run_process("bher-actor", make_parser(), argv, _start)


if __name__ == "__main__":
    sys.exit(main())
