"""Three hosts, a router on each (the per-host layout): network namespaces on this machine.

Host A runs its router, the replay, the learner and the evaluator; hosts B and C each run a
router joined to A's and actors that connect to their own host's router. Shared memory is off,
so every byte between hosts crosses a veth link.

- The weights cross A's link once per remote host, not once per remote actor
  (bench/bench_hosts.py measures it; here at its smallest).
- A short FetchReach run trains across the three; host B's router is killed mid-run and
  started again: its actors reconnect (with a retry period of 200 ms to 1 s, so that they
  are back while the run goes on: host C's actors alone could finish it), their inserts are
  answered again, they play newer weights, and every insert an actor saw acknowledged is in
  the replay.

Skipped where namespaces cannot be made (not root, no iproute2).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import wait_for
from netns import why_no_namespaces

from bher.common.metrics import read_metrics

ROOT = Path(__file__).resolve().parents[1]
PREFIX = f"bh3{os.getpid() % 10000}"
SUBNET = "10.233.0"
ADDRESS = {"a": f"{SUBNET}.1", "b": f"{SUBNET}.2", "c": f"{SUBNET}.3"}
LOCAL = "tcp/127.0.0.1:7447"




def test_weights_cross_the_learners_link_once_per_host() -> None:
    why = why_no_namespaces(f"bhb{os.getpid() % 10000}")
    if why:
        pytest.skip(why)
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_hosts.py"),
                          "--subscribers", "4", "--publications", "8", "--gap", "0.1",
                          "--local-shm", "--json"], capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-3000:]
    rows = {r["layout"]: r for r in map(json.loads, out.stdout.splitlines())}
    per_host, direct = rows["per-host"], rows["direct"]
    for r in rows.values():
        assert r["received"] == r["expected"] == 2 * 4 * 8, r
    # per-host routers: within 1.1x of (remote hosts x payload); without: one per subscriber
    assert 0.95 <= per_host["per_host_payload"] <= 1.1, per_host
    assert direct["per_payload"] >= 0.95 * 2 * 4, direct


@pytest.mark.slow
def test_training_across_three_hosts_survives_a_router_restart(tmp_path, network, hosts):
    ns = {h: network.host(h, a) for h, a in ADDRESS.items()}
    router = ["-m", "bher.app.router", "--no-shm", "--listen", "tcp/0.0.0.0:7447"]
    to_a = ["--connect", f"tcp/{ADDRESS['a']}:7447"]
    hosts.start("router-a", ns["a"], [*router])
    hosts.wait_log("router-a", "routing on", 30)
    for h in ("b", "c"):
        hosts.start(f"router-{h}", ns[h], [*router, *to_a])
        hosts.wait_log(f"router-{h}", "routing on", 30)

    epochs, cycles = 8, 5
    common = ["--connect", LOCAL, "--no-multicast", "--no-shm", "--run", "three",
              "--env", "FetchReach", "--agent.heads", "4", "--n-cycles", str(cycles)]
    run_dir = tmp_path / "run"
    hosts.start("replay", ns["a"], ["-m", "bher.replay.main", *common,
                                    "--data-dir", str(tmp_path / "replay")])
    hosts.start("learner", ns["a"], ["-m", "bher.learner.main", *common, "--epochs",
                                     str(epochs), "--out", str(run_dir), "--no-tensorboard"])
    hosts.start("evaluator", ns["a"], ["-m", "bher.actor.main", "--eval", *common,
                                       "--n-test-rollouts", "2", "--out", str(run_dir)])
    retry = tmp_path / "retry.json5"  # Zenoh's client reconnect period, shortened
    retry.write_text("{ connect: { retry: { period_init_ms: 200, period_max_ms: 1000, "
                     "period_increase_factor: 2 } } }")
    for h, heads in (("b", (0, 1)), ("c", (2, 3))):
        for head in heads:
            hosts.start(f"actor{head}", ns[h], ["-m", "bher.actor.main", *common,
                                                "--zenoh-config", str(retry),
                                                "--head", str(head)])

    metrics = run_dir / "metrics.csv"

    def epochs_done() -> int:
        return len(read_metrics(metrics)) if metrics.exists() else 0

    wait_for(lambda: epochs_done() >= 2, 300, f"two epochs\n{hosts.logs()}")
    hosts.procs["router-b"].kill()  # host B loses its router: its actors lose the bus
    hosts.procs["router-b"].wait()
    time.sleep(0.5)
    hosts.start("router-b", ns["b"], [*router, *to_a])
    hosts.wait_log("router-b", "routing on", 30)

    assert hosts.wait("learner", timeout=600) == 0, hosts.logs()
    # the evaluator plays the epochs it still holds once training is over, then exits
    assert hosts.wait("evaluator", timeout=120) == 0, hosts.logs()
    rows = read_metrics(metrics)
    assert [int(r["epoch"]) for r in rows] == list(range(1, epochs + 1)), rows
    # a random or frozen FetchReach policy succeeds in a few percent of episodes
    assert max(r["success_rate"] for r in rows) >= 0.5, rows
    for name in ("replay", "actor0", "actor1", "actor2", "actor3"):
        hosts.wait(name, timeout=60)
    stored = json.loads(re.search(r"episodes stored by actor (\{.*\})",
                                  hosts.log("replay")).group(1))
    for head in range(4):
        log = hosts.log(f"actor{head}")
        m = re.search(r"actor (\S+) stops after (\d+) episodes \((\d+) unacknowledged\), "
                      r"weights version (-?\d+)", log)
        assert m, f"actor{head}\n{log}"
        ident, acked, version = m.group(1), int(m.group(2)), int(m.group(4))
        # nothing acknowledged is lost (a resend whose first try was stored counts once)
        assert stored.get(ident, 0) >= acked > 0, (ident, acked, stored)
        if head in (0, 1):  # B's actors came back: answered again, and newer weights played
            assert "replay answered again" in log, (ident, log)
            assert version >= 3 * cycles + 1, (ident, version, log)
