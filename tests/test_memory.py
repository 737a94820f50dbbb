"""The documented memory formula matches what the replay and the learner really allocate."""

import numpy as np
import pytest

from bher.common.config import memory
from bher.common.config.settings import build_config, with_derived
from bher.common.types import EnvSpec
from bher.learner.ddpg import MultiHeadDDPG
from bher.replay import snapshot
from bher.replay.core import ReplayCore


@pytest.mark.parametrize("variant", ["bher", "herebp"])
def test_formula_matches_allocations(variant: str) -> None:
    spec = EnvSpec(obs_dim=10, goal_dim=3, act_dim=4, max_u=1.0, horizon=50)
    cfg = with_derived(build_config("FetchReach", overrides={"replay": {"buffer_size": 100_000},
                                                        "variant": variant}), 50)
    core = ReplayCore(cfg, spec, lambda a, g: np.zeros(a.shape[:-1]), 0)
    b = core.original
    energy = getattr(core.samplers.episodes, "energy", np.zeros(0))  # HEREBP's only
    real_o = b.o.nbytes + b.ag.nbytes + b.g.nbytes + b.u.nbytes + energy.nbytes
    assert memory.original_buffer_bytes(cfg, spec) == real_o
    h = core.her
    real_h = sum(getattr(h, n).nbytes for n in ("o", "g", "u", "r", "o2", "relabeled",
                                                  "variance"))
    assert memory.her_buffer_bytes(cfg, spec) == real_h
    agent = MultiHeadDDPG(spec, cfg.agent, 0.98)
    n_params = sum(p.numel() for p in agent.actor.parameters()) + sum(
        p.numel() for p in agent.critic.parameters())
    assert memory.learner_bytes(cfg, spec) == 4 * 4 * n_params


def test_a_checkpoint_is_written_without_a_copy_of_the_buffers_in_memory(tmp_path) -> None:
    """B_o full once cost about twice its formula in RSS while a checkpoint was written (the
    whole .npz was built in memory first); now it goes straight into the file."""
    import subprocess
    import sys

    # VmHWM: this process's peak RSS (ru_maxrss would carry pytest's own over the exec)
    script = f"""
import numpy as np
from pathlib import Path
from bher.replay import snapshot
def peak():
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM"))
arrays = {{n: np.ones((2000, 51, 40), np.float32) for n in ("o", "ag")}}  # 32.6 MB, resident
before = peak()
snapshot.save(Path({str(tmp_path / "replay.npz")!r}), {{"core": {{"original": arrays}}, "n": 1}})
print((peak() - before) / 1024)
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=120, check=True).stdout
    # the writer hands the file 1 MiB at a time (np.savez buffered 16 MiB an array); a copy
    # of the arrays would be 31 MiB more
    assert float(out) < 8.0, f"the checkpoint raised the peak RSS by {out.strip()} MiB"
    state = snapshot.load(tmp_path / "replay.npz")
    assert state["core"]["original"]["o"].shape == (2000, 51, 40) and state["n"] == 1
