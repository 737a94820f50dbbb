"""What every bus process shares: its command line, logging, signals, and the session.

Each entry point (bher-replay, bher-learner, bher-actor) adds its own options and passes a
`start` function that builds its server from the resolved pieces.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import torch

from bher.common.bus import session as bus
from bher.common.bus.keys import Keys
from bher.common.config.flags import add_config_file, add_no_shm
from bher.common.config.settings import (
    ConfigError,
    TrainConfig,
    add_arguments,
    build_config,
    overrides_from_args,
)
from bher.common.envs.base import GoalEnv, UnknownEnvironmentError, env_spec
from bher.common.envs.registry import make_env
from bher.common.types import EnvSpec


class Context(NamedTuple):
    args: argparse.Namespace
    cfg: TrainConfig
    spec: EnvSpec
    env: GoalEnv
    keys: Keys


def base_parser(prog: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    g = p.add_argument_group("bus")
    g.add_argument("--run", default="default",
                   help="run name: the key namespace bher/<run>/ shared by one experiment")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable); "
                   "with it the process is a client of that router")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable)")
    g.add_argument("--mode", choices=("peer", "client"), default=None,
                   help="Zenoh mode; default peer, or client when --connect is given")
    g.add_argument("--zenoh-config", metavar="FILE.json5", default=None,
                   help="a Zenoh configuration file (TLS, auth, ...); options here override it")
    g.add_argument("--no-multicast", action="store_true",
                   help="disable multicast scouting (peers then need --connect/--listen)")
    add_no_shm(g)
    g.add_argument("--user", default=os.environ.get("BHER_ZENOH_USER"),
                   help="Zenoh user name for user/password authentication ($BHER_ZENOH_USER)")
    g.add_argument("--password", default=os.environ.get("BHER_ZENOH_PASSWORD"),
                   help="Zenoh password ($BHER_ZENOH_PASSWORD)")
    r = p.add_argument_group("run")
    add_config_file(r)
    r.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def add_config_arguments(p: argparse.ArgumentParser, no_alias: tuple[str, ...] = ()) -> None:
    add_arguments(p.add_argument_group("configuration (defaults: the environment's preset)"),
                  no_alias=no_alias)


def bus_options(args: argparse.Namespace) -> bus.BusOptions:
    mode = args.mode or ("client" if args.connect else "peer")
    return bus.BusOptions(mode=mode, connect=args.connect, listen=args.listen,
                          config_file=args.zenoh_config, multicast=not args.no_multicast,
                          shm=False if args.no_shm else None, user=args.user,
                          password=args.password)


def resolve(args: argparse.Namespace) -> Context:
    cfg = build_config(file=args.config, overrides=overrides_from_args(args))
    env = make_env(cfg.env, packages=cfg.env_packages)
    spec = env_spec(env)
    from bher.common.config.settings import resolve as resolve_derived

    return Context(args, resolve_derived(cfg, spec.horizon), spec, env, Keys(args.run))


PARENT_ENV = "BHER_PARENT_PID"
"""Set by `bher run` for the processes it starts: the pid of the process they must not outlive."""


def watch_parent(signum: int = signal.SIGTERM) -> None:
    """If this process was started with $BHER_PARENT_PID, send ourselves `signum` when that
    parent dies, even by kill -9, so that we stop cleanly instead of training on as an
    orphan: Linux's parent-death signal where there is one, else a thread watching getppid."""
    parent = os.environ.get(PARENT_ENV, "")
    if not parent.isdigit():
        return
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signum), 0, 0, 0)
        if os.getppid() != int(parent):  # it died before the signal was armed
            os.kill(os.getpid(), signum)
        return

    def watch() -> None:
        while os.getppid() == int(parent):
            time.sleep(1.0)
        os.kill(os.getpid(), signum)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def run_process(name: str, parser: argparse.ArgumentParser, argv: list[str] | None,
                start: Callable[[Context, Any, threading.Event], None]) -> int:
    """Parse, set up, open the session, run `start(ctx, session, stop)`, close everything."""
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format=f"%(asctime)s {name} %(levelname)s %(message)s")
    log = logging.getLogger(f"bher.{name}")
    try:
        ctx = resolve(args)
    except (ConfigError, UnknownEnvironmentError, ValueError) as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return 2
    # a bus process defaults to one torch thread: many processes share few cores
    torch.set_num_threads(ctx.cfg.torch_threads or 1)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("%s received: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    watch_parent()
    try:
        session = bus.open_session(bus_options(args))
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
    return 0
