"""One concurrency shape: each service does its work in the thread that runs it, and answers its
queries from there; the only threads a service starts are its workers (the learner's weights
publisher). Zenoh's callbacks run on Zenoh's own threads and only fill the service's inbox."""

from __future__ import annotations

import threading
import time

from bher.common.bus import session as bus
from bher.common.bus.codec import decode
from bher.common.bus.keys import Keys
from bher.common.bus.messages import encode_control
from bher.common.config.settings import build_config, with_derived
from bher.common.envs.registry import spec_for

KEYS = Keys("oneloop")


def _threads() -> set[str]:
    """Python threads but Zenoh's (its callbacks' threads: dummies, and zenoh-python's
    `pyo3-closure` threads that run a callback handler)."""
    return {t.name for t in threading.enumerate()
            if not isinstance(t, threading._DummyThread) and "pyo3-closure" not in t.name}


def test_the_learner_and_the_evaluator_start_no_thread_but_the_publisher(client, tmp_path):
    from bher.actor.service import EvaluatorService
    from bher.learner.service import LearnerService

    spec = spec_for("Point2DLargeEnv")
    cfg = with_derived(build_config("Point2DLargeEnv", overrides={
        "agent": {"heads": 2, "hidden": 16}, "n_test_rollouts": 1}), spec.horizon)
    before = _threads()
    learner = LearnerService(cfg, spec, client(), KEYS, tmp_path, tensorboard=False)
    evaluator = EvaluatorService(cfg, spec, client(), KEYS, tmp_path, tensorboard=False)
    try:
        assert _threads() - before == {"bher-publish"}
        learner.publish_weights()
        learner.publisher.flush()
        asker = client()
        # nothing answers while neither loop runs: the queries wait in the inboxes
        t0 = time.monotonic()
        replies = asker.get(KEYS.policy_weights, timeout=5.0)
        time.sleep(0.3)
        learner.serve_inbox()  # one turn of the learner's loop answers it
        got = [r for r in replies if r.ok is not None]
        assert len(got) == 1 and decode(bytes(got[0].ok.payload.to_bytes()))["version"] == 0
        assert time.monotonic() - t0 < 4.0
        # the run's stop, published on the bus, is taken in by the loops that poll
        bus.publisher(asker, KEYS.control).put(encode_control("stop"))
        deadline = time.monotonic() + 5.0
        while not (learner.stop_requested.is_set() and evaluator.weights.stop_requested.is_set()):
            assert time.monotonic() < deadline, "the stop was not taken in"
            learner.serve_inbox(0.05)
        assert _threads() - before == {"bher-publish"}
    finally:
        evaluator.close()
        learner.close()
    assert _threads() - before == set()
