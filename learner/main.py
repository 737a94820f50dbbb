"""bher-learner: the learner process."""

from __future__ import annotations

import sys
import threading
from pathlib import Path
from typing import Any

from bher.common.bus.process import Context, add_config_arguments, base_parser, run_process


def make_parser():
    p = base_parser("bher-learner", "The BHER learner: asks the replay for one prioritized "
                    "minibatch per head, updates all K heads in one batched step, publishes "
                    "weights every cycle, owns epochs, writes metrics.csv and checkpoints.")
    p.add_argument("--id", default="0", help="this learner's id in liveliness tokens")
    p.add_argument("--eval-wait", type=float, default=300.0,
                   help="seconds to wait for the last epoch's evaluation before exiting")
    p.add_argument("--no-tensorboard", action="store_true", help="metrics.csv only")
    p.add_argument("--resume", action="store_true",
                   help="continue from the run directory's checkpoint.pt (if there is one)")
    p.add_argument("--checkpoint-every", type=int, default=1000, metavar="UPDATES",
                   help="also checkpoint every this many updates (always at each epoch's end "
                   "and on SIGTERM/SIGINT)")
    add_config_arguments(p)
    return p


def _start(ctx: Context, session: Any, stop: threading.Event) -> None:
    from bher.common.config.settings import save_toml
    from bher.common.nets.device import resolve_device
    from bher.common.rundir import library_versions
    from bher.learner.service import LearnerServer

    args = ctx.args
    run_dir = Path(ctx.cfg.out or f"runs/{args.run}")
    run_dir.mkdir(parents=True, exist_ok=True)
    if not (args.resume and (run_dir / "config.toml").exists()):
        save_toml(ctx.cfg, run_dir / "config.toml", {"versions": library_versions()})
    device = resolve_device(ctx.cfg.agent.device)
    server = LearnerServer(ctx.cfg, ctx.spec, session, ctx.keys, run_dir, ident=args.id,
                           device=str(device), eval_wait_s=args.eval_wait,
                           tensorboard=not args.no_tensorboard,
                           checkpoint_every=args.checkpoint_every)
    checkpoint = run_dir / "checkpoint.pt"
    if args.resume and checkpoint.exists():
        server.load_checkpoint(checkpoint)
    try:
        server.run(stop)
        if not stop.is_set():
            server.announce_stop()  # training is over: actors, evaluator and replay may go
    finally:
        server.close()


def main(argv: list[str] | None = None) -> int:
    return run_process("bher-learner", make_parser(), argv, _start)


if __name__ == "__main__":
    sys.exit(main())
