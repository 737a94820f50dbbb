"""Asynchronous replays draw the refills owed since the last one as one, when the learner asks.

Lock-step runs keep one refill per cycle (tests/test_same_numbers.py holds them to `bher train`).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from test_replay_service import K, T, _ask, _episodes, _publish_critic, _stats

from bher.common.bus.keys import Keys
from bher.common.bus.messages import decode_batch, encode_insert, encode_sample_request
from bher.common.config.settings import build_config, with_derived
from bher.common.envs.registry import make_env
from bher.common.types import EnvSpec, Transitions
from bher.replay.core import ReplayCore
from bher.replay.service import ReplayService


def _cfg(**overrides):
    return with_derived(build_config("Point2DLargeEnv", overrides={"agent": {"heads": K},
                                                             "n_batches": 2, **overrides}), T)


class CountingScore:
    def __init__(self) -> None:
        self.sizes: list[int] = []

    def __call__(self, tr: Transitions) -> np.ndarray:
        self.sizes.append(tr.r.shape[0])
        return np.abs(tr.o[:, 0]).astype(np.float64)


def _core(cfg) -> ReplayCore:
    env = make_env("Point2DLargeEnv")
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u, T)
    return ReplayCore(cfg, spec, env.compute_reward, 0), spec


def test_owed_refills_are_drawn_once_at_most_b_h_s_capacity() -> None:
    cfg = _cfg()
    core, spec = _core(cfg)
    score = CountingScore()
    assert not core.refill_all_due(score)  # nothing owed: no scoring
    for c in range(3):  # three cycles in, no refill between them
        core.insert(_episodes(spec, K, seed=c))
    assert core.refill_all_due(score)
    # B_h holds one refill (the authors' capacity = refill): one draw fills it, once
    assert score.sizes == [cfg.refill()] and core.her.size == core.her.capacity
    assert abs(core.refill_due) < 1e-6 and not core.refill_owed
    core.insert(_episodes(spec, K // 2, seed=9))  # half a cycle: owes half a refill, not due
    assert not core.refill_all_due(score) and score.sizes == [cfg.refill()]


def test_a_b_h_larger_than_a_refill_gets_every_owed_refill_in_one_draw() -> None:
    n = _cfg().refill()
    cfg = _cfg(replay={"her_buffer_size": 3 * n, "refill": n})
    core, spec = _core(cfg)
    score = CountingScore()
    for c in range(5):
        core.insert(_episodes(spec, K, seed=c))
    assert core.refill_all_due(score)
    assert score.sizes == [3 * n]  # 5 owed, 3 fit: the 2 oldest would have been overwritten
    assert core.her.size == 3 * n and abs(core.refill_due) < 1e-6


@pytest.mark.parametrize("workers", [0, 1, 2])
def test_an_asynchronous_replay_refills_once_per_critic_version_at_the_learner_s_pace(
        client, workers: int) -> None:
    """Owed refills are drawn when the learner asks, as one, and at most once per critic
    version (the learner's cycle): more episodes under the same critic owe a refill that waits
    for the next critic. Scored inline (0) or by scorer threads beside the serve thread."""
    env = make_env("Point2DLargeEnv")
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u, T)
    cfg, keys = _cfg(), Keys("t")
    server = ReplayService(cfg, spec, env.compute_reward, client(), keys, tolerance=1e9,
                           park_s=0.3, stats_every_s=0.5, scorer_workers=workers)
    refills: list[int] = []  # rows of each refill claimed (inline or in slices, as one)
    inner = server.core.claim_owed

    def claim() -> int | None:
        n = inner()
        if n is not None:
            refills.append(n)
        return n

    server.core.claim_owed = claim  # type: ignore[method-assign]
    stop = threading.Event()
    thread = threading.Thread(target=server.serve, args=(stop,), daemon=True)
    thread.start()
    s = client()
    try:
        _publish_critic(s, keys, spec, cfg, 0, server)
        for seq in range(4):  # four cycles of episodes before the learner asks
            ack = _ask(s, keys.insert("a"), encode_insert("a", "i", seq, list(range(K)),
                                                          _episodes(spec, K, seq), 0))
            assert ack["type"] == "insert_ok" and ack["stored"] == K
        st = _stats(s)
        assert st["inserted_episodes"] == 4 * K and st["her_size"] == 0 and refills == []
        req = encode_sample_request("L", K, 16)
        for _ in range(3):  # the first request draws the owed refills, once; the rest reuse it
            batch, _, info = decode_batch(_ask(s, keys.sample, req), spec, K, 16)
            assert batch.transitions.o.shape == (K, 16, spec.obs_dim)
        assert refills == [cfg.refill()] and info["her_size"] == cfg.refill()
        _ask(s, keys.insert("a"), encode_insert("a", "i", 4, list(range(K)),
                                                _episodes(spec, K, 4), 0))
        _ask(s, keys.sample, req)  # one more cycle in, under the same critic: no refill yet
        assert refills == [cfg.refill()] and _stats(s)["refills"] == 1
        _publish_critic(s, keys, spec, cfg, 1, server)
        first = _ask(s, keys.sample, req)  # critic 1: the owed refill at the next request
        assert refills == [cfg.refill()] * 2
        end = time.monotonic() + 5
        while _stats(s)["refills"] < 2 and time.monotonic() < end:  # scored beside, pushed
            _ask(s, keys.sample, req)
        st = _stats(s)
        assert st["refills"] == 2 and st["critic_version"] == 1 and first["type"] == "batch"
    finally:
        stop.set()
        thread.join(timeout=5)
        server.close()
