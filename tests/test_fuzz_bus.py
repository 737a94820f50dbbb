"""Property: random and mutated messages thrown at every queryable and subscriber of the replay
and the learner crash nothing, store nothing, and are counted."""

from __future__ import annotations

import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bher.common.bus import session as bus
from bher.common.bus.codec import decode
from bher.common.bus.keys import Keys
from bher.common.bus.messages import (
    encode_control,
    encode_insert,
    encode_sample_request,
    encode_weights,
)
from bher.common.config.settings import build_config, with_derived
from bher.common.envs.registry import make_env
from bher.common.types import EnvSpec, Episodes
from bher.learner.service import LearnerService
from bher.replay.service import ReplayService

K, T = 2, 50
KEYS = Keys("fuzz")


@pytest.fixture(scope="module")
def services(tmp_path_factory):
    router, endpoint = bus.open_router()

    def session() -> zenoh.Session:
        return bus.open_session(bus.BusOptions(mode="client", connect=[endpoint],
                                               multicast=False))

    env = make_env("Point2DLargeEnv")
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u, T)
    cfg = with_derived(build_config("Point2DLargeEnv", overrides={"agent": {"heads": K,
                                                                       "hidden": 16}}), T)
    sessions = [session() for _ in range(3)]
    replay = ReplayService(cfg, spec, env.compute_reward, sessions[0], KEYS, tolerance=0.0,
                           park_s=0.05, data_dir=tmp_path_factory.mktemp("data"))
    learner = LearnerService(cfg, spec, sessions[1], KEYS, tmp_path_factory.mktemp("run"),
                             tensorboard=False)
    learner.publish_weights()
    stop = threading.Event()
    thread = threading.Thread(target=replay.serve, args=(stop,), daemon=True)
    thread.start()

    def learner_loop() -> None:  # the learner's one loop, idle: it answers its inbox
        while not stop.is_set():
            learner.serve_inbox(0.05)

    driver = threading.Thread(target=learner_loop, daemon=True)
    driver.start()
    end = time.monotonic() + 10
    while replay.scorer.version != 0 and time.monotonic() < end:  # the learner's first critic
        time.sleep(0.05)
    yield replay, learner, sessions[2], spec, thread
    stop.set()
    thread.join(5)
    driver.join(5)
    replay.close()
    learner.close()
    for s in sessions:
        s.close()
    router.close()


def _valid_messages(spec: EnvSpec, learner: LearnerService) -> dict[str, bytes]:
    rng = np.random.default_rng(0)
    ep = Episodes(o=rng.normal(size=(1, T + 1, 2)).astype(np.float32),
                  ag=rng.normal(size=(1, T + 1, 2)).astype(np.float32),
                  g=rng.normal(size=(1, T, 2)).astype(np.float32),
                  u=rng.uniform(-1, 1, (1, T, 2)).astype(np.float32),
                  success=np.zeros(1, np.float32))
    a = learner.agent
    return {
        "insert": encode_insert("f", "i", 0, [0], ep, 0),
        "sample": encode_sample_request("f", K, 8),
        "critic": encode_weights("critic", 5, 0, a.critic_state(), {}, "x"),
        "control": encode_control("stop"),
    }


def _mutate(data: st.DataObject, payload: bytes) -> bytes:
    how = data.draw(st.sampled_from(["flip", "truncate", "field", "random", "splice"]))
    if how == "random":
        return data.draw(st.binary(max_size=2000))
    if how == "truncate":
        return payload[: data.draw(st.integers(0, max(0, len(payload) - 1)))]
    if how == "flip":
        b = bytearray(payload)
        for _ in range(data.draw(st.integers(1, 8))):
            i = data.draw(st.integers(0, len(b) - 1))
            b[i] ^= data.draw(st.integers(1, 255))
        return bytes(b)
    msg = msgpack.unpackb(payload, raw=False)
    key = data.draw(st.sampled_from(sorted(msg)))
    if how == "splice":
        msg.pop(key)
    else:
        msg[key] = data.draw(st.one_of(st.none(), st.integers(-2**40, 2**40), st.floats(),
                                       st.text(max_size=5), st.binary(max_size=20),
                                       st.lists(st.integers(-2**40, 2**40), max_size=3),
                                       st.dictionaries(st.text(max_size=3),
                                                       st.integers(-2**40, 2**40), max_size=2)))
    return msgpack.packb(msg, use_bin_type=True)


def _still_valid(kind: str, payload: bytes, spec: EnvSpec, learner) -> bool:
    """A mutation can leave a message valid; those are not faults and are skipped."""
    from bher.common.bus.messages import (
        decode_control,
        decode_insert,
        decode_sample_request,
        decode_weights,
    )

    try:
        if kind == "insert":
            decode_insert(payload, spec, K, K)
        elif kind == "sample":
            decode_sample_request(payload, K)
        elif kind == "critic":
            decode_weights(payload, "critic", learner.agent.critic_state(), {})
        else:
            decode_control(payload)
        return True
    except Exception:
        return False


@pytest.mark.slow
@settings(max_examples=120, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data())
def test_fuzzed_messages_change_nothing(services, data) -> None:
    replay, learner, s, spec, thread = services
    valid = _valid_messages(spec, learner)
    kind = data.draw(st.sampled_from(sorted(valid)))
    payload = _mutate(data, valid[kind])
    if _still_valid(kind, payload, spec, learner):
        return
    errors_before = replay.stats()["errors_total"]
    if kind in ("insert", "sample"):
        key = KEYS.insert("f") if kind == "insert" else KEYS.sample
        try:
            reply = decode(bus.request(s, key, payload, timeout=5.0))
            pytest.fail(f"a bad {kind} was answered {reply.get('type')}")
        except bus.RemoteError:
            pass
    else:
        key = {"critic": KEYS.critic_weights, "control": KEYS.control}[kind]
        s.put(key, payload)
        time.sleep(0.05)
    # the learner's weights queryables ignore payloads but must still answer
    assert decode(bus.request(s, KEYS.policy_weights, payload, timeout=5.0))["type"] == "weights"
    st_ = decode(bus.request(s, KEYS.stats, None, timeout=5.0))
    assert thread.is_alive()
    assert st_["original_episodes"] == 0 and st_["her_size"] == 0
    # the only critic the replay took is the learner's own first publication (version 0)
    assert st_["critic_version"] == 0 and st_["sampled_batches"] == 0
    assert not replay.stopped.is_set() and not learner.stop_requested.is_set()
    if kind in ("insert", "sample", "critic"):
        wait = time.monotonic() + 2
        while replay.stats()["errors_total"] <= errors_before and time.monotonic() < wait:
            time.sleep(0.02)
        assert replay.stats()["errors_total"] > errors_before, "fault not counted"


def test_weights_queries_beyond_64_kib_are_too_large(services) -> None:
    """protocol §2.2: the learner's weights queryables take at most 64 KiB; a bigger query is
    answered too_large (once answered as any other), and a small one is still served."""
    replay, learner, s, spec, thread = services
    big = bytes(10 << 20)
    for key in (KEYS.policy_weights, KEYS.critic_weights):
        with pytest.raises(bus.RemoteError) as info:
            bus.request(s, key, big, timeout=5.0)
        assert info.value.code == "too_large", key
        small = bus.request(s, key, None, timeout=5.0)
        assert decode(small)["type"] == "weights", key
