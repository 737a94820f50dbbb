"""The command-line flags several commands share (`bher train`/`run`, the bus processes), each
defined once here."""

from __future__ import annotations

from typing import Any


def add_config_file(p: Any) -> None:
    p.add_argument("--config", metavar="FILE.toml", default=None,
                   help="TOML configuration file (a run directory's config.toml is one); it "
                   "overrides the env preset, and the options given override it")


def add_no_shm(p: Any) -> None:
    p.add_argument("--no-shm", action="store_true", help="disable Zenoh shared memory")


def add_no_progress(p: Any) -> None:
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def add_pacing(p: Any, tolerance: bool = True) -> None:
    """--sync (both sides of the rate limiter) and, for those who run one, --tolerance."""
    p.add_argument("--sync", action="store_true",
                   help="lock-step Algorithm 2: the replay's rate tolerance is 0 and actors "
                   "wait for each cycle's weights before the next episodes")
    if tolerance:
        p.add_argument("--tolerance", type=float, default=1.0,
                       help="without --sync: cycles the actors or the learner may run ahead "
                       "of the other")
