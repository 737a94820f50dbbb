"""One way to resolve a run: from the configuration a command line gave to the pieces every
entry point builds from (`Run`): the configuration with its derived values, the environment's
dimensions, the run directory, the torch threads and the torch device.

`bher train` (`SyncTrainer`), `bher run` (`Launcher`) and every bus process (`run_process`:
bher-replay, bher-learner, bher-actor) call `resolve_run`; builders take its pieces and set
nothing process-wide themselves.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from bher.common.config.errors import ConfigError
from bher.common.config.settings import TrainConfig, with_derived
from bher.common.envs.registry import spec_for
from bher.common.types import EnvSpec


@dataclass(frozen=True)
class Run:
    """A resolved run. Its `cfg` is a copy: the caller's configuration is never changed."""

    cfg: TrainConfig
    """The configuration with gamma, her_buffer_size and refill filled in (what config.toml
    records)."""
    spec: EnvSpec
    """The environment's dimensions, known without a simulator for every registry entry."""
    run_dir: Path
    """Where config.toml, metrics.csv and checkpoint.pt go (not created here)."""
    threads: int
    """torch intra-op threads of this process; 0: torch's default (one per physical core)."""

    @property
    def device(self) -> torch.device:
        """The torch device of the learner and of the replay's scoring: agent.device resolved
        (ConfigError for cuda without a GPU). Resolved where it is asked for, by the parts
        that compute on it: an actor acts on the CPU and starts on a host without a GPU
        whatever the run's agent.device."""
        return resolve_device(self.cfg.agent.device)

    def set_threads(self) -> None:
        """Apply `threads` to this process: a process-wide setting, so only an entry point
        calls it, never a builder."""
        if self.threads:
            torch.set_num_threads(self.threads)


def resolve_device(name: str) -> torch.device:
    """'auto' is CUDA when torch sees a GPU, else the CPU; 'cuda' without one is a
    ConfigError."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("agent.device cuda requested but torch sees no CUDA device")
    return torch.device(name)


def resolve_run(cfg: TrainConfig, *, default_dir: str | Path | None = None,
                default_threads: int = 0) -> Run:
    """Resolve `cfg` (left unchanged) into a `Run`.

    `default_dir`: the run directory when `cfg.out` is empty (else
    runs/<env>-<variant>-s<seed>, `TrainConfig.run_dir`); a bus process passes
    runs/<run name>. `default_threads`: the torch threads when `cfg.torch_threads` is 0 (0
    keeps torch's default, as `bher train` does; a bus process passes 1, since many share
    few cores).

    Raises UnknownEnvironmentError for an unknown environment (with the known ones), before
    anything is built.
    """
    spec = spec_for(cfg.env, packages=cfg.env_packages)
    run_dir = cfg.run_dir() if cfg.out or default_dir is None else Path(default_dir)
    return Run(cfg=with_derived(cfg, spec.horizon), spec=spec, run_dir=run_dir,
               threads=cfg.torch_threads or default_threads)
