"""Weights across hosts: bytes on the learner host's link per publication, and fan-out latency.

Hosts are network namespaces on this machine, each linked to a switch by a veth pair (root and
iproute2 needed). Host A runs a Zenoh router and a publisher of the real policy-weights message
of --env at --heads (what the learner publishes); each of --remote-hosts hosts runs
--subscribers sessions subscribed to the weights, as that many actors would be. Two layouts, in
one run:

- per-host: each remote host runs its own router, joined to A's; its subscribers connect to it.
  A's router sends each publication once per remote router.
- direct: the subscribers of every remote host connect to A's router themselves. A's router
  sends each publication once per subscriber.

With `--parts H` a publication is the policy as the learner also publishes it, in parts (the
trunk with the normalizer and each head, `weights/policy/<part>`), and remote host i's
subscribers follow the trunk and H heads of their own (heads i*H to i*H + H - 1, mod K), as
actors playing those heads do (`--spread`: subscriber s of each host the trunk and heads s*H ..,
so that a host's subscribers between them follow every head); without it, the whole message.
`--local-shm` turns on shared memory between each remote host's router and its subscribers, as
on a real host (A's router keeps it off, so every byte to a remote host crosses A's link).

Bytes are A's veth link's transmit counter over the publications (the weights, and every other
byte A sends meanwhile: Zenoh's keep-alives, declarations). Latency is from the put to each
subscriber's receipt (the namespaces share one clock), over publications x subscribers samples
(x the parts each follows), and per version from its first message's put to its last message at
its last subscriber.

    python bench/bench_hosts.py                       # 2 remote hosts x 16 subscribers, 100 puts
    python bench/bench_hosts.py --remote-hosts 2 --subscribers 128 --publications 100
    python bench/bench_hosts.py --parts 4             # each host's actors play 4 of the 8 heads
    python bench/bench_hosts.py --json                # one JSON line per layout, for the test
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from netns import Network, ip, why_no_namespaces  # noqa: E402

SUBNET = "10.232.0"
PORT = 7447

# A subscriber host: SUBS client sessions on one endpoint, each following the weights keys;
# each receipt's (session, publication index, put time, receipt time) goes to stdout at the end.
SUBSCRIBER = r"""
import json, sys, threading, time, zenoh
endpoint, subs = sys.argv[1], int(sys.argv[3])
sets = [ks.split(",") for ks in sys.argv[2].split("|")]  # session j follows sets[j % len]
expected = int(sys.argv[4]) * len(sets[0])
shm = sys.argv[6]
def session():
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/shared_memory/enabled", shm)
    return zenoh.open(c)
got, lock, done = [], threading.Lock(), threading.Event()
def on_sample(j, sample):
    now = time.time()
    i, sent = sample.attachment.to_string().split(",")
    with lock:
        got.append((j, int(i), float(sent), now))
        if len(got) >= subs * expected:
            done.set()
sessions = [session() for _ in range(subs)]
subscribers = [s.declare_subscriber(key, lambda x, j=j: on_sample(j, x))
               for j, s in enumerate(sessions) for key in sets[j % len(sets)]]
print("ready", flush=True)
done.wait(float(sys.argv[5]))
print(json.dumps(got), flush=True)
for s in sessions:
    s.close()
"""

# The publisher on host A: waits for "go" on stdin, puts the payload N times, then reports.
PUBLISHER = r"""
import json, sys, time, zenoh
endpoint, keys, paths = sys.argv[1], sys.argv[2].split(","), sys.argv[3].split(",")
n, gap = int(sys.argv[4]), float(sys.argv[5])
payloads = [open(path, "rb").read() for path in paths]
c = zenoh.Config()
c.insert_json5("mode", '"client"')
c.insert_json5("connect/endpoints", json.dumps([endpoint]))
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("transport/shared_memory/enabled", "false")
s = zenoh.open(c)
pubs = [s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        for key in keys]
print("ready", flush=True)
sys.stdin.readline()
for i in range(n):
    for pub, payload in zip(pubs, payloads):
        pub.put(payload, attachment=f"{i},{time.time()!r}")
    time.sleep(gap)
print("sent", flush=True)
sys.stdin.readline()
s.close()
"""


def weights_payloads(env: str, heads: int) -> dict[str, bytes]:
    """The policy-weights messages the learner publishes for this env and K: the whole ("")
    and each part."""
    from bher.common.bus.messages import TRUNK, encode_weights, policy_parts
    from bher.common.config.settings import build_config
    from bher.common.envs.registry import spec_for
    from bher.learner.ddpg import MultiHeadDDPG

    cfg = build_config(env, overrides={"agent": {"heads": heads}})
    spec = spec_for(cfg.env)
    agent = MultiHeadDDPG(spec, cfg.agent, cfg.gamma(spec.horizon))
    actor, norm = agent.actor_state(), agent.norm_state()
    out = {"": encode_weights("policy", 1, 1, actor, norm)}
    for part, params in policy_parts(actor, heads).items():
        out[part] = encode_weights("policy", 1, 1, params, norm if part == TRUNK else {}, "",
                                   part)
    return out


class Layout:
    """One layout's processes on the network; stopped and logged in `close`."""

    def __init__(self, net: Network, hosts: dict[str, str], log_dir: Path) -> None:
        self.net, self.hosts, self.log_dir = net, hosts, log_dir
        self.procs: list[subprocess.Popen] = []

    def start(self, host: str, name: str, *args: str, stdin: bool = False) -> subprocess.Popen:
        log = (self.log_dir / f"{name}.err").open("w")
        p = subprocess.Popen(["ip", "netns", "exec", self.hosts[host], sys.executable, *args],
                             stdout=subprocess.PIPE, stderr=log, text=True,
                             stdin=subprocess.PIPE if stdin else subprocess.DEVNULL)
        self.procs.append(p)
        return p

    def router(self, host: str, *connect: str, shm: bool = False) -> None:
        args = ["-m", "bher.app.router", "--listen", f"tcp/0.0.0.0:{PORT}"]
        if not shm:
            args.append("--no-shm")
        for c in connect:
            args += ["--connect", c]
        p = self.start(host, f"router-{host}", *args)
        line = p.stdout.readline() if p.stdout else ""
        if "routing on" not in line:
            raise RuntimeError(f"router on {host} did not start: {line!r}")

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def measure(net: Network, addresses: dict[str, str], layout: str, args: argparse.Namespace,
            files: dict[str, Path], log_dir: Path) -> dict[str, float]:
    from bher.common.bus.keys import Keys
    from bher.common.bus.messages import TRUNK, head_part

    keys = Keys("hosts")
    remote = [h for h in addresses if h != "a"]
    if args.parts:  # the publisher sends every part; host i follows the trunk and its heads
        sent_parts = [p for p in files if p]
        follows = {h: [[TRUNK, *(head_part((i * args.parts + j) % args.heads)
                                 for j in range(args.parts))]] for i, h in enumerate(remote)}
        if args.spread:  # a host's session s follows heads s*H .. s*H + H - 1 (mod K)
            follows = {h: [[TRUNK, *(head_part((s * args.parts + j) % args.heads)
                                     for j in range(args.parts))] for s in range(args.heads)]
                       for h in remote}
    else:
        sent_parts, follows = [""], {h: [[""]] for h in remote}

    def key(part: str) -> str:
        return keys.policy_part(part) if part else keys.policy_weights

    a = f"tcp/{addresses['a']}:{PORT}"
    run = Layout(net, {h: net.links[h][0] for h in addresses}, log_dir)
    try:
        run.router("a")
        if layout == "per-host":
            for h in remote:  # A's router has it off: nothing crosses A's link through it
                run.router(h, a, shm=args.local_shm)
        endpoint = {h: f"tcp/127.0.0.1:{PORT}" if layout == "per-host" else a for h in remote}
        subs = [run.start(h, f"subs-{h}-{layout}", "-c", SUBSCRIBER, endpoint[h],
                          "|".join(",".join(key(p) for p in f) for f in follows[h]),
                          str(args.subscribers),
                          str(args.publications), "120",
                          "true" if args.local_shm and layout == "per-host" else "false")
                for h in remote]
        pub = run.start("a", f"pub-{layout}", "-c", PUBLISHER, a,
                        ",".join(key(p) for p in sent_parts),
                        ",".join(str(files[p]) for p in sent_parts),
                        str(args.publications), str(args.gap), stdin=True)
        for p in [*subs, pub]:
            line = p.stdout.readline() if p.stdout else ""
            if line.strip() != "ready":
                raise RuntimeError(f"a process did not start ({line!r}); logs in {log_dir}")
        time.sleep(2.0)  # the subscriptions reach A's router (through the remote routers)
        before = net.bytes("a", "tx")
        assert pub.stdin is not None and pub.stdout is not None
        pub.stdin.write("go\n")
        pub.stdin.flush()
        pub.stdout.readline()  # "sent"
        receipts = []  # (host, session, publication, put time, receipt time)
        for h, p in zip(remote, subs, strict=True):
            out = p.stdout.readline() if p.stdout else ""
            receipts += [(h, *r) for r in json.loads(out or "[]")]
        sent = net.bytes("a", "tx") - before
        pub.stdin.write("stop\n")
        pub.stdin.flush()
    finally:
        run.close()
    n, size = args.publications, files[""].stat().st_size  # per the whole message
    expected = sum(len(f[0]) for f in follows.values()) * args.subscribers * n
    lat = np.array([(r - s) * 1e3 for *_, s, r in receipts]) if receipts else np.array([np.nan])
    # A version reaches a subscriber when the last of its messages does (its first put the
    # start), and its fan-out ends at its last subscriber: per publication, over the complete.
    first_put: dict[int, float] = {}
    last_in: dict[tuple[str, int, int], tuple[int, float]] = {}
    for h, j, i, s, r in receipts:
        first_put[i] = min(first_put.get(i, s), s)
        got, latest = last_in.get((h, j, i), (0, 0.0))
        last_in[(h, j, i)] = (got + 1, max(latest, r))
    per_host = {h: len(f[0]) for h, f in follows.items()}
    done_at: dict[int, list[float]] = {}
    for (h, _, i), (got, r) in last_in.items():
        if got == per_host[h]:
            done_at.setdefault(i, []).append(r)
    subscribers = args.subscribers * len(remote)
    fan = np.array([(max(rs) - first_put[i]) * 1e3 for i, rs in done_at.items()
                    if len(rs) == subscribers]) if done_at else np.array([np.nan])
    return {"layout": layout, "remote_hosts": len(remote), "subscribers": args.subscribers,
            "publications": n, "payload_bytes": size, "received": len(receipts),
            "expected": expected, "link_bytes_per_publication": sent / n,
            "per_payload": sent / n / size, "per_host_payload": sent / n / size / len(remote),
            "latency_p50_ms": float(np.percentile(lat, 50)),
            "latency_p99_ms": float(np.percentile(lat, 99)), "latency_max_ms": float(lat.max()),
            "latency_samples": len(receipts),
            "fanout_p50_ms": float(np.percentile(fan, 50)),
            "fanout_p99_ms": float(np.percentile(fan, 99)), "fanout_max_ms": float(fan.max()),
            "fanout_versions": int(np.isfinite(fan).sum())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--remote-hosts", type=int, default=2, help="hosts of actors (default 2)")
    p.add_argument("--subscribers", type=int, default=16,
                   help="subscribers (actors) per remote host (default 16)")
    p.add_argument("--publications", type=int, default=100, help="puts (default 100)")
    p.add_argument("--gap", type=float, default=0.2, help="seconds between puts (default 0.2)")
    p.add_argument("--env", default="FetchReach", help="whose weights (default FetchReach)")
    p.add_argument("--heads", type=int, default=8, help="K of those weights (default 8)")
    p.add_argument("--layouts", default="per-host,direct", help="default per-host,direct")
    p.add_argument("--parts", type=int, default=0, metavar="H",
                   help="publish the policy's parts; each remote host follows the trunk and H "
                        "heads (default 0: the whole message)")
    p.add_argument("--spread", action="store_true",
                   help="with --parts: a host's subscribers between them follow every head "
                        "(subscriber s the trunk and heads s*H ..), as a host's actors playing "
                        "all K heads; without it every subscriber of host i follows host i's")
    p.add_argument("--local-shm", action="store_true",
                   help="per-host: shared memory between each remote host's router and its "
                        "subscribers (as on a real host); A's router keeps it off, so A's link "
                        "still carries every byte")
    p.add_argument("--json", action="store_true", help="one JSON line per layout")
    args = p.parse_args(argv)
    if args.remote_hosts < 1 or args.subscribers < 1 or args.publications < 1:
        p.error("--remote-hosts, --subscribers and --publications must be >= 1")
    layouts = [x.strip() for x in args.layouts.split(",") if x.strip()]
    if not layouts or any(x not in ("per-host", "direct") for x in layouts):
        p.error("--layouts: per-host and/or direct")
    prefix = f"bh{os.getpid() % 100000}"
    why = why_no_namespaces(prefix)
    if why:
        print(f"bench_hosts: {why}", file=sys.stderr)
        return 2
    if not 0 <= args.parts <= args.heads:
        p.error(f"--parts must be in [0, --heads], got {args.parts}")
    with tempfile.TemporaryDirectory() as tmp:
        files = {}
        for part, payload in weights_payloads(args.env, args.heads).items():
            files[part] = Path(tmp) / f"weights-{part or 'whole'}.bin"
            files[part].write_bytes(payload)
        net = Network(prefix)
        try:
            addresses = {"a": f"{SUBNET}.1"}
            addresses.update({f"h{i}": f"{SUBNET}.{i + 2}" for i in range(args.remote_hosts)})
            for host, address in addresses.items():
                net.host(host, address)
            rows = [measure(net, addresses, layout, args, files, Path(tmp))
                    for layout in layouts]
        finally:
            net.close()
            left = ip("netns", "list", check=False).stdout
            if prefix + "-" in left:
                print(f"bench_hosts: namespaces left behind: {left}", file=sys.stderr)
    if args.json:
        for row in rows:
            print(json.dumps(row))
        return 0
    what = (f"as parts, each subscriber following the trunk and {args.parts} heads"
            f"{' (a host between its subscribers: every head)' if args.spread else ''}"
            if args.parts else "whole")
    print(f"{args.env} policy weights, K={args.heads}: {rows[0]['payload_bytes']:,} bytes, "
          f"sent {what}; "
          f"{args.remote_hosts} remote hosts x {args.subscribers} subscribers, "
          f"{args.publications} publications {args.gap:g} s apart; shared memory "
          f"{'between each remote host router and its subscribers' if args.local_shm else 'off'}"
          f"\n")
    print("| layout | received | bytes on A's link per publication | / payload | "
          "/ (remote hosts x payload) | per message: latency p50 / p99 / max ms | "
          "per version, to its last subscriber: fan-out p50 / p99 / max ms (versions) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['layout']} | {r['received']} of {r['expected']} | "
              f"{r['link_bytes_per_publication']:,.0f} | {r['per_payload']:.2f} | "
              f"{r['per_host_payload']:.2f} | {r['latency_p50_ms']:.1f} / "
              f"{r['latency_p99_ms']:.1f} / {r['latency_max_ms']:.1f} | "
              f"{r['fanout_p50_ms']:.1f} / {r['fanout_p99_ms']:.1f} / "
              f"{r['fanout_max_ms']:.1f} ({r['fanout_versions']}) |")
    print(f"\n(per message: over publications x subscribers x messages followed, "
          f"{rows[0]['latency_samples']} receipts per layout; per version: from its first "
          f"message's put to its last message at its last subscriber, over the versions every "
          f"subscriber completed; a p99 over 100 versions is about their second largest)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
