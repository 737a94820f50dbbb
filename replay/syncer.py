"""Group commit beside the serve loop: the episode log's fsync, then the replies that waited
for it, in a thread of their own.

Every acknowledgement (an insert stored, a minibatch whose `sampled` record is in the log)
may go out only once its record is durable. The serve loop used to fsync at the end of each
turn and then reply, so a slow fsync (a disk busy with a checkpoint's 54 MB: 30-100 ms for
HandReach here) held every request behind it. Now the loop hands each turn's replies over
with the log position they need (`submit`) and goes on; this thread syncs the log up to the
newest position handed over (one fsync for every turn that queued meanwhile) and then sends
their replies, in the order they were handed over. A reply therefore still never precedes its
record's fsync, and what a kill -9 leaves is what it left before: records written, perhaps
synced, never answered before the mark that says so.

The worker pattern of docs/architecture.md: owned by the replay service, fed by its loop,
reading none of its state (the log syncs under its own lock), stopped by `close`. A sync that
fails (a disk error) is kept in `error` and nothing of it is answered: the serve loop raises
it, as it did when the fsync was its own.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

from bher.replay.episode_log import LogPosition

log = logging.getLogger("bher.replay")

Replies = Sequence[tuple[Any, bytes]]


class Syncer:
    def __init__(self, sync_to: Callable[[LogPosition], None],
                 reply: Callable[[Any, bytes], None]) -> None:
        self._sync_to, self._reply = sync_to, reply
        self._queue: deque[tuple[LogPosition, Replies]] = deque()
        self._cv = threading.Condition()
        self._busy = False
        self._closed = False
        self.error: BaseException | None = None
        self.syncs = 0
        self.sync_s_max = 0.0  # the longest one fsync (and mark) took
        self._thread = threading.Thread(target=self._run, name="bher-sync", daemon=True)
        self._thread.start()

    def submit(self, pos: LogPosition, replies: Replies) -> None:
        """Send `replies` once the log is durable up to `pos`; returns at once."""
        with self._cv:
            if self._closed:
                raise RuntimeError("the replay's syncer is closed")
            self._queue.append((pos, replies))
            self._cv.notify_all()

    def __len__(self) -> int:
        """Turns whose replies wait for their fsync."""
        with self._cv:
            return len(self._queue) + self._busy

    def _run(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._queue or self._closed)
                if not self._queue:
                    return  # closed, and everything answered
                batch = list(self._queue)
                self._queue.clear()
                self._busy = True
            if self.error is None:
                t0 = time.monotonic()
                try:
                    self._sync_to(max(pos for pos, _ in batch))
                except Exception as exc:  # nothing of it is answered: not durable
                    self.error = exc
                    log.error("syncing the episode log failed: %s", exc)
                self.sync_s_max = max(self.sync_s_max, time.monotonic() - t0)
                self.syncs += 1
            if self.error is None:
                for _, replies in batch:
                    for query, payload in replies:
                        try:
                            self._reply(query, payload)
                        except Exception as exc:  # a query gone: its client asks again
                            log.warning("a reply failed: %s", exc)
            with self._cv:
                self._busy = False
                self._cv.notify_all()

    def flush(self, timeout: float = 60.0) -> bool:
        """Wait until everything handed over is synced and answered; False after `timeout`."""
        with self._cv:
            return self._cv.wait_for(lambda: not self._queue and not self._busy, timeout)

    def close(self, timeout: float = 60.0) -> None:
        """Sync and answer what is waiting, then stop the thread."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._thread.join(timeout)
