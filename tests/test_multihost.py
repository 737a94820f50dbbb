"""Several hosts on one machine: every process in its own network namespace, over veth links.

The test makes a switch (a namespace holding a bridge) and one namespace per host, each with
its own address on 10.231.0.0/24 and a veth link to the switch: two routers (A, and B joined to
A as a second machine's router would be), the replay, the learner, the evaluator and two
actors, one a client of router A (a second machine's actor that connects to the first machine's
router) and one of router B. Training crosses the links to a first epoch. Shared memory is off,
so every byte goes over the links. It skips where namespaces cannot be made (not root, no
iproute2) and removes every namespace and process it made, pass or fail.

The actors take their heads as the compose replicas do (BHER_HEAD=replica): each namespace has
its own /etc/hosts and /etc/resolv.conf (`ip netns exec` mounts /etc/netns/NS/ over /etc/), and
a DNS server on its own host answers the reverse query of an actor's address with a compose
container name, as Docker's embedded DNS does.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

from bher.common.metrics import read_metrics

ROOT = Path(__file__).resolve().parents[1]
SUBNET = "10.231.0"
PREFIX = f"bher{os.getpid() % 100000}"
HOSTS = {  # namespace suffix -> address
    "ra": f"{SUBNET}.1", "rb": f"{SUBNET}.2", "replay": f"{SUBNET}.3",
    "learner": f"{SUBNET}.4", "eval": f"{SUBNET}.5", "actor0": f"{SUBNET}.6",
    "actor1": f"{SUBNET}.7", "dns": f"{SUBNET}.8",
}
# Docker's embedded DNS, for the PTR queries of the actors: address -> container name
DNS_SERVER = r"""
import socket, struct, sys
names = dict(a.split("=", 1) for a in sys.argv[1:])
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("0.0.0.0", 53))
print("dns ready", flush=True)
while True:
    q, addr = s.recvfrom(512)
    pos, labels = 12, []
    while q[pos]:
        labels.append(q[pos + 1:pos + 1 + q[pos]].decode())
        pos += 1 + q[pos]
    question = q[12:pos + 5]
    name = names.get(".".join(reversed(labels[:4])))
    if name is None:
        s.sendto(q[:2] + struct.pack(">HHHHH", 0x8183, 1, 0, 0, 0) + question, addr)
        continue
    rdata = b"".join(bytes([len(p)]) + p.encode() for p in name.split(".")) + b"\0"
    rr = struct.pack(">HHHIH", 0xC00C, 12, 1, 600, len(rdata)) + rdata
    s.sendto(q[:2] + struct.pack(">HHHHH", 0x8180, 1, 1, 0, 0) + question + rr, addr)
"""




@pytest.mark.slow
def test_training_crosses_veth_links_between_namespaces(tmp_path, network, hosts) -> None:
    ns = {name: network.host(name, address) for name, address in HOSTS.items()}
    a, b = f"tcp/{HOSTS['ra']}:7447", f"tcp/{HOSTS['rb']}:7447"
    # router A: deploy/router.json5 as it is (it listens on tcp/0.0.0.0:7447); router B joins A
    plain = (ROOT / "deploy" / "router.json5").read_text()
    joined = plain.replace("connect: { endpoints: [] }", f'connect: {{ endpoints: ["{a}"] }}')
    assert joined != plain, "deploy/router.json5 has no `connect: { endpoints: [] }` to fill"
    (tmp_path / "router-b.json5").write_text(joined)
    router = ["-m", "bher.app.router", "--no-shm", "--config"]
    hosts.start("router-a", ns["ra"], [*router, str(ROOT / "deploy" / "router.json5")])
    hosts.wait_log("router-a", "routing on", 30)
    hosts.start("router-b", ns["rb"], [*router, str(tmp_path / "router-b.json5")])
    hosts.wait_log("router-b", "routing on", 30)

    def bus_args(endpoint: str) -> list[str]:
        return ["--connect", endpoint, "--no-multicast", "--no-shm", "--run", "multihost",
                "--env", "Point2DLargeEnv", "--agent.heads", "2"]

    # the actors' Docker-like name service: /etc/hosts names this host, DNS names its replica
    hosts.start("dns", ns["dns"], ["-c", DNS_SERVER,
                                   f"{HOSTS['actor0']}=bher-actor-1.bher_default",
                                   f"{HOSTS['actor1']}=bher-actor-2.bher_default"])
    hosts.wait_log("dns", "dns ready", 30)
    for actor in ("actor0", "actor1"):
        network.etc(actor, hosts=f"127.0.0.1 localhost\n{HOSTS[actor]} {socket.gethostname()}\n",
                    resolv_conf=f"nameserver {HOSTS['dns']}\n")

    run_dir = tmp_path / "run"
    hosts.start("replay", ns["replay"], ["-m", "bher.replay.main", *bus_args(a),
                                         "--data-dir", str(tmp_path / "replay")])
    hosts.start("learner", ns["learner"], ["-m", "bher.learner.main", *bus_args(a),
                                           "--epochs", "1", "--out", str(run_dir),
                                           "--no-tensorboard"])
    hosts.start("evaluator", ns["eval"], ["-m", "bher.actor.main", "--eval", *bus_args(a),
                                          "--n-test-rollouts", "5", "--out", str(run_dir)])
    for actor, endpoint in (("actor0", a), ("actor1", b)):
        hosts.start(actor, ns[actor], ["-m", "bher.actor.main", *bus_args(endpoint)],
                    BHER_HEAD="replica")

    assert hosts.wait("learner", timeout=240) == 0, hosts.logs()
    assert hosts.wait("evaluator", timeout=120) == 0, hosts.logs()  # its last epochs, then out
    rows = read_metrics(run_dir / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == [1], hosts.logs()
    assert rows[0]["updates"] > 0 and 0.0 <= rows[0]["success_rate"] <= 1.0, rows
    for name, head in (("actor0", 0), ("actor1", 1)):
        log = hosts.log(name)
        assert f"compose replica {head + 1} of 2 heads: head {head}" in log, hosts.logs()
        assert f"playing heads [{head}]" in log and "weights version" in log, hosts.logs()
    # over the links: the weights (~0.8 MB a publication) to each actor and the evaluator,
    # the episodes from the actors, the minibatches (5 x 2 heads x 64 transitions) to the
    # learner, and actor1's traffic through router B
    traffic = {h: (network.bytes(h, "rx"), network.bytes(h, "tx")) for h in HOSTS}
    for host in ("actor0", "actor1", "eval"):
        assert traffic[host][0] > 500_000, traffic
    for host in ("actor0", "actor1"):
        assert traffic[host][1] > 5_000, traffic
    assert traffic["learner"][1] > 1_000_000 and traffic["learner"][0] > 20_000, traffic
    assert traffic["rb"][0] > 500_000 and traffic["rb"][1] > 500_000, traffic
    for name in ("replay", "evaluator"):
        assert hosts.wait(name, timeout=60) == 0, f"{name}\n{hosts.logs()}"
