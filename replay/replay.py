"""The replay's rules in one bus-free component, driven alike by `bher train` (in process) and
by `bher-replay` (`ReplayService`: decode -> `Replay` -> durability -> reply).

It holds the core (B_o, B_h, the normalizer), the scorer (the learner's critic as last
offered), the rate limiter, the lock-step round stage (`--sync`, tolerance 0), admission
(resends, the warm-up quota) and the refill's timing. Its interface is narrow:

- `admit(req)`: what an insert gets now (`STORE`, `LATER` while the limiter holds it back,
  `DUPLICATE` for a resend, `BEYOND_WARMUP` past the run's random_init share); `store(req)`
  then counts and stores it (the server writes its log record between the two);
- `sample(...)`: one minibatch per head, or None while the limiter (or an incomplete lock-step
  round, or its refill waiting for its critic) says later;
- `offer_critic(params, version)`: the learner's critic, which lock-step refills wait for;
- `state_dict()` / `load_state_dict()`, `stats()`.

When B_h is refilled: lock-step (`bher train`, `bher run --sync`), once per cycle, when the
cycle's round is complete and the critic of the weights it was played with is in (Algorithm 2,
line 13), scored right there. Asynchronous (tolerance > 0), at most once per critic version
(the learner's cycle, as in Algorithm 2): when the learner asks for a minibatch, a cycle's
worth of episodes has come in since the last refill and a critic newer than the last refill's
is in, the refills owed since then are drawn as one (`ReplayCore.draw_owed`) and scored by
`scorer_workers` threads beside the caller (`Refiller`), and pushed into B_h whole by `poll`;
minibatches meanwhile come from the B_h there was (with `scorer_workers` 0, scored inline).
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from enum import Enum
from typing import Any

import torch

from bher.common.bus.messages import InsertRequest
from bher.common.config.settings import TrainConfig, rows_for
from bher.common.envs.registry import RewardFn
from bher.common.types import Batch, EnvSpec, Transitions
from bher.replay import faults
from bher.replay.admission import Admission
from bher.replay.build import make_replay
from bher.replay.rate_limiter import RateLimiter
from bher.replay.refiller import CHUNK, Refiller
from bher.replay.staging import RoundStage

log = logging.getLogger("bher.replay")

MAX_LEARNERS = 64
"""Learner ids counted at most (they come from the wire)."""


class Admit(Enum):
    STORE = "store"
    LATER = "later"  # the rate limiter holds it back: ask again after a change
    DUPLICATE = "duplicate"  # a resend: acknowledged, not stored
    BEYOND_WARMUP = "beyond_warmup"  # the run's warm-up is complete: acknowledged, not stored


class Replay:
    def __init__(self, cfg: TrainConfig, spec: EnvSpec, reward_fn: RewardFn, *,
                 tolerance: float, device: torch.device | str = "cpu", scorer_workers: int = 0,
                 on_scored: Callable[[], None] | None = None) -> None:
        """`scorer_workers`: threads that score asynchronous refills beside the caller (0:
        inline); `on_scored` is called from one of them when a refill is scored, e.g. to wake
        the caller, which then pushes it (`poll`)."""
        self.cfg, self.spec = cfg, spec
        self.core, self.scorer = make_replay(cfg, spec, reward_fn, device)
        self.limiter = RateLimiter(cfg.cycle_episodes(), cfg.n_batches, tolerance)
        # lock-step: each round's inserts stored together, in head order (Algorithm 2 stores a
        # cycle's K episodes at once; on the bus they come in whatever order the actors finish)
        self.stage: RoundStage[InsertRequest] | None = (
            RoundStage(rows_for(list(range(cfg.agent.heads)), cfg)) if tolerance == 0 else None)
        # random_init episodes: stored outside the rate limiter's count, up to this run's share
        self.admission = Admission(cfg.warmup_rounds() * cfg.cycle_episodes())
        self.inserts_by_actor: Counter[str] = Counter()
        self.policy_inserts = 0
        # cycles between the weights that played an episode and the critic that scored it
        self.lag_last = self.lag_sum = self.lag_max = 0
        self.learner_version = -1  # the newest sample request's version (-1: not said)
        self.samples_by_learner: Counter[str] = Counter()
        self.restoring = False  # replaying the log (`begin_restore` .. `end_restore`)
        # lock-step: the critic version the newest refill had to be scored with, and the one it
        # was; after a restore B_h waits for the first (`rescore_for`) before it is sampled
        self.refill_needed: int | None = None
        self.refill_scored: int | None = None
        self.rescore_for: int | None = None
        self.refiller = (Refiller(self.scorer, scorer_workers, on_scored)
                         if scorer_workers > 0 and tolerance > 0 else None)
        self._pending_due = 0.0  # refill_due handed to the refiller and not yet pushed
        self.refilled_version: int | None = None  # the critic of the last async refill
        self.refills = 0
        self.refill_wall_s_last = self.refill_wall_s_max = 0.0

    @property
    def lockstep(self) -> bool:
        return self.stage is not None

    # -- inserts ------------------------------------------------------------------------------

    def admit(self, req: InsertRequest) -> Admit:
        if self.admission.is_duplicate(req):
            return Admit.DUPLICATE
        if self.admission.beyond_warmup(req):
            return Admit.BEYOND_WARMUP
        if not req.warmup and not self.limiter.can_insert(req.episodes.n_episodes):
            return Admit.LATER
        return Admit.STORE

    def store(self, req: InsertRequest) -> None:
        """Count an admitted insert and store it (also when replaying the log after a
        restart); lock-step, it is stored once its round is complete."""
        n = req.episodes.n_episodes
        if not req.warmup:
            self.limiter.insert(n)
        self.inserts_by_actor[req.actor] += n
        self.admission.stored(req)
        if self.stage is None:
            # warm-up episodes owe B_h no refill and the learner no cycle (random_init); what
            # policy episodes owe is drawn when the learner next asks (`sample`)
            self.core.insert(req.episodes, warmup=req.warmup)
        else:
            self.stage.add(req.heads, req.episodes, req.warmup, req)
            self.store_rounds()
        if not req.warmup and not self.restoring:  # random actions: no policy to lag
            # against the learner's own version where its requests say it: with --publish-every
            # the critic here lags too; a resumed learner restarts lower, hence the floor
            newest = max(self.scorer.version, self.learner_version)
            self.lag_last = max(0, newest - req.version)
            self.lag_sum += self.lag_last
            self.lag_max = max(self.lag_max, self.lag_last)
            self.policy_inserts += 1

    def restage(self, req: InsertRequest) -> None:
        """An insert of an incomplete lock-step round from a checkpoint: counted already, so
        held (or, for a replay that is not lock-step now, stored) without counting."""
        if self.stage is None:
            self.core.insert(req.episodes, warmup=req.warmup)
        else:
            self.stage.add(req.heads, req.episodes, req.warmup, req)

    def store_rounds(self) -> None:
        """Lock-step: store every complete round; refill B_h once the critic of the round's
        version is in (Algorithm 2 scores cycle c's refill with the critic after c - 1 cycles,
        published with the weights the round was played with)."""
        if self.stage is None:
            return
        while True:
            if self.core.refill_owed:
                if self.awaits_critic() and not self.restoring:
                    return  # again when the critic arrives (`offer_critic`)
                self.refill_needed = self._round_version()
                self.refill_scored = self.scorer.version
                self.core.refill_if_due(self.scorer)
            rnd = self.stage.pop_round()
            if rnd is None:
                return
            self.core.insert(rnd.episodes, warmup=rnd.warmup)

    def _round_version(self) -> int:
        """The weights version the newest stored round was played with: the critic its refill
        is scored with (Algorithm 2 scores cycle c's refill with the critic after c - 1)."""
        return self.core.inserted // self.cfg.cycle_episodes() - 1

    def awaits_critic(self) -> bool:
        """Lock-step: a refill is owed, or B_h restored, and the critic it must be scored with
        is not in."""
        if self.stage is None:
            return False
        if self.rescore_for is not None:
            return self.scorer.version < self.rescore_for
        return self.core.refill_owed and self.scorer.version < self._round_version()

    def round_pending(self) -> bool:
        """Lock-step: inserts that are not stored yet, a refill that waits for its critic, or
        a restored B_h that does."""
        return self.stage is not None and (len(self.stage) > 0 or self.core.refill_owed
                                           or self.rescore_for is not None)

    # -- the critic ---------------------------------------------------------------------------

    def offer_critic(self, params: dict[str, torch.Tensor], version: int) -> None:
        self.scorer.load(params, version)
        if self.rescore_for is not None and version >= self.rescore_for:
            self._rescore()
        self.store_rounds()  # a lock-step refill may have waited for it

    # -- restore ------------------------------------------------------------------------------

    def begin_restore(self) -> None:
        """Replaying the log from here (refills due there are made with the critic there is:
        the critics of past versions are gone; `end_restore` says what that costs)."""
        self.restoring = True
        self.store_rounds()

    def end_restore(self) -> None:
        """Lock-step: B_h as restored holds the newest refill's transitions, but scored with
        whatever critic the restore had. Each refill replaces all of B_h (refill = its
        capacity, the authors' setting), so its transitions are those of the run, and so is
        every draw from the minibatch stream (a draw takes as many random numbers whatever
        the priorities); only the variances are not. B_h is held back from sampling until the
        critic of that refill's version arrives (the learner still has it: it cannot go past
        that version before this cycle's minibatches are drawn), rescored with it, and the
        run goes on with Algorithm 2's numbers."""
        self.restoring = False
        if (self.stage is None or self.core.her.size == 0 or self.refill_needed is None
                or self.refill_scored == self.refill_needed):
            return
        rounds = self.core.inserted // self.cfg.cycle_episodes()
        if self.limiter.sampled >= self.cfg.n_batches * rounds:
            return  # the cycle's minibatches are all drawn: the next round's refill replaces B_h
        if self.cfg.refill() < self.core.her.capacity:
            log.warning("B_h (%d transitions) holds several refills (%d each): after this "
                        "restart all of it is rescored with the critic of version %d, and the "
                        "run departs from Algorithm 2's numbers", self.core.her.capacity,
                        self.cfg.refill(), self.refill_needed)
        self.rescore_for = self.refill_needed
        log.info("B_h waits for the critic of version %d, to be rescored as before the restart",
                 self.rescore_for)
        if self.scorer.version >= self.rescore_for:
            self._rescore()

    def _rescore(self) -> None:
        her = self.core.her
        if self.scorer.version != self.rescore_for:
            log.warning("B_h rescored with the critic of version %d, not %d (the learner's "
                        "newest): the run departs from Algorithm 2's numbers",
                        self.scorer.version, self.rescore_for)
        n = her.size
        tr = Transitions(her.o[:n], her.g[:n], her.u[:n], her.r[:n], her.o2[:n],
                         her.relabeled[:n])
        her.set_variance(self.scorer(tr))
        self.refill_scored = self.scorer.version
        self.rescore_for = None

    # -- minibatches --------------------------------------------------------------------------

    def can_sample(self) -> bool:
        return self.limiter.can_sample() and not self.round_pending()

    def sample(self, heads: int, batch_size: int, *, learner: str = "",
               version: int = -1) -> tuple[Batch, dict[str, Any]] | None:
        """One minibatch per head and the counters that go with it (`ReplayCore.info` and the
        limiter's), or None: later."""
        if not self.can_sample():
            return None
        if self.stage is None:  # asynchronous: the refills owed since the last, as one
            self._refill_async()
        if self.core.her.size == 0:
            return None
        batch = self.core.sample(heads, batch_size)
        if version >= 0:
            self.learner_version = version
        self.limiter.sample()
        if learner not in self.samples_by_learner and self.samples_by_learner:
            log.warning("learner %r samples too, besides %s: two learners share this replay's "
                        "rate limiter (one run name for two runs?)", learner,
                        ", ".join(map(repr, self.samples_by_learner)))
        if learner in self.samples_by_learner or len(self.samples_by_learner) < MAX_LEARNERS:
            self.samples_by_learner[learner] += 1
        return batch, {**self.core.info(), "sampled": self.limiter.sampled,
                       "critic_version": self.scorer.version}

    def _refill_async(self) -> None:
        # a refill the scorers finished goes in first; the slices of one under way, and of
        # the one begun here, are drawn by the caller's `poll` (the serve loop draws one per
        # turn), never inside a minibatch request: a draw of 8 192 HandReach rows took 10-25
        # ms on busy cores, and a request that began a refill drew up to two
        self.poll(draw=False)
        if not self.core.refill_owed or (self.refiller is not None and self.refiller.busy):
            return
        if self.refilled_version == self.scorer.version and self.core.her.size > 0:
            return  # at most one refill per critic version: wait for the learner's next
        if self.refiller is None:
            t0 = time.perf_counter()
            self.core.refill_all_due(self.scorer)
            self._count_refill(self.scorer.version, time.perf_counter() - t0)
            return
        due = self.core.refill_due
        n = self.core.claim_owed()
        if n is not None:
            self._pending_due = due - self.core.refill_due
            self.refiller.begin(n)

    def _draw_slice(self) -> None:
        """The next slice of the refill under way, drawn here and handed to the scorers."""
        assert self.refiller is not None
        wanted = self.refiller.wanted
        if wanted > 0:  # at most CHUNK rows, and a refill spread over every scorer thread
            share = -(-self.refiller.pending_n // self.refiller.workers)
            self.refiller.add(self.core.draw(min(wanted, CHUNK, share)))

    @property
    def drawing(self) -> bool:
        """A refill under way has slices left to draw (`poll` draws the next)."""
        return self.refiller is not None and self.refiller.busy and self.refiller.wanted > 0

    def _count_refill(self, version: int, wall_s: float) -> None:
        self.refilled_version = version
        self.refills += 1
        self.refill_wall_s_last = wall_s
        self.refill_wall_s_max = max(self.refill_wall_s_max, wall_s)

    def poll(self, wait: bool = False, draw: bool = True) -> bool:
        """Draw the next slice of a refill under way (with `wait`, all of them; with `draw`
        False, none), and push a refill that the scorer threads have finished into B_h (with
        `wait`, after waiting for it); True if one was pushed."""
        if self.refiller is None:
            return False
        if draw:
            self._draw_slice()
        while wait and self.drawing:
            self._draw_slice()
        done = self.refiller.poll(wait)
        if done is None:
            return False
        faults.reached("refill_scored")
        self.core.her.push(done.transitions, done.variance)
        faults.reached("refill_swapped")
        self._pending_due = 0.0
        self._count_refill(done.version, done.wall_s)
        return True

    def close(self) -> None:
        if self.refiller is not None:
            self.refiller.close()

    def replayed_sample(self) -> None:
        """A minibatch drawn before a restart (the log's `sampled` record): counted, and drawn
        again and dropped, so that the minibatch stream (and CHER's count) goes on where it
        was (a draw takes as many random numbers whatever B_h's priorities)."""
        self.limiter.sample()
        if self.core.her.size > 0:
            self.core.sample(self.cfg.agent.heads, self.cfg.batch_size)

    # -- state --------------------------------------------------------------------------------

    def staged(self) -> list[InsertRequest]:
        """The inserts of an incomplete lock-step round, oldest first within each head set."""
        return self.stage.items() if self.stage is not None else []

    def state_dict(self) -> dict[str, Any]:
        """Everything but the staged inserts (`staged`); a refill being scored counts as still
        owed (after a restore it is drawn again)."""
        core = self.core.state_dict()
        core["refill_due"] = self.core.refill_due + self._pending_due
        return {"core": core, "limiter": self.limiter.state_dict(),
                "refill_critic": [-2 if v is None else v for v in (
                    self.refill_needed, self.refill_scored, self.rescore_for)],
                **self.admission.state_dict(), "inserts_by_actor": dict(self.inserts_by_actor)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if "refill_critic" in state:  # checkpoints from before it: unknown, not rescored
            self.refill_needed, self.refill_scored, self.rescore_for = (
                None if int(v) == -2 else int(v) for v in state["refill_critic"])
        self.core.load_state_dict(state["core"])
        self.limiter.load_state_dict(state["limiter"])
        self.admission.load_state_dict(state)
        self.inserts_by_actor = Counter({str(a): int(n) for a, n in
                                         state["inserts_by_actor"].items()})

    def stats(self) -> dict[str, Any]:
        rel, orig = self.core.her.variance_by_origin()
        return {
            "inserted_episodes": self.limiter.inserted, "sampled_batches": self.limiter.sampled,
            "warmup_episodes": self.admission.warmup_inserted,
            "warmup_stored": self.core.warmup_inserted,
            "warmup_quota": self.admission.warmup_quota, "lockstep": self.lockstep,
            "original_episodes": self.core.original.size,
            "original_transitions": self.core.original.n_transitions,
            "her_size": self.core.her.size, "critic_version": self.scorer.version,
            "her_variance_relabeled": rel, "her_variance_original": orig,
            "goal_cells": len(self.core.coverage), "refills": self.refills,
            "refill_wall_s_last": self.refill_wall_s_last,
            "refill_wall_s_max": self.refill_wall_s_max,
            "inserts_by_actor": dict(self.inserts_by_actor),
            "policy_lag_last": self.lag_last, "policy_lag_max": self.lag_max,
            "policy_lag_mean": self.lag_sum / max(1, self.policy_inserts),
            "samples_by_learner": dict(self.samples_by_learner),
            "actor_id_collisions": sorted(self.admission.collisions),
        }

    def norm_state(self) -> tuple[dict[str, Any], dict[str, Any]]:
        return self.core.o_stats.state_dict(), self.core.g_stats.state_dict()
