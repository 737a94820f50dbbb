"""Running mean / standard deviation normalizer (as OpenAI baselines HER).

Statistics are kept as float64 sums so that merging and checkpointing are exact; the
networks read them as float32 tensors through `torch_stats`.
"""

from __future__ import annotations

import numpy as np
import torch


class Normalizer:
    def __init__(self, size: int, eps: float = 0.01, clip: float = 5.0) -> None:
        self.size = size
        self.eps = eps
        self.clip = clip
        self.sum = np.zeros(size, np.float64)
        self.sumsq = np.zeros(size, np.float64)
        self.count = 0.0

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(-1, self.size)
        if not np.all(np.isfinite(x)):
            raise ValueError("normalizer update with non-finite values")
        self.sum += x.sum(axis=0)
        self.sumsq += np.square(x).sum(axis=0)
        self.count += x.shape[0]

    @property
    def mean(self) -> np.ndarray:
        return self.sum / max(self.count, 1.0)

    @property
    def std(self) -> np.ndarray:
        if self.count == 0:  # nothing seen yet: identity, as the networks start
            return np.ones(self.size)
        var = self.sumsq / max(self.count, 1.0) - np.square(self.mean)
        return np.sqrt(np.maximum(self.eps**2, var))

    def torch_stats(self, device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
        return (
            torch.as_tensor(self.mean, dtype=torch.float32, device=device),
            torch.as_tensor(self.std, dtype=torch.float32, device=device),
        )

    def state_dict(self) -> dict[str, np.ndarray | float]:
        return {"sum": self.sum.copy(), "sumsq": self.sumsq.copy(), "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        s, sq = np.asarray(state["sum"], np.float64), np.asarray(state["sumsq"], np.float64)
        if s.shape != (self.size,) or sq.shape != (self.size,):
            raise ValueError(f"normalizer state of shape {s.shape}, expected ({self.size},)")
        self.sum, self.sumsq, self.count = s.copy(), sq.copy(), float(state["count"])
