"""The compose cluster, run for real with Docker (marked `docker`; skipped where no engine
answers, as in CI).

It builds the image as `docker compose build` does (TORCH_INDEX_URL, TORCH_FIND_LINKS and
BHER_BUILD_NETWORK from the environment, as a user passes them), runs the attached
`docker compose up --scale actor=8` of deploy/ for a few FetchReach epochs and checks that it
returns by itself with status 0, the learner's metrics.csv in the `runs` volume, the 8 heads
that the 8 actor replicas found through Docker's DNS, and every container's clean exit; then
`docker compose down -v`. A second test kills containers mid-run (the replay, the learner, two
actors): `restart: on-failure` brings each back, the run ends with status 0, and the replay's
counters never go down. A third gives the learner a configuration it refuses: `up` returns
non-zero once the learner has been given up. Each run is its own compose project (`-p`), on
its own host port.

The router: eclipse/zenoh when that image is already on this machine (nothing is pulled), else
bher-router from the bher image (docker-compose.bher-router.yml); BHER_TEST_ROUTER=zenohd|bher
chooses. BHER_TEST_EPOCHS sets the epochs of the first test (default 3).
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
ZENOH_IMAGE = "eclipse/zenoh:1.10.2"
ACTORS = 8

pytestmark = pytest.mark.docker


def _docker(*args: str, timeout: float = 60.0, check: bool = False,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout,
                          check=check, env=env, stdin=subprocess.DEVNULL)


def _why_no_engine() -> str | None:
    if shutil.which("docker") is None:
        return "no docker client on PATH"
    try:
        info = _docker("info", "--format", "{{.ServerVersion}}", timeout=20)
    except subprocess.TimeoutExpired:
        return "no Docker engine answers (`docker info` timed out)"
    if info.returncode != 0 or not info.stdout.strip():
        return f"no Docker engine answers (`docker info`: {info.stderr.strip()[:200]})"
    try:
        compose = _docker("compose", "version", "--short", timeout=20)
    except subprocess.TimeoutExpired:
        return "`docker compose version` timed out"
    m = re.match(r"v?(\d+)\.(\d+)", compose.stdout.strip())
    if compose.returncode != 0 or not m:
        return "Docker Compose v2 (`docker compose`) is not installed"
    if (int(m.group(1)), int(m.group(2))) < (2, 20):
        return f"deploy/docker-compose.yml needs Docker Compose v2.20 or later, not {m.group(0)}"
    return None


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Cluster:
    """One compose project of deploy/, with its own name, port, run and variables."""

    project: str
    files: list[Path]
    variables: dict[str, str]
    log_dir: Path
    up_proc: subprocess.Popen | None = None
    figures: dict[str, object] = field(default_factory=dict)

    @property
    def env(self) -> dict[str, str]:
        return {**os.environ, **self.variables}

    def compose(self, *args: str, timeout: float = 120.0,
                check: bool = True) -> subprocess.CompletedProcess:
        argv = ["compose", "-p", self.project]
        for f in self.files:
            argv += ["-f", str(f)]
        r = _docker(*argv, *args, timeout=timeout, env=self.env)
        if check and r.returncode != 0:
            raise AssertionError(f"docker compose {' '.join(args)}: rc {r.returncode}\n"
                                 f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
        return r

    def build(self) -> float:
        start = time.monotonic()
        r = self.compose("build", timeout=1800, check=False)
        (self.log_dir / "build.log").write_text(r.stdout + r.stderr)
        assert r.returncode == 0, f"the image did not build:\n{(r.stdout + r.stderr)[-4000:]}"
        # built once: one service builds bher:latest
        out = r.stdout + r.stderr
        assert len(re.findall(r"naming to docker\.io/library/bher:latest|Successfully tagged "
                              r"bher:latest", out)) == 1, out[-3000:]
        return time.monotonic() - start

    def up(self, *args: str) -> subprocess.Popen:
        """The attached `docker compose up` a user types, in the background."""
        argv = ["docker", "compose", "-p", self.project]
        for f in self.files:
            argv += ["-f", str(f)]
        with (self.log_dir / "up.log").open("w") as fh:
            self.up_proc = subprocess.Popen([*argv, "up", *args], stdout=fh,
                                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                            env=self.env, cwd=DEPLOY)
        return self.up_proc

    def up_log(self) -> str:
        path = self.log_dir / "up.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def wait_up(self, timeout: float) -> int:
        assert self.up_proc is not None
        try:
            return self.up_proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"`docker compose up` still runs after {timeout:.0f} s\n"
                                 f"{self.up_log()[-4000:]}") from None

    def containers(self) -> list[dict]:
        r = self.compose("ps", "-a", "--format", "json", timeout=60)
        text = r.stdout.strip()
        if not text:
            return []
        if text.startswith("["):
            return list(json.loads(text))
        return [json.loads(line) for line in text.splitlines() if line.strip()]

    def inspect(self, container: str) -> dict:
        r = _docker("inspect", container, timeout=30, check=True)
        return dict(json.loads(r.stdout)[0])

    def logs(self, service: str) -> str:
        return self.compose("logs", "--no-color", service, timeout=120).stdout

    def read_volume(self, path: str) -> str:
        r = _docker("run", "--rm", "--network", "none", "-v", f"{self.project}_runs:/runs:ro",
                    "--entrypoint", "cat", "bher:latest", path, timeout=120)
        assert r.returncode == 0, f"cat {path} in the runs volume: {r.stderr}"
        return r.stdout

    def down(self) -> None:
        if self.up_proc is not None and self.up_proc.poll() is None:
            self.up_proc.terminate()
            try:
                self.up_proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.up_proc.kill()
                self.up_proc.wait()
        self.compose("down", "-v", "--timeout", "20", "--remove-orphans", timeout=300,
                     check=False)


def _router_choice() -> str:
    choice = os.environ.get("BHER_TEST_ROUTER", "")
    if choice not in ("", "zenohd", "bher"):
        raise ValueError(f"BHER_TEST_ROUTER must be zenohd or bher, not {choice!r}")
    if choice:
        return choice
    have = _docker("image", "inspect", ZENOH_IMAGE, timeout=30).returncode == 0
    return "zenohd" if have else "bher"


@pytest.fixture
def cluster(tmp_path, request) -> Iterator[Cluster]:
    why = _why_no_engine()
    if why:
        pytest.skip(why)
    router = _router_choice()
    files = [DEPLOY / "docker-compose.yml"]
    if router == "bher":
        files.append(DEPLOY / "docker-compose.bher-router.yml")
    name = re.sub(r"[^a-z0-9]", "", request.node.name.lower())[:20]
    c = Cluster(project=f"bhert{os.getpid()}{name}", files=files, log_dir=tmp_path,
                variables={"BHER_ENV": "FetchReach", "BHER_HEADS": str(ACTORS),
                           "BHER_RUN": "docker-test", "BHER_TEST_ROLLOUTS": "2",
                           # published on loopback only
                           "BHER_ROUTER_PORT": f"127.0.0.1:{_free_port()}",
                           "BHER_PEER_ROUTERS": "[]"})
    c.figures["router"] = router
    try:
        yield c
    finally:
        c.down()
        left = _docker("ps", "-a", "-q", "--filter", f"label=com.docker.compose.project="
                       f"{c.project}", timeout=60).stdout.strip()
        volumes = _docker("volume", "ls", "-q", "--filter", f"name={c.project}_",
                          timeout=60).stdout.strip()
        print(f"\n{request.node.name}: {json.dumps(c.figures)}")
        assert not left and not volumes, f"left behind: {left} {volumes}"


def _metrics(cluster: Cluster) -> list[dict[str, str]]:
    text = cluster.read_volume(f"/runs/{cluster.variables['BHER_RUN']}/metrics.csv")
    return list(csv.DictReader(text.splitlines()))


def _heads_of_actors(cluster: Cluster) -> dict[str, set[int]]:
    """container -> the heads its bher-actor said it plays."""
    out: dict[str, set[int]] = {}
    for line in cluster.logs("actor").splitlines():
        m = re.match(r"^(\S+)\s+\|.*playing heads \[([\d, ]+)\]", line)
        if m:
            out.setdefault(m.group(1), set()).update(int(h) for h in m.group(2).split(","))
    return out


def test_compose_up_trains_and_returns_by_itself(cluster) -> None:
    epochs = int(os.environ.get("BHER_TEST_EPOCHS", "3"))
    cluster.variables["BHER_EPOCHS"] = str(epochs)
    cluster.figures["build_s"] = round(cluster.build(), 1)
    start = time.monotonic()
    cluster.up("--scale", f"actor={ACTORS}")
    rc = cluster.wait_up(timeout=300 + 600 * epochs)
    cluster.figures.update(up_s=round(time.monotonic() - start, 1), up_rc=rc, epochs=epochs)
    log = cluster.up_log()
    assert rc == 0, log[-5000:]
    assert "the epochs are trained and evaluated" in log, log[-3000:]
    rows = _metrics(cluster)
    assert [int(r["epoch"]) for r in rows] == list(range(1, epochs + 1)), rows
    for r in rows:
        assert int(r["updates"]) > 0 and int(r["env_steps"]) > 0, r
        success = float(r["success_rate"])
        assert not math.isnan(success) and 0.0 <= success <= 1.0, r
    cluster.figures["success"] = [float(r["success_rate"]) for r in rows]
    # the 8 replicas found 8 distinct heads, one each, through Docker's DNS
    heads = _heads_of_actors(cluster)
    assert len(heads) == ACTORS, heads
    assert sorted(h for hs in heads.values() for h in hs) == list(range(ACTORS)), heads
    found = re.findall(r"compose replica (\d+) of 8 heads: head (\d+)", cluster.logs("actor"))
    assert sorted(int(h) for _, h in found) == list(range(ACTORS)), found
    # every container exited by itself, cleanly (the zenohd router has no end of its own)
    states = {c["Name"]: (c["State"], c.get("ExitCode")) for c in cluster.containers()}
    for name, (state, code) in states.items():
        if cluster.figures["router"] == "zenohd" and "-router-" in name:
            continue
        assert state == "exited" and code == 0, states
    assert sum("-actor-" in n for n in states) == ACTORS, states


# -- faults ----------------------------------------------------------------------------------


class StatsWatcher:
    """Asks the replay for its counters through the published router port, every second."""

    def __init__(self, port: int, run: str) -> None:
        self.port, self.run = port, run
        self.samples: list[tuple[float, dict]] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)

    def __enter__(self) -> StatsWatcher:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=30)

    def _loop(self) -> None:
        from bher.common.bus import session as bus
        from bher.common.bus.codec import decode
        from bher.common.bus.keys import Keys

        session = None
        try:
            while not self.stop.is_set():
                if session is None:
                    try:
                        session = bus.open_session(bus.BusOptions(
                            mode="client", connect=[f"tcp/127.0.0.1:{self.port}"],
                            multicast=False, shm=False))
                    except Exception:
                        self.stop.wait(1.0)
                        continue
                try:
                    st = decode(bus.request(session, Keys(self.run).stats, None, timeout=2.0))
                    self.samples.append((time.monotonic(), st))
                except Exception:
                    pass
                self.stop.wait(1.0)
        finally:
            if session is not None:
                session.close()

    def latest(self) -> dict | None:
        return self.samples[-1][1] if self.samples else None

    def wait(self, pred, timeout: float, what: str, since: float = 0.0) -> dict:
        """The latest counters (asked after `since`) for which pred holds."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.samples and self.samples[-1][0] > since and pred(self.samples[-1][1]):
                return self.samples[-1][1]
            time.sleep(0.5)
        raise AssertionError(f"timed out waiting for {what}; last stats {self.latest()}")


def _crash(cluster: Cluster, container: str) -> int:
    """SIGKILL every process of the container but its init, as a crash or the OOM killer
    would: the bher process dies, tini exits 137 and the engine applies the restart policy.

    (`docker kill` would not do: the engine takes it for a manual stop and cancels the
    restart policy, so the container stays down.) Returns the restart count before."""
    count = int(cluster.inspect(container)["RestartCount"])
    _docker("exec", container, "python", "-c", "import os, signal; os.kill(-1, signal.SIGKILL)",
            timeout=60)
    return count


def _wait_restarted(cluster: Cluster, container: str, count: int, timeout: float) -> None:
    start = time.monotonic()
    while time.monotonic() - start < timeout:
        st = cluster.inspect(container)
        if int(st["RestartCount"]) > count and st["State"]["Running"]:
            return
        time.sleep(0.2)
    raise AssertionError(f"{container} did not come back in {timeout:.0f} s")


def test_killed_containers_come_back_and_no_acknowledged_episode_is_lost(cluster) -> None:
    epochs = int(os.environ.get("BHER_TEST_FAULT_EPOCHS", "5"))
    cluster.variables["BHER_EPOCHS"] = str(epochs)
    cluster.figures["build_s"] = round(cluster.build(), 1)
    run = cluster.variables["BHER_RUN"]
    port = int(cluster.variables["BHER_ROUTER_PORT"].rsplit(":", 1)[1])
    p = cluster.project
    start = time.monotonic()
    cluster.up("--scale", f"actor={ACTORS}")
    events: list[dict] = []
    with StatsWatcher(port, run) as stats:
        for group in (["replay"], ["learner"], ["actor-2", "actor-5"]):
            containers = [f"{p}-{name}-1" if "-" not in name else f"{p}-{name}"
                          for name in group]
            # mid-run: wait for more acknowledged episodes than at the last fault
            target = (stats.latest() or {}).get("inserted_episodes", 0) + 24
            before = stats.wait(lambda st, t=target: st["inserted_episodes"] >= t, 900,
                                f"{target} episodes before killing {group}")
            counts = {c: _crash(cluster, c) for c in containers}
            t_kill = time.monotonic()
            for c, n in counts.items():
                _wait_restarted(cluster, c, n, 180)
            event = {"killed": group, "t_s": round(t_kill - start, 1),
                     "acked_before": before["inserted_episodes"],
                     "stored_before": before["original_episodes"],
                     "running_again_s": round(time.monotonic() - t_kill, 1)}
            if group == ["replay"]:
                # the new replay answers, with every acknowledged episode back
                after = stats.wait(lambda st: st["restored_checkpoint_episodes"]
                                   + st["restored_log_episodes"] > 0, 300,
                                   "the restarted replay's counters", since=t_kill)
                event["answers_after_s"] = round(time.monotonic() - t_kill, 1)
                event["restored"] = (after["restored_checkpoint_episodes"]
                                     + after["restored_log_episodes"])
            else:
                after = stats.wait(lambda st: True, 60, "the replay's counters",
                                   since=time.monotonic())
            event.update(acked_after=after["inserted_episodes"],
                         stored_after=after["original_episodes"])
            assert after["inserted_episodes"] >= before["inserted_episodes"], event
            assert after["original_episodes"] >= before["original_episodes"], event
            events.append(event)
        rc = cluster.wait_up(timeout=300 + 600 * epochs)
    cluster.figures.update(up_s=round(time.monotonic() - start, 1), up_rc=rc, epochs=epochs,
                           faults=events)
    assert rc == 0, cluster.up_log()[-5000:]
    # the counters never went down, over the whole run (a restarted replay restores them)
    series = [st["inserted_episodes"] for _, st in stats.samples]
    assert series == sorted(series), series
    final = stats.samples[-1][1]
    cluster.figures.update(final_acked=final["inserted_episodes"],
                           final_stored=final["original_episodes"],
                           duplicates=final["duplicate_inserts"])
    rows = _metrics(cluster)
    assert [int(r["epoch"]) for r in rows] == list(range(1, epochs + 1)), rows
    cluster.figures["success"] = [float(r["success_rate"]) for r in rows]
    restarts = {c["Name"].removeprefix(p + "-"): int(cluster.inspect(c["Name"])["RestartCount"])
                for c in cluster.containers()}
    cluster.figures["restarts"] = {k: v for k, v in restarts.items() if v}
    for e in events:
        for name in e["killed"]:
            assert restarts[name if "-" in name else f"{name}-1"] >= 1, restarts


def test_compose_up_returns_non_zero_when_the_learner_fails(cluster) -> None:
    """A learner that cannot run (here: it refuses 0 epochs, exit 2) is restarted three times
    (`restart: on-failure:3`), then given up, and the attached `up` returns non-zero."""
    cluster.variables["BHER_EPOCHS"] = "0"
    cluster.figures["build_s"] = round(cluster.build(), 1)
    start = time.monotonic()
    cluster.up("learner", "end")  # and the router, its dependency
    rc = cluster.wait_up(timeout=900)
    cluster.figures.update(up_s=round(time.monotonic() - start, 1), up_rc=rc)
    log = cluster.up_log()
    assert rc != 0, log[-3000:]
    assert "service \"learner\" didn't complete successfully: exit 2" in log, log[-3000:]
    assert "the epochs are trained and evaluated" not in log
    learner = cluster.inspect(f"{cluster.project}-learner-1")
    cluster.figures["learner_restarts"] = int(learner["RestartCount"])
    assert learner["State"]["Status"] == "exited" and learner["State"]["ExitCode"] == 2
    assert int(learner["RestartCount"]) == 3, learner["RestartCount"]
    assert cluster.inspect(f"{cluster.project}-end-1")["State"]["Status"] == "created"
