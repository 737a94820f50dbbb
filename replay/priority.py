"""Counterintuitive prioritization over the HER buffer (paper eq. 2) and its two ablations,
each a `TransitionPriority` picked once when the replay is built (`make_priority`).

    low-variance (eq. 2):  p_t = ((s2_max - s2_t + eps) / sum_j (s2_max - s2_j + eps)) ** T
    high-variance:         p_t = ((s2_t - s2_min + eps) / sum_j (s2_j - s2_min + eps)) ** T
    uniform:               p_t = 1 / N

Sampling draws transition t with probability p_t / sum_j p_j.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


class TransitionPriority(Protocol):
    """How B_h's transitions are weighted for sampling, from their Q variances. Hashable:
    B_h keeps the distribution it derived until its contents change."""

    def probs(self, variance: np.ndarray) -> np.ndarray:
        """Probabilities (summing to 1) of drawing each transition."""
        ...


def _sharpened(d: np.ndarray, temperature: float) -> np.ndarray:
    # (d / sum d)^T / sum(...) == (d / max d)^T / sum(...): the second form cannot underflow
    # to all zeros at T = 9 over thousands of transitions.
    w = (d / d.max()) ** temperature
    return w / w.sum()


@dataclass(frozen=True)
class LowVariance:
    """Paper eq. 2: lower Q variance across the heads, drawn more often."""

    temperature: float
    eps: float = 1e-6

    def probs(self, variance: np.ndarray) -> np.ndarray:
        v = np.asarray(variance, np.float64)
        return _sharpened(v.max() - v + self.eps, self.temperature)


@dataclass(frozen=True)
class HighVariance:
    """The ablation of paper Fig. 5 and 7: higher Q variance, drawn more often."""

    temperature: float
    eps: float = 1e-6

    def probs(self, variance: np.ndarray) -> np.ndarray:
        v = np.asarray(variance, np.float64)
        return _sharpened(v - v.min() + self.eps, self.temperature)


@dataclass(frozen=True)
class Uniform:
    """Every transition alike (BHER without prioritization, and HER)."""

    def probs(self, variance: np.ndarray) -> np.ndarray:
        v = np.asarray(variance)
        return np.full(v.shape, 1.0 / v.size)


def make_priority(mode: str, temperature: float, eps: float = 1e-6) -> TransitionPriority:
    """The priority named by `replay.priority`."""
    if mode == "low-variance":
        return LowVariance(temperature, eps)
    if mode == "high-variance":
        return HighVariance(temperature, eps)
    if mode == "uniform":
        return Uniform()
    raise ValueError(f"unknown priority mode {mode!r}; known: low-variance, high-variance, "
                     "uniform")


def cumulative(probs: np.ndarray) -> np.ndarray:
    """The CDF `sample_indices` draws by, its last entry exactly 1."""
    cdf = np.cumsum(probs)
    cdf /= cdf[-1]
    return cdf


def sample_indices(probs: np.ndarray, shape: tuple[int, ...], rng: np.random.Generator,
                   cdf: np.ndarray | None = None) -> np.ndarray:
    """Draw indices with replacement by `probs` (inverse CDF, vectorized); `cdf`, where
    given, is `cumulative(probs)` computed before."""
    cdf = cumulative(probs) if cdf is None else cdf
    idx = np.searchsorted(cdf, rng.random(shape), side="right")
    return np.minimum(idx, probs.size - 1)


def loss_weights(probs_of_sampled: np.ndarray) -> np.ndarray:
    """Priorities of the drawn samples normalized to mean 1 within each head's minibatch."""
    p = np.asarray(probs_of_sampled, np.float64)
    return (p / p.mean(axis=-1, keepdims=True)).astype(np.float32)
