"""The command-line layer: the flags several commands share, each defined once here, and `parse`,
which reads a command's dataclass from the command line with tyro.

A command is a dataclass with a `cfg: Config` field (the run configuration, its flags
unprefixed: `--epochs`, `--agent.heads`) and a `config: ConfigFile` field. `parse` resolves
the defaults the way the configuration does (dataclass < env preset < variant < TOML file), so
`--help` shows the values a run would use, and the flags given override them.
"""

from __future__ import annotations

import argparse
import functools
import inspect
from collections.abc import Sequence
from typing import Annotated, Any, Protocol, TypeVar

import tyro
import tyro._docstrings

from bher.common.config.settings import TrainConfig, build_config, validate


def _flowing(parse_docstrings: Any) -> Any:
    """tyro keeps a line break wherever a field docstring's next line starts with a space, so
    the indented continuation lines of our docstrings would break `--help` mid-sentence: hand
    it the docstrings dedented (inspect.cleandoc), as Python itself shows them.

    A private function, because tyro (1.0) has no public hook for it: its public help sources
    (`tyro.conf.arg(help=)`, a field's `metadata["help"]`) would repeat every docstring, and
    `dataclasses.field(doc=)`, which it dedents first, needs Python 3.14. Without the patch
    help still works, unflowed; tests/test_config.py fails then."""

    @functools.lru_cache(maxsize=1024)
    def parse(obj: object) -> dict[str, str]:
        return {k: inspect.cleandoc(v) for k, v in parse_docstrings(obj).items()}

    return parse


if hasattr(tyro._docstrings, "parse_docstring_from_object"):
    tyro._docstrings.parse_docstring_from_object = _flowing(
        tyro._docstrings.parse_docstring_from_object)

ConfigFile = Annotated[str | None, tyro.conf.arg(
    metavar="FILE.toml",
    help="TOML configuration file (a run directory's config.toml is one); it overrides the env "
    "preset, and the options given override it")]
NoShm = Annotated[bool, tyro.conf.FlagCreatePairsOff,
                  tyro.conf.arg(help="disable Zenoh shared memory")]
NoProgress = Annotated[bool, tyro.conf.FlagCreatePairsOff, tyro.conf.arg(help="no progress bars")]
Sync = Annotated[bool, tyro.conf.FlagCreatePairsOff, tyro.conf.arg(
    help="lock-step Algorithm 2: the replay's rate tolerance is 0 and actors wait for each "
    "cycle's weights before the next episodes")]
Tolerance = Annotated[float, tyro.conf.arg(
    help="without --sync: cycles the actors or the learner may run ahead of the other")]
PublishEvery = Annotated[float, tyro.conf.arg(
    metavar="SECONDS",
    help="without --sync: the learner publishes its weights at most every SECONDS (an epoch's "
    "last weights always), bounding the weights traffic to the actors; 0: after every cycle")]
DEFAULT_PREFETCH = 4
"""The learner's minibatch requests in flight by default (learner/bus_replay.py; chosen with
bench/bench_scale.py, docs/scaling.md)."""
Prefetch = Annotated[int, tyro.conf.arg(
    metavar="W",
    help="minibatch requests the learner keeps in flight to the replay, so that the next ones "
    "are drawn while it trains on this one (1: one at a time); under --sync the numbers are the "
    "same for any W")]
Config = Annotated[TrainConfig, tyro.conf.arg(name="")]
"""The run configuration inside a command: its flags carry no `cfg.` prefix."""
Flag = tyro.conf.FlagCreatePairsOff
"""A command's own on/off switch (`--resume`), without tyro's `--no-...` twin."""


class Command(Protocol):
    cfg: TrainConfig
    config: str | None


C = TypeVar("C", bound=Command)


def parse(command: type[C], argv: Sequence[str], prog: str, description: str) -> C:
    """Parse `argv` into `command` (every field but `cfg` has a default).

    Raises ConfigError for a bad configuration file or value; tyro exits with status 2 (and
    says why) for an unknown flag or a value of the wrong type.
    """
    argv = list(argv)
    # the env, the variant and the file choose the defaults, so they are read first
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    for name in ("--env", "--variant", "--config"):
        pre.add_argument(name)
    known, _ = pre.parse_known_args(argv)
    overrides = {k: v for k, v in (("env", known.env), ("variant", known.variant)) if v}
    base = build_config(file=known.config, overrides=overrides)
    default = command(cfg=base)  # type: ignore[call-arg]
    parsed = tyro.cli(command, default=default, args=argv, prog=prog, description=description)
    validate(parsed.cfg)
    return parsed
