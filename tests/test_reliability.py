"""Reliability: SIGKILL and restart of each component, no acknowledged episode lost, Ctrl-C."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import stop_processes, wait_for

from bher.common.bus import session as bus
from bher.common.bus.codec import decode
from bher.common.bus.keys import Keys
from bher.common.bus.messages import encode_insert, encode_sample_request
from bher.common.bus.shm import is_orphan, zenoh_segments
from bher.common.config.settings import build_config, with_derived
from bher.common.envs.registry import make_env
from bher.common.types import EnvSpec, Episodes
from bher.replay.service import ReplayService

PY = sys.executable
T = 50


def spawn(module: str, router: str, log: Path, run: str, *args: str) -> subprocess.Popen:
    cmd = [PY, "-m", module, "--connect", router, "--no-multicast", "--run", run,
           "--env", "Point2DLargeEnv", "--threads", "1", *args]
    return subprocess.Popen(cmd, stdout=log.open("a"), stderr=subprocess.STDOUT)


def stats(session, run: str) -> dict | None:
    try:
        return decode(bus.request(session, Keys(run).stats, None, timeout=3.0))
    except (bus.NoReply, bus.RemoteError):
        return None


def episodes(i: int) -> Episodes:
    rng = np.random.default_rng(i)
    return Episodes(o=rng.uniform(-4, 4, (2, T + 1, 2)).astype(np.float32),
                    ag=rng.uniform(-4, 4, (2, T + 1, 2)).astype(np.float32),
                    g=rng.uniform(-4, 4, (2, T, 2)).astype(np.float32),
                    u=rng.uniform(-1, 1, (2, T, 2)).astype(np.float32),
                    success=np.zeros(2, np.float32))


def assert_restores(data_dir: Path, session, acked: list[Episodes]) -> None:
    """A replay restored from `data_dir` holds in B_o exactly the acked episodes, in order."""
    env = make_env("Point2DLargeEnv")
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u, T)
    cfg = with_derived(build_config("Point2DLargeEnv", overrides={"agent": {"heads": 2}}), T)
    server = ReplayService(cfg, spec, env.compute_reward, session, Keys("restored"),
                           tolerance=1000.0, data_dir=data_dir)
    try:
        b = server.core.original
        slots = (b.next - b.size + np.arange(b.size)) % b.capacity  # oldest first
        for name in ("o", "ag", "g", "u"):
            np.testing.assert_array_equal(
                getattr(b, name)[slots], np.concatenate([getattr(ep, name) for ep in acked]),
                err_msg=f"stored episodes' {name} differ from the acked")
    finally:
        server.close()


@pytest.mark.slow
def test_replay_sigkill_loses_no_acknowledged_episode(tmp_path, router, client) -> None:
    s, run = client(), "durable"
    args = ("--data-dir", str(tmp_path / "data"), "--checkpoint-every", "1.5", "--tolerance",
            "1000", "--agent.heads", "2")
    replay = spawn("bher.replay.main", router, tmp_path / "replay.log", run, *args)
    acked: list[Episodes] = []
    try:
        wait_for(lambda: stats(s, run), 60, "the replay")
        for i in range(24):
            ep = episodes(i)
            reply = decode(bus.request(s, Keys(run).insert("t"),
                                       encode_insert("t", "x", i, [0, 1], ep, 0), 10.0))
            assert reply["type"] == "insert_ok", reply
            acked.append(ep)
            if i == 11:
                time.sleep(2.0)  # a checkpoint happens here; the rest lives only in the log
        for _ in range(5):  # the sample count must survive the crash as well
            reply = decode(bus.request(s, Keys(run).sample,
                                       encode_sample_request("t", 2, 8), 10.0))
            assert reply["type"] == "batch", reply
        replay.send_signal(signal.SIGKILL)
        replay.wait()
        # the data directory as the crash left it, restored here: what it holds
        shutil.copytree(tmp_path / "data", tmp_path / "crashed")
        assert_restores(tmp_path / "crashed", client(), acked)
        replay = spawn("bher.replay.main", router, tmp_path / "replay.log", run, *args)
        st = wait_for(lambda: stats(s, run), 60, "the restarted replay")
        assert st["original_episodes"] == 48 and st["inserted_episodes"] == 48
        assert st["sampled_batches"] == 5
        assert st["restored_checkpoint_episodes"] >= 24 and st["restored_log_episodes"] > 0
        # a resend of an acknowledged insert is recognised after the restart too
        again = decode(bus.request(s, Keys(run).insert("t"),
                                   encode_insert("t", "x", 23, [0, 1], acked[-1], 0), 10.0))
        assert again["duplicate"] is True
    finally:
        stop_processes([replay])


@pytest.mark.slow
def test_each_component_killed_and_restarted_training_goes_on(tmp_path, router, client) -> None:
    s, run = client(), "crashy"
    # enough epochs that training outlasts the kills: at 70 updates/s a 12-epoch run (60
    # updates) could finish within 0.3 s of the replay's return, before the test looked
    epochs = 40
    cfg = ("--agent.heads", "2", "--epochs", str(epochs), "--n-test-rollouts", "1")
    out = tmp_path / "run"
    replay_args = ("--data-dir", str(tmp_path / "data"), *cfg)
    learner_args = ("--out", str(out), "--no-tensorboard", "--checkpoint-every", "5", *cfg)
    procs = {
        "replay": spawn("bher.replay.main", router, tmp_path / "replay.log", run, *replay_args),
        "learner": spawn("bher.learner.main", router, tmp_path / "learner.log", run,
                         *learner_args),
        "actor": spawn("bher.actor.main", router, tmp_path / "actor.log", run, "--head",
                       "0-1", *cfg),
        "eval": spawn("bher.actor.main", router, tmp_path / "eval.log", run, "--eval",
                      "--out", str(out), *cfg),
    }
    try:
        def sampled() -> int:
            st = stats(s, run)
            return st["sampled_batches"] if st else -1

        wait_for(lambda: sampled() >= 10, 120, "training")
        # an actor dies; another takes its heads
        procs["actor"].send_signal(signal.SIGKILL)
        procs["actor"].wait()
        procs["actor"] = spawn("bher.actor.main", router, tmp_path / "actor2.log", run,
                               "--head", "0-1", *cfg)
        mark = sampled()
        wait_for(lambda: sampled() >= mark + 10, 120, "training after the actor's restart")
        # the replay dies: the others wait for it and say so
        procs["replay"].send_signal(signal.SIGKILL)
        procs["replay"].wait()
        time.sleep(4)
        assert all(procs[n].poll() is None for n in ("learner", "actor", "eval"))
        assert "waiting for the replay" in (tmp_path / "learner.log").read_text()
        procs["replay"] = spawn("bher.replay.main", router, tmp_path / "replay.log", run,
                                *replay_args)
        mark = wait_for(lambda: sampled() if sampled() >= 0 else None, 60, "the replay back")
        wait_for(lambda: sampled() >= mark + 10, 120, "training after the replay's restart")
        # the learner dies and resumes from its checkpoint
        ckpt = wait_for(lambda: (out / "checkpoint.pt").exists(), 60, "a checkpoint")
        assert ckpt
        procs["learner"].send_signal(signal.SIGKILL)
        procs["learner"].wait()
        import torch

        saved = torch.load(out / "checkpoint.pt", weights_only=True)
        procs["learner"] = spawn("bher.learner.main", router, tmp_path / "learner.log", run,
                                 *learner_args, "--resume")
        assert procs["learner"].wait(timeout=150) == 0
        # the evaluator plays the epochs it still holds once training is over, then exits
        assert procs["eval"].wait(timeout=150) == 0
        log = (tmp_path / "learner.log").read_text()
        assert f"version {saved['version']}" in log.split("resumed from", 1)[1].splitlines()[0]
        assert saved["version"] > 0
        final = torch.load(out / "checkpoint.pt", weights_only=True)
        assert final["version"] == epochs and final["epoch"] == epochs
        rows = [int(line.split(",")[0]) for line in
                (out / "metrics.csv").read_text().splitlines()[1:]]
        assert rows == sorted(set(rows)) and rows[-1] == epochs, rows  # continued, once each
        # every row has the evaluation of its epoch's weights by the learner process that
        # wrote it: those of the epochs the restart trained again are the resumed one's
        rates = [line.split(",")[3] for line in
                 (out / "metrics.csv").read_text().splitlines()[1:]]
        assert "" not in rates and "nan" not in [r.lower() for r in rates], rates
    finally:
        stop_processes(list(procs.values()))


@pytest.mark.slow
def test_ctrl_c_stops_everything_leaves_a_checkpoint_and_no_orphans(tmp_path) -> None:
    out = tmp_path / "run"
    before = zenoh_segments()
    proc = subprocess.Popen([PY, "-m", "bher.app.cli", "run", "--env", "Point2DLargeEnv",
                             "--epochs", "200", "--out", str(out), "--no-progress"],
                            stdout=(tmp_path / "run.log").open("w"), stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: (out / "metrics.csv").exists() and
                 len((out / "metrics.csv").read_text().splitlines()) >= 3, 180, "two epochs")
        proc.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        assert proc.wait(timeout=30) == 130
        assert time.monotonic() - t0 < 15, "Ctrl-C took too long"
    finally:
        if proc.poll() is None:
            proc.kill()
    assert (out / "checkpoint.pt").exists() and (out / "replay" / "replay.npz").exists()
    left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout
    assert not left.strip(), f"processes left: {left}"
    orphans = [p for p in zenoh_segments() - before if is_orphan(p)]
    assert not orphans, f"shared-memory segments left: {orphans}"


@pytest.mark.slow
def test_a_run_frozen_past_zenoh_s_lease_goes_on(tmp_path) -> None:
    """Every process of a run (the launcher and its router included) frozen with SIGSTOP for
    longer than Zenoh's session lease (10 s), twice: the sessions are dropped and opened again,
    and training and evaluation go on. (A Reacher run at 16609aa frozen ~90 s twice stalled:
    docs/operations.md.)"""
    out = tmp_path / "run"
    proc = subprocess.Popen([PY, "-m", "bher.app.cli", "run", "--env", "Point2DLargeEnv",
                             "--epochs", "400", "--out", str(out), "--no-progress"],
                            stdout=(tmp_path / "run.log").open("w"), stderr=subprocess.STDOUT)

    def rows(name: str) -> int:
        path = out / name
        return max(0, len(path.read_text().splitlines()) - 1) if path.exists() else 0

    try:
        wait_for(lambda: rows("evaluations.csv") >= 2, 180, "two evaluated epochs")
        for _ in range(2):
            tree = _run_tree(out)
            for pid in tree:
                subprocess.run(["kill", "-STOP", str(pid)])
            time.sleep(15.0)
            for pid in tree:
                subprocess.run(["kill", "-CONT", str(pid)])
            trained, evaluated = rows("learner.csv"), rows("evaluations.csv")
            wait_for(lambda t=trained, e=evaluated: rows("learner.csv") >= t + 3
                     and rows("evaluations.csv") >= e + 3, 180,
                     f"training after the freeze\n{(tmp_path / 'run.log').read_text()[-3000:]}")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in _run_tree(out):
            subprocess.run(["kill", "-CONT", str(pid)])
            subprocess.run(["kill", "-9", str(pid)])


def _run_tree(out: Path) -> list[int]:
    """Pids of the processes working for the run in `out` (launcher and children)."""
    found = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout
    return [int(p) for p in found.split()]


@pytest.mark.slow
@pytest.mark.parametrize("victim", ["bher run", "launcher"])
def test_kill_9_of_bher_run_or_its_launcher_leaves_no_process(tmp_path, victim: str) -> None:
    """Children notice that the process above them is gone and stop cleanly, checkpointing,
    and the Zenoh shared-memory segments of the run are removed once they all have exited."""
    out = tmp_path / "run"
    before = zenoh_segments()
    proc = subprocess.Popen([PY, "-m", "bher.app.cli", "run", "--env", "Point2DLargeEnv",
                             "--epochs", "200", "--out", str(out), "--no-progress"],
                            stdout=(tmp_path / "run.log").open("w"), stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: (out / "metrics.csv").exists() and
                 len((out / "metrics.csv").read_text().splitlines()) >= 2, 180, "an epoch")
        if victim == "bher run":
            proc.kill()
        else:
            launcher = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True,
                                      text=True).stdout.split()
            assert len(launcher) == 1
            subprocess.run(["kill", "-9", launcher[0]], check=True)
        wait_for(lambda: not _run_tree(out), 30, "every process of the run to stop")
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in _run_tree(out):
            subprocess.run(["kill", "-9", str(pid)])
    assert (out / "checkpoint.pt").exists() and (out / "replay" / "replay.npz").exists()

    def orphans() -> list:
        return [p for p in zenoh_segments() - before if is_orphan(p)]

    try:  # the last process out removes them; a few seconds after the run tree is gone
        wait_for(lambda: not orphans(), 20, "the run's shared-memory segments to go")
    except AssertionError:
        raise AssertionError(f"shared-memory segments left: {orphans()}") from None


def test_a_query_nobody_answers_in_time_is_no_reply_not_a_refusal(client) -> None:
    """Zenoh 1.10 ends a query whose timeout passes with an error reply of its own
    (b"Timeout"): that is no reply (the actor resends, the learner waits), never RemoteError,
    which would make the actor drop its episodes and the learner exit as if refused."""
    server, asker = client(), client()
    held: list = []
    queryable = server.declare_queryable("t/held", held.append)  # takes it, never answers
    try:
        time.sleep(0.3)
        t0 = time.monotonic()
        with pytest.raises(bus.NoReply):
            bus.request(asker, "t/held", b"x", timeout=1.0)
        assert held and time.monotonic() - t0 >= 0.9
    finally:
        queryable.undeclare()


def test_actors_send_their_episodes_through_the_socket_even_with_shared_memory_on(
        monkeypatch) -> None:
    """Each session that sends through Zenoh's shared memory makes a 16 MiB pool that every
    receiver maps: at 256 actors the replay held 3 GB of them and stored 40 episodes/s instead
    of 830 (docs/scaling.md). The actor process turns it off for its own messages only."""
    from bher.actor import main as actor_main
    from bher.common import process

    key = "transport/shared_memory/transport_optimization/enabled"
    assert bus.make_config(bus.BusOptions(shm_send=False)).get_json(key) == "false"
    assert bus.make_config(bus.BusOptions()).get_json(key) == "true"  # Zenoh's default
    opened: list[bus.BusOptions] = []

    def refuse(opts: bus.BusOptions):
        opened.append(opts)
        raise RuntimeError("no session in this test")

    monkeypatch.setattr(process.bus, "open_session", refuse)
    monkeypatch.setattr(process, "watch_parent", lambda: None)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        assert actor_main.main(["--env", "Point2DLargeEnv", "--head", "0"]) == 2
    finally:  # run_process installs its own
        for s, h in handlers.items():
            signal.signal(s, h)
    assert opened and opened[0].shm_send is False and opened[0].shm is None
