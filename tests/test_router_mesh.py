"""bher-router as zenohd's compose service uses it: a configuration file, `--connect` to
another router (a mesh), zenohd's `--cfg KEY:VALUE`, and `--exit-with-run`, which lets
`docker compose up` return at the end of a run.

The mesh test runs two bher-router processes on loopback, router B joined to router A, a real
bher-replay behind A, and clients on each: an insert sent through B reaches the replay behind
A, and the replay's counters, asked through A, show it.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from helpers import LoggedProcs, stop_processes, wait_for

from bher.app import router as router_main
from bher.common.bus import session as bus
from bher.common.bus.codec import decode
from bher.common.bus.keys import Keys
from bher.common.bus.messages import encode_control, encode_insert
from bher.common.envs.registry import make_env
from bher.common.types import Episodes

ROOT = Path(__file__).resolve().parents[1]
RUN = "mesh"
T = 50  # Point2DLargeEnv's episode length


class Procs(LoggedProcs):
    def start(self, name: str, module: str, *args: str) -> subprocess.Popen:
        with (self.log_dir / f"{name}.log").open("w") as fh:
            self.procs[name] = subprocess.Popen(
                [sys.executable, "-m", module, *args], stdout=fh, stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL, cwd=self.log_dir)
        return self.procs[name]


@pytest.fixture
def procs(tmp_path) -> Iterator[Procs]:
    p = Procs(tmp_path)
    try:
        yield p
    finally:
        stop_processes(p.procs.values(), 15.0)


def _client(endpoint: str) -> zenoh.Session:
    return bus.open_session(bus.BusOptions(mode="client", connect=[endpoint], multicast=False,
                                           shm=False))


def _episodes(n: int) -> Episodes:
    env = make_env("Point2DLargeEnv")
    rng = np.random.default_rng(0)
    o, g, a = env.observation_dim, env.goal_dim, env.action_dim
    return Episodes(
        o=rng.uniform(-4, 4, (n, T + 1, o)).astype(np.float32),
        ag=rng.uniform(-4, 4, (n, T + 1, g)).astype(np.float32),
        g=np.repeat(rng.uniform(-4, 4, (n, 1, g)), T, axis=1).astype(np.float32),
        u=rng.uniform(-1, 1, (n, T, a)).astype(np.float32),
        success=np.zeros(n, np.float32))


def _stats(session: zenoh.Session) -> dict | None:
    try:
        return decode(bus.request(session, Keys(RUN).stats, None, timeout=2.0))
    except bus.NoReply:
        return None


def test_an_insert_through_one_router_reaches_the_replay_behind_the_other(procs) -> None:
    a, b = bus.free_tcp_endpoint(), bus.free_tcp_endpoint()
    config = str(ROOT / "deploy" / "router.json5")
    # A: deploy/router.json5 with its listener on a free loopback port; B joins A
    procs.start("router-a", "bher.app.router", "-c", config, "--listen", a, "--no-shm")
    procs.wait_log("router-a", "routing on", 30)
    procs.start("router-b", "bher.app.router", "-c", config, "--listen", b,
                "--connect", a, "--no-shm")
    procs.wait_log("router-b", f'joining ["{a}"]', 30)
    procs.start("replay", "bher.replay.main", "--connect", a, "--no-multicast", "--no-shm",
                "--run", RUN, "--env", "Point2DLargeEnv", "--agent.heads", "2", "--no-persist")
    with _client(a) as on_a, _client(b) as on_b:
        # the replay's stats queryable, declared behind A, answers a client of B
        before = wait_for(lambda: _stats(on_b), 90, f"the replay's stats through B\n"
                                                    f"{procs.logs()}")
        assert before["inserted_episodes"] == 0, before
        ack = decode(bus.request(on_b, Keys(RUN).insert("h0"),
                                 encode_insert("h0", "i1", 0, [0, 1], _episodes(2), 0),
                                 timeout=30.0))
        assert ack["type"] == "insert_ok" and ack["stored"] == 2, ack
        after = _stats(on_a)
        assert after is not None, procs.logs()
        assert after["inserted_episodes"] == 2 and after["inserts_by_actor"] == {"h0": 2}, after
        # and the other way: a publication from a client of A reaches a subscriber on B
        got: list[bytes] = []
        sub = on_b.declare_subscriber(f"bher/{RUN}/probe", lambda s: got.append(
            bytes(s.payload.to_bytes())))
        try:
            wait_for(lambda: (on_a.put(f"bher/{RUN}/probe", b"x",
                                       congestion_control=bus.BLOCK), got)[1], 10,
                     "a put through A on B's subscriber")
        finally:
            sub.undeclare()
    assert procs.procs["router-a"].poll() is None and procs.procs["router-b"].poll() is None


def test_without_connect_the_routers_do_not_meet(procs) -> None:
    """The control for the test above: two routers that do not join carry nothing between
    their clients (no multicast scouting in deploy/router.json5)."""
    a, b = bus.free_tcp_endpoint(), bus.free_tcp_endpoint()
    config = str(ROOT / "deploy" / "router.json5")
    procs.start("router-a", "bher.app.router", "-c", config, "--listen", a, "--no-shm")
    procs.start("router-b", "bher.app.router", "-c", config, "--listen", b, "--no-shm")
    procs.wait_log("router-a", "routing on", 30)
    procs.wait_log("router-b", "joining []", 30)
    with _client(a) as on_a, _client(b) as on_b:
        got: list[bytes] = []
        sub = on_b.declare_subscriber(f"bher/{RUN}/probe", lambda s: got.append(b"1"))
        try:
            for _ in range(10):
                on_a.put(f"bher/{RUN}/probe", b"x", congestion_control=bus.BLOCK)
                time.sleep(0.1)
            time.sleep(0.5)
            assert not got
        finally:
            sub.undeclare()


def test_cfg_as_zenohd_and_connect_give_the_same_peers() -> None:
    peer = "tcp/192.0.2.1:7447"
    config = str(ROOT / "deploy" / "router.json5")
    as_zenohd = router_main.make_config(router_main.parse_args(
        ["-c", config, f'--cfg=connect/endpoints:["{peer}"]']))
    as_option = router_main.make_config(router_main.parse_args(["-c", config,
                                                                "--connect", peer]))
    plain = router_main.make_config(router_main.parse_args(["-c", config]))
    for cfg in (as_zenohd, as_option):
        assert cfg.get_json("connect/endpoints") == f'["{peer}"]'
        assert cfg.get_json("listen/endpoints") == '["tcp/0.0.0.0:7447"]'
        assert cfg.get_json("mode") == '"router"'
    assert plain.get_json("connect/endpoints") == "[]"
    # compose's default BHER_PEER_ROUTERS
    empty = router_main.make_config(router_main.parse_args(
        ["-c", config, "--cfg=connect/endpoints:[]"]))
    assert empty.get_json("connect/endpoints") == "[]"


@pytest.mark.parametrize("argv, message", [
    (["--cfg", "connect/endpoints"], "KEY:VALUE"),
    (["--exit-with-run", "a/b"], "--exit-with-run"),
    (["--linger", "-1"], "between 0 and 3600"),
    (["--linger", "soon"], "not a number"),
])
def test_bad_options_are_refused_with_a_reason(argv, message, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        router_main.parse_args(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_a_bad_value_or_endpoint_is_a_clear_error_at_start(capsys) -> None:
    assert router_main.main(["--cfg", "connect/endpoints:[oops", "--listen",
                             bus.free_tcp_endpoint()]) == 2
    assert "cannot start: --cfg connect/endpoints:[oops" in capsys.readouterr().err
    assert router_main.main(["--connect", "nowhere", "--listen", bus.free_tcp_endpoint()]) == 2
    assert "cannot start" in capsys.readouterr().err


def test_exit_with_run_ends_the_router_at_the_runs_stop(procs) -> None:
    a = bus.free_tcp_endpoint()
    router = procs.start("router", "bher.app.router", "--listen", a, "--no-shm",
                         "--exit-with-run", RUN, "--linger", "0.5")
    procs.wait_log("router", "routing on", 30)
    with _client(a) as s:
        # another run's stop, and a bad control message, leave it routing
        s.put(Keys("other").control, encode_control("stop"), congestion_control=bus.BLOCK)
        s.put(Keys(RUN).control, b"\x00garbage", congestion_control=bus.BLOCK)
        time.sleep(1.0)
        assert router.poll() is None, procs.logs()
        s.put(Keys(RUN).control, encode_control("stop"), congestion_control=bus.BLOCK)
        assert router.wait(timeout=20) == 0, procs.logs()
    log = procs.log("router")
    assert f"run {RUN} is over" in log and "ignored a bad control message" in log, log
