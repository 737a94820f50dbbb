"""What every run records and seeds the same way, whichever process writes it."""

from __future__ import annotations

import importlib.metadata
import platform
import random

import numpy as np
import torch

LIBRARIES = ("torch", "numpy", "gymnasium", "gymnasium-robotics", "metaworld", "mujoco",
             "eclipse-zenoh")


def library_versions() -> dict[str, str]:
    """Python and library versions, written into config.toml for the record."""
    out = {"python": platform.python_version()}
    for name in LIBRARIES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def derived_seed(seed: int, stream: str, index: int = 0) -> int:
    """The seed of each random stream of a run, all derived here from the run's seed:
    - "explore": `bher train`'s exploring envs and its replay's generator;
    - "evaluate": the evaluation envs, in `bher train` and in the evaluator (the same episodes);
    - "replay": the replay service's generator;
    - "actor": an actor process's envs, `index` its lowest head (distinct per actor, fixed per
      head set, so a restarted actor replays the same stream);
    - "env": row `index` of a rollout worker whose seed is `seed`.
    """
    if stream == "explore":
        return seed
    if stream == "evaluate":
        return seed + 10_000
    if stream == "replay":
        return seed + 1
    if stream == "actor":
        return seed * 7919 + 1 + index
    if stream == "env":
        return seed * 1000 + index
    raise ValueError(f"unknown seed stream {stream!r}")
