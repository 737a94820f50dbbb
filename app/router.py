"""bher-router: a Zenoh router in a Python session, where zenohd cannot be installed.

It reads a JSON5 Zenoh configuration (listen endpoints, access control, TLS, user/password
authentication: see deploy/), takes zenohd's `-c FILE` and `--cfg KEY:VALUE`, listens and
connects to other routers (a mesh: clients of either router reach each other), and routes
until SIGINT or SIGTERM, or, with --exit-with-run RUN, until that run's learner announces the
end of the run (its `control` stop).

    bher-router -c deploy/router.json5
    bher-router -c deploy/router.json5 --connect tcp/10.0.0.1:7447      # join another router
    bher-router -c router.json5 --cfg='connect/endpoints:["tcp/10.0.0.1:7447"]'   # as zenohd
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading

import zenoh

from bher.common.bus import session as bus
from bher.common.bus.keys import Keys, check_name
from bher.common.bus.messages import decode_control
from bher.common.bus.parent import PARENT_ENV
from bher.common.bus.shm import prune_after_exit, prune_orphans
from bher.common.cores import check_cpus, pin_to_cpus


def _cfg_item(text: str) -> tuple[str, str]:
    """zenohd's --cfg KEY:VALUE: a configuration path and a JSON5 value."""
    key, sep, value = text.partition(":")
    if not sep or not key.strip() or not value.strip():
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected KEY:VALUE with a JSON5 value, e.g. "
            "'connect/endpoints:[\"tcp/10.0.0.1:7447\"]'")
    return key.strip(), value.strip()


def _run_name(text: str) -> str:
    try:
        return check_name(text, "--exit-with-run")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not 0.0 <= value <= 3600.0:
        raise argparse.ArgumentTypeError(f"{text}: must be between 0 and 3600 seconds")
    return value


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="bher-router", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-c", "--config", metavar="FILE.json5", default=None,
                   help="Zenoh router configuration (JSON5)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable (default tcp/0.0.0.0:7447 unless "
                        "the file says)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router to join, repeatable (e.g. tcp/10.0.0.1:7447); "
                        "replaces the file's connect/endpoints")
    p.add_argument("--cfg", action="append", default=[], type=_cfg_item, metavar="KEY:VALUE",
                   help="set one configuration value (JSON5), as zenohd's --cfg; applied "
                        "after the file, --listen and --connect")
    p.add_argument("--no-shm", action="store_true", help="disable shared memory")
    p.add_argument("--cpus", type=int, nargs="+", default=[], metavar="CPU",
                   help="route on these cores only, as the bher-* services' --cpus (e.g. off "
                        "the learner's cores); default: any core")
    p.add_argument("--exit-with-run", metavar="RUN", type=_run_name, default=None,
                   help="exit (status 0) once run RUN's learner announces the end of the run "
                        "(bher/RUN/control stop), so that `docker compose up` can return")
    p.add_argument("--linger", metavar="SECONDS", type=_seconds, default=5.0,
                   help="with --exit-with-run: seconds to keep routing after the stop, for "
                        "the others' last messages (default 5)")
    return p.parse_args(argv)


def make_config(args: argparse.Namespace) -> zenoh.Config:
    listen = args.listen or ([] if args.config else ["tcp/0.0.0.0:7447"])
    opts = bus.BusOptions(mode="router", listen=listen, connect=list(args.connect),
                          config_file=args.config, multicast=False,
                          shm=False if args.no_shm else None)
    cfg = bus.make_config(opts)
    for key, value in args.cfg:
        try:
            cfg.insert_json5(key, value)
        except Exception as exc:
            raise ValueError(f"--cfg {key}:{value}: {exc}") from None
    cfg.insert_json5("mode", '"router"')
    return cfg


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    prune_orphans()  # segments of processes killed before they could remove theirs
    try:
        if args.cpus:  # before the session starts Zenoh's threads, which inherit it
            pin_to_cpus(check_cpus(tuple(args.cpus)))
        cfg = make_config(args)
        endpoints = cfg.get_json("listen/endpoints")
        peers = cfg.get_json("connect/endpoints")
        session = zenoh.open(cfg)
    except Exception as exc:
        print(f"bher-router: cannot start: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    run_over = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def on_control(sample: zenoh.Sample) -> None:
        try:
            if decode_control(bytes(sample.payload.to_bytes())) == "stop":
                run_over.set()
                stop.set()
        except Exception as exc:  # a bad control message is ignored, as the others do
            print(f"bher-router: ignored a bad control message: {exc}", file=sys.stderr,
                  flush=True)

    subscriber = None
    try:
        if args.exit_with_run is not None:
            subscriber = session.declare_subscriber(Keys(args.exit_with_run).control,
                                                    on_control)
        print(f"bher-router: routing on {endpoints}, joining {peers} "
              f"(zid {session.info.zid()})", flush=True)
        stop.wait()
        if run_over.is_set():
            print(f"bher-router: run {args.exit_with_run} is over; routing {args.linger:g} s "
                  "more for the last messages, then exiting", flush=True)
            threading.Event().wait(args.linger)
    finally:
        if subscriber is not None:
            subscriber.undeclare()
        session.close()
        # the router maps the segments of what it routes: once it has exited, whatever the
        # processes it served left behind is nobody's (bher run's launcher prunes its own)
        if os.environ.get(PARENT_ENV) is None:
            prune_after_exit()
    return 0


if __name__ == "__main__":
    sys.exit(main())
