"""Counterintuitive prioritization over the HER buffer (paper eq. 2) and its two ablations.

    low-variance (eq. 2):  p_t = ((s2_max - s2_t + eps) / sum_j (s2_max - s2_j + eps)) ** T
    high-variance:         p_t = ((s2_t - s2_min + eps) / sum_j (s2_j - s2_min + eps)) ** T
    uniform:               p_t = 1 / N

Sampling draws transition t with probability p_t / sum_j p_j.
"""

from __future__ import annotations

import numpy as np

from bher.common.config.settings import PRIORITY_MODES


def sampling_probs(variance: np.ndarray, mode: str, temperature: float,
                   eps: float = 1e-6) -> np.ndarray:
    """Probabilities (summing to 1) of drawing each transition of B_h."""
    v = np.asarray(variance, np.float64)
    if mode == "uniform":
        return np.full(v.shape, 1.0 / v.size)
    if mode == "low-variance":
        d = v.max() - v + eps
    elif mode == "high-variance":
        d = v - v.min() + eps
    else:
        raise ValueError(f"unknown priority mode {mode!r}; known: {', '.join(PRIORITY_MODES)}")
    # (d / sum d)^T / sum(...) == (d / max d)^T / sum(...): the second form cannot underflow
    # to all zeros at T = 9 over thousands of transitions.
    w = (d / d.max()) ** temperature
    return w / w.sum()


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
