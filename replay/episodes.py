"""The original buffer B_o: whole episodes in a FIFO ring, stored as actors produced them."""

from __future__ import annotations

import numpy as np

from bher.common.types import Episodes


class EpisodeBuffer:
    """Ring buffer of `capacity` episodes of `horizon` steps (capacity = transitions // T)."""

    def __init__(self, capacity_transitions: int, horizon: int, obs_dim: int, goal_dim: int,
                 act_dim: int) -> None:
        self.capacity = max(1, capacity_transitions // horizon)
        self.horizon = horizon
        self.dims = (obs_dim, goal_dim, act_dim)
        c, t = self.capacity, horizon
        self.o = np.zeros((c, t + 1, obs_dim), np.float32)
        self.ag = np.zeros((c, t + 1, goal_dim), np.float32)
        self.g = np.zeros((c, t, goal_dim), np.float32)
        self.u = np.zeros((c, t, act_dim), np.float32)
        self.size = 0  # stored episodes, <= capacity
        self.next = 0  # slot the next episode goes to
        self.total_episodes = 0  # ever stored

    def check(self, ep: Episodes) -> None:
        """Raise ValueError unless `ep` fits this buffer (shapes and finite values)."""
        e, (od, gd, ad), t = ep.n_episodes, self.dims, self.horizon
        want = {"o": (e, t + 1, od), "ag": (e, t + 1, gd), "g": (e, t, gd), "u": (e, t, ad),
                "success": (e,)}
        for name, shape in want.items():
            arr = getattr(ep, name)
            if arr.shape != shape:
                raise ValueError(f"episodes.{name} has shape {arr.shape}, expected {shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"episodes.{name} holds non-finite values")

    def store(self, ep: Episodes) -> np.ndarray:
        """Store a batch of episodes, overwriting the oldest; returns the slots used."""
        self.check(ep)
        slots = (self.next + np.arange(ep.n_episodes)) % self.capacity
        self.o[slots], self.ag[slots], self.g[slots], self.u[slots] = ep.o, ep.ag, ep.g, ep.u
        self.next = int((self.next + ep.n_episodes) % self.capacity)
        self.size = min(self.capacity, self.size + ep.n_episodes)
        self.total_episodes += ep.n_episodes
        return slots

    @property
    def n_transitions(self) -> int:
        return self.size * self.horizon

    def state_dict(self) -> dict[str, np.ndarray | int]:
        n = self.size
        return {"o": self.o[:n], "ag": self.ag[:n], "g": self.g[:n], "u": self.u[:n],
                "next": self.next, "size": n, "total_episodes": self.total_episodes}

    def load_state_dict(self, state: dict) -> None:
        n = int(state["size"])
        for name in ("o", "ag", "g", "u"):
            getattr(self, name)[:n] = state[name]
        self.size, self.next = n, int(state["next"])
        self.total_episodes = int(state["total_episodes"])
