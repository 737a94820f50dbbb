"""The secured router (deploy/router-secure.json5): TLS, a user and password per role, and
access control, enforced by a Python Zenoh router (bher-router) as zenohd would.

Certificates and passwords are made here by deploy/gen-certs.sh; the router configuration is
adapted in a temporary folder (certificate paths, a free loopback port). The cluster runs the
commands of docker-compose.secure.yml as written. While it trains, clients without credentials
cannot connect at all, and credentialed clients of the wrong role cannot publish weights, insert
episodes, sample, fake the evaluator's results, stop the run or stand in for the learner or the
replay: their messages are dropped by the router (a denied query gets no reply). The run ends
with every epoch trained and evaluated.
"""

from __future__ import annotations

import math
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from test_deploy import (
    DEPLOY,
    ROOT,
    SHORT,
    Processes,
    clean_env,
    compose_local,
    local_argv,
    map_paths,
    stop_actors,
)

from bher.common.bus import session as bus
from bher.common.bus.codec import decode
from bher.common.bus.messages import (
    encode_control,
    encode_insert,
    encode_metrics,
    encode_sample_request,
    encode_weights,
)
from bher.common.config.settings import build_config
from bher.common.envs.registry import make_env
from bher.common.metrics import read_metrics
from bher.common.nets.policy import Policy
from bher.common.types import EnvSpec, Episodes

ROLES = ("learner", "replay", "actor", "evaluator", "monitor", "host")
FORGED_VERSION = 10**9
FAKE_SUCCESS = 0.987654
EPOCHS = 15  # long enough (~9 s here) for the attacks (~3 s) to happen while it trains


def replay_stats(monitor: zenoh.Session, root: str) -> dict | None:
    try:
        return decode(bus.request(monitor, f"{root}/replay/stats", None, timeout=2.0))
    except (bus.NoReply, bus.RemoteError):
        return None


def wait_until_training(monitor: zenoh.Session, root: str, processes: Processes,
                        timeout: float = 120.0) -> None:
    """Until the replay (asked as the monitor) has served a minibatch: the run trains."""
    end = time.monotonic() + timeout
    while not ((st := replay_stats(monitor, root)) and st["sampled_batches"] >= 1):
        assert time.monotonic() < end and processes.procs["learner"].poll() is None, \
            processes.logs()
        time.sleep(0.3)


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    if shutil.which("openssl") is None or shutil.which("bash") is None:
        pytest.skip("deploy/gen-certs.sh needs bash and openssl")
    out = tmp_path_factory.mktemp("certs")
    subprocess.run(["bash", str(DEPLOY / "gen-certs.sh"), str(out)], check=True,
                   capture_output=True, timeout=120)
    return out


def passwords(certs: Path) -> dict[str, str]:
    creds = dict(line.split(":", 1) for line in (certs / "credentials.txt").read_text().split())
    env = compose_local.read_dotenv(certs / "secure.env")
    assert set(creds) == set(ROLES)
    assert all(env[f"BHER_PASSWORD_{role.upper()}"] == pw for role, pw in creds.items())
    return creds


def adapt(src: Path, dst: Path, replacements: dict[str, str]) -> Path:
    text = src.read_text()
    for old, new in replacements.items():
        assert old in text, f"{src.name} has no {old!r} to adapt"
        text = text.replace(old, new)
    dst.write_text(text)
    return dst


class Secure:
    """The adapted configurations and sessions of any user against the secured router."""

    def __init__(self, tmp: Path, certs: Path) -> None:
        self.endpoint = bus.free_tcp_endpoint().replace("tcp/", "tls/")
        self.router_config = adapt(DEPLOY / "router-secure.json5", tmp / "router-secure.json5", {
            "/etc/zenoh/certs/": f"{certs}/",
            "/etc/zenoh/credentials.txt": str(certs / "credentials.txt"),
            "tls/0.0.0.0:7447": self.endpoint,
        })
        self.client_config = adapt(DEPLOY / "client-tls.json5", tmp / "client-tls.json5", {
            "/etc/bher/certs/ca.pem": str(certs / "ca.pem")})
        self.passwords = passwords(certs)
        self.sessions: list[zenoh.Session] = []

    def options(self, user: str | None, password: str | None = None,
                endpoint: str | None = None, tls: bool = True) -> bus.BusOptions:
        if user is not None and password is None:
            password = self.passwords[user]
        return bus.BusOptions(mode="client", connect=[endpoint or self.endpoint],
                              config_file=str(self.client_config) if tls else None,
                              multicast=False, user=user, password=password)

    def session(self, user: str) -> zenoh.Session:
        s = bus.open_session(self.options(user))
        self.sessions.append(s)
        return s

    def close(self) -> None:
        for s in self.sessions:
            s.close()


@pytest.fixture
def secure(tmp_path, certs):
    sec = Secure(tmp_path, certs)
    try:
        yield sec
    finally:
        sec.close()


def start_router(processes: Processes, secure: Secure) -> None:
    processes.start("router", local_argv(["bher-router", "--config", str(secure.router_config)]),
                    env=clean_env(), cwd=ROOT)
    end = time.monotonic() + 30
    while "routing on" not in processes.log("router"):
        assert processes.procs["router"].poll() is None and time.monotonic() < end, \
            processes.logs()
        time.sleep(0.1)


def test_without_credentials_or_tls_nobody_connects(secure, processes) -> None:
    start_router(processes, secure)
    refused = {
        "no credentials": secure.options(None),
        "a wrong password": secure.options("actor", "not-the-password"),
        "an unknown user": secure.options("mallory", "secret"),
        "another role's password": secure.options("learner", secure.passwords["actor"]),
        "plain TCP to the TLS port": secure.options("actor", endpoint=secure.endpoint.replace(
            "tls/", "tcp/"), tls=False),
        "TLS without the CA": secure.options("actor", tls=False),
    }
    for why, opts in refused.items():
        with pytest.raises(zenoh.ZError):
            bus.open_session(opts).close()
            pytest.fail(f"a client with {why} connected")
    secure.session("actor")  # the right ones do


def _episodes(spec: EnvSpec, n: int) -> Episodes:
    t = spec.horizon
    return Episodes(o=np.zeros((n, t + 1, spec.obs_dim), np.float32),
                    ag=np.zeros((n, t + 1, spec.goal_dim), np.float32),
                    g=np.zeros((n, t, spec.goal_dim), np.float32),
                    u=np.zeros((n, t, spec.act_dim), np.float32),
                    success=np.ones(n, np.float32))


def _get(session: zenoh.Session, key: str, payload: bytes | None = None,
         timeout: float = 1.5):
    """Start a query; its replies are collected later (denied ones wait out the timeout)."""
    return session.get(key, payload=zenoh.ZBytes(payload) if payload is not None else None,
                       timeout=timeout, congestion_control=bus.BLOCK)


def _replies(handler) -> list[tuple[bool, bytes]]:
    return [(r.ok is not None, bytes((r.ok or r.err).payload.to_bytes())) for r in handler]


@pytest.mark.slow
@pytest.mark.parametrize("publish_process", [False, True], ids=["thread", "process"])
def test_wrong_roles_cannot_insert_publish_or_sample_and_training_goes_on(
        tmp_path, secure, processes, publish_process) -> None:
    """With `--publish-process` the learner's child publishes and answers under the learner's
    own login, with the same rules."""
    start_router(processes, secure)
    run = SHORT["BHER_RUN"]
    root = f"bher/{run}"
    variables = {**SHORT, "BHER_EPOCHS": str(EPOCHS),
                 **{f"BHER_PASSWORD_{r.upper()}": pw for r, pw in secure.passwords.items()}}
    project = compose_local.load([DEPLOY / "docker-compose.yml",
                                  DEPLOY / "docker-compose.secure.yml"], variables)
    services = project["services"]
    volume_root = tmp_path / "volumes"
    (volume_root / "runs").mkdir(parents=True)
    mounts = {"/runs": volume_root / "runs", "/etc/bher/client-tls.json5": secure.client_config}
    k = int(SHORT["BHER_HEADS"])
    runs = [(n, services[n], {}) for n in ("replay", "learner", "evaluator")]
    runs += [(f"actor-{h}", services["actor"], {"BHER_HEAD": str(h)}) for h in range(k)]

    # observers with the right credentials: what an actor receives as weights, what the
    # learner's and an operator's subscriptions see as evaluations
    versions: list[int] = []
    evals: list[float] = []
    watcher, monitor = secure.session("actor"), secure.session("monitor")
    watch = watcher.declare_subscriber(f"{root}/weights/policy", lambda s: versions.append(
        int(decode(bytes(s.payload.to_bytes()), "weights")["version"])))

    def on_metrics(sample: zenoh.Sample) -> None:
        msg = decode(bytes(sample.payload.to_bytes()), "metrics")
        if msg["who"] == "evaluator":
            evals.append(float(msg["values"]["success_rate"]))

    mon = monitor.declare_subscriber(f"{root}/metrics/*", on_metrics)

    for name, svc, extra in runs:
        cmd = [secure.endpoint if a == "tls/router:7447" else a
               for a in compose_local.command(svc)]
        if name == "learner" and publish_process:
            cmd.append("--publish-process")
        env = clean_env(**{**compose_local.environment(svc), **extra})
        processes.start(name, map_paths(local_argv(cmd), mounts), env=env, cwd=tmp_path)
    # the compose actor's command without credentials cannot even join
    bare = clean_env(BHER_HEAD="0")
    cmd = [secure.endpoint if a == "tls/router:7447" else a
           for a in compose_local.command(services["actor"])]
    processes.start("no-credentials", map_paths(local_argv(cmd), mounts), env=bare)

    wait_until_training(monitor, root, processes)

    # -- the attacks, by credentialed clients of the wrong roles -----------------------------
    env = make_env(SHORT["BHER_ENV"])
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u,
                   env.max_episode_steps)
    env.close()
    cfg = build_config(SHORT["BHER_ENV"], overrides={"agent": {"heads": k}})
    policy = Policy(spec, cfg.agent)
    forged = encode_weights("policy", FORGED_VERSION, 1, policy.actor.state_dict(),
                            policy.norm.state_dict())
    forged_insert = encode_insert("intruder", "x" * 12, 0, [0], _episodes(spec, 1), 0)
    bad_heads = encode_insert("intruder", "y" * 12, 0, [99], _episodes(spec, 1), 0)
    sessions = {role: secure.session(role) for role in ("actor", "evaluator", "replay",
                                                         "learner", "monitor")}
    rogue = secure.session("actor")  # its own session: a session answers its own queries
    entities = []
    # stand in for the learner (forged weights to late joiners) and for the replay
    entities.append(rogue.declare_queryable(f"{root}/weights/policy", lambda q: (
        q.reply(q.key_expr, zenoh.ZBytes(forged)), q.drop())))
    swallowed: list[str] = []
    for key in ("replay/insert/*", "replay/sample"):
        entities.append(rogue.declare_queryable(f"{root}/{key}", lambda q: (
            swallowed.append(str(q.key_expr)), q.drop())))
    time.sleep(0.5)
    for role in ("actor", "evaluator", "replay", "monitor"):
        s = sessions[role]
        s.put(f"{root}/weights/policy", forged, congestion_control=bus.BLOCK)
        s.put(f"{root}/weights/critic", b"junk", congestion_control=bus.BLOCK)
    for role in ("actor", "replay"):
        sessions[role].put(f"{root}/metrics/evaluator", encode_metrics(
            "evaluator", "eval", {"epoch": 1, "version": 1, "success_rate": FAKE_SUCCESS,
                                  "eval_s": 0.0}), congestion_control=bus.BLOCK)
    for role in ("actor", "evaluator", "replay"):
        sessions[role].put(f"{root}/control", encode_control("stop"),
                           congestion_control=bus.BLOCK)
    pending = {
        # only actors may insert: the learner's, the evaluator's, the replay's and the
        # monitor's inserts never reach the replay
        **{f"{r} inserts": _get(sessions[r], f"{root}/replay/insert/intruder", forged_insert)
           for r in ("learner", "evaluator", "replay", "monitor")},
        # only the learner may sample
        **{f"{r} samples": _get(sessions[r], f"{root}/replay/sample",
                                encode_sample_request("intruder", k, 64))
           for r in ("actor", "evaluator")},
        # the same bad insert from an actor reaches the replay, which refuses it (bad heads)
        "actor inserts bad heads": _get(sessions["actor"], f"{root}/replay/insert/intruder",
                                        bad_heads, timeout=10.0),
        # a late joiner asks for the weights: the learner answers, the rogue cannot
        "late joiner": _get(watcher, f"{root}/weights/policy", timeout=5.0),
    }
    replies = {what: _replies(h) for what, h in pending.items()}
    attacked_while_training = processes.procs["learner"].poll() is None
    for what, got in replies.items():
        if what == "actor inserts bad heads":
            assert len(got) == 1 and not got[0][0], (what, got)
            assert decode(got[0][1], "error")["code"] == "bad_field", got
        elif what == "late joiner":
            assert got and all(ok for ok, _ in got), got
            assert all(decode(p, "weights")["version"] < FORGED_VERSION for _, p in got), \
                "a rogue actor answered for the learner"
        else:
            assert got == [], f"{what}: got a reply {got}"
    assert swallowed == [], "a rogue queryable took the place of the replay"
    after = replay_stats(monitor, root)
    assert after is not None, processes.logs()
    assert "intruder" not in after["inserts_by_actor"], after
    # the one bad message that reached the replay is the actor's insert, refused as malformed:
    # not the junk critic weights, not the stop
    assert after["errors_total"] == 1 and after["errors"] == {"bad_field": 1}, after

    # -- the run goes on, unharmed --------------------------------------------------------
    assert processes.wait("no-credentials", timeout=60) == 2
    assert "cannot open the Zenoh session" in processes.log("no-credentials")
    assert processes.wait("learner", timeout=300) == 0, processes.logs()
    assert ("weights published from a process of their own" in processes.log("learner", 10**6)
            ) == publish_process
    assert attacked_while_training, f"the run ended before the attacks: raise EPOCHS ({EPOCHS})"
    # the evaluator plays the epochs it still holds once training is over, then exits
    assert processes.wait("evaluator", timeout=120) == 0, processes.logs()
    rows = read_metrics(volume_root / "runs" / run / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == list(range(1, EPOCHS + 1)), processes.logs()
    for r in rows:
        assert not math.isnan(r["success_rate"]) and 0.0 <= r["success_rate"] <= 1.0, r
        assert r["success_rate"] != FAKE_SUCCESS
    assert versions and max(versions) < FORGED_VERSION and versions == sorted(versions)
    assert len(evals) >= EPOCHS and FAKE_SUCCESS not in evals, evals
    ids = after["inserts_by_actor"]  # default ids: h<head>.<host>
    assert len(ids) == k and {i.split(".")[0] for i in ids} == {f"h{h}" for h in range(k)}, after
    assert processes.wait("replay", timeout=60) == 0, f"replay\n{processes.logs()}"
    stop_actors(processes, [f"actor-{h}" for h in range(k)])
    bus.undeclare_all([watch, mon, *entities])


def test_an_actor_with_its_own_login_inserts_only_on_its_own_key(tmp_path, certs,
                                                                  processes) -> None:
    """deploy/README.md's recipe: one user per actor and a rule for its own insert key. The
    router then drops that login's inserts on any other actor's key."""
    creds = tmp_path / "credentials.txt"
    creds.write_text((certs / "credentials.txt").read_text().rstrip() + "\nactor-h0:pw-h0\n")
    sec = Secure(tmp_path, certs)
    text = sec.router_config.read_text().replace(str(certs / "credentials.txt"), str(creds))
    text = text.replace("    rules: [\n", """    rules: [
      { id: "insert-h0", permission: "allow", flows: ["ingress"], messages: ["query"],
        key_exprs: ["bher/*/replay/insert/h0"] },
""", 1).replace("    subjects: [\n", """    subjects: [
      { id: "actor-h0", usernames: ["actor-h0"] },
""", 1).replace("    policies: [\n", """    policies: [
      { id: "actor-h0", subjects: ["actor-h0"],
        rules: ["egress", "observe", "stats", "policy", "insert-h0", "actor-metrics",
                "actor-alive"] },
""", 1)
    sec.router_config.write_text(text)
    try:
        start_router(processes, sec)
        replay = sec.session("replay")
        got: list[str] = []
        queryable = replay.declare_queryable("bher/r/replay/insert/*", lambda q: (
            got.append(str(q.key_expr)), q.reply(q.key_expr, zenoh.ZBytes(b"ok")), q.drop()))
        h0 = bus.open_session(sec.options("actor-h0", "pw-h0"))
        sec.sessions.append(h0)
        time.sleep(0.5)
        own = _replies(_get(h0, "bher/r/replay/insert/h0", b"x", timeout=3.0))
        other = _replies(_get(h0, "bher/r/replay/insert/h1", b"x", timeout=1.5))
        shared = _replies(_get(sec.session("actor"), "bher/r/replay/insert/h1", b"x",
                               timeout=3.0))
        queryable.undeclare()
    finally:
        sec.close()
    assert own == [(True, b"ok")] and shared == [(True, b"ok")]
    assert other == [] and got == ["bher/r/replay/insert/h0", "bher/r/replay/insert/h1"]
