"""The training preset of each environment: the paper's Table 1 temperatures with the authors'
n_cycles / batch / n_batches, nested like the TOML file and applied over the dataclass
defaults, under the variant, the TOML file and the command line (`settings.build_config`).

The environment registry (`bher.common.envs.registry`) says what an environment is; this table
says how bher trains on it. Adding an environment without an entry here trains it with
`DEFAULT_PRESET`.
"""

from __future__ import annotations

from typing import Any

from bher.common.envs.registry import canonical_name

# 30 epochs for goal reaching (batch 64), 100 for robotics control (batch 256).
_GOAL_REACHING: dict[str, Any] = {"epochs": 30, "batch_size": 64, "n_batches": 5}
_ROBOTICS: dict[str, Any] = {"epochs": 100, "batch_size": 256, "n_batches": 40, "n_cycles": 50}

DEFAULT_PRESET: dict[str, Any] = {**_ROBOTICS, "replay": {"temperature": 7.0}}
"""The preset of environments without one of their own (gymnasium ids, Meta-World's)."""

PRESETS: dict[str, dict[str, Any]] = {
    "Point2DLargeEnv": {**_GOAL_REACHING, "n_cycles": 1, "replay": {"temperature": 9.0}},
    "Reacher": {**_GOAL_REACHING, "n_cycles": 15, "replay": {"temperature": 9.0}},
    "FetchReach": {**_GOAL_REACHING, "n_cycles": 5, "replay": {"temperature": 9.0}},
    "SawyerReach": {**_GOAL_REACHING, "n_cycles": 5, "replay": {"temperature": 7.0}},
    # Authors: 10-20 cycles of 64 x 5 for SawyerDoor; 100 epochs as a robotics task.
    "SawyerDoor": {"epochs": 100, "batch_size": 64, "n_batches": 5, "n_cycles": 20,
                   "replay": {"temperature": 1.0}},
    "HandReach": {**_ROBOTICS, "replay": {"temperature": 7.0}},
    "HandManipulatePenRotate": {**_ROBOTICS, "replay": {"temperature": 7.0}},
}
"""Registry name (never an alias) -> preset."""


def preset_for(name: str) -> dict[str, Any]:
    """The preset of an environment name or alias; `DEFAULT_PRESET` for any other."""
    return PRESETS.get(canonical_name(name), DEFAULT_PRESET)
