"""What every bus process shares: its command line, logging, signals, and the session (the
process bootstrap, above the transport in `bher.common.bus`: it resolves the run with
`bher.common.config.run.resolve_run`, as `bher train` and `bher run` do, and sets torch's
threads).

Each entry point (bher-replay, bher-learner, bher-actor) adds its own options and passes a
`start` function that builds its server from the resolved pieces.
"""

from __future__ import annotations

import ctypes
import logging
import os
import resource
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from bher.common.bus import session as bus
from bher.common.bus.keys import Keys
from bher.common.bus.parent import PARENT_ENV, watch_parent
from bher.common.bus.shm import prune_after_exit, prune_orphans
from bher.common.config.flags import Config, ConfigFile, Flag, NoShm
from bher.common.config.run import Run, resolve_run
from bher.common.config.settings import ConfigError, TrainConfig
from bher.common.cores import check_cpus, pin_to_cpus
from bher.common.envs.base import UnknownEnvironmentError
from bher.common.types import EnvSpec


@dataclass(frozen=True)
class Context:
    """What a bus process's `start` gets: its options, its resolved run and its keys."""

    args: Any
    run: Run
    keys: Keys

    @property
    def cfg(self) -> TrainConfig:
        return self.run.cfg

    @property
    def spec(self) -> EnvSpec:
        return self.run.spec


def _from_env(name: str) -> Callable[[], str | None]:
    return lambda: os.environ.get(name) or None


@dataclass
class BusFlags:
    """The Zenoh session and logging options of every bus process."""

    run: str = "default"
    """Run name: the key namespace bher/<run>/ shared by one experiment."""
    connect: Annotated[list[str], tyro.conf.UseAppendAction,
                       tyro.conf.arg(metavar="ENDPOINT")] = field(default_factory=list)
    """Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable); with it the process
    is a client of that router."""
    listen: Annotated[list[str], tyro.conf.UseAppendAction,
                      tyro.conf.arg(metavar="ENDPOINT")] = field(default_factory=list)
    """Zenoh endpoint to listen on (repeatable)."""
    mode: Literal["peer", "client"] | None = None
    """Zenoh mode; default peer, or client when --connect is given."""
    zenoh_config: Annotated[str | None, tyro.conf.arg(metavar="FILE.json5")] = None
    """A Zenoh configuration file (TLS, auth, ...); options here override it."""
    no_multicast: Annotated[bool, Flag] = False
    """Disable multicast scouting (peers then need --connect/--listen)."""
    no_shm: NoShm = False
    user: Annotated[str | None, tyro.conf.arg(metavar="NAME")] = field(
        default_factory=_from_env("BHER_ZENOH_USER"))
    """Zenoh user name for user/password authentication (default $BHER_ZENOH_USER)."""
    password: Annotated[str | None, tyro.conf.arg(
        metavar="PASSWORD", help_behavior_hint="(default: $BHER_ZENOH_PASSWORD)")] = field(
        default_factory=_from_env("BHER_ZENOH_PASSWORD"))
    """Zenoh password; --help never prints its value."""
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    """Logging threshold of this process (to stderr)."""


Bus = Annotated[BusFlags, tyro.conf.arg(name="")]
"""The bus options inside a process's command: unprefixed (`--connect`, `--run`)."""


@dataclass
class ProcessArgs:
    """What every bus process's command line has; each role's adds its own fields."""

    cfg: Config
    bus: Bus = field(default_factory=BusFlags)
    config: ConfigFile = None
    nice: Annotated[int, tyro.conf.arg(metavar="N")] = 0
    """Lower this process's CPU priority by N (from 0 to 19, as `nice -n N`) before it starts
    any thread. `bher run` starts the replay, the learner and the actors at 10 and the
    evaluator at none: nothing waits for the evaluation, and on shared cores it goes first."""
    cpus: Annotated[tuple[int, ...], tyro.conf.arg(
        metavar="CPU", help_behavior_hint="(default: any core)")] = ()
    """Run this process, every thread of it and what it starts, on these cores only (as with
    taskset -c), e.g. the learner on a core of its own and the actors on the others, as bher
    run --learner-cpus does."""


def lower_priority(nice: int) -> None:
    """This process's CPU priority `nice` below the default, before it starts any thread (the
    threads a process starts inherit its priority). Where the kernel groups the processes of
    a session (autogroup: each `bher run` child has a session of its own) a process's nice
    only ranks it within its group, and the groups share the CPU equally whatever their
    members' nice: the group's own nice is lowered too."""
    os.nice(nice)
    try:
        Path("/proc/self/autogroup").write_text(f"{nice}\n")
    except OSError:  # no autogroup (not Linux, or the kernel has none): the nice is enough
        pass


SWITCH_INTERVAL_S = 0.0005
"""Python's thread switch interval in a process whose loop shares the interpreter with busy
worker threads (the default is 5 ms)."""


def shorten_switch_interval() -> None:
    """A thread that releases the GIL (a reply, an fsync, a Zenoh call, a torch kernel) and
    asks for it back while a worker thread runs Python waits up to the switch interval: 5 ms
    by default, each time. The replay's serve thread beside its scorer threads, and the
    learner's update loop beside its publisher thread and its replay client's callbacks,
    take it back within 0.5 ms instead."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)


@dataclass(frozen=True)
class ThreadUsage:
    """What the calling thread has used so far: its CPU seconds, its voluntary switches (it
    waited: for a lock, the GIL, the disk) and its involuntary ones (the scheduler gave its
    core to another thread: it waited for a core). Subtract two to see where a span of wall
    time went; the switch counts are 0 where the system does not count per thread."""

    cpu_s: float
    waits: int
    preemptions: int

    @staticmethod
    def now() -> ThreadUsage:
        kind = getattr(resource, "RUSAGE_THREAD", None)  # Linux only
        if kind is None:
            return ThreadUsage(time.thread_time(), 0, 0)
        ru = resource.getrusage(kind)
        return ThreadUsage(time.thread_time(), ru.ru_nvcsw, ru.ru_nivcsw)

    def since(self, start: ThreadUsage) -> dict[str, float]:
        return {"thread CPU ms": round((self.cpu_s - start.cpu_s) * 1e3, 1),
                "waits": self.waits - start.waits,
                "preemptions": self.preemptions - start.preemptions}


def trim_heap() -> None:
    """Hand freed heap back to the system (glibc's malloc_trim; nothing elsewhere): numpy's
    temporaries of many small requests otherwise stay in the process's RSS after they are
    freed, above what the configuration says it holds (docs/operations.md, Memory)."""
    global _libc
    if _libc is None:
        try:
            _libc = ctypes.CDLL("libc.so.6")
            _libc.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _libc = False
    if _libc:
        _libc.malloc_trim(0)


_libc: Any = None


def bus_options(args: BusFlags, shm_send: bool | None = None,
                max_message_bytes: int | None = None) -> bus.BusOptions:
    mode = args.mode or ("client" if args.connect else "peer")
    return bus.BusOptions(mode=mode, connect=args.connect, listen=args.listen,
                          config_file=args.zenoh_config, multicast=not args.no_multicast,
                          shm=False if args.no_shm else None, shm_send=shm_send,
                          user=args.user, password=args.password,
                          max_message_bytes=max_message_bytes)


def _context(args: Any) -> Context:
    """The run as every entry point resolves it; a bus process's run directory defaults to
    runs/<run name> and its torch threads to 1 (many processes share few cores). The
    environment's dimensions need no simulator for a registry entry, so a learner builds none
    (an actor builds its own environments, the replay one for its compute_reward)."""
    run = resolve_run(args.cfg, default_dir=Path("runs") / args.bus.run, default_threads=1)
    return Context(args, run, Keys(args.bus.run))


def run_process(name: str, parse_args: Callable[[list[str]], Any], argv: list[str] | None,
                start: Callable[[Context, Any, threading.Event], None],
                check: Callable[[Any], None] | None = None,
                shm_send: bool | None = None,
                max_message: Callable[[Context], int] | None = None) -> int:
    """Parse, `check` the options (ValueError: exit 2), set up, open the session, run
    `start(ctx, session, stop)`, close everything. `shm_send`: as `bus.BusOptions`'s;
    `max_message(ctx)`: the largest message this process takes (its transport drops a bigger
    one before reassembling it).

    `parse_args` returns the process's options: a ProcessArgs (see `flags.parse`).
    """
    try:
        args: Any = parse_args(sys.argv[1:] if argv is None else argv)
        if not 0 <= args.nice <= 19:
            raise ValueError(f"--nice must be in [0, 19], got {args.nice}")
        cpus = check_cpus(args.cpus) if args.cpus else None
        if check is not None:
            check(args)
    except (ConfigError, ValueError) as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return 2
    if args.nice:
        lower_priority(args.nice)
    cores = " ".join(map(str, sorted(cpus or ())))
    if cpus:
        try:
            pin_to_cpus(cpus)
        except OSError as exc:
            print(f"{name}: --cpus {cores}: {exc}", file=sys.stderr)
            return 2
    logging.basicConfig(level=args.bus.log_level, stream=sys.stderr,
                        format=f"%(asctime)s {name} %(levelname)s %(message)s")
    log = logging.getLogger(f"bher.{name}")
    if cpus:
        log.info("on cores %s only", cores)
    try:
        ctx = _context(args)
    except (ConfigError, UnknownEnvironmentError, ValueError) as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return 2
    ctx.run.set_threads()
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("%s received: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    watch_parent()
    prune_orphans()  # segments of processes that were killed before they could remove theirs
    try:
        session = bus.open_session(bus_options(
            args.bus, shm_send, max_message(ctx) if max_message is not None else None))
    except Exception as exc:  # zenoh raises ZError for bad endpoints and configs
        print(f"{name}: cannot open the Zenoh session: {exc}", file=sys.stderr)
        return 2
    try:
        start(ctx, session, stop)
    except ValueError as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return 2
    finally:
        session.close()
        if os.environ.get(PARENT_ENV) is None:
            # started by hand: no launcher outlives this process to remove the shared-memory
            # segments it holds until it exits (bher run's launcher does it for its children)
            prune_after_exit()
    return 0
