"""The learner's checkpoint file, one format for `bher train` and `bher-learner`.

It holds everything to continue exactly: networks, targets, every optimizer, the normalizer,
the loop's counters (version, updates, the cycle's position), the resolved configuration and
the environment's dimensions. Tensors and plain values only, so it loads with
`weights_only=True` (nothing is unpickled). Written to a temporary file and renamed: a reader
never sees half a checkpoint.
"""

from __future__ import annotations

from pathlib import Path

import torch

from bher.common.config.settings import TrainConfig, to_dict
from bher.common.types import EnvSpec
from bher.learner.loop import LearnerLoop


def save_checkpoint(path: Path, loop: LearnerLoop, cfg: TrainConfig, spec: EnvSpec, *,
                    wall_s: float) -> Path:
    state = {**loop.state_dict(), "config": to_dict(cfg), "spec": spec._asdict(),
             "wall_s": wall_s,
             "torch_rng": torch.get_rng_state()}
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)
    return path


def load_checkpoint_file(path: str | Path, device: torch.device | str = "cpu") -> dict:
    """A learner checkpoint, loaded without unpickling code (weights_only); a damaged or
    foreign file is a ValueError naming it and what to do."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # BadZipFile, EOFError, RuntimeError, UnpicklingError, ...
        raise ValueError(f"cannot read the checkpoint {path} ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else 'damaged'}); move it "
                         "away to start afresh, or put back a good copy") from None
    if not isinstance(state, dict) or "agent" not in state:
        raise ValueError(f"{path} is not a bher checkpoint (no agent state)")
    return state
