"""Seed streams and library versions: what every run seeds and records the same way, whichever
process does it (the run directory itself is written by `bher.common.config.record`)."""

from __future__ import annotations

import importlib.metadata
import platform
import zlib

import numpy as np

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


StreamKey = str | int


def _word(part: StreamKey) -> int:
    # crc32, not hash(): str hashes are salted per process, and every process of a run must
    # derive the same stream from the same name
    if isinstance(part, bool) or (isinstance(part, int) and part < 0):
        raise ValueError(f"stream key parts are names or integers >= 0, not {part!r}")
    return part if isinstance(part, int) else zlib.crc32(part.encode())


def seed_sequence(seed: int, *key: StreamKey) -> np.random.SeedSequence:
    """The run's random stream named `key`, derived from the run's seed alone: the same in
    every process and whatever else the run draws. The streams of a run:
    - ("row", role, head, replica, part): one row of a rollout, role "explore" (training
      episodes) or "evaluate" (the evaluation's), `replica` counting the rows of one head (the
      one-head baselines play 8); part "env" (the env's reset seed), "noise" (exploration
      noise and random actions) or "warmup" (the random_init episodes' actions). A head's
      episodes are then the same whichever process plays it, beside whichever other heads;
    - ("replay", "relabel"): the replay's 'future' relabeling (B_h refills, normalizer goals);
    - ("replay", "sample"): its minibatch draws (priorities, CHER's candidates);
    - ("learner", "init"): the torch generator the networks are initialized from.
    """
    return np.random.SeedSequence(entropy=seed, spawn_key=tuple(_word(k) for k in key))


def generator(seed: int, *key: StreamKey) -> np.random.Generator:
    """A numpy Generator on the stream `key` (`seed_sequence`)."""
    return np.random.default_rng(seed_sequence(seed, *key))


def stream_int(seed: int, *key: StreamKey) -> int:
    """A 31-bit integer seed drawn from the stream `key` (env resets, torch)."""
    return int(seed_sequence(seed, *key).generate_state(1, np.uint32)[0] >> 1)
