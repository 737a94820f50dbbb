"""A router per host, secured: an actor host's router (deploy/router-host-secure.json5) joined
to the first machine's secured router (deploy/router-secure.json5), on loopback.

The certificates and passwords come from deploy/gen-certs.sh (A's, then host B's bundle with
`--host`). What is enforced where, measured here with eclipse-zenoh 1.10.2:

- A checks what B's router forwards by the user name B logs in with (`host`), with the rules of
  the `host` role (the actor's): a host router that forwards anything (no ACL of its own) still
  cannot get forged weights, a sample or a rogue replay queryable past A, and a `host` user
  that matches no subject at A gets nothing through at all.
- B checks what its own clients send (actors only, with B's own password), and identifies the
  link it opened to A by the common name of A's certificate (`router`): A does not log in to
  the router that connects to it, so a subject by user name never matches that link. B joins
  A only with the `host` password, and only where A's certificate names the address.
- A short run trains with its actors behind B, while B's `host` credentials used directly at A,
  and a B actor publishing weights, are dropped.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh
from test_deploy import (
    DEPLOY,
    SHORT,
    clean_env,
    compose_local,
    local_argv,
    map_paths,
    stop_actors,
)
from test_secure_router import (
    FORGED_VERSION,
    Secure,
    _get,
    _replies,
    adapt,
    replay_stats,
    start_router,
    wait_until_training,
)

from bher.common.bus import session as bus
from bher.common.bus.codec import decode
from bher.common.bus.messages import encode_control, encode_sample_request, encode_weights
from bher.common.config.settings import build_config
from bher.common.envs.registry import make_env
from bher.common.metrics import read_metrics
from bher.common.nets.policy import Policy
from bher.common.types import EnvSpec

HOST = "hostb"
EPOCHS = 10  # long enough for the attacks (~3 s) to happen while it trains
COMPOSE_B = [DEPLOY / "docker-compose.yml", DEPLOY / "docker-compose.secure.yml",
             DEPLOY / "docker-compose.secure-host.yml"]


@pytest.fixture(scope="module")
def bundles(tmp_path_factory) -> tuple[Path, Path]:
    """A's certificates and passwords, and host B's bundle signed by the same CA."""
    if shutil.which("openssl") is None or shutil.which("bash") is None:
        pytest.skip("deploy/gen-certs.sh needs bash and openssl")
    out = tmp_path_factory.mktemp("certs")
    for args in ([str(out)], ["--host", HOST, str(out)]):
        subprocess.run(["bash", str(DEPLOY / "gen-certs.sh"), *args], check=True,
                       capture_output=True, timeout=120)
    return out, out / "hosts" / HOST


class HostB:
    """Host B's router configuration, adapted (its bundle's paths, a free loopback port), and
    the passwords of its bundle."""

    def __init__(self, tmp: Path, bundle: Path, a: Secure) -> None:
        self.bundle = bundle
        self.endpoint = bus.free_tcp_endpoint().replace("tcp/", "tls/")
        self.config = adapt(DEPLOY / "router-host-secure.json5", tmp / "router-host-secure.json5",
                            {"/etc/zenoh/certs/": f"{bundle}/",
                             "/etc/zenoh/credentials.txt": str(bundle / "credentials.txt"),
                             "tls/0.0.0.0:7447": self.endpoint})
        creds = dict(line.split(":", 1)
                     for line in (bundle / "credentials.txt").read_text().split())
        assert set(creds) == {"actor"}  # B's own dictionary: its actors only
        self.env = compose_local.read_dotenv(bundle / "secure.env")
        assert self.env["BHER_PASSWORD_ACTOR"] == creds["actor"] != a.passwords["actor"]
        assert self.env["BHER_PASSWORD_HOST"] == a.passwords["host"]
        assert not (bundle / "ca.key").exists()
        self.a = a

    def options(self, user: str, password: str | None = None) -> bus.BusOptions:
        opts = self.a.options(user, password or self.env["BHER_PASSWORD_ACTOR"])
        opts.connect = [self.endpoint]
        return opts

    def router_config(self, edit: Callable[[str], str] = lambda t: t,
                      acl: bool = True) -> zenoh.Config:
        """B's router as `bher-router -c ... --connect A --cfg password` configures it."""
        text = edit(self.config.read_text())
        cfg = zenoh.Config.from_json5(text)
        cfg.insert_json5("connect/endpoints", json.dumps([self.a.endpoint]))
        cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(self.env[
            "BHER_PASSWORD_HOST"]))
        if not acl:
            cfg.insert_json5("access_control/enabled", "false")
        return cfg


@pytest.fixture
def hosts(tmp_path, bundles):
    a = Secure(tmp_path, bundles[0])
    try:
        yield a, HostB(tmp_path, bundles[1], a)
    finally:
        a.close()


def _probe(a: Secure, b: HostB, a_edit: Callable[[str], str] = lambda t: t,
           b_edit: Callable[[str], str] = lambda t: t, b_acl: bool = True) -> dict[str, list]:
    """A's and B's routers in this process, clients of each, and what crosses between them."""
    a_router = zenoh.open(zenoh.Config.from_json5(a_edit(a.router_config.read_text())))
    opened = [a_router]
    got: dict[str, list] = {}

    def keep(tag: str) -> Callable[[zenoh.Sample], None]:
        return lambda s: got.setdefault(tag, []).append(bytes(s.payload.to_bytes()))

    def answer(tag: str, reply: bytes) -> Callable[[zenoh.Query], None]:
        return lambda q: (got.setdefault(tag, []).append(str(q.key_expr)),
                          q.reply(q.key_expr, zenoh.ZBytes(reply)), q.drop())

    try:
        opened.append(zenoh.open(b.router_config(b_edit, b_acl)))
        s = {name: bus.open_session(opts) for name, opts in (
            ("a-replay", a.options("replay")), ("a-learner", a.options("learner")),
            ("a-monitor", a.options("monitor")), ("a-actor", a.options("actor")),
            ("b-actor", b.options("actor")), ("b-watcher", b.options("actor")),
            ("b-rogue", b.options("actor")))}
        opened += s.values()
        entities = [
            s["a-replay"].declare_queryable("bher/r/replay/**", answer("replay asked", b"ok")),
            s["a-monitor"].declare_subscriber("bher/r/metrics/**", keep("metrics at A")),
            s["a-actor"].declare_subscriber("bher/r/weights/policy", keep("weights at A")),
            s["b-watcher"].declare_subscriber("bher/r/weights/policy", keep("weights at B")),
            s["b-watcher"].declare_subscriber("bher/r/control", keep("control at B")),
            s["b-rogue"].declare_queryable("bher/r/replay/sample", answer("rogue asked", b"x")),
        ]
        time.sleep(1.0)  # the routers exchange their declarations
        s["b-actor"].put("bher/r/weights/policy", b"forged", congestion_control=bus.BLOCK)
        s["b-actor"].put("bher/r/metrics/actor-h0", b"m", congestion_control=bus.BLOCK)
        s["a-learner"].put("bher/r/weights/policy", b"learner", congestion_control=bus.BLOCK)
        s["a-learner"].put("bher/r/control", b"stop", congestion_control=bus.BLOCK)
        pending = {"insert from B": _get(s["b-actor"], "bher/r/replay/insert/h0", b"e"),
                   "sample from B": _get(s["b-actor"], "bher/r/replay/sample", b"s"),
                   "sample at A": _get(s["a-learner"], "bher/r/replay/sample", b"s")}
        got.update({what: [p for _, p in _replies(h)] for what, h in pending.items()})
        bus.undeclare_all(entities)
    finally:
        for session in reversed(opened):
            session.close()
    return got


def test_a_joining_router_is_held_to_its_actors_role_and_b_trusts_a_by_certificate(
        hosts) -> None:
    a, b = hosts
    # as shipped: B's actors get A's weights and stop, their inserts and metrics reach A;
    # nothing else of theirs crosses either router, nor reaches B's other clients
    got = _probe(a, b)
    assert got["weights at B"] == [b"learner"] and got["control at B"] == [b"stop"], got
    assert got["insert from B"] == [b"ok"] and got["metrics at A"] == [b"m"], got
    assert got["weights at A"] == [b"learner"], got
    assert got["sample from B"] == [] and got["sample at A"] == [b"ok"], got
    assert "rogue asked" not in got, got
    assert sorted(got["replay asked"]) == ["bher/r/replay/insert/h0", "bher/r/replay/sample"]

    # a host router that forwards anything (no ACL): A still drops the forged weights, B's
    # sample and B's rogue queryable, by the rules of the user B logged in as (inside B,
    # without its ACL, its clients reach each other)
    got = _probe(a, b, b_acl=False)
    assert sorted(got["weights at B"]) == [b"forged", b"learner"], got  # B delivers it locally
    assert got["weights at A"] == [b"learner"], got
    # B's sample never reaches A's replay (B's rogue answers it inside B), and A's learner
    # never reaches B's rogue: its replies are the replay's alone
    assert b"ok" not in got["sample from B"] and got["sample at A"] == [b"ok"], got
    assert got["insert from B"] == [b"ok"] and got["metrics at A"] == [b"m"], got

    # the user name is what selects those rules: a `host` that matches no subject at A gets
    # nothing through, either way
    got = _probe(a, b, a_edit=lambda t: t.replace('usernames: ["host"]', 'usernames: ["x"]'),
                 b_acl=False)
    assert got["insert from B"] == [] and "metrics at A" not in got, got
    assert got["weights at B"] == [b"forged"] and "control at B" not in got, got

    # on B's side the link to A carries no user name (A does not log in to B): a subject by
    # user name does not match it, and B drops everything A sends
    got = _probe(a, b, b_edit=lambda t: t.replace('cert_common_names: ["router"]',
                                                  'usernames: ["host"]'))
    assert "weights at B" not in got and "control at B" not in got, got
    assert got["insert from B"] == [], got


def test_wrong_logins_at_b_are_refused(hosts) -> None:
    a, b = hosts
    a_cfg = zenoh.Config.from_json5(a.router_config.read_text())
    # A also on 127.0.0.2, an address its certificate does not name
    unnamed = a.endpoint.replace("127.0.0.1", "127.0.0.2")
    a_cfg.insert_json5("listen/endpoints", json.dumps([a.endpoint, unnamed]))
    a_router = zenoh.open(a_cfg)
    b_router = zenoh.open(b.router_config())

    def b_joins(password: str, endpoint: str) -> None:
        cfg = b.router_config()
        cfg.insert_json5("listen/endpoints", json.dumps([bus.free_tcp_endpoint().replace(
            "tcp/", "tls/")]))
        cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
        cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
        cfg.insert_json5("connect/timeout_ms", "2000")
        cfg.insert_json5("connect/exit_on_failure", "true")
        zenoh.open(cfg).close()

    try:
        refused = {"A's learner": b.options("learner", a.passwords["learner"]),
                   "A's actor password": b.options("actor", a.passwords["actor"]),
                   "the host user": b.options("host", b.env["BHER_PASSWORD_HOST"]),
                   "TLS without the CA": bus.BusOptions(
                       mode="client", connect=[b.endpoint], multicast=False, user="actor",
                       password=b.env["BHER_PASSWORD_ACTOR"])}
        for why, opts in refused.items():
            with pytest.raises(zenoh.ZError):
                bus.open_session(opts).close()
                pytest.fail(f"a client with {why} connected to B")
        bus.open_session(b.options("actor")).close()
        # B's router joins A with the `host` password, not with a wrong one, nor at an
        # address that A's certificate does not name
        b_joins(b.env["BHER_PASSWORD_HOST"], a.endpoint)
        for password, endpoint in (("wrong", a.endpoint), ("", a.endpoint),
                                   (b.env["BHER_PASSWORD_HOST"], unnamed)):
            with pytest.raises(zenoh.ZError):
                b_joins(password, endpoint)
                pytest.fail(f"B joined A at {endpoint} with password {password!r}")
    finally:
        b_router.close()
        a_router.close()


@pytest.mark.slow
def test_actors_behind_a_secured_host_router_train_and_host_credentials_cannot_attack(
        tmp_path, hosts, processes) -> None:
    a, b = hosts
    start_router(processes, a)
    run = SHORT["BHER_RUN"]
    root = f"bher/{run}"
    k = int(SHORT["BHER_HEADS"])
    a_vars = {**SHORT, "BHER_EPOCHS": str(EPOCHS),
              **{f"BHER_PASSWORD_{r.upper()}": pw for r, pw in a.passwords.items()}}
    a_services = compose_local.load(COMPOSE_B[:2], a_vars)["services"]
    # B: its bundle's secure.env, A's router to join; the router's command is zenohd's, run
    # here by bher-router
    b_vars = {**SHORT, **b.env, "BHER_PEER_ROUTERS": json.dumps([a.endpoint])}
    b_services = compose_local.load(COMPOSE_B, b_vars)["services"]
    mounts = {"/etc/zenoh/router.json5": b.config}
    processes.start("router-b", local_argv(["bher-router", *map_paths(
        compose_local.command(b_services["router"]), mounts)]), env=clean_env())
    end = time.monotonic() + 30
    while "routing on" not in processes.log("router-b"):
        assert processes.procs["router-b"].poll() is None and time.monotonic() < end, \
            processes.logs()
        time.sleep(0.1)

    volume_root = tmp_path / "volumes"
    (volume_root / "runs").mkdir(parents=True)
    mounts = {"/runs": volume_root / "runs", "/etc/bher/client-tls.json5": a.client_config}
    runs = [(n, a_services[n], a.endpoint, {}) for n in ("replay", "learner", "evaluator")]
    runs += [(f"actor-{h}", b_services["actor"], b.endpoint, {"BHER_HEAD": str(h)})
             for h in range(k)]
    # what an actor on A and one on B receive as weights
    versions: dict[str, list[int]] = {"A": [], "B": []}

    def on_weights(where: str) -> Callable[[zenoh.Sample], None]:
        return lambda s: versions[where].append(
            int(decode(bytes(s.payload.to_bytes()), "weights")["version"]))

    watchers = [a.session("actor"), bus.open_session(b.options("actor"))]
    a.sessions.append(watchers[1])
    subs = [w.declare_subscriber(f"{root}/weights/policy", on_weights(where))
            for w, where in zip(watchers, ("A", "B"), strict=True)]
    for name, svc, endpoint, extra in runs:
        cmd = [endpoint if arg == "tls/router:7447" else arg for arg in compose_local.command(svc)]
        env = clean_env(**{**compose_local.environment(svc), **extra})
        processes.start(name, map_paths(local_argv(cmd), mounts), env=env, cwd=tmp_path)

    monitor = a.session("monitor")

    wait_until_training(monitor, root, processes)

    # -- the attacks: B's `host` credentials used directly at A, and a B actor --------------
    env = make_env(SHORT["BHER_ENV"])
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u,
                   env.max_episode_steps)
    env.close()
    policy = Policy(spec, build_config(SHORT["BHER_ENV"], overrides={"agent": {"heads": k}}).agent)
    forged = encode_weights("policy", FORGED_VERSION, 1, policy.actor.state_dict(),
                            policy.norm.state_dict())
    host = bus.open_session(a.options("host", b.env["BHER_PASSWORD_HOST"]))
    rogue = bus.open_session(a.options("host", b.env["BHER_PASSWORD_HOST"]))
    b_actor = bus.open_session(b.options("actor"))
    a.sessions += [host, rogue, b_actor]
    swallowed: list[str] = []
    entities = [rogue.declare_queryable(f"{root}/{key}", lambda q: (
        swallowed.append(str(q.key_expr)), q.drop()))
        for key in ("replay/insert/*", "replay/sample", "replay/stats")]
    entities.append(rogue.declare_queryable(f"{root}/weights/policy", lambda q: (
        q.reply(q.key_expr, zenoh.ZBytes(forged)), q.drop())))
    time.sleep(0.5)
    for s in (host, b_actor):
        s.put(f"{root}/weights/policy", forged, congestion_control=bus.BLOCK)
        s.put(f"{root}/control", encode_control("stop"), congestion_control=bus.BLOCK)
    pending = {f"{who} samples": _get(s, f"{root}/replay/sample",
                                      encode_sample_request("intruder", k, 64))
               for who, s in (("host", host), ("B's actor", b_actor))}
    pending["late joiner on B"] = _get(watchers[1], f"{root}/weights/policy", timeout=5.0)
    replies = {what: _replies(h) for what, h in pending.items()}
    attacked_while_training = processes.procs["learner"].poll() is None
    for what, got in replies.items():
        if what == "late joiner on B":  # the learner answers through B; the rogue cannot
            assert got and all(ok and decode(p, "weights")["version"] < FORGED_VERSION
                               for ok, p in got), got
        else:
            assert got == [], f"{what}: got a reply {got}"
    # the learner's samples and B's actors' inserts still went to the replay, not the rogue
    assert swallowed == [], "a `host` login took the place of the replay"
    after = replay_stats(monitor, root)
    assert after is not None and after["errors_total"] == 0, (after, processes.logs())

    # -- the run goes on, its actors behind B -----------------------------------------------
    assert processes.wait("learner", timeout=300) == 0, processes.logs()
    assert attacked_while_training, f"the run ended before the attacks: raise EPOCHS ({EPOCHS})"
    # the evaluator plays the epochs it still holds once training is over, then exits
    assert processes.wait("evaluator", timeout=120) == 0, processes.logs()
    rows = read_metrics(volume_root / "runs" / run / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == list(range(1, EPOCHS + 1)), processes.logs()
    assert all(not math.isnan(r["success_rate"]) for r in rows), rows
    for where, seen in versions.items():
        assert seen and max(seen) < FORGED_VERSION and seen == sorted(seen), (where, seen)
    assert processes.wait("replay", timeout=60) == 0, f"replay\n{processes.logs()}"
    stored = re.search(r"episodes stored by actor (\{.*\})", processes.log("replay"))
    assert stored, processes.log("replay")
    ids = json.loads(stored.group(1))  # every actor's inserts came through B
    assert {i.split(".")[0] for i in ids} == {f"h{h}" for h in range(k)}, ids
    stop_actors(processes, [f"actor-{h}" for h in range(k)])
    bus.undeclare_all([*subs, *entities])
