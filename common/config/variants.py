"""The algorithms the paper compares, as settings of the same code (applied over the env preset,
under the TOML file and the command line).

- `bher` (default): K = 8 heads, B_h sampled low-variance first (eq. 2), temperature from the
  preset (paper Table 1). Bootstrapped Hindsight Experience Replay with Counterintuitive
  Prioritization.
- `bher-uniform`: BHER without prioritization (uniform over B_h) — paper Fig. 5.
- `bher-high-variance`: BHER with higher variance first, p ~ (s2 - s2_min + eps)^T — Fig. 5.
- `bher-no-original`: BHER without original data: every transition relabeled — Appendix C.
- `bher-no-original-high-variance`: BHER without original data, higher variance first — the
  paper's Fig. 7 (against `bher-no-original`, low variance first).
- `her`: Hindsight Experience Replay (Andrychowicz et al. 2017) as in OpenAI baselines: one
  head, ReLU after every hidden layer, no random-action warm-up, 'future' relabeling with
  replay_k = 4, uniform sampling, no loss weights; 8 episodes per
  cycle (the paper runs baselines on 8 parallel environments so they see as much data as BHER's
  8 heads), the preset's batch size and updates per cycle.
- `herebp`: Energy-Based Hindsight Experience Prioritization (Zhao & Tresp 2018): `her`, with
  episodes drawn from B_o in proportion to their trajectory energy (bher.replay.energy).
- `her-8x`: `her` with 8 times the preset's updates per cycle (n_batches), the compute-matched
  baseline: BHER updates each of its K = 8 heads on its own minibatch in every update, so per
  environment step it takes 8 times HER's gradient steps on 8 times the samples; `her-8x`
  takes as many steps on as many samples (and its HER buffer, batch_size * n_batches, is as
  large as BHER's), with one head. A gain of `bher` over `her-8x` is more than its extra
  updates.
- `cher`: Curriculum-guided HER (Fang et al. 2019): `her`, with each minibatch selected greedily
  from a larger relabeled candidate set by goal diversity plus a proximity term whose weight
  grows with training (bher.replay.cher).

Temperatures {1, 3, 5, 7, 9} (paper Appendix B) are `--temperature T` on any bher variant.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal, get_args

from bher.common.config.errors import ConfigError

Variant = Literal["bher", "bher-uniform", "bher-high-variance", "bher-no-original",
                  "bher-no-original-high-variance", "her", "her-8x", "herebp", "cher"]

HER_8X_FACTOR = 8
"""`her-8x`'s updates per cycle, in units of the preset's (BHER's K)."""

_HER: dict[str, Any] = {
    # baselines' HER network: every hidden layer ReLU; no random-action warm-up episodes
    "agent": {"heads": 1, "trunk": "relu"},
    "random_init": 0,
    "rollouts_per_cycle": 8,
    "replay": {"priority": "uniform", "weight_by_priority": False},
}

VARIANTS: dict[str, dict[str, Any]] = {
    "bher": {},
    "bher-uniform": {"replay": {"priority": "uniform", "weight_by_priority": False}},
    "bher-high-variance": {"replay": {"priority": "high-variance"}},
    "bher-no-original": {"replay": {"relabel_all": True}},
    "bher-no-original-high-variance": {"replay": {"relabel_all": True,
                                                  "priority": "high-variance"}},
    "her": _HER,
    "her-8x": {**_HER},  # and n_batches scaled by HER_8X_FACTOR: variant_settings
    "herebp": {**_HER, "replay": {**_HER["replay"], "episode_priority": "energy"}},
    "cher": {**_HER, "replay": {**_HER["replay"], "minibatch": "cher"}},
}

if set(VARIANTS) != set(get_args(Variant)):  # one list: the settings and the typed choice
    raise AssertionError("VARIANTS and Variant name different variants")

_UPDATE_FACTORS = {"her-8x": HER_8X_FACTOR}
"""Variants whose updates per cycle are a multiple of the preset's (not a fixed number)."""


def variant_settings(name: str, preset: Mapping[str, Any] | None = None,
                     n_batches: int = 5) -> dict[str, Any]:
    """The settings of variant `name` over an env preset; `n_batches` is the updates per cycle
    without a preset value (TrainConfig's default), which a factor scales."""
    if name not in VARIANTS:
        raise ConfigError(f"unknown variant {name!r}; known: {', '.join(VARIANTS)}")
    settings: dict[str, Any] = {"variant": name, **VARIANTS[name]}
    if name in _UPDATE_FACTORS:
        base = int((preset or {}).get("n_batches", n_batches))
        settings["n_batches"] = _UPDATE_FACTORS[name] * base
    return settings
