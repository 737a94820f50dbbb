"""The weights' encoding and puts in a process of their own, under the learner's credentials.

On the learner's publisher thread the encoding (a few MB of copies a version, each holding the
GIL) slows the update loop's own work while a version is encoded: the same 1 ms copy took up to
12-25 ms then on 2 cores, against 3.5-6.9 ms with the thread idle (docs/scaling.md, the
control beside the hand-over). Here the learner copies each version into one of a few slots of
shared memory and sends the slot's number down a pipe; a child process encodes from the slot,
gives it back, and puts the messages with the same `WeightsPublisher` rules (the newest version
only when asynchronous, every version in order under lock-step). The child also answers the late
joiners' queries for the latest weights, from its last encoded version, and so it declares the
weights keys in the learner's place: one session, the learner's user, the same access rules.

The pipe carries slot numbers, versions and counts between the learner and its own child; the
slots' tensors reach the child once, at its start, as shared memory (torch.multiprocessing).
Nothing of this crosses the bus: the child puts the codec's messages, as the thread did.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Sequence
from typing import Any

import torch
import torch.multiprocessing as tmp

from bher.common.bus import session as bus
from bher.common.bus.keys import Keys
from bher.common.cores import pin_to_cpus
from bher.learner.publisher import (
    States,
    WeightsPublisher,
    answer_weights_query,
    copy_states,
    encode_version,
    weights_publishers,
    weights_queryables,
)

log = logging.getLogger("bher.learner")

SLOTS = 4
"""Copies in shared memory: one being filled, one queued, one being encoded, and one spare
(under lock-step the learner waits for the actors before the next version anyway)."""


class ChildGone(Exception):
    """The pipe to the child closed."""


class PublisherProcess:
    """The learner's side. `offer_states` copies the weights into a free slot and returns;
    `flush` waits until the child has sent everything offered; `close` stops it."""

    def __init__(self, opts: bus.BusOptions, run: str, parts: Sequence[str], heads: int,
                 like: States, slots: int = SLOTS, start_timeout_s: float = 120.0,
                 cpus: set[int] | None = None) -> None:
        """`cpus`: the child's cores (None: the learner's)."""
        ctx = tmp.get_context("spawn")
        with torch.no_grad():
            self._slots = [[{k: v.detach().clone().share_memory_() for k, v in d.items()}
                            for d in like] for _ in range(slots)]
        self._free = list(range(slots))
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, name="bher-publish", daemon=True,
                                 args=(child, opts, run, list(parts), heads, self._slots,
                                       sorted(cpus) if cpus else None))
        self._proc.start()
        child.close()
        self.sent = self.dropped = 0
        self.put_s_max = 0.0
        self.error: str | None = None
        self._every = False
        reply = self._wait_for("ready", start_timeout_s)
        if reply is None:
            self._proc.kill()
            raise RuntimeError(f"the weights publisher process did not start: {self.error}")
        log.info("weights published from a process of their own (pid %d)", self._proc.pid)

    # -- the pipe -------------------------------------------------------------------------

    def _take(self, msg: tuple[Any, ...]) -> tuple[Any, ...] | None:
        """Keep what the child says of its own; return anything else."""
        if msg[0] == "free":
            self._free.append(msg[1])
            return None
        if msg[0] == "error":
            self.error = msg[1]
            log.warning("publishing weights failed: %s", msg[1])
            return None
        return msg

    def _pump(self, timeout_s: float) -> tuple[Any, ...] | None:
        """One word from the child, if one comes within `timeout_s` (its own kept)."""
        try:
            if not self._conn.poll(timeout_s):
                return None
            return self._take(self._conn.recv())
        except (EOFError, OSError):
            self.error = self.error or "the weights publisher process exited"
            raise ChildGone from None

    def _wait_for(self, what: str, timeout_s: float) -> tuple[Any, ...] | None:
        deadline = time.monotonic() + timeout_s
        try:
            while time.monotonic() < deadline:
                msg = self._pump(min(0.5, max(0.0, deadline - time.monotonic())))
                if msg is not None and msg[0] == what:
                    return msg
                if msg is not None:
                    log.warning("unexpected word from the weights publisher: %r", msg[0])
                elif not self._proc.is_alive() and not self._conn.poll(0):
                    self.error = self.error or (f"the weights publisher process exited "
                                                f"(code {self._proc.exitcode})")
                    return None
        except ChildGone:
            return None
        return None

    def _drain(self) -> None:
        try:
            while (msg := self._pump(0.0)) is not None or self._conn.poll(0):
                if msg is not None:
                    log.warning("unexpected word from the weights publisher: %r", msg[0])
        except ChildGone:
            pass

    def _send(self, msg: tuple[Any, ...]) -> None:
        try:
            self._conn.send(msg)
        except (BrokenPipeError, OSError) as exc:
            raise RuntimeError(f"the weights publisher process is gone ({self.error or exc})"
                               ) from None

    # -- the learner's calls --------------------------------------------------------------

    @property
    def every(self) -> bool:
        return self._every

    @every.setter
    def every(self, value: bool) -> None:
        self._every = bool(value)
        self._send(("every", self._every))

    def offer_states(self, states: States, version: int, epoch: int, instance: str) -> None:
        """One version: a copy of `states` as they are now goes to the child. Blocks only
        while no slot is free (every slot queued or being encoded)."""
        self._drain()
        deadline = time.monotonic() + 60.0
        while not self._free:
            if time.monotonic() > deadline or not self._proc.is_alive():
                raise RuntimeError(f"the weights publisher gave no copy back "
                                   f"({self.error or 'for 60 s'})")
            try:
                self._pump(0.05)
            except ChildGone:
                raise RuntimeError(f"the weights publisher process is gone ({self.error})"
                                   ) from None
        slot = self._free.pop()
        copy_states(self._slots[slot], states)
        self._send(("version", slot, version, epoch, instance))

    def flush(self, timeout: float = 60.0) -> bool:
        """Wait until every version offered is sent (or dropped); False after `timeout`."""
        try:
            self._send(("flush", timeout))
        except RuntimeError:
            return False
        reply = self._wait_for("flushed", timeout + 5.0)
        if reply is None:
            return False
        _, ok, self.sent, self.dropped, self.put_s_max = reply
        return bool(ok)

    def close(self, timeout: float = 60.0) -> None:
        """Send what is waiting, then stop the child."""
        if self._proc.is_alive():
            try:
                self._conn.send(("close", timeout))
                reply = self._wait_for("closed", timeout + 5.0)
                if reply is not None:
                    _, self.sent, self.dropped, self.put_s_max = reply
            except (BrokenPipeError, OSError):
                pass
        self._proc.join(10.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5.0)
        self._conn.close()


def _serve(conn: Any, opts: bus.BusOptions, run: str, parts: list[str], heads: int,
           slots: list[States], cpus: list[int] | None = None) -> None:
    """The child: the learner's weights on the bus, until the learner closes it or is gone."""
    if cpus:  # before its session starts Zenoh's threads, which inherit it
        try:
            pin_to_cpus(set(cpus))
        except OSError as exc:
            conn.send(("error", f"cannot run on cores {cpus}: {exc}"))
            return
    # Ctrl-C and SIGTERM reach the learner's whole group: the learner decides when this ends
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    torch.set_num_threads(1)
    lock = threading.Lock()

    def say(msg: tuple[Any, ...]) -> None:
        with lock:
            conn.send(msg)

    try:
        session = bus.open_session(opts)
    except Exception as exc:  # zenoh raises ZError for bad endpoints and configs
        say(("error", f"cannot open the Zenoh session: {exc}"))
        return
    keys = Keys(run)
    pubs = weights_publishers(session, keys, parts)
    publisher = WeightsPublisher(pubs)
    inbox = bus.Inbox(session)
    weights_queryables(inbox, keys)
    said_error = False
    try:
        say(("ready",))
        while True:
            item = inbox.get(timeout=0.0)
            while item is not None:
                answer_weights_query(*item, publisher.latest, parts)
                item = inbox.get(timeout=0.0)
            if publisher.error is not None and not said_error:
                say(("error", str(publisher.error)))
                said_error = True
            if not conn.poll(0.005):
                continue
            msg = conn.recv()
            if msg[0] == "version":
                _, slot, version, epoch, instance = msg

                def encode(states: States = slots[slot], v: int = version, e: int = epoch,
                           i: str = instance) -> list[bytes]:
                    return encode_version(states, heads, v, e, i)

                publisher.offer(encode, lambda s=slot: say(("free", s)))
            elif msg[0] == "every":
                publisher.every = msg[1]
            elif msg[0] == "flush":
                ok = publisher.flush(msg[1])
                say(("flushed", ok, publisher.sent, publisher.dropped, publisher.put_s_max))
            elif msg[0] == "close":
                publisher.close(msg[1])
                say(("closed", publisher.sent, publisher.dropped, publisher.put_s_max))
                return
    except (EOFError, OSError):  # the learner is gone: so is the reason to publish
        pass
    finally:
        publisher.close(5.0)
        inbox.close()
        bus.undeclare_all(pubs)
        session.close()
