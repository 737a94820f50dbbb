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


def test_a_learner_with_no_replay_anywhere_says_it_waits_for_the_replay(
        client, tmp_path, caplog) -> None:
    """Not "waiting for the actors' warm-up episodes": with no replay there is none to hold
    them, and the learner says what it waits for."""
    import logging

    from bher.common.bus.keys import Keys
    from bher.common.config.settings import build_config, with_derived
    from bher.common.envs.registry import spec_for
    from bher.learner.service import LearnerService

    spec = spec_for("Point2DLargeEnv")
    cfg = with_derived(build_config("Point2DLargeEnv", overrides={"agent": {"hidden": 16}}),
                  spec.horizon)
    learner = LearnerService(cfg, spec, client(), Keys("nobody"), tmp_path, tensorboard=False,
                             request_timeout_s=0.5)
    stop = threading.Event()
    thread = threading.Thread(target=learner.run, args=(stop,), daemon=True)
    with caplog.at_level(logging.INFO, logger="bher.learner"):
        thread.start()
        time.sleep(3.0)
        stop.set()
        thread.join(timeout=15)
    learner.close()
    said = [r.getMessage() for r in caplog.records]
    assert any("waiting for the replay" in m for m in said), said
    assert not any("warm-up episodes" in m for m in said), said


def test_a_dropped_or_encoded_version_gives_its_copy_back_and_the_pool_copies_exactly() -> None:
    import torch

    from bher.learner.publisher import Snapshots

    snaps = Snapshots()
    w = {"a": torch.randn(3, 4, requires_grad=True), "b": torch.tensor(2.0)}
    (first,), give_back = snaps.take([w])
    assert first["a"] is not w["a"] and torch.equal(first["a"], w["a"])
    with torch.no_grad():
        w["a"].add_(1.0)  # the next update: the copy keeps what it was
    assert not torch.equal(first["a"], w["a"])
    link = SlowLink()
    link.gate.set()
    pub = WeightsPublisher([link])
    given: list[int] = []
    pub.offer(lambda: [b"v0"], lambda: (give_back(), given.append(0)))
    assert pub.flush(10) and given == [0]  # encoded: its copy is free again
    (again,), give_back = snaps.take([w])
    assert again is first and torch.equal(again["a"], w["a"]) and snaps.allocated == 1
    assert not again["a"].requires_grad and torch.equal(again["b"], w["b"])
    # a version superseded before it went out gives its copy back too, unencoded
    link.gate.clear()
    pub.offer(lambda: [b"v1"])
    assert link.entered.wait(5)
    encoded: list[int] = []
    pub.offer(lambda: (encoded.append(2), [b"v2"])[1], lambda: given.append(2))
    pub.offer(lambda: [b"v3"], lambda: given.append(3))
    assert given == [0, 2] and encoded == []
    link.gate.set()
    assert pub.flush(10) and given == [0, 2, 3]
    pub.close()
