"""Environments stepped in worker processes (bher.common.envs.batch): the same episodes as in
this process, clear errors, and no process left behind."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from bher.actor.rollout import Rollouts
from bher.app.trainer import SyncTrainer
from bher.common.config.settings import AgentConfig, build_config
from bher.common.envs.base import env_spec
from bher.common.envs.batch import EnvWorkerError, LocalEnvs, WorkerEnvs, env_batch
from bher.common.envs.registry import make_env
from bher.common.nets.policy import Policy


@pytest.fixture(scope="module")
def fetch_workers():
    pool = WorkerEnvs("FetchReach", 3, 2)
    yield pool
    pool.close()


@pytest.fixture(scope="module")
def fetch_here_and_worker():
    pool = env_batch("FetchReach", 3, 2)  # rows 0-1 here, row 2 in one worker
    assert isinstance(pool, WorkerEnvs) and len(pool._procs) == 1
    yield pool
    pool.close()


@pytest.mark.parametrize("pool_name", ["fetch_workers", "fetch_here_and_worker"])
def test_worker_envs_play_the_episodes_local_envs_play(pool_name, request) -> None:
    """Same seeds and policy: exploring (noisy) and greedy episodes equal to the bit, with the
    rows split unevenly over two workers (2 + 1) or between this process and one (2 + 1)."""
    fetch_workers = request.getfixturevalue(pool_name)
    torch.manual_seed(0)
    spec = env_spec(make_env("FetchReach"))
    policy = Policy(spec, AgentConfig(heads=3))
    local = Rollouts([make_env("FetchReach") for _ in range(3)], policy, [0, 1, 2], seed=5)
    remote = Rollouts(fetch_workers, policy, [0, 1, 2], seed=5)
    for explore, random_actions in ((True, True), (True, False), (False, False)):
        a = local.generate(explore, random_actions)
        b = remote.generate(explore, random_actions)
        for name, x, y in zip(a._fields, a, b, strict=True):
            np.testing.assert_array_equal(x, y, err_msg=name)
    assert remote.steps == local.steps == 3 * 3 * spec.horizon
    local.close()


def test_worker_envs_reject_bad_actions_and_bad_sizes(fetch_workers) -> None:
    o, ag, s = np.empty((3, 10), np.float32), np.empty((3, 3), np.float32), np.empty(3)
    with pytest.raises(ValueError, match="actions of shape"):
        fetch_workers.step_all(np.zeros((3, 5), np.float32), o, ag, s)
    fetch_workers.reset_all([1, 2, 3], o, ag, np.empty((3, 3), np.float32))
    fetch_workers.step_all(np.zeros((3, 4), np.float32), o, ag, s)  # still usable
    with pytest.raises(ValueError, match="env workers must be in 1..3"):
        WorkerEnvs("FetchReach", 3, 4)
    with pytest.raises(ValueError, match="env workers must be in 1..1"):
        WorkerEnvs("FetchReach", 3, 2, here=2)
    with pytest.raises(ValueError, match="rows kept here"):
        WorkerEnvs("FetchReach", 3, 1, here=3)
    with pytest.raises(ValueError, match="2 seeds for 3"):
        fetch_workers.reset_all([1, 2], o, ag, np.empty((3, 3), np.float32))
    with pytest.raises(ValueError, match="no environments"):
        LocalEnvs([])


def test_a_worker_that_fails_or_dies_is_a_clear_error() -> None:
    with pytest.raises(EnvWorkerError, match="env worker 0: .*NoSuchEnv"):
        WorkerEnvs("NoSuchEnv-v0", 2, 1)
    pool = WorkerEnvs("Point2DLargeEnv", 2, 2)
    procs = list(pool._procs)
    procs[1].kill()
    procs[1].wait()
    o, ag = np.empty((2, 2), np.float32), np.empty((2, 2), np.float32)
    with pytest.raises(EnvWorkerError, match="env worker 1 exited"):
        pool.reset_all([0, 1], o, ag, np.empty((2, 2), np.float32))
    # worker 0's reply stays unread: a later call must not take it for its own
    with pytest.raises(EnvWorkerError, match="unusable after an earlier error"):
        pool.reset_all([0, 1], o, ag, np.empty((2, 2), np.float32))
    pool.close()
    assert all(p.poll() is not None for p in procs)  # none left running


def test_a_dead_worker_beside_rows_kept_here_is_a_clear_error() -> None:
    pool = env_batch("Point2DLargeEnv", 2, 2)  # row 0 here, row 1 in a worker
    proc = pool._procs[0]
    proc.kill()
    proc.wait()
    o, ag, s = np.empty((2, 2), np.float32), np.empty((2, 2), np.float32), np.empty(2)
    with pytest.raises(EnvWorkerError, match="env worker 0 exited"):
        pool.step_all(np.zeros((2, 2), np.float32), o, ag, s)
    with pytest.raises(EnvWorkerError, match="unusable after an earlier error"):
        pool.step_all(np.zeros((2, 2), np.float32), o, ag, s)
    pool.close()
    assert pool._local is None


def test_bher_train_with_env_workers_gives_the_same_run(tmp_path) -> None:
    """env_workers only moves where the simulators step: the run's numbers are the same."""
    cfg = build_config("FetchReach", overrides={
        "epochs": 1, "n_cycles": 2, "n_batches": 2, "n_test_rollouts": 1, "random_init": 2,
        "batch_size": 16, "torch_threads": 1, "agent": {"heads": 2}})
    import os

    # n: this process and n - 1 workers; 0, the default: min(2, cores)
    default = 1 if len(os.sched_getaffinity(0)) > 1 else 0
    rows = []
    for workers, explore_procs, eval_procs in ((1, 0, 0), (2, 1, 1), (0, default, default)):
        c = dataclasses.replace(cfg, env_workers=workers, out=str(tmp_path / f"w{workers}"))
        trainer = SyncTrainer(c, progress=False, verbose=False, tensorboard=False)
        per_role = [getattr(w.envs, "_procs", []) for w in (trainer.explorer, trainer.evaluator)]
        assert [len(p) for p in per_role] == [explore_procs, eval_procs]
        procs = [p for role in per_role for p in role]
        result = trainer.run()
        b_o = trainer.replay.core.original
        rows.append((result.success_rates, b_o.o[:b_o.size],
                     [p.detach().clone() for p in trainer.agent.critic.parameters()]))
        assert all(p.poll() is not None for p in procs)  # the run stopped its workers
    r1, o1, p1 = rows[0]
    for r2, o2, p2 in rows[1:]:
        assert r1 == r2
        np.testing.assert_array_equal(o1, o2)
        for a, b in zip(p1, p2, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_env_workers_resolve() -> None:
    """0 (the default) gives min(2, cores), 1 for Point2DLargeEnv and for a single row; an
    explicit count is kept, at most one per row."""
    import os

    cores = len(os.sched_getaffinity(0))
    cfg = build_config("FetchReach")
    assert cfg.env_workers == 0
    assert cfg.env_workers_for(8) == min(2, cores)
    assert cfg.env_workers_for(1) == 1
    assert build_config("Point2DLargeEnv").env_workers_for(8) == 1
    three = dataclasses.replace(cfg, env_workers=3)
    assert three.env_workers_for(8) == 3 and three.env_workers_for(2) == 2
    with pytest.raises(Exception, match="env_workers must be >= 0"):
        build_config("FetchReach", overrides={"env_workers": -1})


def test_an_error_of_the_rows_kept_here_leaves_the_workers_in_step(monkeypatch) -> None:
    """A local env that raises mid-step: the error reaches the caller, the workers' replies
    are read, and the next step is answered with that step's observations."""
    pool = env_batch("Point2DLargeEnv", 2, 2)  # row 0 here, row 1 in a worker
    o, ag, s = np.empty((2, 2), np.float32), np.empty((2, 2), np.float32), np.empty(2)
    pool.reset_all([0, 1], o, ag, np.empty((2, 2), np.float32))
    env = pool.local_env
    step = env.step

    def fails_once(action):
        monkeypatch.setattr(env, "step", step)
        raise RuntimeError("local env failed")

    monkeypatch.setattr(env, "step", fails_once)
    with pytest.raises(RuntimeError, match="local env failed"):
        pool.step_all(np.zeros((2, 2), np.float32), o, ag, s)
    pool.step_all(np.full((2, 2), 0.5, np.float32), o, ag, s)
    # the worker's row took both steps: zeros (in the failed call), then 0.5
    reference = make_env("Point2DLargeEnv")
    reference.reset(seed=1)
    reference.step(np.zeros(2, np.float32))
    expected = reference.step(np.full(2, 0.5, np.float32))[0]["observation"]
    np.testing.assert_array_equal(o[1], np.asarray(expected, np.float32))
    pool.close()
    reference.close()
