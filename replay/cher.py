"""Minibatch selection of CHER (Fang et al. 2019, "Curriculum-guided Hindsight Experience
Replay").

From a candidate set V of relabeled transitions, a minibatch A of size B is chosen greedily to
maximize

    F(A) = lambda * F_prox(A) + F_div(A)
    F_prox(A) = -sum_{j in A} |g_j - g*_j|              (relabeled goal near the episode's goal)
    F_div(A)  = sum_{i in V} max_{j in A} sim(g_i, g_j)  (facility location: goals cover V)
    sim(a, b) = exp(-|a - b|)

F is monotone submodular, so the greedy choice is within 1 - 1/e of the best. lambda grows as
training goes on (lambda0 * (1 + growth) ** cycles): early minibatches favour diverse goals,
later ones goals close to the desired ones — the curriculum.
"""

from __future__ import annotations

import numpy as np


def select(goals: np.ndarray, desired: np.ndarray, batch_size: int, lam: float) -> np.ndarray:
    """Indices of `batch_size` distinct candidates (goals [N, G], desired [N, G])."""
    n = goals.shape[0]
    if batch_size >= n:
        return np.arange(n)
    dist = np.linalg.norm(goals[:, None, :] - goals[None, :, :], axis=-1)
    sim = np.exp(-dist)  # [N, N]
    proximity = -np.linalg.norm(goals - desired, axis=-1)  # [N]
    cover = np.zeros(n)  # max similarity of each candidate to the chosen set so far
    chosen = np.zeros(n, bool)
    out = np.empty(batch_size, np.int64)
    for step in range(batch_size):
        gain = np.maximum(sim - cover[:, None], 0.0).sum(axis=0) + lam * proximity
        gain[chosen] = -np.inf
        j = int(np.argmax(gain))
        out[step] = j
        chosen[j] = True
        cover = np.maximum(cover, sim[:, j])
    return out
