"""The weights published from a process of their own (`bher-learner --publish-process`): the
copy is taken at the hand-over, every message arrives bit-exact, lock-step sends every version
in order, late joiners get the latest, and a publisher that died is an error, not a hang."""

from __future__ import annotations

import os
import threading
import time

import psutil
import pytest
import torch

from bher.common.bus import session as bus
from bher.common.bus.keys import Keys
from bher.common.bus.messages import TRUNK, decode_weights, head_part, policy_parts
from bher.learner.publish_process import PublisherProcess

KEYS = Keys("pubproc")
HEADS = 2


def states() -> list[dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(0)
    actor = {"trunk.w": torch.randn(6, 4, generator=g),
             "pi.head_w": torch.randn(HEADS, 3, 6, generator=g)}
    critic = {"q.w": torch.randn(HEADS, 1, 6, generator=g)}
    norm = {"o_mean": torch.randn(4, generator=g)}
    return [actor, critic, norm]


class Received:
    """Every message on the weights keys, decoded, in arrival order per key."""

    def __init__(self, session, like) -> None:
        actor, critic, norm = like
        self.parts = list(policy_parts(actor, HEADS))
        self.got: dict[str, list] = {}
        self.lock = threading.Lock()
        self.subs = []
        for part, params in policy_parts(actor, HEADS).items():
            n = norm if part == TRUNK else {}
            self._follow(session, KEYS.policy_part(part), part,
                         lambda b, p=params, n=n, part=part: decode_weights(b, "policy", p, n,
                                                                            part))
        self._follow(session, KEYS.policy_weights, "policy",
                     lambda b: decode_weights(b, "policy", actor, norm))
        self._follow(session, KEYS.critic_weights, "critic",
                     lambda b: decode_weights(b, "critic", critic, {}))

    def _follow(self, session, key, name, dec) -> None:
        def on(sample) -> None:
            w = dec(bytes(sample.payload.to_bytes()))
            with self.lock:
                self.got.setdefault(name, []).append(w)
        self.subs.append(session.declare_subscriber(key, on))

    def versions(self, name: str) -> list[int]:
        with self.lock:
            return [w.version for w in self.got.get(name, [])]

    def wait(self, name: str, version: int, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while version not in self.versions(name):
            assert time.monotonic() < deadline, (name, version, self.versions(name))
            time.sleep(0.02)


@pytest.fixture
def publisher(router):
    pub = PublisherProcess(bus.BusOptions(mode="client", connect=[router], multicast=False),
                           KEYS.run, list(policy_parts(states()[0], HEADS)), HEADS, states())
    try:
        yield pub
    finally:
        pub.close()


def test_each_version_arrives_bit_exact_as_it_was_at_the_hand_over(publisher, client) -> None:
    s = states()
    got = Received(client(), s)
    time.sleep(0.5)  # the subscriptions reach the router
    publisher.every = True
    expected = []
    for v in range(1, 4):
        publisher.offer_states(s, v, 0, "inst")
        expected.append([{k: t.clone() for k, t in d.items()} for d in s])
        with torch.no_grad():  # the next update changes them at once: the copy is taken
            for d in s:
                for t in d.values():
                    t.add_(1.0)
    assert publisher.flush(20)
    for name in ("policy", "critic", TRUNK, head_part(0), head_part(1)):
        got.wait(name, 3)
        assert got.versions(name) == [1, 2, 3], name  # lock-step: every version, in order
    for w, (actor, _, norm) in zip(got.got["policy"], expected, strict=True):
        assert w.instance == "inst" and w.epoch == 0
        assert all(torch.equal(w.params[k], actor[k]) for k in actor)
        assert all(torch.equal(w.norm[k], norm[k]) for k in norm)
    for w, (_, critic, _) in zip(got.got["critic"], expected, strict=True):
        assert all(torch.equal(w.params[k], critic[k]) for k in critic) and w.norm == {}
    for w, (actor, _, _) in zip(got.got[head_part(1)], expected, strict=True):
        assert torch.equal(w.params["pi.head_w"], actor["pi.head_w"][1])
    assert publisher.sent == 3 and publisher.dropped == 0


def test_late_joiners_get_the_latest_from_the_process(publisher, client) -> None:
    s, session = states(), client()
    with pytest.raises(bus.RemoteError, match="not_ready"):
        bus.request(session, KEYS.policy_weights, None, 10)
    publisher.offer_states(s, 7, 1, "inst")
    assert publisher.flush(20)
    actor, critic, norm = s
    w = decode_weights(bus.request(session, KEYS.policy_weights, None, 10), "policy", actor,
                       norm)
    assert w.version == 7 and w.epoch == 1
    part = policy_parts(actor, HEADS)[head_part(1)]
    w = decode_weights(bus.request(session, KEYS.policy_part(head_part(1)), None, 10),
                       "policy", part, {}, head_part(1))
    assert w.version == 7 and torch.equal(w.params["pi.head_w"], actor["pi.head_w"][1])
    w = decode_weights(bus.request(session, KEYS.critic_weights, None, 10), "critic", critic,
                       {})
    assert w.version == 7


def test_asynchronous_runs_send_the_newest_and_give_every_copy_back(publisher) -> None:
    s = states()
    for v in range(1, 41):  # more than the slots: the dropped and the sent come back
        publisher.offer_states(s, v, 0, "inst")
    assert publisher.flush(20)
    assert publisher.sent + publisher.dropped == 40 and publisher.sent >= 1


def test_a_publisher_process_that_died_is_an_error_not_a_hang(publisher) -> None:
    publisher._proc.kill()
    publisher._proc.join(10)
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="publisher"):
        for v in range(10):  # the slots run out, or the pipe is found closed
            publisher.offer_states(states(), v, 0, "inst")
    assert time.monotonic() - t0 < 30
    assert not publisher.flush(1)


@pytest.mark.skipif((os.cpu_count() or 1) < 2 or not hasattr(os, "sched_setaffinity"),
                    reason="needs two cores and Linux's sched_setaffinity")
def test_the_process_runs_on_the_cores_it_is_given(router, client) -> None:
    """`--publish-cpus`: every thread of the child (its Zenoh runtime's too) on those cores,
    and it still publishes from there."""
    last = (os.cpu_count() or 2) - 1
    assert os.sched_getaffinity(0) != {last}  # else the check below could not fail
    pub = PublisherProcess(bus.BusOptions(mode="client", connect=[router], multicast=False),
                           KEYS.run, list(policy_parts(states()[0], HEADS)), HEADS, states(),
                           cpus={last})
    try:
        tids = [t.id for t in psutil.Process(pub._proc.pid).threads()]
        assert len(tids) > 1
        assert {tid: os.sched_getaffinity(tid) for tid in tids} == {t: {last} for t in tids}
        got = Received(client(), states())
        time.sleep(0.5)  # the subscriptions reach the router
        pub.every = True
        pub.offer_states(states(), 1, 0, "inst")
        assert pub.flush(20)
        got.wait("critic", 1)
    finally:
        pub.close()
