"""RSS of a replay whose B_o fills, then checkpoints, then is restored (docs/operations.md).

    python bench/bench_replay_memory.py [--env Point2DLargeEnv]

B_o is filled through ReplayCore.insert (B_o and the normalizer; the refill, which only rewrites
the fixed-size B_h, is left out so that the fill takes seconds).
"""

from __future__ import annotations

import argparse
import resource
import tempfile
from pathlib import Path

import numpy as np

from bher.common.bus import session as bus
from bher.common.bus.keys import Keys
from bher.common.config import memory
from bher.common.config.settings import build_config, with_derived
from bher.common.envs.registry import make_env, spec_for
from bher.common.types import Episodes
from bher.replay.service import ReplayService


def rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) * 1024 / 1e6
    raise RuntimeError("no VmRSS in /proc/self/status")


def trim_mb() -> float:
    """RSS after glibc's malloc_trim (freed heap back to the system), where there is glibc."""
    import ctypes

    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    return rss_mb()


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="Point2DLargeEnv")
    args = ap.parse_args()
    env = make_env(args.env)  # for compute_reward
    spec = spec_for(args.env)
    cfg = with_derived(build_config(args.env), spec.horizon)
    t, o, g, a = spec.horizon, spec.obs_dim, spec.goal_dim, spec.act_dim
    router, endpoint = bus.open_router()
    session = bus.open_session(bus.BusOptions(mode="client", connect=[endpoint],
                                              multicast=False))
    data = Path(tempfile.mkdtemp(prefix="bher-memory-"))

    def server(name: str, data_dir: Path) -> ReplayService:
        return ReplayService(cfg, spec, env.compute_reward, session, Keys(name),
                             tolerance=1e9, data_dir=data_dir, checkpoint_s=1e9)

    first = server("a", data / "a")
    base = rss_mb()
    rng = np.random.default_rng(0)
    n, step = first.core.original.capacity, 500
    for _ in range(0, n, step):
        e = min(step, n - first.core.original.size)
        first.core.insert(Episodes(
            o=rng.uniform(-1, 1, (e, t + 1, o)).astype(np.float32),
            ag=rng.uniform(-1, 1, (e, t + 1, g)).astype(np.float32),
            g=rng.uniform(-1, 1, (e, t, g)).astype(np.float32),
            u=rng.uniform(-1, 1, (e, t, a)).astype(np.float32), success=np.zeros(e, np.float32)))
    full = rss_mb()
    trimmed = trim_mb()
    cells = len(first.core.coverage)
    first.checkpoint(background=False)
    after, peak = rss_mb(), peak_mb()
    print(f"{args.env}: B_o {first.core.original.size} episodes, formula "
          f"{memory.original_buffer_bytes(cfg, spec) / 1e6:.1f} MB")
    print(f"RSS above the empty replay: B_o full +{full - base:.1f} MB (+{trimmed - base:.1f} "
          f"MB once malloc_trim has handed freed heap back; the goal coverage holds {cells} "
          f"cells), after the checkpoint +{after - base:.1f} MB, peak so far "
          f"+{peak - base:.1f} MB")
    first.close()
    before = rss_mb()
    restored = server("c", data / "a")
    print(f"a restart restoring it: +{rss_mb() - before:.1f} MB, peak +{peak_mb() - before:.1f} "
          f"MB ({restored.core.original.size} episodes)")
    session.close()
    router.close()


if __name__ == "__main__":
    main()
