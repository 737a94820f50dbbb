"""The inbox every process reads the bus through is bounded in bytes, not only in count."""

from __future__ import annotations

import threading
import time

import pytest

from bher.common.bus import session as bus
from bher.common.bus.codec import ProtocolError, encode


def _drain(inbox: bus.Inbox) -> list:
    items, item = [], inbox.get(0.5)
    while item is not None:
        items.append(item)
        item = inbox.get(0.2)
    return items


def test_publications_are_bounded_in_bytes_and_oversized_ones_never_copied(client) -> None:
    rx, tx = client(), client()
    inbox = bus.Inbox(rx, max_bytes=3 << 20, max_item_bytes=2 << 20)
    inbox.subscriber("big", "t/big")
    time.sleep(0.3)
    pub = bus.publisher(tx, "t/big")
    for _ in range(5):
        pub.put(bytes(1 << 20))
    pub.put(bytes(3 << 20))  # over the per-message limit
    time.sleep(1.0)
    assert inbox.queued_bytes <= 3 << 20
    items = _drain(inbox)
    assert len(items) == 3 and all(len(p) == 1 << 20 for _, p in items)
    assert inbox.oversized == 1 and inbox.dropped == 3 and inbox.queued_bytes == 0
    inbox.close()


def test_an_oversized_query_is_answered_too_large_without_its_payload(client) -> None:
    rx, tx = client(), client()
    inbox = bus.Inbox(rx, max_item_bytes=1 << 20)
    inbox.queryable("q", "t/q")
    time.sleep(0.3)

    def serve() -> None:
        item = inbox.get(5.0)
        assert item is not None
        try:
            bus.query_payload(item[1])
        except ProtocolError as exc:
            bus.reply_error(item[1], encode("error", {"code": exc.code, "error": str(exc)}))

    thread = threading.Thread(target=serve)
    thread.start()
    with pytest.raises(bus.RemoteError) as info:
        bus.request(tx, "t/q", bytes(2 << 20), timeout=5.0)
    thread.join(5)
    assert info.value.code == "too_large" and inbox.oversized == 1
    inbox.close()
