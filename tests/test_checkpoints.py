"""Checkpoints load without unpickling code, and a damaged one is a clear error, not a crash."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from bher.app.trainer import SyncTrainer
from bher.common.bus.keys import Keys
from bher.common.config.settings import AgentConfig, build_config, with_derived
from bher.common.envs.registry import make_env
from bher.common.types import EnvSpec
from bher.learner.checkpoint import load_checkpoint_file
from bher.learner.ddpg import MultiHeadDDPG
from bher.replay.service import ReplayService

SPEC = EnvSpec(obs_dim=3, goal_dim=2, act_dim=2, max_u=1.0, horizon=50)


def _good(path: Path) -> dict:
    agent = MultiHeadDDPG(SPEC, AgentConfig(heads=2, hidden=8), gamma=0.98)
    agent.o_stats.update(np.random.default_rng(0).normal(size=(10, 3)))
    state = {"agent": agent.state_dict(), "spec": SPEC._asdict()}
    torch.save(state, path)
    return state


class _Evil:
    def __reduce__(self):  # what an unpickling load would run
        return (os.system, ("echo pwned",))


def test_agent_checkpoint_loads_weights_only_and_round_trips(tmp_path) -> None:
    state = _good(tmp_path / "c.pt")
    loaded = load_checkpoint_file(tmp_path / "c.pt")
    agent = MultiHeadDDPG(SPEC, AgentConfig(heads=2, hidden=8), gamma=0.98)
    agent.load_state_dict(loaded["agent"])
    np.testing.assert_array_equal(agent.o_stats.sum, state["agent"]["o_stats"]["sum"].numpy())


def test_sync_trainer_checkpoint_loads_weights_only(tmp_path) -> None:
    cfg = build_config("Point2DLargeEnv", overrides={
        "out": str(tmp_path / "run"), "epochs": 1, "n_test_rollouts": 1, "random_init": 0,
        "agent": {"heads": 2}})
    SyncTrainer(cfg, progress=False, verbose=False, tensorboard=False).run()
    state = load_checkpoint_file(tmp_path / "run" / "checkpoint.pt")
    assert state["agent"]["updates"] == cfg.n_batches


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty", "pickled code", "foreign"])
def test_damaged_checkpoint_is_a_clear_error(tmp_path, damage: str) -> None:
    path = tmp_path / "checkpoint.pt"
    _good(path)
    data = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        path.write_bytes(bytes(np.random.default_rng(1).integers(0, 256, 4096, np.uint8)))
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "pickled code":
        buf = io.BytesIO()
        torch.save({"agent": _Evil()}, buf)
        path.write_bytes(buf.getvalue())
    else:
        torch.save({"weights": torch.zeros(3)}, path)
    with pytest.raises(ValueError) as info:
        load_checkpoint_file(path)
    message = str(info.value)
    assert str(path) in message and "\n" not in message
    assert "move it away" in message or "not a bher checkpoint" in message


def test_learner_resume_from_a_damaged_checkpoint_exits_2_with_one_line(tmp_path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"PK\x03\x04 not really a zip file")
    proc = subprocess.run(
        [sys.executable, "-m", "bher.learner.main", "--env", "Point2DLargeEnv", "--out",
         str(run), "--resume", "--no-multicast", "--log-level", "ERROR"],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "checkpoint.pt" in lines[0] and "Traceback" not in proc.stderr


def test_damaged_replay_checkpoint_is_a_clear_error(tmp_path, client) -> None:
    env = make_env("Point2DLargeEnv")
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u, 50)
    cfg = with_derived(build_config("Point2DLargeEnv", overrides={"agent": {"heads": 2}}), 50)
    data = tmp_path / "replay"
    data.mkdir()
    (data / "replay.npz").write_bytes(b"PK\x03\x04" + bytes(100))
    with pytest.raises(ValueError, match="replay.npz"):
        ReplayService(cfg, spec, env.compute_reward, client(), Keys("t"), tolerance=1.0,
                      data_dir=data)


@pytest.mark.parametrize("content", ["random", "npy"])
def test_a_replay_checkpoint_that_is_no_checkpoint_is_named_so_never_with_unsafe_advice(
        tmp_path, content: str) -> None:
    """numpy takes bytes that are no .npy/.npz for a pickle and advises loading them unsafely;
    the replay says what the file is not, in its own words."""
    from bher.replay import snapshot
    from bher.replay.durability import Durability

    (tmp_path / "replay.npz").write_bytes(
        bytes(np.random.default_rng(2).integers(0, 256, 4096, np.uint8)) if content == "random"
        else b"")
    if content == "npy":
        np.save(tmp_path / "replay.npz.npy", np.zeros(3))
        (tmp_path / "replay.npz.npy").rename(tmp_path / "replay.npz")
    d = Durability(tmp_path)
    with pytest.raises(ValueError) as info:
        d.load_checkpoint()
    d.close()
    message = str(info.value)
    assert "replay.npz" in message and "pickle" not in message.lower()
    assert snapshot.NOT_A_CHECKPOINT in message and "\n" not in message


def test_replay_snapshot_round_trips_every_kind_of_array(tmp_path) -> None:
    """The checkpoint's own zip writer (1 MB writes, replay/snapshot.py) reads back with
    np.load as np.savez's did: 0-d, empty, bool, non-contiguous, and several chunks long."""
    import numpy as np

    from bher.replay import snapshot

    big = np.random.default_rng(0).normal(size=(3, (1 << 20) // 4 + 7)).astype(np.float32)
    state = {"core": {"zero_d": np.array(3.5), "empty": np.zeros((0, 3), np.float32),
                      "mask": np.array([True, False, True]),
                      "strided": np.arange(40, dtype=np.int64).reshape(5, 8)[:, ::3],
                      "big": big},
             "count": 7, "rng": {"state": 1}}
    snapshot.save(tmp_path / "replay.npz", state)
    back = snapshot.load(tmp_path / "replay.npz")
    for name, arr in state["core"].items():
        got = back["core"][name]
        assert got.shape == arr.shape and got.dtype == arr.dtype and np.array_equal(got, arr)
    assert back["count"] == 7 and back["rng"] == {"state": 1}
