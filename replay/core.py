"""The replay's algorithm, free of any bus: B_o, 'future' relabeling, the producer that scores
Q variance across heads, and B_h with its priority sampler (paper Algorithm 1).

`bher train` calls it in-process; the replay service wraps it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from bher.common.config.settings import TrainConfig
from bher.common.envs.registry import RewardFn, goal_cell, goal_layout
from bher.common.nets.normalizer import Normalizer
from bher.common.streams import generator
from bher.common.types import Batch, EnvSpec, Episodes, Transitions
from bher.replay.coverage import GoalCoverage
from bher.replay.episodes import EpisodeBuffer
from bher.replay.her_buffer import HERBuffer
from bher.replay.relabel import Relabeler, episode_goals_for_normalizer
from bher.replay.samplers import build_samplers, draw_transitions

ScoreFn = Callable[[Transitions], np.ndarray]
"""Variance of Q(o, g, u) across the K critic heads, one per transition."""


class ReplayCore:
    def __init__(self, cfg: TrainConfig, spec: EnvSpec, reward_fn: RewardFn, seed: int) -> None:
        """`seed`: the run's seed; the core draws from two streams of it, one for relabeling
        (refills, the normalizer's goals) and one for minibatches, so that the order in which
        the two sides ask never changes what the other draws."""
        self.cfg, self.spec, self.reward_fn = cfg, spec, reward_fn
        self.rng = generator(seed, "replay", "relabel")
        self.sample_rng = generator(seed, "replay", "sample")
        self.original = EpisodeBuffer(cfg.replay.buffer_size, spec.horizon, spec.obs_dim,
                                      spec.goal_dim, spec.act_dim)
        self.her = HERBuffer(cfg.her_buffer_size(), spec.obs_dim, spec.goal_dim, spec.act_dim)
        rc = cfg.replay
        # the variant's parts, picked here once: nothing below asks which variant this is
        self.relabeler = Relabeler.of(rc.goal_selection, rc.replay_k, reward_fn, rc.relabel_all)
        self.samplers = build_samplers(rc, self.original, self.her, self.relabeler,
                                       goal_layout(cfg.env, spec.goal_dim), cfg.n_batches)
        # policy episodes in, and the sum of their successes; the warm-up's apart
        self.inserted, self.succeeded = 0, 0.0
        self.warmup_inserted = 0
        # Appendix D: the goal-space cells the policy's exploration episodes reached
        self.coverage = GoalCoverage(goal_cell(cfg.env))
        self.refill_due = 0.0  # transitions owed to B_h by the episodes inserted so far
        # Input statistics come from the data, so the replay owns them and hands them out.
        self.o_stats = Normalizer(spec.obs_dim, cfg.agent.norm_eps, cfg.agent.norm_clip)
        self.g_stats = Normalizer(spec.goal_dim, cfg.agent.norm_eps, cfg.agent.norm_clip)

    def insert(self, episodes: Episodes, *, warmup: bool = False) -> None:
        """Store whole episodes in B_o and update the normalizer with them (as baselines: the
        observations and hindsight-relabeled goals of the new episodes). Each episode owes B_h
        its share of one cycle's refill (`refill_if_due`); warm-up episodes (the authors'
        random_init) owe nothing and are counted apart from the policy's."""
        slots = self.original.store(episodes)
        if warmup:
            self.warmup_inserted += episodes.n_episodes
        else:
            self.inserted += episodes.n_episodes
            self.succeeded += float(episodes.success.sum())
            self.coverage.add(episodes.ag)
            self.refill_due += episodes.n_episodes * self.cfg.refill() / self.cfg.cycle_episodes()
        self.samplers.episodes.stored(slots, episodes)
        o, g = episode_goals_for_normalizer(episodes.o, episodes.ag, episodes.g,
                                            self.cfg.replay.replay_k, self.rng,
                                            self.relabeler.steps)
        clip = self.cfg.agent.clip_obs
        self.o_stats.update(np.clip(o, -clip, clip))
        self.g_stats.update(np.clip(g, -clip, clip))

    def draw(self, n: int | None = None) -> Transitions:
        """Algorithm 1, lines 3-4: n transitions sampled from B_o and relabeled ('future'), to
        be scored and pushed into B_h (`refill`, or a scorer worker and `HERBuffer.push`)."""
        n = self.cfg.refill() if n is None else n
        return draw_transitions(self.original, n, self.samplers.episodes, self.relabeler,
                                self.rng)[0]

    def refill(self, score: ScoreFn, n: int | None = None) -> Transitions:
        """Algorithm 1, lines 3-7: sample from B_o, relabel, score, push into B_h. The returned
        transitions may be B_h's own storage now (`HERBuffer.push`): read them only."""
        tr = self.draw(n)
        # Scored in every mode, uniform included, so the ablations record the same variances.
        self.her.push(tr, score(tr))
        return tr

    @property
    def refill_owed(self) -> bool:
        """A cycle's worth of episodes is in since the last refill."""
        return self.refill_due >= self.cfg.refill() - 1e-6

    def refill_if_due(self, score: ScoreFn) -> bool:
        """Algorithm 2, line 13, once a cycle's worth of episodes is in, however they arrived
        (one insert per cycle in `bher train`, one per actor and cycle on the bus)."""
        if not self.refill_owed:
            return False
        n = self.cfg.refill()
        self.refill(score, n)
        self.refill_due -= n
        return True

    def draw_owed(self) -> Transitions | None:
        """Asynchronous runs: every refill owed since the last one, as one draw now (None if
        none is owed), counted as made. A refill overwrites B_h's oldest transitions, so of k
        owed refills of n transitions only the newest min(k n, capacity) could ever be
        sampled; drawing just those, from B_o as it is now and scored by the newest critic,
        leaves B_h as fresh as the k refills would have, at 1/k of their cost. The replay
        draws them when the learner asks for a minibatch (bher.replay.replay), so that
        episodes arriving faster than the learner consumes them cost no scoring. Lock-step
        runs and `bher train` refill once per cycle (`refill_if_due`), as Algorithm 2."""
        n = self.claim_owed()
        return None if n is None else self.draw(n)

    def claim_owed(self) -> int | None:
        """`draw_owed`'s count: the transitions to draw for every refill owed (counted as made
        now), None if none is owed; for a caller that draws them in slices."""
        if not self.refill_owed:
            return None
        n = self.cfg.refill()
        k = int((self.refill_due + 1e-6) // n)
        self.refill_due -= k * n
        return min(k * n, self.her.capacity)

    def refill_all_due(self, score: ScoreFn) -> bool:
        """`draw_owed`, scored and pushed here and now."""
        tr = self.draw_owed()
        if tr is None:
            return False
        self.her.push(tr, score(tr))
        return True

    def info(self) -> dict[str, float]:
        """The counters a learner reads with every minibatch."""
        rel, orig = self.her.variance_by_origin()
        return {"inserted": self.inserted, "succeeded": self.succeeded,
                "warmup_inserted": self.warmup_inserted, "her_size": self.her.size,
                "goal_cells": len(self.coverage),
                "her_variance_relabeled": rel, "her_variance_original": orig}

    def sample(self, heads: int, batch_size: int) -> Batch:
        """One minibatch per head, from the variant's minibatch source."""
        return self.samplers.minibatches.sample(heads, batch_size, self.sample_rng)

    # -- checkpoints ---------------------------------------------------------------------------

    def state_dict(self) -> dict:
        return {
            "original": self.original.state_dict(),
            "her": self.her.state_dict(),
            "episodes": self.samplers.episodes.state_dict(self.original.size),
            "minibatches": self.samplers.minibatches.state_dict(),
            "o_stats": self.o_stats.state_dict(), "g_stats": self.g_stats.state_dict(),
            "rng": self.rng.bit_generator.state, "sample_rng": self.sample_rng.bit_generator.state,
            "inserted": self.inserted, "succeeded": self.succeeded,
            "warmup_inserted": self.warmup_inserted,
            "refill_due": self.refill_due, "coverage": self.coverage.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.original.load_state_dict(state["original"])
        self.her.load_state_dict(state["her"])
        self.samplers.episodes.load_state_dict(state["episodes"], self.original.size)
        self.samplers.minibatches.load_state_dict(state["minibatches"])
        self.o_stats.load_state_dict(state["o_stats"])
        self.g_stats.load_state_dict(state["g_stats"])
        self.rng.bit_generator.state = state["rng"]
        self.sample_rng.bit_generator.state = state["sample_rng"]
        self.inserted = int(state["inserted"])
        self.succeeded = float(state["succeeded"])
        self.refill_due = float(state["refill_due"])
        self.warmup_inserted = int(state["warmup_inserted"])
        self.coverage.load_state_dict(state["coverage"])
