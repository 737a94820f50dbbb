"""The learner's weights publisher: the update loop hands a version over and goes on; the
newest goes out (asynchronous) or every version in order (lock-step)."""

from __future__ import annotations

import threading
import time

from bher.learner.publisher import WeightsPublisher


class SlowLink:
    """A publisher whose put blocks until released, as BLOCK does on a slow subscriber."""

    def __init__(self) -> None:
        self.got: list[bytes] = []
        self.gate = threading.Event()
        self.entered = threading.Event()

    def put(self, payload: bytes) -> None:
        self.entered.set()
        self.gate.wait(10)
        self.got.append(payload)


def test_the_loop_never_waits_and_only_the_newest_waiting_version_goes_out() -> None:
    policy, critic = SlowLink(), SlowLink()
    pub = WeightsPublisher([policy, critic])
    t0 = time.perf_counter()
    pub.offer(lambda: [b"p0", b"c0"])
    assert policy.entered.wait(5)  # the thread took version 0 and blocks on the link
    for v in range(1, 5):  # 1-3 are superseded while it blocks, 4 waits
        pub.offer(lambda v=v: [b"p%d" % v, b"c%d" % v])
    assert time.perf_counter() - t0 < 0.5  # the link blocks, the caller does not
    policy.gate.set()
    critic.gate.set()
    assert pub.flush(10)
    assert policy.got == [b"p0", b"p4"] and critic.got == [b"c0", b"c4"]
    assert pub.dropped == 3 and pub.sent == 2 and pub.latest == [b"p4", b"c4"]
    pub.close()


def test_lock_step_sends_every_version_in_order() -> None:
    link = SlowLink()
    pub = WeightsPublisher([link], every=True)
    for v in range(6):
        pub.offer(lambda v=v: [b"%d" % v])
    link.gate.set()
    pub.close()  # sends what waits, then stops
    assert link.got == [b"%d" % v for v in range(6)] and pub.dropped == 0 and pub.sent == 6
