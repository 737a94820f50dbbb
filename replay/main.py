"""bher-replay: the replay server process."""

from __future__ import annotations

import sys
import threading
from pathlib import Path
from typing import Any

from bher.common.bus.process import Context, add_config_arguments, base_parser, run_process
from bher.common.config.flags import add_pacing


def make_parser():
    p = base_parser("bher-replay", "The BHER replay server: the original buffer B_o, 'future' "
                    "relabeling, Q-variance scoring with the learner's critic, the prioritized "
                    "HER buffer B_h and the samples-per-insert rate limiter, served over Zenoh.")
    add_pacing(p)
    p.add_argument("--id", default="0", help="this replay's id in liveliness tokens")
    p.add_argument("--data-dir", default=None,
                   help="episode log and checkpoints (default runs/<run>/replay); a restart "
                   "with the same directory restores everything acknowledged")
    p.add_argument("--no-persist", action="store_true",
                   help="keep nothing on disk (an acknowledged episode dies with the process)")
    p.add_argument("--checkpoint-every", type=float, default=60.0, metavar="SECONDS",
                   help="seconds between replay checkpoints (the log covers the time between)")
    add_config_arguments(p)
    return p


def _start(ctx: Context, session: Any, stop: threading.Event) -> None:
    from bher.common.nets.device import resolve_device
    from bher.replay.service import ReplayServer

    args = ctx.args
    tolerance = 0.0 if args.sync else args.tolerance
    data_dir = None if args.no_persist else Path(args.data_dir or f"runs/{args.run}/replay")
    server = ReplayServer(ctx.cfg, ctx.spec, ctx.env.compute_reward, session, ctx.keys,
                          tolerance=tolerance, ident=ctx.args.id,
                          device=str(resolve_device(ctx.cfg.agent.device)),
                          data_dir=data_dir, checkpoint_s=args.checkpoint_every)
    try:
        server.serve(stop)
    finally:
        server.close()


def main(argv: list[str] | None = None) -> int:
    return run_process("bher-replay", make_parser(), argv, _start)


if __name__ == "__main__":
    sys.exit(main())
