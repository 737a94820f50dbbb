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
