"""deploy/: the compose files, the router configurations and the image, checked without Docker.

The compose file is read as docker compose reads it (deploy/compose_local.py) and every bher
service's command is started here as written there, with the router endpoint pointed at an
in-process router on loopback and the named volumes at temporary folders: the cluster trains
through a first epoch, so the compose file cannot drift from the CLI.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from helpers import stop_processes

from bher.common.metrics import read_metrics

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
ROUTER = "tcp/router:7447"
ENTRY_POINTS = {"bher-replay": "bher.replay.main", "bher-learner": "bher.learner.main",
                "bher-actor": "bher.actor.main", "bher-router": "bher.app.router"}
BHER_SERVICES = ("replay", "learner", "actor", "evaluator")
# a short run: what `BHER_ENV=Point2DLargeEnv BHER_HEADS=2 BHER_EPOCHS=1 docker compose up` runs
SHORT = {"BHER_ENV": "Point2DLargeEnv", "BHER_HEADS": "2", "BHER_EPOCHS": "1",
         "BHER_RUN": "deploy-test"}


def _load_compose_local():
    spec = importlib.util.spec_from_file_location("compose_local", DEPLOY / "compose_local.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


compose_local = _load_compose_local()


def constraint(name: str) -> str:
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if line.lower().startswith(name.lower() + "=="):
            return line.split("==", 1)[1].strip()
    raise AssertionError(f"{name} is not pinned in constraints.txt")


def local_argv(cmd: list[str]) -> list[str]:
    """A compose command as this machine runs it: the entry point of this environment."""
    script = Path(sys.executable).parent / cmd[0]
    if script.exists():
        return [str(script), *cmd[1:]]
    return [sys.executable, "-m", ENTRY_POINTS[cmd[0]], *cmd[1:]]


def map_paths(args: list[str], mounts: dict[str, Path]) -> list[str]:
    """Container paths (volume targets) in arguments -> the local folders standing for them."""
    out = []
    for arg in args:
        for target, local in mounts.items():
            if arg == target or arg.startswith(target + "/"):
                arg = str(local) + arg[len(target):]
                break
        out.append(arg)
    return out


def local_mounts(service: dict, volume_root: Path) -> dict[str, Path]:
    mounts = {}
    for source, target in compose_local.volumes(service):
        if source.startswith((".", "/")):  # a bind mount of a file of deploy/
            mounts[target] = (DEPLOY / source).resolve()
        else:  # a named volume
            mounts[target] = volume_root / source
            mounts[target].mkdir(parents=True, exist_ok=True)
    return mounts


class Processes:
    """Processes with their logs; stops all of them, SIGTERM then SIGKILL, even on failure."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, argv: list[str], env: dict[str, str] | None = None,
              cwd: Path | None = None) -> subprocess.Popen:
        with (self.log_dir / f"{name}.log").open("w") as fh:
            proc = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=cwd,
                                    stdin=subprocess.DEVNULL)
        self.procs[name] = proc
        return proc

    def log(self, name: str, tail: int = 3000) -> str:
        path = self.log_dir / f"{name}.log"
        return path.read_text(errors="replace")[-tail:] if path.exists() else ""

    def logs(self) -> str:
        return "\n".join(f"--- {n} (rc {p.poll()}) ---\n{self.log(n, 1500)}"
                         for n, p in self.procs.items())

    def wait(self, name: str, timeout: float) -> int:
        try:
            return self.procs[name].wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{name} still runs after {timeout:.0f} s\n"
                                 f"{self.logs()}") from None

    def stop(self, grace: float = 15.0) -> None:
        stop_processes(self.procs.values(), grace)


def stop_actors(processes: Processes, names: list[str], wait_s: float = 3.0) -> None:
    """Actors leave by themselves after the learner's stop, or cleanly on SIGTERM."""
    end = time.monotonic() + wait_s
    for name in names:
        try:
            processes.procs[name].wait(timeout=max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            processes.procs[name].terminate()
    for name in names:
        assert processes.wait(name, timeout=30) == 0, f"{name}\n{processes.logs()}"


def clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("BHER_ZENOH_", "BHER_HEAD"))}
    env.update(extra)
    return env


# -- the files ---------------------------------------------------------------------------------


def test_env_file_names_the_environment_and_k() -> None:
    env = compose_local.read_dotenv(DEPLOY / ".env")
    for key in ("BHER_ENV", "BHER_HEADS", "BHER_EPOCHS", "BHER_RUN"):
        assert env.get(key), f"deploy/.env sets no {key}"
    assert int(env["BHER_HEADS"]) >= 1 and int(env["BHER_EPOCHS"]) >= 1
    text = (DEPLOY / "docker-compose.yml").read_text()
    for key in env:
        assert "${" + key in text, f"{key} of .env is not used by docker-compose.yml"


def _parsed(svc: dict, monkeypatch, **env: str):
    """A compose service's command as its own CLI reads it, in its own environment."""
    import importlib

    for key, value in {**compose_local.environment(svc), **env}.items():
        monkeypatch.setenv(key, value)
    cmd = compose_local.command(svc)
    return importlib.import_module(ENTRY_POINTS[cmd[0]]).parse_args(cmd[1:])


def test_compose_services_make_one_run(monkeypatch) -> None:
    """The services, parsed by their own CLIs, are one run: the same environment, variant and K
    (what every message's shapes follow) and key namespace over the router; their actor
    replicas play every head once; only the evaluator evaluates; and what a restarted learner
    or replay continues from outlives its container."""
    from bher.actor.replica import head_of

    project = compose_local.load(variables={})
    services = project["services"]
    assert set(BHER_SERVICES) <= set(services)
    # the router runs the Zenoh that the Python client speaks
    assert services["router"]["image"] == f"eclipse/zenoh:{constraint('eclipse-zenoh')}"
    parsed = {name: _parsed(services[name], monkeypatch) for name in BHER_SERVICES}
    learner = parsed["learner"]
    for name, args in parsed.items():
        assert args.bus.connect == [ROUTER] and args.bus.no_multicast, name
        assert args.bus.run == learner.bus.run, name
        assert (args.cfg.env, args.cfg.variant, args.cfg.agent.heads) == (
            learner.cfg.env, learner.cfg.variant, learner.cfg.agent.heads), name
    assert parsed["evaluator"].eval and not parsed["actor"].eval
    heads = learner.cfg.agent.heads
    actor = services["actor"]
    replicas = int(actor["deploy"]["replicas"])
    played = [int(head_of(_parsed(actor, monkeypatch).head, heads, index=i))
              for i in range(1, replicas + 1)]
    assert sorted(played) == list(range(heads)), played
    # the learner's and the evaluator's run directory (one: metrics.csv joins their rows) and
    # the replay's data directory are on named volumes
    assert parsed["evaluator"].cfg.out == learner.cfg.out
    for name, path in (("learner", learner.cfg.out), ("evaluator", parsed["evaluator"].cfg.out),
                       ("replay", parsed["replay"].data_dir)):
        on = [s for s, t in compose_local.volumes(services[name]) if path.startswith(t + "/")]
        assert on and on[0] in project["volumes"], (name, path)
    assert learner.resume


def test_bher_router_override_takes_zenohds_arguments() -> None:
    """docker-compose.bher-router.yml runs bher-router from the bher image with the arguments
    of the zenohd service (the same file, the same peers), and leaves at the end of the run."""
    from bher.app import router as router_main

    base = compose_local.load(variables={})["services"]["router"]
    files = [DEPLOY / "docker-compose.yml", DEPLOY / "docker-compose.bher-router.yml"]
    peers = '["tcp/192.0.2.1:7447"]'
    for variables, expected in (({}, "[]"), ({"BHER_PEER_ROUTERS": peers}, peers)):
        router = compose_local.load(files, variables)["services"]["router"]
        assert router["image"] == "bher:latest" and router["pull_policy"] == "never"
        assert "build" not in router  # the learner builds the image
        cmd = compose_local.command(router)
        assert cmd[0] == "bher-router"
        zenohd = compose_local.command(compose_local.load(variables=variables)["services"][
            "router"])
        assert cmd[1:len(zenohd) + 1] == zenohd, (cmd, zenohd)
        assert cmd[cmd.index("--exit-with-run") + 1] == compose_local.read_dotenv(
            DEPLOY / ".env")["BHER_RUN"]
        assert router["restart"] == "on-failure" and router["attach"] is False
        assert compose_local.volumes(router) == compose_local.volumes(base)
        args = router_main.parse_args(cmd[1:])
        mounted = {t: DEPLOY / s for s, t in compose_local.volumes(router)}
        args.config = str(mounted[args.config])
        cfg = router_main.make_config(args)
        assert cfg.get_json("connect/endpoints") == expected
        assert cfg.get_json("listen/endpoints") == '["tcp/0.0.0.0:7447"]'
    # laid over the secured override too: the secured configuration, bher-router's command
    secure = compose_local.load([DEPLOY / "docker-compose.yml",
                                 DEPLOY / "docker-compose.secure.yml",
                                 DEPLOY / "docker-compose.bher-router.yml"],
                                {f"BHER_PASSWORD_{r.upper()}": "pw" for r in BHER_SERVICES})
    router = secure["services"]["router"]
    assert compose_local.command(router)[0] == "bher-router"
    assert ("./router-secure.json5", "/etc/zenoh/router.json5") in compose_local.volumes(router)


@pytest.mark.parametrize("name", BHER_SERVICES)
def test_compose_commands_parse_with_the_cli(name, monkeypatch) -> None:
    """Each command's options exist, with the values the service gives them."""
    args = _parsed(compose_local.load(variables={})["services"][name], monkeypatch)
    assert args.bus.connect == [ROUTER] and args.bus.no_multicast
    if name == "actor":
        assert args.head == "replica" and not args.eval
    if name == "evaluator":
        assert args.eval


def test_secure_override_is_the_base_over_tls_with_a_user_per_role() -> None:
    variables = {f"BHER_PASSWORD_{r.upper()}": "pw" for r in BHER_SERVICES}
    base = compose_local.load(variables={})["services"]
    secure = compose_local.load([DEPLOY / "docker-compose.yml",
                                 DEPLOY / "docker-compose.secure.yml"], variables)["services"]
    router = secure["router"]
    mounted = {t: s for s, t in compose_local.volumes(router)}
    assert mounted["/etc/zenoh/router.json5"] == "./router-secure.json5"
    rcfg = zenoh.Config.from_file(str(DEPLOY / "router-secure.json5"))
    # every file the secured router reads is mounted where the configuration says
    for key in ("transport/link/tls/listen_certificate", "transport/link/tls/listen_private_key",
                "transport/auth/usrpwd/dictionary_file"):
        path = rcfg.get_json(key).strip('"')
        assert path in mounted, (key, path)
    users = {u for s in json.loads(rcfg.get_json("access_control/subjects"))
             for u in s["usernames"] or []}
    ca = zenoh.Config.from_file(str(DEPLOY / "client-tls.json5")).get_json(
        "transport/link/tls/root_ca_certificate").strip('"')
    for name in BHER_SERVICES:
        expected = compose_local.command(base[name])
        i = expected.index("--connect")
        expected[i + 1] = "tls/router:7447"
        expected[i + 2:i + 2] = ["--zenoh-config", "/etc/bher/client-tls.json5"]
        assert compose_local.command(secure[name]) == expected, name
        env = compose_local.environment(secure[name])
        assert env["BHER_ZENOH_USER"] in users and env["BHER_ZENOH_PASSWORD"] == "pw", name
        targets = {t for _, t in compose_local.volumes(secure[name])}
        assert {"/etc/bher/client-tls.json5", ca} <= targets, name
        assert set(compose_local.volumes(base[name])) <= set(compose_local.volumes(secure[name]))
    assert compose_local.environment(secure["actor"])["BHER_HEAD"] == "replica"
    assert compose_local.environment(secure["learner"])["BHER_ZENOH_USER"] == "learner"
    assert compose_local.environment(secure["actor"])["BHER_ZENOH_USER"] == "actor"
    with pytest.raises(compose_local.InterpolationError, match="gen-certs.sh"):
        compose_local.load([DEPLOY / "docker-compose.yml", DEPLOY / "docker-compose.secure.yml"],
                           variables={})


def test_remote_override_points_actors_at_the_first_machine() -> None:
    remote = compose_local.load([DEPLOY / "docker-compose.yml",
                                 DEPLOY / "docker-compose.remote.yml"],
                                {"BHER_ROUTER_ADDRESS": "192.0.2.10"})["services"]
    assert "router:192.0.2.10" in remote["actor"]["extra_hosts"]
    # on the second machine the actor service builds the image, as the learner does on the
    # first
    base = compose_local.load(variables={})["services"]["learner"]
    assert remote["actor"]["build"] == base["build"]
    assert remote["actor"]["pull_policy"] == "never"
    assert compose_local.command(remote["actor"])[2] == ROUTER
    with pytest.raises(compose_local.InterpolationError):
        compose_local.load([DEPLOY / "docker-compose.yml", DEPLOY / "docker-compose.remote.yml"],
                           variables={})


def test_router_configurations_load_and_the_plain_one_routes(tmp_path) -> None:
    from bher.common.bus import session as bus

    for name in ("router.json5", "router-secure.json5", "client-tls.json5"):
        zenoh.Config.from_file(str(DEPLOY / name))  # valid JSON5 with zenoh's schema
    plain = zenoh.Config.from_file(str(DEPLOY / "router.json5"))
    assert plain.get_json("listen/endpoints") == '["tcp/0.0.0.0:7447"]'
    secure = zenoh.Config.from_file(str(DEPLOY / "router-secure.json5"))
    assert secure.get_json("listen/endpoints") == '["tls/0.0.0.0:7447"]'
    assert secure.get_json("access_control/default_permission") == '"deny"'
    router, endpoint = bus.open_router(config_file=str(DEPLOY / "router.json5"))
    try:
        with bus.open_session(bus.BusOptions(mode="client", connect=[endpoint],
                                             multicast=False)) as a, \
             bus.open_session(bus.BusOptions(mode="client", connect=[endpoint],
                                             multicast=False)) as b:
            got = threading.Event()
            sub = b.declare_subscriber("bher/t/x", lambda _s: got.set())
            time.sleep(0.3)
            a.put("bher/t/x", b"1", congestion_control=bus.BLOCK)
            assert got.wait(5.0)
            sub.undeclare()
    finally:
        router.close()


def test_dockerfile_pins_and_copies_what_exists() -> None:
    text = (DEPLOY / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim\b", text, re.M)
    torch = constraint("torch")
    # the torch source is a build argument: the CPU index by default, or a wheel directory
    # or URL (the +cpu build); the version is the pinned one either way
    assert re.search(r"^ARG TORCH_INDEX_URL=https://download\.pytorch\.org/whl/cpu$", text, re.M)
    assert re.search(r"^ARG TORCH_FIND_LINKS=$", text, re.M)
    assert re.search(r'--index-url "\$TORCH_INDEX_URL"\s+"torch==' + re.escape(torch) + '"',
                     text), "torch must come from $TORCH_INDEX_URL, pinned"
    assert re.search(r'--find-links "\$TORCH_FIND_LINKS"\s+"torch==' + re.escape(torch)
                     + r'\+cpu"', text), "with $TORCH_FIND_LINKS: the pinned +cpu build"
    assert "-c constraints.txt" in text
    for src in re.findall(r"^COPY\s+(\S+)", text, re.M):
        assert (ROOT / src).exists(), f"COPY {src}: not in the repository"
    ignore = (DEPLOY / "Dockerfile.dockerignore").read_text()
    for src in re.findall(r"^COPY\s+(\S+)", text, re.M):
        assert f"!{src}" in ignore or f"!{src}/**" in ignore, f"{src} is excluded by .dockerignore"
    # every package of the project is copied
    import tomllib

    dirs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-dir"].values()
    copied = set(re.findall(r"^COPY\s+(\S+)", text, re.M))
    assert set(dirs) <= copied


# -- the head of a scaled actor replica ----------------------------------------------------------


def _fake_dns(answer: str | None) -> tuple[socket.socket, int, threading.Thread]:
    """A one-query DNS server on loopback: PTR answers `answer` (NXDOMAIN when None)."""
    srv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    srv.bind(("127.0.0.1", 0))
    srv.settimeout(5.0)

    def serve() -> None:
        try:
            query, addr = srv.recvfrom(512)
        except OSError:
            return
        qid = query[:2]
        question = query[12:]
        if answer is None:
            srv.sendto(qid + struct.pack(">HHHHH", 0x8183, 1, 0, 0, 0) + question, addr)
            return
        rdata = b"".join(bytes([len(p)]) + p.encode() for p in answer.split(".")) + b"\0"
        # the answer's name is a compression pointer to the question's (offset 12)
        rr = struct.pack(">HHHIH", 0xC00C, 12, 1, 600, len(rdata)) + rdata
        srv.sendto(qid + struct.pack(">HHHHH", 0x8180, 1, 1, 0, 0) + question + rr, addr)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    return srv, srv.getsockname()[1], t


def test_replica_index_from_docker_dns_and_the_head_it_gives() -> None:
    from bher.actor import replica as actor_main

    for name, index in (("bher-actor-3.bher_default", 3), ("deploy_actor_12.deploy_default", 12)):
        srv, port, t = _fake_dns(name)
        try:
            assert actor_main.replica_index("172.18.0.7", "127.0.0.1", port) == index
        finally:
            t.join(5.0)
            srv.close()
    srv, port, t = _fake_dns(None)
    try:
        with pytest.raises(OSError):
            actor_main.replica_index("172.18.0.7", "127.0.0.1", port)
    finally:
        t.join(5.0)
        srv.close()
    assert actor_main.head_of("replica", 8, index=1) == "0"
    assert actor_main.head_of("replica", 8, index=3) == "2"
    assert actor_main.head_of("replica", 8, index=9) == "0"  # --scale actor=16: two per head
    assert actor_main.head_of("replica+4", 8, index=2) == "5"  # the second machine's replicas
    assert actor_main.head_of("5", 8) == "5"


def test_actor_head_from_the_environment(monkeypatch) -> None:
    from bher.actor import main as actor_main

    monkeypatch.setenv("BHER_HEAD", "3")
    args = actor_main.parse_args(["--env", "Point2DLargeEnv"])
    assert args.head == "3" and not args.eval
    actor_main._check(args)
    args = actor_main.parse_args(["--head", "0-1"])
    assert args.head == "0-1"
    args = actor_main.parse_args(["--eval"])
    assert args.eval
    actor_main._check(args)  # $BHER_HEAD does not conflict with --eval
    with pytest.raises(ValueError, match="exclude"):
        actor_main._check(actor_main.parse_args(["--eval", "--head", "1"]))
    monkeypatch.delenv("BHER_HEAD")
    with pytest.raises(ValueError, match="--head"):
        actor_main._check(actor_main.parse_args(["--env", "Point2DLargeEnv"]))
    assert actor_main.main(["--env", "Point2DLargeEnv"]) == 2  # said before any session


# -- the cluster, as written ---------------------------------------------------------------------


@pytest.mark.slow
def test_compose_cluster_trains_through_a_first_epoch(tmp_path, router, processes) -> None:
    """Every bher service of docker-compose.yml, started with its command as written there."""
    project = compose_local.load(variables=SHORT)
    services = project["services"]
    volume_root = tmp_path / "volumes"
    replicas = int(services["actor"]["deploy"]["replicas"])
    assert replicas == int(SHORT["BHER_HEADS"])
    runs: list[tuple[str, dict, dict[str, str]]] = []
    for name in ("replay", "learner", "evaluator"):
        runs.append((name, services[name], {}))
    for index in range(1, replicas + 1):
        # BHER_HEAD=replica finds the replica index in Docker's DNS (tested above); here each
        # replica is given the head that its index gives
        from bher.actor.main import head_of

        head = head_of(compose_local.environment(services["actor"])["BHER_HEAD"],
                       int(SHORT["BHER_HEADS"]), index=index)
        runs.append((f"actor-{index}", services["actor"], {"BHER_HEAD": head}))
    for name, svc, extra in runs:
        cmd = [router if a == ROUTER else a for a in compose_local.command(svc)]
        argv = map_paths(local_argv(cmd), local_mounts(svc, volume_root))
        env = clean_env(**{**compose_local.environment(svc), **extra})
        processes.start(name, argv, env=env, cwd=tmp_path)
    assert processes.wait("learner", timeout=240) == 0, processes.logs()
    # the evaluator plays the epochs it still holds once training is over, then exits
    assert processes.wait("evaluator", timeout=120) == 0, processes.logs()
    run_dir = volume_root / "runs" / SHORT["BHER_RUN"]
    rows = read_metrics(run_dir / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == [1], processes.logs()
    assert rows[0]["updates"] > 0 and rows[0]["env_steps"] > 0
    assert not math.isnan(rows[0]["success_rate"]), "the evaluator's result did not arrive"
    assert 0.0 <= rows[0]["success_rate"] <= 1.0
    assert (run_dir / "checkpoint.pt").exists()
    assert (run_dir / "replay").is_dir(), "the replay kept nothing on the runs volume"
    # the learner announced the end: the replay leaves by itself
    assert processes.wait("replay", timeout=60) == 0, f"replay\n{processes.logs()}"
    # an actor that was waiting for the replay's answer when the stop came does not see it
    # (actor/service.py reads the control channel only between episodes) and waits for the
    # replay that has gone: `docker compose down` (SIGTERM) stops it cleanly
    stop_actors(processes, [n for n in processes.procs if n.startswith("actor-")])
    for index in range(1, replicas + 1):
        assert f"playing heads [{index - 1}]" in processes.log(f"actor-{index}", 100_000)


def test_child_logs_are_capped_and_the_child_keeps_writing(tmp_path) -> None:
    """A child writes its log with O_APPEND (as `bher run` starts it); past the cap the log
    moves to .1 and the file starts again, and later lines land in the new file."""
    import subprocess
    import sys

    from bher.app.launch import cap_log

    path = tmp_path / "learner.log"
    writer = subprocess.Popen(
        [sys.executable, "-u", "-c",
         "import sys, time\n"
         "for i in range(400):\n"
         "    print('line', i, 'x' * 200, flush=True)\n"
         "    time.sleep(0.005)\n"],
        stdout=path.open("a"), stderr=subprocess.STDOUT)
    cut = 0
    while writer.poll() is None:
        cut += cap_log(path, 20_000)
    writer.wait()
    assert cut >= 1
    older = (tmp_path / "learner.log.1").read_text()
    assert older.startswith("line") and len(older) > 20_000
    latest = path.read_text()
    assert "line 399" in latest and len(latest) < 400 * 220
    assert not latest.startswith("\0")  # appends land at the new end, no hole


def _acl_allows(role: str, message: str, key: str) -> bool:
    """Whether deploy/router-secure.json5 lets `role` send `message` on `key` (ingress)."""
    import json

    cfg = zenoh.Config.from_file(str(DEPLOY / "router-secure.json5"))
    rules = {r["id"]: r for r in json.loads(cfg.get_json("access_control/rules"))}
    policy = next(p for p in json.loads(cfg.get_json("access_control/policies"))
                  if role in p["subjects"])
    ke = zenoh.KeyExpr(key)
    return any(r["permission"] == "allow" and "ingress" in r["flows"]
               and message in r["messages"]
               and any(zenoh.KeyExpr(k).includes(ke) for k in r["key_exprs"])
               for r in (rules[i] for i in policy["rules"]))


def test_every_key_has_an_acl_rule_for_each_role_that_uses_it() -> None:
    """Each key of bher.common.bus.keys, with every role that uses it and how (from the code),
    is allowed by the secured router's ACL. A new key fails here until it is in this table,
    and then until deploy/router-secure.json5 has a rule for it."""
    import inspect

    from bher.common.bus.keys import Keys

    k = Keys("r")
    roles = ("learner", "replay", "actor", "evaluator", "monitor")
    uses: dict[str, list[tuple[str, str, str]]] = {
        "insert": [("actor", "query", k.insert("h0-3"))],
        "all_inserts": [("replay", "declare_queryable", k.all_inserts)],
        "sample": [("replay", "declare_queryable", k.sample), ("learner", "query", k.sample)],
        "stats": [("replay", "declare_queryable", k.stats),
                  *((r, "query", k.stats) for r in roles)],
        "policy_weights": [("learner", "put", k.policy_weights),
                           ("learner", "declare_queryable", k.policy_weights),
                           *((r, m, k.policy_weights) for r in ("actor", "evaluator")
                             for m in ("declare_subscriber", "query"))],
        "policy_part": [("learner", "put", k.policy_part("h3")),
                        ("learner", "declare_queryable", k.policy_part("*")),
                        *((r, m, k.policy_part(p)) for r in ("actor", "evaluator")
                          for m in ("declare_subscriber", "query") for p in ("trunk", "h3"))],
        "critic_weights": [("learner", "put", k.critic_weights),
                           ("learner", "declare_queryable", k.critic_weights),
                           ("replay", "declare_subscriber", k.critic_weights),
                           ("replay", "query", k.critic_weights)],
        "metrics": [("learner", "put", k.metrics("learner")),
                    ("replay", "put", k.metrics("replay")),
                    ("actor", "put", k.metrics("actor-0-3")),
                    ("evaluator", "put", k.metrics("evaluator"))],
        "all_metrics": [("monitor", "declare_subscriber", k.all_metrics)],
        "control": [("learner", "put", k.control), ("monitor", "put", k.control),
                    *((r, "declare_subscriber", k.control) for r in roles)],
        "alive": [(r, "liveliness_token", k.alive(r, "0"))
                  for r in ("learner", "replay", "actor", "evaluator")],
        "all_alive": [(r, m, k.all_alive("evaluator")) for r in roles if r != "monitor"
                      for m in ("declare_liveliness_subscriber", "liveliness_query")],
    }
    members = {name for name, _ in inspect.getmembers(Keys)
               if not name.startswith("_") and name not in ("run", "root")}
    assert members == set(uses), f"keys without an ACL entry in this test: {members - set(uses)}"
    denied = [u for us in uses.values() for u in us if not _acl_allows(*u)]
    assert not denied, f"not allowed by deploy/router-secure.json5: {denied}"
    # and the ACL is not simply open: a role may not act for another
    assert not _acl_allows("actor", "query", k.sample)
    assert not _acl_allows("actor", "put", k.metrics("evaluator"))
    assert not _acl_allows("replay", "put", k.policy_weights)


def test_help_never_prints_the_password(monkeypatch, capsys) -> None:
    """The password's default comes from $BHER_ZENOH_PASSWORD; --help names the variable and
    never shows its value (a screen share or a pasted log would leak it)."""
    from bher.learner import main as learner_main

    monkeypatch.setenv("BHER_ZENOH_PASSWORD", "s3cret-pw")
    with pytest.raises(SystemExit):
        learner_main.parse_args(["--help"])
    out = capsys.readouterr().out
    assert "$BHER_ZENOH_PASSWORD" in out and "s3cret-pw" not in out
    assert learner_main.parse_args([]).bus.password == "s3cret-pw"
