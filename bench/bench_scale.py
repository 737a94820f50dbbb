"""How many actors one replay, one router and one learner serve: simulated actors on the real bus.

Run by hand:  python bench/bench_scale.py [--quick] [--env FetchReach] [--actors 1 2 4 ... 256]

For the whole sweep one `bher-router` process and one `bher-replay` process (the env's preset,
the rate limiter at `--tolerance` cycles, 1 by default as for a user, `1e9` to open it wide;
episode log fsynced in a temporary directory unless --no-persist) run on loopback. Per N:
- N simulated actors, each its own Zenoh client session, spread over `--procs` processes:
  no simulator and no torch. Actor i plays head i mod K: it sends valid inserts of the env's
  shapes (C/K episodes, random finite values, actions within max_u) one at a time, each as soon
  as the previous one is acknowledged (or at --rate episodes/s), resending on `busy`, and
  subscribes to the learner's `weights/policy` as a real actor does, decoding each message;
- a simulated learner in this process: per cycle it draws the preset's n_batches minibatches
  (K x B each, through the learner's own client `BusReplay` with `--prefetch` requests in
  flight, decoded and checked as the learner does), spends `--update-ms` on each "update"
  (a sleep: the time a GPU, or the CPU learner, takes; no gradient step here), and then
  publishes real policy and critic weights (the preset's networks, 2.4 MB each for
  FetchReach) on the real keys, at most --publish-hz cycles a second. Its utilization is
  the time in updates over the window's wall time; the window starts after its first cycle
  (the warm-up of B_h's first refill is not counted).
Printed per N: the learner's utilization, episodes/s stored (the replay's count) and
acknowledged (the actors'), ack latency p50/p99, the learner's sample latency p50/p99 (and
how many samples carry them: a "p99" of fewer than 100 is a maximum), weights publications/s
(and how many) and their
fan-out (publish to the last of the N subscribers, p50/p99 over publications) with the bytes/s
delivered, CPU ms per stored episode of the replay and of the router, the replay's RSS, and
what was refused, dropped or lost: busy replies, error replies, publications that a subscriber
never got, and acknowledged episodes that the replay does not count; then the replay's own
figures: B_h refills in the window and the longest refill's wall time (scored beside the
serve thread with --replay-args "--scorer-workers W"), and the serve thread's longest stall
since the replay started (refill, checkpoint, anything between two requests) and the longest
a checkpoint held it; and the longest the learner's loop spent publishing one version (encode
and hand-over; on a checkout without bher.learner.publisher, the puts themselves). A replay
from a checkout without these figures shows nan.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

QUICK_ACTORS = (1, 16, 64, 256)
FULL_ACTORS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


@dataclass
class ActorResult:
    """What one worker process's actors saw in one window."""

    acked: int = 0  # episodes the replay acknowledged as stored
    inserts: int = 0
    busy: int = 0
    errors: int = 0
    codes: dict[str, int] = field(default_factory=dict)  # error replies by code
    no_reply: int = 0
    ack_ms: list[float] = field(default_factory=list)
    receipts: dict[int, list[float]] = field(default_factory=dict)  # version -> wall times
    weights_bytes: int = 0


def _episodes(spec: Any, e: int, rng: np.random.Generator) -> Any:
    from bher.common.types import Episodes

    t = spec.horizon
    return Episodes(o=rng.normal(size=(e, t + 1, spec.obs_dim)).astype(np.float32),
                    ag=rng.normal(size=(e, t + 1, spec.goal_dim)).astype(np.float32),
                    g=rng.normal(size=(e, t, spec.goal_dim)).astype(np.float32),
                    u=rng.uniform(-spec.max_u, spec.max_u, (e, t, spec.act_dim)).astype(np.float32),
                    success=(rng.random(e) < 0.5).astype(np.float32))


def _actor(i: int, session: Any, keys: Any, spec: Any, heads: int, per_insert: int,
           rate: float, go: threading.Event, stop: threading.Event, out: ActorResult,
           lock: threading.Lock) -> None:
    from bher.common.bus import session as bus
    from bher.common.bus.codec import decode
    from bher.common.bus.messages import encode_insert

    rng = np.random.default_rng(i)
    pool = [_episodes(spec, per_insert, rng) for _ in range(4)]
    actor, instance, key = f"s{i}", uuid.uuid4().hex[:12], keys.insert(f"s{i}")
    row_heads = [i % heads] * per_insert
    go.wait()
    t_next, seq = time.perf_counter(), 0
    while not stop.is_set():
        payload = encode_insert(actor, instance, seq, row_heads, pool[seq % len(pool)], 0)
        t0 = time.perf_counter()
        while not stop.is_set():  # resend the same payload on busy, as request_until_served
            try:
                msg = decode(bus.request(session, key, payload, 10.0))
            except bus.NoReply:
                with lock:
                    out.no_reply += 1
                continue
            except bus.RemoteError as exc:
                with lock:
                    out.errors += 1
                    out.codes[exc.code] = out.codes.get(exc.code, 0) + 1
                break
            if msg.get("type") == "busy":
                with lock:
                    out.busy += 1
                continue
            with lock:
                out.acked += int(msg["stored"])
                out.inserts += 1
                out.ack_ms.append((time.perf_counter() - t0) * 1e3)
            break
        seq += 1
        if rate > 0:
            t_next += per_insert / rate
            time.sleep(max(0.0, t_next - time.perf_counter()))


def _version_of(payload: bytes) -> int:
    """The `version` of a weights message, read without decoding its 2.4 MB of arrays: a real
    actor's decode runs on its own core, and here it would take the service's."""
    import msgpack

    up = msgpack.Unpacker(raw=False)
    up.feed(payload)
    for _ in range(up.read_map_header()):
        if up.unpack() == "version":
            return int(up.unpack())
        up.skip()
    raise ValueError("a weights message without a version")


def worker(conn: Connection, endpoint: str, env: str, first: int, count: int,
           rate: float, shm: bool | None, config_file: str | None,
           shm_send: bool | None, whole: bool = False, nice: int = 0) -> None:
    """One process of `count` simulated actors; reports an ActorResult through `conn`."""
    global SHM
    SHM = shm
    if nice:  # below the replay, router and learner (one session: nice works within it)
        os.nice(nice)
    from bher.common.bus import session as bus
    from bher.common.bus.keys import Keys
    from bher.common.config.settings import build_config
    from bher.common.envs.registry import spec_for

    cfg, spec, keys = build_config(env), spec_for(env), Keys("bench")
    heads, per_insert = cfg.agent.heads, cfg.cycle_episodes() // cfg.agent.heads
    out, lock = ActorResult(), threading.Lock()
    go, stop = threading.Event(), threading.Event()
    sessions, subs, threads = [], [], []

    from bher.common.bus.messages import TRUNK, head_part

    def follower(parts: int) -> Any:
        """A subscriber's callback: a version is received when all its `parts` are (the
        whole message, or the trunk and the actor's head, as actors follow them)."""
        seen: dict[int, int] = {}

        def on_weights(sample: Any) -> None:
            t = time.time()  # wall clock: the learner stamps its publication in another process
            payload = sample.payload.to_bytes()
            version = _version_of(payload)
            with lock:
                out.weights_bytes += len(payload)
                seen[version] = seen.get(version, 0) + 1
                if seen[version] == parts:
                    del seen[version]
                    out.receipts.setdefault(version, []).append(t)
        return on_weights

    for i in range(first, first + count):
        s = _connect(endpoint, time.time() + 60, config_file, shm_send)
        sessions.append(s)
        if whole:
            subs.append(s.declare_subscriber(keys.policy_weights, follower(1)))
        else:  # actor i plays head i mod K: it follows the trunk and that head
            on = follower(2)
            subs += [s.declare_subscriber(keys.policy_part(p), on)
                     for p in (TRUNK, head_part(i % heads))]
        threads.append(threading.Thread(target=_actor, daemon=True, args=(
            i, s, keys, spec, heads, per_insert, rate, go, stop, out, lock)))
    for t in threads:
        t.start()
    conn.send("ready")
    conn.recv()  # go
    go.set()
    last = conn.recv()  # the learner has stopped: the last version it published
    stop.set()
    for t in threads:
        t.join(timeout=15)
    deadline = time.time() + 10  # until every subscriber has the last publication
    while time.time() < deadline:
        with lock:
            if len(out.receipts.get(last, [])) >= count:
                break
        time.sleep(0.05)
    bus.undeclare_all(subs)
    for s in sessions:
        s.close()
    with lock:
        conn.send(out)


class Learner:
    """The simulated learner: per cycle the preset's minibatches, then policy and critic."""

    def __init__(self, endpoint: str, env: str, publish_hz: float, publish_every: float,
                 update_ms: float = 0.0, prefetch: int = 1, control: bool = True,
                 process: bool = False) -> None:
        from bher.common.bus import session as bus
        from bher.common.bus.keys import Keys
        from bher.common.bus.messages import policy_parts
        from bher.common.config.settings import build_config, with_derived
        from bher.common.envs.registry import spec_for
        from bher.learner.build import make_learner

        self.cfg, self.spec, self.keys = build_config(env), spec_for(env), Keys("bench")
        self.cfg = with_derived(self.cfg, self.spec.horizon)
        self.session = _connect(endpoint, time.time() + 60)
        self.agent = make_learner(self.cfg, self.spec).agent
        self.pub_policy = bus.publisher(self.session, self.keys.policy_weights)
        self.pub_critic = bus.publisher(self.session, self.keys.critic_weights)
        # as the learner: the policy's parts (trunk, each head) first, then whole, then critic
        self.parts = list(policy_parts(self.agent.actor_state(), self.cfg.agent.heads))
        self.pub_parts = [bus.publisher(self.session, self.keys.policy_part(p))
                          for p in self.parts]
        self.pubs = [*self.pub_parts, self.pub_policy, self.pub_critic]
        self.process: Any = None
        if process:  # bher-learner --publish-process: encoding and puts in a child
            from bher.common.bus import session as bus_
            from bher.learner.publish_process import PublisherProcess

            bus.undeclare_all(self.pubs)  # the child declares the weights keys
            a = self.agent
            # with --learner-cpus the child on the other cores, as bher run puts it
            cores = {"cpus": _others(_LEARNER_CPUS)} if _LEARNER_CPUS else {}
            self.process = PublisherProcess(
                bus_.BusOptions(mode="client", connect=[endpoint], multicast=False, shm=SHM),
                self.keys.run, self.parts, self.cfg.agent.heads,
                [a.actor_state(), a.critic_state(), a.norm_state()], **cores)
        self.publisher: Any = None
        if self.process is None:
            try:  # the learner's own: the puts on a thread of their own
                from bher.learner.publisher import WeightsPublisher
                try:  # and the learner's switch interval beside that thread
                    from bher.common.process import shorten_switch_interval
                    shorten_switch_interval()
                except ImportError:
                    pass

                self.publisher = WeightsPublisher(self.pubs)
            except ImportError:  # a checkout from before it: the puts on the learner's thread
                self.publisher = None
        try:
            from bher.learner.publisher import Snapshots
            self.snapshots: Any = Snapshots()
            # a control: the same copy into a pool of its own, given back at once and never
            # handed over, before or after the hand-over in turn; what the longest of it
            # takes, any piece of the learner's work that size takes under this load
            self.control: Any = Snapshots() if control else None
        except ImportError:
            self.snapshots = self.control = None
        self.control_ms: list[float] = []
        self.control_after: list[bool] = []  # taken after the hand-over (the publisher busy)
        self.publish_ms: list[float] = []  # the learner's loop, per publication
        self.publish_cpu_ms: list[float] = []  # of which the learner thread's own CPU time
        # and the thread's page faults, waits (voluntary switches: a lock, the GIL) and
        # preemptions (involuntary: the scheduler gave its core to another process) in it
        self.publish_usage: list[tuple[int, int, int]] = []
        self.publish_hz, self.version = publish_hz, 0
        self.publish_every, self._published_at = publish_every, -float("inf")
        self.sample_ms: list[float] = []
        self.update_s, self.prefetch = update_ms / 1e3, prefetch
        self.busy_s = 0.0  # in updates, after the first cycle
        self.t_start: float | None = None  # the end of the first cycle (warm-up excluded)
        self.published: dict[int, float] = {}  # version -> wall time of its put
        self.policy_bytes = 0
        self.stop = threading.Event()

    def cycle_done(self) -> None:
        """The learner service's rule (--publish-every): at most one publication per interval;
        an epoch's last weights always go out, and this bench's windows have no epochs."""
        self.version += 1
        if time.monotonic() - self._published_at >= self.publish_every:
            self.publish()

    def _control(self, after: bool) -> None:
        if self.control is None:
            return
        a, t0 = self.agent, time.monotonic()
        _, release = self.control.take([a.actor_state(), a.critic_state(), a.norm_state()])
        release()
        self.control_ms.append((time.monotonic() - t0) * 1e3)
        self.control_after.append(after)

    def publish(self) -> None:
        from bher.common.bus.messages import TRUNK, encode_weights, policy_parts

        if self.version % 2 == 0:
            self._control(after=False)
        self._published_at = time.monotonic()
        cpu0, ru0 = time.thread_time(), resource.getrusage(resource.RUSAGE_THREAD)
        a, version = self.agent, self.version

        if self.process is not None:  # the copy into shared memory is the hand-over
            self.published[self.version] = time.time()
            self.process.offer_states([a.actor_state(), a.critic_state(), a.norm_state()],
                                      version, 0, "bench")
        else:
            def copy(d: dict[str, Any]) -> dict[str, Any]:
                return {k: v.clone() for k, v in d.items()}

            release = None
            if self.snapshots is not None:  # as the learner: copies from its pool
                (actor, critic, norm), release = self.snapshots.take(
                    [a.actor_state(), a.critic_state(), a.norm_state()])
            else:  # a checkout from before it: a clone of every tensor
                actor, critic, norm = (copy(a.actor_state()), copy(a.critic_state()),
                                       copy(a.norm_state()))

            def encode() -> list[bytes]:  # as the learner: on its publisher's thread
                parts = [encode_weights("policy", version, 0, params,
                                        norm if part == TRUNK else {}, "bench", part)
                         for part, params in policy_parts(actor, self.cfg.agent.heads).items()]
                return [*parts, encode_weights("policy", version, 0, actor, norm, "bench"),
                        encode_weights("critic", version, 0, critic, {}, "bench")]

            self.published[self.version] = time.time()
            if self.publisher is not None:
                if release is not None:
                    self.publisher.offer(encode, release)
                else:
                    self.publisher.offer(encode)
            else:
                for pub, payload in zip(self.pubs, encode(), strict=True):
                    pub.put(payload)
        self.publish_ms.append((time.monotonic() - self._published_at) * 1e3)
        self.publish_cpu_ms.append((time.thread_time() - cpu0) * 1e3)
        ru = resource.getrusage(resource.RUSAGE_THREAD)
        self.publish_usage.append((ru.ru_minflt - ru0.ru_minflt, ru.ru_nvcsw - ru0.ru_nvcsw,
                                   ru.ru_nivcsw - ru0.ru_nivcsw))
        if self.version % 2 == 1:
            self._control(after=True)
        if not self.policy_bytes:
            self.policy_bytes = len(encode_weights("policy", version, 0, a.actor_state(),
                                                   a.norm_state(), "bench"))

    def run(self) -> None:
        k, b = self.cfg.agent.heads, self.cfg.batch_size
        replay = _client(self.session, self.keys, self.spec, self.stop, lambda: self.version,
                         self.prefetch)
        while not self.stop.is_set():
            t_cycle = time.perf_counter()
            for _ in range(self.cfg.n_batches):
                t0 = time.perf_counter()
                try:
                    replay(k, b)
                except InterruptedError:
                    return
                t1 = time.perf_counter()
                if self.t_start is not None:
                    self.sample_ms.append((t1 - t0) * 1e3)
                if self.update_s > 0:
                    time.sleep(self.update_s)
                    if self.t_start is not None:
                        self.busy_s += time.perf_counter() - t1
            self.cycle_done()
            if self.t_start is None:
                self.t_start = time.perf_counter()
            self.stop.wait(max(0.0, 1.0 / self.publish_hz - (time.perf_counter() - t_cycle)))

    def close(self) -> None:
        if self.process is not None:
            self.process.close()
        if self.publisher is not None:
            self.publisher.close()
        self.session.close()


def _client(session: Any, keys: Any, spec: Any, stop: threading.Event, version: Any,
            prefetch: int) -> Any:
    """The learner's own replay client (bher.learner.bus_replay.BusReplay) with `prefetch`
    requests in flight; on a checkout from before it, one request at a time as its learner."""
    try:
        from bher.learner.bus_replay import BusReplay
    except ImportError:
        from bher.common.bus import session as bus
        from bher.common.bus.messages import decode_batch, encode_sample_request

        if prefetch != 1:
            raise SystemExit("--prefetch needs a checkout with bher.learner.bus_replay") from None

        def one(k: int, b: int) -> Any:
            try:
                req = encode_sample_request("bench", k, b, version())
            except TypeError:  # a checkout from before requests carried the version
                req = encode_sample_request("bench", k, b)
            msg, _ = bus.request_until_served(session, keys.sample, req, 10.0, stop, "replay",
                                              _log())
            return decode_batch(msg, spec, k, b)

        return one
    client = BusReplay(session, keys, spec, "bench", 10.0, stop, version, prefetch)
    return client.sample


def _log() -> Any:
    import logging

    return logging.getLogger("bench")


def _stats(session: Any) -> dict[str, Any]:
    from bher.common.bus import session as bus
    from bher.common.bus.codec import decode
    from bher.common.bus.keys import Keys

    return decode(bus.request(session, Keys("bench").stats, None, 10.0))


SHM: bool | None = None  # None: Zenoh's default (on); False: --no-shm


def _connect(endpoint: str, deadline: float, config_file: str | None = None,
             shm_send: bool | None = None) -> Any:
    from bher.common.bus import session as bus

    # shm_send only where set: the bench also runs on checkouts from before it (--actor-shm-send)
    extra = {} if shm_send is None else {"shm_send": shm_send}
    opts = bus.BusOptions(mode="client", connect=[endpoint], multicast=False, shm=SHM,
                          config_file=config_file, **extra)
    while True:
        try:
            return bus.open_session(opts)
        except Exception:  # zenoh.ZError: the router does not listen yet
            if time.time() > deadline:
                raise
            time.sleep(0.2)


_LEARNER_CPUS: set[int] | None = None  # --learner-cpus


def _others(learner_cpus: set[int] | None) -> set[int] | None:
    """Every core but the learner's (None: no pinning)."""
    if not learner_cpus:
        return None
    return set(range(os.cpu_count() or 1)) - learner_cpus


def _pin(cpus: set[int] | None) -> None:
    """This thread, and the threads and processes it starts from now on, on `cpus`."""
    if cpus:
        os.sched_setaffinity(0, cpus)


def _of_longest(wall: list[float], of: list[Any]) -> Any:
    """What `of` says about the longest of `wall`."""
    if not wall:
        return float("nan")
    return of[max(range(len(wall)), key=wall.__getitem__)]


def _pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def _cpu(p: Any) -> float:
    t = p.cpu_times()
    return t.user + t.system


def window(n: int, args: argparse.Namespace, endpoint: str, procs: dict[str, Any],
           monitor: Any) -> dict[str, float]:
    """One measurement with n actors."""
    import psutil

    ctx = mp.get_context("spawn")
    n_procs = min(args.procs, n)
    workers = []
    for w in range(n_procs):
        first = n * w // n_procs
        count = n * (w + 1) // n_procs - first
        parent, child = ctx.Pipe()
        p = ctx.Process(target=worker, daemon=True,
                        args=(child, endpoint, args.env, first, count, args.rate, SHM,
                              args.actor_zenoh_config, None if args.actor_shm_send else False,
                              args.whole_weights, args.actor_nice))
        p.start()
        workers.append((p, parent))
    for _, conn in workers:
        if conn.recv() != "ready":
            raise RuntimeError("a worker did not start")
    _pin(args.learner_cpus)  # the learner's threads, made from here on, on its own cores
    learner = Learner(endpoint, args.env, args.publish_hz, args.publish_every, args.update_ms,
                      args.prefetch, control=not args.no_control,
                      process=args.publish_process)
    learner.publish()  # version 0 before the clock starts, as the learner's start
    before = _stats(monitor)
    cpu0 = {name: _cpu(p) for name, p in procs.items()}
    lo0 = psutil.net_io_counters(pernic=True)["lo"].bytes_sent
    t0 = time.time()
    thread = threading.Thread(target=learner.run, daemon=True)
    thread.start()
    for _, conn in workers:
        conn.send("go")
    while learner.t_start is None and time.time() - t0 < 120:  # the first cycle: warm-up
        time.sleep(0.05)
    first = dict(learner.published)  # publications of the warm-up: not counted
    mid = _stats(monitor)
    t_meas = time.perf_counter()
    time.sleep(args.seconds)
    learner.stop.set()
    measured = time.perf_counter() - t_meas  # the learner's clock stops here, not at the drain
    end = _stats(monitor)
    thread.join(timeout=15)
    elapsed = time.time() - t0
    for _, conn in workers:
        conn.send(max(learner.published))
    results: list[ActorResult] = [conn.recv() for _, conn in workers]
    cpu1 = {name: _cpu(p) for name, p in procs.items()}
    lo1 = psutil.net_io_counters(pernic=True)["lo"].bytes_sent
    after = _stats(monitor)
    for p, _ in workers:
        p.join(timeout=15)
    stored = after["inserted_episodes"] - before["inserted_episodes"]
    acked = sum(r.acked for r in results)
    ack_ms = [x for r in results for x in r.ack_ms]
    # fan-out: per publication in the window, publish -> its last subscriber's receipt
    fan, missed = [], 0
    for version, t_pub in learner.published.items():
        if version == 0:
            continue
        got = [t for r in results for t in r.receipts.get(version, [])]
        missed += n - len(got)
        if got:
            fan.append((max(got) - t_pub) * 1e3)
    n_pub = len(learner.published) - len(first)
    learner.close()
    _pin(_others(args.learner_cpus))  # the next window's actors on the other cores
    busy_window = learner.busy_s / max(time.perf_counter() - (learner.t_start or 0), 1e-9)

    nan = float("nan")
    control = list(zip(learner.control_ms[len(first):], learner.control_after[len(first):],
                       strict=True))

    def stat(key: str, d: dict[str, Any] = after) -> float:
        return float(d.get(key, float("nan")))

    return {
        "n": n, "util": busy_window if args.update_ms > 0 else float("nan"),
        "samples": len(learner.sample_ms), "pubs": n_pub,
        "refills": stat("refills") - stat("refills", mid),
        "refill_ms": 1e3 * stat("refill_wall_s_max"),
        "stall_ms": 1e3 * stat("serve_stall_max_s"),
        "ckpt_ms": 1e3 * stat("checkpoint_stall_s"),
        "stall_parts": after.get("serve_stall_parts_ms", {}),
        "pub_stall": max(learner.publish_ms[len(first):], default=float("nan")),
        "pub_p50": _pct(learner.publish_ms[len(first):], 0.5),
        # the learner thread's CPU time in its longest publish: the rest of that publish it
        # waited (for a core, or for the GIL another thread of its process held)
        "pub_stall_cpu": _of_longest(learner.publish_ms[len(first):],
                                     learner.publish_cpu_ms[len(first):]),
        "pub_stall_usage": _of_longest(learner.publish_ms[len(first):],
                                       learner.publish_usage[len(first):]),
        "control_max": max(learner.control_ms[len(first):], default=float("nan")),
        "control_p50": _pct(learner.control_ms[len(first):], 0.5),
        "control_before_max": max((t for t, after in control if not after), default=nan),
        "control_after_max": max((t for t, after in control if after), default=nan),
        # stored over the measured window only (warm-up and the end's drain not counted);
        # acknowledged over the whole run of the actors, drain included
        "stored_s": (end["inserted_episodes"] - mid["inserted_episodes"]) / measured,
        "acked_s": acked / elapsed,
        "ack_p50": _pct(ack_ms, 0.5), "ack_p99": _pct(ack_ms, 0.99),
        "sample_p50": _pct(learner.sample_ms, 0.5), "sample_p99": _pct(learner.sample_ms, 0.99),
        "pub_s": n_pub / measured, "fan_p50": _pct(fan, 0.5), "fan_p99": _pct(fan, 0.99),
        "weights_mb_s": sum(r.weights_bytes for r in results) / elapsed / 1e6,
        "lo_mb_s": (lo1 - lo0) / elapsed / 1e6,
        "replay_ms_ep": 1e3 * (cpu1["replay"] - cpu0["replay"]) / max(stored, 1),
        "router_ms_ep": 1e3 * (cpu1["router"] - cpu0["router"]) / max(stored, 1),
        "replay_cpu": (cpu1["replay"] - cpu0["replay"]) / elapsed,
        "router_cpu": (cpu1["router"] - cpu0["router"]) / elapsed,
        "rss_mb": procs["replay"].memory_info().rss / 2**20,
        "busy": sum(r.busy for r in results) + (after["busy_samples"] - before["busy_samples"]),
        "errors": sum(r.errors for r in results) + after["errors_total"] - before["errors_total"],
        "no_reply": sum(r.no_reply for r in results),
        "dropped": after["inbox_dropped"] - before["inbox_dropped"],
        # acknowledged but not counted by the replay: lost; counted but never acknowledged (a
        # reply that did not come back in time, the actor then moved on): not lost
        "missed": missed, "lost": max(0, acked - stored), "unacked": max(0, stored - acked),
        "policy_mb": learner.policy_bytes / 1e6,
        "codes": {c: sum(r.codes.get(c, 0) for r in results)
                  for c in {c for r in results for c in r.codes}},
    }


COLUMNS = [("N", "n", "d"), ("learner busy", "util", ".2f"), ("samples", "samples", "d"),
           ("pubs", "pubs", "d"), ("stored ep/s", "stored_s", ".0f"),
           ("acked ep/s", "acked_s", ".0f"),
           ("ack p50 ms", "ack_p50", ".1f"), ("ack p99 ms", "ack_p99", ".1f"),
           ("sample p50 ms", "sample_p50", ".1f"), ("sample p99 ms", "sample_p99", ".1f"),
           ("pub/s", "pub_s", ".1f"), ("fan-out p50 ms", "fan_p50", ".1f"),
           ("fan-out p99 ms", "fan_p99", ".1f"), ("weights MB/s", "weights_mb_s", ".0f"),
           ("lo MB/s", "lo_mb_s", ".0f"), ("replay CPU ms/ep", "replay_ms_ep", ".3f"),
           ("router CPU ms/ep", "router_ms_ep", ".3f"), ("replay cores", "replay_cpu", ".2f"),
           ("router cores", "router_cpu", ".2f"), ("replay RSS MB", "rss_mb", ".0f"),
           ("busy", "busy", "d"), ("errors", "errors", "d"), ("no reply", "no_reply", "d"),
           ("inbox dropped", "dropped", "d"), ("weights missed", "missed", "d"),
           ("stored unacked", "unacked", "d"), ("lost", "lost", "d"),
           ("refills", "refills", ".0f"), ("longest refill ms", "refill_ms", ".0f"),
           ("serve stall max ms", "stall_ms", ".0f"), ("checkpoint stall ms", "ckpt_ms", ".0f"),
           ("learner publish p50 ms", "pub_p50", ".2f"),
           ("learner publish max ms", "pub_stall", ".1f"),
           ("its CPU ms", "pub_stall_cpu", ".1f"),
           ("control copy p50 ms", "control_p50", ".2f"),
           ("control copy max ms", "control_max", ".1f")]


def table(rows: list[dict[str, float]]) -> str:
    head = "| " + " | ".join(c[0] for c in COLUMNS) + " |"
    rule = "|" + "---|" * len(COLUMNS)
    body = ["| " + " | ".join(format(r[key], fmt) for _, key, fmt in COLUMNS) + " |"
            for r in rows]
    return "\n".join([head, rule, *body])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", default="FetchReach", help="FetchReach or HandReach (any env works)")
    p.add_argument("--actors", type=int, nargs="+", default=None,
                   help=f"actor counts (default {' '.join(map(str, FULL_ACTORS))}; --quick: "
                        f"{' '.join(map(str, QUICK_ACTORS))})")
    p.add_argument("--seconds", type=float, default=10.0, help="measured seconds per N")
    p.add_argument("--procs", type=int, default=8, help="processes the actors are spread over")
    p.add_argument("--rate", type=float, default=0.0,
                   help="episodes/s per actor; 0: each insert as soon as the last is acked")
    p.add_argument("--publish-hz", type=float, default=10.0,
                   help="the simulated learner's cycles (and weights publications) per second, "
                        "at most")
    p.add_argument("--publish-every", type=float, default=0.0, metavar="SECONDS",
                   help="publish weights at most every SECONDS (the learner's --publish-every)")
    p.add_argument("--tolerance", type=float, default=1.0,
                   help="the replay's rate limiter in cycles (1: bher run's default; 1e9: wide "
                        "open, the first benches')")
    p.add_argument("--update-ms", type=float, default=0.0,
                   help="the simulated learner's time per update (a sleep), e.g. 32 (one CPU "
                        "thread, FetchReach's preset) or 2 (a GPU's order); 0: none")
    p.add_argument("--prefetch", type=int, default=2,
                   help="minibatch requests in flight (bher-learner --prefetch)")
    p.add_argument("--no-shm", action="store_true", help="Zenoh shared memory off everywhere")
    p.add_argument("--whole-weights", action="store_true",
                   help="actors follow the whole policy message, not its trunk and their head")
    p.add_argument("--actor-shm-send", action="store_true",
                   help="actors send through shared memory (Zenoh's default; bher-actor does "
                        "not since the first bench)")
    p.add_argument("--actor-zenoh-config", default=None, metavar="FILE.json5",
                   help="the simulated actors' Zenoh configuration file (the options override it)")
    p.add_argument("--actor-nice", type=int, default=0, metavar="N",
                   help="lower the simulated actors' processes by N (nice), below the replay, "
                        "router and learner, as actors on cores of their own would be")
    p.add_argument("--publish-process", action="store_true",
                   help="the learner's weights encoded and put from a process of their own "
                        "(bher-learner --publish-process), not a thread")
    p.add_argument("--learner-cpus", type=int, nargs="+", default=None, metavar="CPU",
                   help="the simulated learner's threads on these cores, everything else (router, "
                        "replay, actors, a --publish-process child, the Zenoh runtime's "
                        "threads) on the others: a learner with cores of its own")
    p.add_argument("--no-control", action="store_true",
                   help="no control copy beside each hand-over (the learner's loop as it is)")
    p.add_argument("--no-persist", action="store_true", help="replay without its episode log")
    p.add_argument("--replay-args", default="", help="more bher-replay flags, space-separated")
    p.add_argument("--quick", action="store_true", help=f"N = {QUICK_ACTORS}, 5 s each")
    args = p.parse_args()
    if args.quick:
        args.actors = args.actors or list(QUICK_ACTORS)
        args.seconds = min(args.seconds, 5.0)
    args.actors = args.actors or list(FULL_ACTORS)
    if any(n < 1 for n in args.actors) or args.procs < 1 or args.seconds <= 0:
        p.error("--actors, --procs and --seconds must be positive")
    if args.prefetch < 1 or args.update_ms < 0 or args.tolerance < 0:
        p.error("--prefetch must be >= 1, --update-ms and --tolerance >= 0")

    global _LEARNER_CPUS
    if args.learner_cpus is not None:
        _LEARNER_CPUS = set(args.learner_cpus)
        if not _LEARNER_CPUS <= set(range(os.cpu_count() or 1)) or not _others(_LEARNER_CPUS):
            p.error(f"--learner-cpus must leave a core of the {os.cpu_count()} for the rest")
    args.learner_cpus = _LEARNER_CPUS
    _pin(_others(_LEARNER_CPUS))  # the router, replay and Zenoh's runtime start there

    import psutil

    from bher.common.bus import session as bus
    from bher.common.config.settings import build_config

    build_config(args.env)  # an unknown env fails here, before anything starts
    global SHM
    SHM = False if args.no_shm else None
    shm_flag = ["--no-shm"] if args.no_shm else []
    endpoint = bus.free_tcp_endpoint()
    data = tempfile.mkdtemp(prefix="bench-scale-")
    quiet = ["--log-level", "WARNING"]
    router = subprocess.Popen([sys.executable, "-m", "bher.app.router", "--listen",
                               endpoint, *shm_flag])
    replay = monitor = None
    rows = []
    try:
        monitor = _connect(endpoint, time.time() + 60)  # once the router listens
        cmd = [sys.executable, "-m", "bher.replay.main", "--connect", endpoint,
               "--no-multicast", "--run", "bench", "--env", args.env, "--tolerance",
               str(args.tolerance),
               *quiet, *shm_flag]
        cmd += ["--no-persist"] if args.no_persist else ["--data-dir", data]
        replay = subprocess.Popen(cmd + args.replay_args.split())
        procs = {"router": psutil.Process(router.pid), "replay": psutil.Process(replay.pid)}
        deadline = time.time() + 60
        while True:  # the replay is up once it answers stats
            try:
                _stats(monitor)
                break
            except bus.NoReply:
                if time.time() > deadline or replay.poll() is not None:
                    raise RuntimeError("bher-replay did not start") from None
        for n in args.actors:
            rows.append(window(n, args, endpoint, procs, monitor))
            r = rows[-1]
            print(f"N={n:>4}: the replay's longest turn, by phase (ms): {r['stall_parts']}")
            if isinstance(r["pub_stall_usage"], tuple):
                faults, waits, preempted = r["pub_stall_usage"]
                print(f"N={n:>4}: the learner's longest publish: {r['pub_stall']:.1f} ms, "
                      f"{r['pub_stall_cpu']:.1f} ms of its thread's CPU, {faults} page faults, "
                      f"{waits} waits (a lock, the GIL), {preempted} preemptions; the same "
                      f"copy not handed over (control): longest {r['control_max']:.1f} ms "
                      f"({r['control_before_max']:.1f} before a hand-over, "
                      f"{r['control_after_max']:.1f} after), p50 {r['control_p50']:.2f}")
            print(f"N={n:>4}: learner busy {r['util']:.2f}, stored {r['stored_s']:.0f} ep/s, "
                  f"ack p99 {r['ack_p99']:.1f} ms, "
                  f"sample p99 {r['sample_p99']:.1f} ms, fan-out p99 {r['fan_p99']:.1f} ms"
                  + (f", error replies {r['codes']}" if r["codes"] else ""),
                  flush=True)
    finally:
        if monitor is not None:
            monitor.close()
        if replay is not None:
            replay.terminate()
            replay.wait(timeout=30)
        router.terminate()
        router.wait(timeout=30)
    print(f"\n{args.env}, {rows[0]['policy_mb']:.2f} MB policy weights per publication, "
          f"{args.seconds:.0f} s per N after the first cycle, tolerance {args.tolerance:g} "
          f"cycles, learner {args.update_ms:g} ms per update with {args.prefetch} requests in "
          f"flight, actors over {args.procs} processes"
          f"{f' at nice {args.actor_nice}' if args.actor_nice else ''}, rate "
          f"{'as fast as acked' if args.rate <= 0 else f'{args.rate:g} ep/s each'}, learner "
          f"at most {args.publish_hz:g} cycles/s, publishing "
          f"{f'at most every {args.publish_every:g} s' if args.publish_every else 'every cycle'}"
          f", shared memory {'off' if args.no_shm else 'on'} (actors "
          f"{'send through it' if args.actor_shm_send else 'send through the socket'}), "
          "episode log "
          f"{'off' if args.no_persist else 'fsynced'}, {os.cpu_count()} cores"
          + (f", the learner on cores {sorted(args.learner_cpus)} and the rest on the others"
             if args.learner_cpus else "") + "\n")
    print(table(rows), flush=True)
    os._exit(0)  # zenoh's runtime can hang the interpreter's exit after many sessions


if __name__ == "__main__":
    main()
