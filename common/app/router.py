"""bher-router: a Zenoh router in a Python session, where zenohd cannot be installed.

It reads a JSON5 Zenoh configuration (listen endpoints, access control, TLS, user/password
authentication: see deploy/) and routes until SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from bher.common.bus import session as bus


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bher-router", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE.json5", default=None,
                   help="Zenoh router configuration (JSON5)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (default tcp/0.0.0.0:7447 unless the file says)")
    p.add_argument("--no-shm", action="store_true", help="disable shared memory")
    args = p.parse_args(argv)
    listen = args.listen or ([] if args.config else ["tcp/0.0.0.0:7447"])
    opts = bus.BusOptions(mode="router", listen=listen, config_file=args.config,
                          multicast=False, shm=False if args.no_shm else None)
    try:
        session = bus.open_session(opts)
    except Exception as exc:
        print(f"bher-router: cannot start: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(f"bher-router: routing on {', '.join(listen) or 'the endpoints of ' + args.config} "
          f"(zid {session.info.zid()})", flush=True)
    try:
        stop.wait()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
