"""Hardening figures: what no input and no crash may do to a run.

Run by hand:  python bench/bench_hardening.py [--rounds 6] [--fuzz 10000] [--load 2]
                                             [--no-run]

1. kill -9 rounds: a `bher-replay` with a data directory under three concurrent writers (each
   resends an insert until it is acknowledged, as actors do) is killed with SIGKILL at random
   moments and restarted; at the end the episodes acknowledged must equal those restored.
2. Fuzz: a `bher run` (Point2DLargeEnv, K = 2, one actor) trains while this process sends
   `--fuzz` invalid messages to every key some process of it serves or follows: random bytes,
   truncated messages and valid messages with one field spoiled (any that the receiver's own
   decoder would accept are not sent). Afterwards every process must be alive, the run must
   still train, and no fuzzed insert may be stored.
3. Memory: the replay's resident memory before and after two bursts of 8 concurrent 100 MB
   inserts (each refused as too large before Python copies it).
4. Ctrl-C: with `--load` busy processes on the machine, the seconds from SIGINT to the exit of
   `bher run` and all its children.

`--no-run` measures 1 only: 2 to 4 need a `bher run` that trains for two epochs.
"""

from __future__ import annotations

import argparse
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from bher.common.bus import session as bus
from bher.common.bus.codec import ProtocolError, decode, encode
from bher.common.bus.keys import Keys
from bher.common.bus.messages import (
    decode_control,
    decode_insert,
    decode_metrics,
    decode_sample_request,
    decode_weights,
    encode_control,
    encode_insert,
    encode_metrics,
    encode_sample_request,
    encode_weights,
)
from bher.common.config.settings import build_config
from bher.common.nets.policy import make_actor, make_critic, make_norm
from bher.common.types import EnvSpec, Episodes

PY = sys.executable
T, K = 50, 2
SPEC = EnvSpec(obs_dim=2, goal_dim=2, act_dim=2, max_u=1.0, horizon=T)  # Point2DLargeEnv


def episodes(rng: np.random.Generator, n: int = 2) -> Episodes:
    def u(*shape: int) -> np.ndarray:
        return rng.uniform(-1, 1, shape).astype(np.float32)

    return Episodes(u(n, T + 1, 2), u(n, T + 1, 2), u(n, T, 2), u(n, T, 2),
                    np.zeros(n, np.float32))


def stats(session: Any, keys: Keys) -> dict | None:
    try:
        return decode(bus.request(session, keys.stats, None, timeout=3.0))
    except (bus.NoReply, bus.RemoteError):
        return None


def descendants(pid: int) -> list[str]:
    """Every process below `pid` (bher run starts a launcher, which starts the roles)."""
    rows = [line.split() for line in subprocess.run(["ps", "-e", "-o", "pid=,ppid="],
                                                    capture_output=True, text=True).stdout
            .splitlines()]
    out, frontier = [], {str(pid)}
    while frontier:
        frontier = {c for c, parent in rows if parent in frontier}
        out.extend(sorted(frontier))
    return out


def wait_for(pred: Any, timeout: float, what: str) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = pred()
        if got:
            return got
        time.sleep(0.2)
    raise TimeoutError(f"timed out waiting for {what}")


# -- 1. kill -9 rounds ------------------------------------------------------------------------


def kill_rounds(rounds: int, tmp: Path) -> dict[str, Any]:
    router, endpoint = bus.open_router()
    keys = Keys("hardening-kill")
    session = bus.open_session(bus.BusOptions(mode="client", connect=[endpoint],
                                              multicast=False))
    cmd = [PY, "-m", "bher.replay.main", "--connect", endpoint, "--no-multicast", "--run",
           keys.run, "--env", "Point2DLargeEnv", "--agent.heads", str(K), "--tolerance", "1e6",
           "--data-dir", str(tmp / "replay"), "--checkpoint-every", "2"]
    log = (tmp / "replay.log").open("a")

    def start() -> subprocess.Popen:
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)

    replay = start()
    wait_for(lambda: stats(session, keys), 60, "the replay")
    acked = [0, 0, 0]
    stop = threading.Event()

    def writer(w: int) -> None:
        rng, seq = np.random.default_rng(w), 0
        actor = f"w{w}"
        while not stop.is_set():
            payload = encode_insert(actor, f"inst{w}", seq, [0, 1], episodes(rng), 0)
            while True:  # resend until acknowledged, as an actor does
                try:
                    reply = decode(bus.request(session, keys.insert(actor), payload, 3.0))
                except (bus.NoReply, bus.RemoteError):
                    time.sleep(0.05)
                    continue
                if reply["type"] == "insert_ok":  # a duplicate: stored before its ack was lost
                    acked[w] += 2
                    break
                time.sleep(0.05)  # busy
            seq += 1

    threads = [threading.Thread(target=writer, args=(w,), daemon=True) for w in range(3)]
    for t in threads:
        t.start()
    rng = random.Random(0)
    restored = []
    try:
        for _ in range(rounds):
            time.sleep(rng.uniform(1.0, 3.0))
            replay.send_signal(signal.SIGKILL)
            replay.wait()
            replay = start()
            st = wait_for(lambda: stats(session, keys), 60, "the restarted replay")
            restored.append(st["inserted_episodes"])
        time.sleep(1.0)
        stop.set()
        for t in threads:
            t.join(30)
        # the writers' last inserts are acknowledged; a restart restores what is stored
        replay.send_signal(signal.SIGKILL)
        replay.wait()
        replay = start()
        st = wait_for(lambda: stats(session, keys), 60, "the last restart")
        final = st["inserted_episodes"]
    finally:
        replay.terminate()
        replay.wait(30)
        session.close()
        router.close()
    return {"rounds": rounds, "acked": sum(acked), "restored": final,
            "restored_per_round": restored, "lost": sum(acked) - final}


# -- 2. fuzz every key of a bher run ----------------------------------------------------------


def _spoil(template: dict[str, Any], rng: random.Random) -> dict[str, Any]:
    bad = [float("nan"), float("inf"), -1, 2**64 - 1, "x" * rng.randint(0, 80), [], {}, None,
           True, b"\x00" * rng.randint(0, 64), {"__nd__": 1, "dtype": "<f4", "shape": [3],
                                                  "data": b"\x00" * 4}]
    msg = dict(template)
    key = rng.choice(list(msg))
    msg[key] = rng.choice(bad)
    if rng.random() < 0.2:
        msg[f"extra{rng.randint(0, 9)}"] = rng.choice(bad)
    return msg


def _fuzz_payload(template: bytes, rng: random.Random) -> bytes:
    r = rng.random()
    if r < 0.3:
        return rng.randbytes(rng.randint(0, 300))
    if r < 0.5:
        return template[: rng.randint(0, len(template) - 1)]
    msg = msgpack.unpackb(template, raw=False)
    return msgpack.packb(_spoil(msg, rng), use_bin_type=True)


def fuzz_run(n: int, tmp: Path, load: int) -> dict[str, Any]:
    out = tmp / "run"
    proc = subprocess.Popen([PY, "-m", "bher.app.cli", "run", "--env", "Point2DLargeEnv",
                             "--epochs", "100000", "--agent.heads", str(K), "--actors", "1",
                             "--out", str(out), "--no-progress"],
                            stdout=(tmp / "run.log").open("w"), stderr=subprocess.STDOUT,
                            start_new_session=True)
    head = wait_for(lambda: re.search(r"router (tcp/\S+), run (\S+),",
                                      (tmp / "run.log").read_text()), 60, "bher run's router")
    endpoint, run = head.group(1), head.group(2)
    keys = Keys(run)
    s = bus.open_session(bus.BusOptions(mode="client", connect=[endpoint], multicast=False))
    result: dict[str, Any] = {}
    loaders: list[subprocess.Popen] = []
    try:
        wait_for(lambda: (out / "metrics.csv").exists()
                 and len((out / "metrics.csv").read_text().splitlines()) >= 2, 180, "an epoch")
        children = descendants(proc.pid)
        cfg = build_config("Point2DLargeEnv", overrides={"agent": {"heads": K}}).agent
        params = {"policy": {k: v for k, v in make_actor(SPEC, cfg).state_dict().items()},
                  "critic": {k: v for k, v in make_critic(SPEC, cfg).state_dict().items()}}
        norm = make_norm(SPEC, cfg).state_dict()
        ep = episodes(np.random.default_rng(0))
        rows_before = len((out / "metrics.csv").read_text().splitlines())
        st0 = stats(s, keys)

        def accepted(kind: str, payload: bytes) -> bool:
            """Whether the receiver's own decoder would take it (then it is not sent)."""
            try:
                if kind == "insert":
                    decode_insert(payload, SPEC, K, K)
                elif kind == "sample":
                    decode_sample_request(payload, K)
                elif kind in ("policy", "critic"):
                    decode_weights(payload, kind, params[kind],
                                   norm if kind == "policy" else {})
                elif kind == "control":
                    decode_control(payload)
                elif kind.startswith("metrics"):
                    decode_metrics(payload, kind.split("/", 1)[1])
                else:
                    return False
            except (ProtocolError, ValueError, TypeError, KeyError):
                return False
            return True

        targets = {  # name: (key, query?, template)
            "insert": (keys.insert("fuzz"), True,
                       encode_insert("fuzz", "f", 0, [0, 1], ep, 0)),
            "sample": (keys.sample, True, encode_sample_request("fuzz", K, 64)),
            "stats": (keys.stats, True, encode("stats", {"digest": False})),
            "policy": (keys.policy_weights, False,
                       encode_weights("policy", 10**6, 0, params["policy"], norm, "fuzz")),
            "critic": (keys.critic_weights, False,
                       encode_weights("critic", 10**6, 0, params["critic"], {}, "fuzz")),
            "policy-query": (keys.policy_weights, True, b""),
            "critic-query": (keys.critic_weights, True, b""),
            "control": (keys.control, False, encode_control("stop")),
            **{f"metrics/{who}": (keys.metrics(who), False, encode_metrics(
                who, "eval", {"epoch": 1, "version": 1, "success_rate": 1.0, "eval_s": 0.0}))
               for who in ("evaluator", "learner", "replay", "actor-h0-1")},
        }
        rng = random.Random(1)
        sent: dict[str, int] = {}
        t0 = time.monotonic()
        for name, (key, query, template) in targets.items():
            pub = None if query else bus.publisher(s, key)
            count = 0
            while count < n:
                payload = _fuzz_payload(template, rng) if template else rng.randbytes(
                    rng.randint(0, 64))
                if accepted(name, payload):
                    continue
                if query:
                    try:
                        bus.request(s, key, payload, timeout=5.0)
                    except (bus.NoReply, bus.RemoteError, ProtocolError):
                        pass
                else:
                    pub.put(payload)
                count += 1
            if pub is not None:
                pub.undeclare()
            sent[name] = count
        result["fuzz_s"] = round(time.monotonic() - t0, 1)
        time.sleep(2.0)
        alive = {c: subprocess.run(["ps", "-o", "args=", "-p", c], capture_output=True,
                                   text=True).stdout.strip() for c in children}
        result["children_alive"] = sum(bool(v) for v in alive.values())
        result["children"] = len(children)
        result["bher_run_alive"] = proc.poll() is None
        st1 = wait_for(lambda: stats(s, keys), 30, "the replay's stats")
        result["fuzz_inserts_stored"] = st1["inserts_by_actor"].get("fuzz", 0)
        result["replay_errors_counted"] = st1["errors_total"] - st0["errors_total"]
        result["sent_per_key"] = sent
        wait_for(lambda: len((out / "metrics.csv").read_text().splitlines()) > rows_before + 1,
                 120, "training to go on after the fuzz")
        result["still_trains"] = True

        # 3. memory: 8 concurrent 100 MB inserts to the replay
        replay_pid = next(c for c, a in alive.items() if "bher.replay.main" in a)

        def rss_mb() -> float:
            for line in Path(f"/proc/{replay_pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
            return float("nan")

        result["replay_rss_before_mb"] = round(rss_mb(), 1)
        big = b"\x00" * (100 << 20)

        def oversized() -> None:
            try:
                bus.request(s, keys.insert("fuzz"), big, timeout=30.0)
            except (bus.NoReply, bus.RemoteError):
                pass

        after = []
        for _ in range(2):  # a second burst shows whether what stays is bounded
            burst = [threading.Thread(target=oversized) for _ in range(8)]
            for t in burst:
                t.start()
            for t in burst:
                t.join(60)
            time.sleep(2.0)
            after.append(round(rss_mb(), 1))
        result["replay_rss_after_mb"] = " / ".join(map(str, after))

        # 4. Ctrl-C on a loaded machine
        loaders = [subprocess.Popen([PY, "-c", "while True: pass"]) for _ in range(load)]
        time.sleep(1.0)
        os.killpg(proc.pid, signal.SIGINT)
        t0 = time.monotonic()
        proc.wait(timeout=60)
        while any(Path(f"/proc/{c}").exists() for c in children) and \
                time.monotonic() - t0 < 60:
            time.sleep(0.05)
        result["ctrl_c_s"] = round(time.monotonic() - t0, 2)
        result["exit_code"] = proc.returncode
    finally:
        for p in loaders:
            p.kill()
        s.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    return result


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=6, help="kill -9 rounds")
    p.add_argument("--fuzz", type=int, default=10_000, help="fuzzed messages per key")
    p.add_argument("--load", type=int, default=2, help="busy processes during Ctrl-C")
    p.add_argument("--no-run", action="store_true",
                   help="the kill -9 rounds only (no bher run: no fuzz, memory or Ctrl-C figures)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as tmp:
        kill = kill_rounds(args.rounds, Path(tmp))
        fuzz = None if args.no_run else fuzz_run(args.fuzz, Path(tmp), args.load)
    print("| figure | value |\n|---|---|")
    print(f"| kill -9 rounds of the replay (3 writers) | {kill['rounds']} |")
    print(f"| episodes acknowledged / restored / lost | {kill['acked']} / {kill['restored']} / "
          f"{kill['lost']} |")
    if fuzz is None:
        print("\nrestored after each round:", kill["restored_per_round"])
        return 0 if kill["lost"] == 0 else 1
    print(f"| fuzzed messages per key | {min(fuzz['sent_per_key'].values())} at each of "
          f"{len(fuzz['sent_per_key'])} targets ({fuzz['fuzz_s']} s) |")
    print(f"| processes alive after the fuzz | {fuzz['children_alive']} of "
          f"{fuzz['children']} children, bher run {'alive' if fuzz['bher_run_alive'] else 'DEAD'}"
          f" |")
    print(f"| fuzzed inserts stored | {fuzz['fuzz_inserts_stored']} |")
    print(f"| bad messages the replay counted | {fuzz['replay_errors_counted']} |")
    print(f"| training went on after the fuzz | {fuzz['still_trains']} |")
    print(f"| replay RSS before / after one, two bursts of 8 x 100 MB inserts | "
          f"{fuzz['replay_rss_before_mb']} / {fuzz['replay_rss_after_mb']} MB |")
    print(f"| Ctrl-C to every process gone, {args.load} busy processes | {fuzz['ctrl_c_s']} s "
          f"(exit {fuzz['exit_code']}) |")
    print("\nper key:", fuzz["sent_per_key"])
    print("restored after each round:", kill["restored_per_round"])
    return 0 if kill["lost"] == 0 and fuzz["fuzz_inserts_stored"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
