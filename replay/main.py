"""bher-replay: the replay server process."""

from __future__ import annotations

import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro

from bher.common.config.errors import ConfigError
from bher.common.config.flags import Flag, Sync, Tolerance, parse
from bher.common.process import Context, ProcessArgs, run_process

DESCRIPTION = ("The BHER replay service: the original buffer B_o, 'future' relabeling, Q-variance "
               "scoring with the learner's critic, the prioritized HER buffer B_h and the "
               "samples-per-insert rate limiter, served over Zenoh.")


@dataclass
class ReplayArgs(ProcessArgs):
    sync: Sync = False
    tolerance: Tolerance = 1.0
    id: str = "0"
    """This replay's id in liveliness tokens."""
    data_dir: Annotated[str | None, tyro.conf.arg(metavar="DIR")] = None
    """Episode log and checkpoints (default runs/<run>/replay); a restart with the same
    directory restores everything acknowledged."""
    no_persist: Annotated[bool, Flag] = False
    """Keep nothing on disk (an acknowledged episode dies with the process)."""
    checkpoint_every: Annotated[float, tyro.conf.arg(metavar="SECONDS")] = 60.0
    """Seconds between replay checkpoints (the log covers the time between)."""
    log_segment_bytes: Annotated[int, tyro.conf.arg(metavar="BYTES")] = 64 << 20
    """Size past which the episode log moves on to a new segment file."""
    strict: Annotated[bool, Flag] = False
    """Refuse to start when a log segment that the checkpoint says follows it is gone (the
    log/ folder deleted, or a gap): by default that is an ERROR naming it, counted in
    log_damage, and the replay serves what is left, as for any other damage of the log."""
    scorer_workers: Annotated[int, tyro.conf.arg(metavar="W")] = 1
    """Without --sync: threads that score B_h's refills (relabeled transitions' Q variance
    across the critic's heads) beside the serve thread, on --agent.device (cuda where the host
    has one); 0: on the serve thread. Lock-step refills are scored in place, as Algorithm 2."""


def _start(ctx: Context, session: Any, stop: threading.Event) -> None:
    from bher.common.envs.registry import reward_fn
    from bher.replay.service import ReplayService

    args = ctx.args
    if args.scorer_workers < 0:
        raise ConfigError(f"--scorer-workers must be >= 0, got {args.scorer_workers}")
    tolerance = 0.0 if args.sync else args.tolerance
    data_dir = None if args.no_persist else Path(args.data_dir or f"runs/{args.bus.run}/replay")
    reward = reward_fn(ctx.cfg.env, packages=ctx.cfg.env_packages)
    service = ReplayService(ctx.cfg, ctx.spec, reward, session, ctx.keys,
                            tolerance=tolerance, ident=args.id,
                            device=str(ctx.run.device),
                            data_dir=data_dir, checkpoint_s=args.checkpoint_every,
                            segment_bytes=args.log_segment_bytes,
                            scorer_workers=args.scorer_workers, strict=args.strict)
    try:
        service.serve(stop)
    finally:
        service.close()


def parse_args(argv: list[str]) -> ReplayArgs:
    return parse(ReplayArgs, argv, "bher-replay", DESCRIPTION)


def max_message(ctx: Context) -> int:
    """The largest message the replay takes: an insert of a whole cycle, or the critic's
    weights (each bound is twice a valid one's size), whichever is larger."""
    from bher.common.bus.messages import insert_bytes_bound, weights_bytes_bound
    from bher.common.bus.session import SMALL_MESSAGE_BYTES
    from bher.common.nets.policy import make_critic, make_norm

    critic, norm = make_critic(ctx.spec, ctx.cfg.agent), make_norm(ctx.spec, ctx.cfg.agent)
    return max(insert_bytes_bound(ctx.spec, ctx.cfg.cycle_episodes()), SMALL_MESSAGE_BYTES,
               weights_bytes_bound(critic.state_dict(), norm.state_dict()))


def main(argv: list[str] | None = None) -> int:
    return run_process("bher-replay", parse_args, argv, _start, max_message=max_message)


if __name__ == "__main__":
    sys.exit(main())
