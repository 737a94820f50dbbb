"""Zenoh session helpers: opening sessions and routers, requests with retries, inboxes.

Zenoh callbacks only hand their query or sample to a bounded `Inbox`; the component's own thread
does the work (blocking or calling Zenoh inside a callback stalls the session). Data goes with
CongestionControl.BLOCK: the default DROP silently loses large messages.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from bher.common.bus.codec import MAX_MESSAGE_BYTES, ProtocolError, decode, error_reply

log = logging.getLogger("bher.bus")
BLOCK = zenoh.CongestionControl.BLOCK


@dataclass
class BusOptions:
    """How a component joins the Zenoh network."""

    mode: str = "peer"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    config_file: str | None = None
    multicast: bool = True
    shm: bool | None = None  # None: Zenoh's default (on)
    shm_send: bool | None = None
    """False: this session's own messages go through the socket even where shared memory is
    on (it still takes shared memory from others). None: Zenoh's default, where every message
    over 3 KiB goes through a 16 MiB pool of this session's, which each receiver maps."""
    user: str | None = None
    password: str | None = None
    max_message_bytes: int | None = None
    """The largest message this session's transport reassembles (Zenoh's
    transport/link/rx/max_message_size, 1 GiB by default): a bigger one is dropped as its
    fragments arrive, before it takes its size in memory. None: Zenoh's default."""


def make_config(opts: BusOptions) -> zenoh.Config:
    cfg = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
    if opts.mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, not {opts.mode!r}")
    cfg.insert_json5("mode", json.dumps(opts.mode))
    if opts.connect:
        cfg.insert_json5("connect/endpoints", json.dumps(opts.connect))
    if opts.listen:
        cfg.insert_json5("listen/endpoints", json.dumps(opts.listen))
    if not opts.multicast:
        cfg.insert_json5("scouting/multicast/enabled", "false")
    if opts.shm is not None:
        cfg.insert_json5("transport/shared_memory/enabled", json.dumps(opts.shm))
    if opts.shm_send is not None:
        cfg.insert_json5("transport/shared_memory/transport_optimization/enabled",
                         json.dumps(opts.shm_send))
    if opts.max_message_bytes is not None:
        cfg.insert_json5("transport/link/rx/max_message_size", str(int(opts.max_message_bytes)))
    if opts.user is not None:
        auth = {"user": opts.user, "password": opts.password or ""}
        cfg.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    return cfg


def open_session(opts: BusOptions) -> zenoh.Session:
    return zenoh.open(make_config(opts))


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    with socket.socket() as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


def open_router(listen: str | None = None, config_file: str | None = None,
                shm: bool | None = None) -> tuple[zenoh.Session, str]:
    """An in-process Zenoh router (a Python session in mode 'router') and its endpoint."""
    endpoint = listen or free_tcp_endpoint()
    opts = BusOptions(mode="router", listen=[endpoint], config_file=config_file,
                      multicast=False, shm=shm)
    return open_session(opts), endpoint


class RemoteError(RuntimeError):
    """The other side answered with an error."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code


RETRYABLE = frozenset({"disk_full"})
"""Error codes that refuse a request for now, not for good: the request is sent again."""


ZENOH_TIMEOUT = b"Timeout"
"""The payload of the error reply that Zenoh 1.10 itself delivers when a query's timeout
passes without a reply (ours are msgpack maps, never this)."""


class NoReply(TimeoutError):
    """Nobody answered (the server is not there, or took longer than the timeout)."""


def request(session: zenoh.Session, key: str, payload: bytes | None,
            timeout: float) -> bytes:
    """One query; the first reply's payload. Error replies raise RemoteError."""
    replies = session.get(key, payload=zenoh.ZBytes(payload) if payload is not None else None,
                          timeout=timeout, congestion_control=BLOCK)
    for reply in replies:
        if reply.ok is not None:
            return bytes(reply.ok.payload.to_bytes())
        raw = bytes(reply.err.payload.to_bytes())
        if raw == ZENOH_TIMEOUT:
            break  # Zenoh's own answer when nobody replied in time: no reply, not a refusal
        try:
            msg = decode(raw, "error")
            raise RemoteError(str(msg.get("code")), str(msg.get("error")))
        except ProtocolError:
            raise RemoteError("error", raw[:200].decode("utf-8", "replace")) from None
    raise NoReply(f"no reply on {key} within {timeout:.0f} s")


def request_until_served(session: zenoh.Session, key: str, payload: bytes, timeout: float,
                         stop: Any, what: str, logger: logging.Logger,
                         retry_s: float = 1.0) -> tuple[dict[str, Any], float]:
    """Repeat a query while the server is absent, answers 'busy' (backpressure) or refuses
    for a passing reason (RETRYABLE error codes, e.g. its disk is full).

    Returns the decoded reply and the seconds spent waiting. `stop` is a threading.Event; when
    it is set, raises InterruptedError. Waiting is logged once per change of reason.
    """
    t0, last_reason = time.monotonic(), ""
    while not stop.is_set():
        try:
            msg = decode(request(session, key, payload, timeout))
        except NoReply:
            reason = f"waiting for the {what} (no reply on {key})"
        except RemoteError as exc:
            if exc.code not in RETRYABLE:
                raise
            reason = f"the {what} refused for now ({exc}); retrying"
        else:
            if msg.get("type") != "busy":
                if last_reason:
                    logger.info("%s answered again after %.1f s", what, time.monotonic() - t0)
                return msg, time.monotonic() - t0
            reason = ""  # backpressure is normal; not logged
        if reason and reason != last_reason:
            logger.warning(reason)
        last_reason = reason or last_reason
        if reason:
            stop.wait(retry_s)
    raise InterruptedError(f"stopped while waiting for the {what}")


class Inbox:
    """Queryables and subscribers whose callbacks only enqueue (name, query-or-payload).

    Bounded in count and in bytes: a payload larger than `max_item_bytes` is refused before it
    is copied (a query is answered `too_large` by its handler, which sees it with an empty
    payload marker; a publication is dropped), and items that would take the queued payloads
    past `max_bytes` are dropped (a query then gets no reply and its client asks again).

    Keys declared `urgent` have a lane of their own that `get` empties first, each lane in
    arrival order: the replay's sample requests then never queue behind hundreds of actors'
    inserts, which would hold every minibatch, and so the whole run, for hundreds of ms
    (docs/scaling.md)."""

    def __init__(self, session: zenoh.Session, maxsize: int = 1024,
                 max_bytes: int = 512 << 20, max_item_bytes: int = MAX_MESSAGE_BYTES) -> None:
        self.session = session
        self.maxsize = maxsize
        self._lanes: tuple[deque[tuple[str, Any]], deque[tuple[str, Any]]] = (deque(), deque())
        self._ready = threading.Condition(threading.Lock())
        self.max_bytes, self.max_item_bytes = max_bytes, max_item_bytes
        self.queued_bytes = 0
        self.dropped = 0
        self.oversized = 0
        self._sizes: dict[int, int] = {}  # id(item) -> bytes it holds
        self._entities: list[Any] = []

    def __len__(self) -> int:
        return len(self._lanes[0]) + len(self._lanes[1])

    def _put(self, item: tuple[str, Any], nbytes: int = 0, urgent: bool = False) -> None:
        with self._ready:
            room = self.queued_bytes + nbytes <= self.max_bytes and len(self) < self.maxsize
            if room:
                self._lanes[0 if urgent else 1].append(item)
                self.queued_bytes += nbytes
                self._sizes[id(item)] = nbytes
                self._ready.notify()
        if not room:
            self.dropped += 1
            held = item[1].query if isinstance(item[1], OversizedQuery) else item[1]
            if isinstance(held, zenoh.Query):
                held.drop()

    def queryable(self, name: str, key: str, max_item_bytes: int | None = None,
                  urgent: bool = False) -> None:
        """`max_item_bytes` (default the inbox's): the most a request on this key can need;
        `urgent`: its requests go before every other key's."""
        limit = self.max_item_bytes if max_item_bytes is None else max_item_bytes

        def on_query(q: zenoh.Query, name: str = name) -> None:
            n = len(q.payload) if q.payload is not None else 0
            if n > limit:  # its handler answers too_large without reading it
                self.oversized += 1
                self._put((name, OversizedQuery(q, n)), urgent=urgent)
            else:
                self._put((name, q), n, urgent)

        self._entities.append(self.session.declare_queryable(key, on_query))

    def subscriber(self, name: str, key: str, with_key: bool = False,
                   max_item_bytes: int | None = None, urgent: bool = False) -> None:
        """Enqueue (name, payload), or (name, (key, payload)) with `with_key`: the key names
        the sender where a wildcard subscription cannot. `max_item_bytes` and `urgent` as for
        queryables."""
        limit = self.max_item_bytes if max_item_bytes is None else max_item_bytes

        def on_sample(sample: zenoh.Sample, name: str = name) -> None:
            n = len(sample.payload)
            if n > limit:  # dropped before it is copied
                self.oversized += 1
                self.dropped += 1
                return
            payload = bytes(sample.payload.to_bytes())
            self._put((name, (str(sample.key_expr), payload) if with_key else payload), n,
                      urgent)

        self._entities.append(self.session.declare_subscriber(key, on_sample))

    def wake(self) -> None:
        """Wake the component's loop (from one of its own worker threads): `get` returns
        (WAKE, None), in the urgent lane."""
        self._put((WAKE, None), urgent=True)

    def get(self, timeout: float) -> tuple[str, Any] | None:
        """The oldest urgent item, else the oldest other one; None after `timeout` s."""
        with self._ready:
            if not len(self) and timeout > 0:
                self._ready.wait_for(lambda: len(self) > 0, timeout)
            lane = self._lanes[0] or self._lanes[1]
            if not lane:
                return None
            item = lane.popleft()
            self.queued_bytes -= self._sizes.pop(id(item), 0)
            return item

    def close(self) -> None:
        for entity in self._entities:
            try:
                entity.undeclare()
            except Exception:  # already gone with the session
                pass
        self._entities.clear()


WAKE = "__wake__"
"""The name of `Inbox.wake`'s item (no key is declared under it)."""

SMALL_MESSAGE_BYTES = 64 << 10
"""The most a control, metrics, stats or sample-request message needs (they are far smaller)."""


def reply(query: zenoh.Query | OversizedQuery, payload: bytes) -> None:
    if isinstance(query, OversizedQuery):
        query = query.query
    try:
        # a reply travels with the congestion control of its query (BLOCK, see `request`)
        query.reply(query.key_expr, zenoh.ZBytes(payload))
    finally:
        query.drop()


def reply_error(query: zenoh.Query | OversizedQuery, payload: bytes) -> None:
    if isinstance(query, OversizedQuery):
        query = query.query
    try:
        query.reply_err(zenoh.ZBytes(payload))
    finally:
        query.drop()


class OversizedQuery:
    """A query whose payload was too large to copy: `query_payload` raises too_large."""

    def __init__(self, query: zenoh.Query, nbytes: int) -> None:
        self.query, self.nbytes = query, nbytes


def refuse_oversized(query: object) -> bool:
    """Answer `too_large` if `query` is an OversizedQuery (True then): a handler that ignores
    payloads must still refuse one bigger than its key's bound (protocol §2.2)."""
    if not isinstance(query, OversizedQuery):
        return False
    reply_error(query, error_reply("too_large", f"message of {query.nbytes} bytes exceeds the "
                                   "limit of this key"))
    return True


def query_payload(query: zenoh.Query | OversizedQuery) -> bytes:
    if isinstance(query, OversizedQuery):
        raise ProtocolError("too_large", f"message of {query.nbytes} bytes exceeds the limit")
    return bytes(query.payload.to_bytes()) if query.payload is not None else b""


def query_key(query: zenoh.Query | OversizedQuery) -> str:
    """The key a query was sent on (with a wildcard queryable, it names the sender)."""
    if isinstance(query, OversizedQuery):
        query = query.query
    return str(query.key_expr)


def publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    return session.declare_publisher(key, congestion_control=BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE)


def undeclare_all(entities: Iterable[Any]) -> None:
    for entity in entities:
        try:
            entity.undeclare()
        except Exception:
            pass


class AnyEvent:
    """`is_set` / `wait` over several threading.Events: set when any of them is."""

    def __init__(self, *events: Any) -> None:
        self.events = events

    def is_set(self) -> bool:
        return any(e.is_set() for e in self.events)

    def wait(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while not self.is_set() and time.monotonic() < end:
            time.sleep(min(0.05, max(0.0, end - time.monotonic())))
        return self.is_set()
