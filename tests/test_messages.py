"""Message schemas: round trips, and every bad input of every decoder -> ProtocolError(code)."""

from __future__ import annotations

import copy
import math

import msgpack
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from bher.common.bus import codec
from bher.common.bus import messages as m
from bher.common.bus.codec import ProtocolError, encode
from bher.common.nets.networks import InputNorm
from bher.common.nets.normalizer import Normalizer
from bher.common.types import Batch, EnvSpec, Episodes, Transitions

SPEC = EnvSpec(obs_dim=3, goal_dim=2, act_dim=2, max_u=2.0, horizon=4)
K, B, MAX_EP, F32, DROP = 3, 5, 4, np.float32, object()
NET = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(), torch.nn.Linear(4, 2))
PARAMS, NORM = NET.state_dict(), InputNorm(3, 2, 200.0, 5.0).state_dict()
DECODERS = {"insert": lambda p: m.decode_insert(p, SPEC, K, MAX_EP),
            "sample": lambda p: m.decode_sample_request(p, K),
            "batch": lambda p: m.decode_batch(p, SPEC, K, B),
            "weights": lambda p: m.decode_weights(p, "policy", PARAMS, NORM),
            "metrics": m.decode_metrics, "control": m.decode_control}


def over(body: dict, changes: dict | None) -> dict:
    return {k: v for k, v in {**body, **(changes or {})}.items() if v is not DROP}


def rand(seed: int, *shape: int) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal(shape).astype(F32)


def episodes(e: int) -> Episodes:
    u = np.random.default_rng(e).uniform(-2, 2, (e, 4, 2)).astype(F32)
    return Episodes(o=rand(1, e, 5, 3), ag=rand(2, e, 5, 2), g=rand(3, e, 4, 2), u=u,
                    success=(np.arange(e) % 2).astype(F32))


def insert_msg(e: int = 2, **changes: object) -> bytes:
    body = {"actor": "actor-0", "instance": "i1", "seq": 7, "heads": [i % K for i in range(e)],
            "version": 3, **episodes(e)._asdict()}
    return encode("insert", over(body, changes))


def batch_parts() -> tuple[Batch, dict]:
    tr = Transitions(o=rand(1, K, B, 3), g=rand(2, K, B, 2), u=rand(3, K, B, 2),
                     r=-np.abs(rand(4, K, B)), o2=rand(5, K, B, 3), relabeled=rand(6, K, B) > 0)
    stats = [Normalizer(3), Normalizer(2)]
    for n, x in zip(stats, (rand(7, 10, 3), rand(8, 7, 2)), strict=True):
        n.update(x)
    return Batch(tr, np.ones((K, B), F32)), m.encode_norm(*(n.state_dict() for n in stats))


def batch_msg(stats: dict | None = None, **changes: object) -> bytes:
    batch, norm = batch_parts()
    body = {**batch.transitions._asdict(), "weights": batch.weights, "norm": over(norm, stats),
            "waited_s": 0.5, "tag": "x"}
    return encode("batch", over(body, changes))


def weights_msg(top: dict | None = None, params: dict | None = None,
                norm: dict | None = None) -> bytes:
    body = {"kind": "policy", "version": 4, "epoch": 1, "instance": "",
            "params": over({k: v.numpy() for k, v in PARAMS.items()}, params),
            "norm": over({k: v.numpy() for k, v in NORM.items()}, norm)}
    return encode("weights", over(body, top))


def raises(code: str, fn, *args) -> None:
    with pytest.raises(ProtocolError) as exc:
        fn(*args)
    assert exc.value.code == code, f"code {exc.value.code!r}: {exc.value}"


def test_insert_round_trip() -> None:
    ep = episodes(3)
    p = m.encode_insert("actor-0", "i1", 7, [0, 1, 2], ep, 3)
    assert p == insert_msg(3)  # the builder of the bad cases below speaks the real schema
    for payload in (p, codec.decode(p)):
        req = DECODERS["insert"](payload)
        assert (req.actor, req.instance, req.seq, req.heads, req.version) == (
            "actor-0", "i1", 7, [0, 1, 2], 3)
        for a, b in zip(req.episodes, ep, strict=True):
            np.testing.assert_array_equal(a, b)
    assert DECODERS["insert"](insert_msg(MAX_EP)).heads == [0, 1, 2, 0]  # repeats are fine
    edge = episodes(1)._replace(u=np.array([[[2.0, -2.0]] * 4], F32))  # exactly +-max_u
    assert DECODERS["insert"](m.encode_insert("a", "b", 0, [K - 1], edge, 0)).heads == [K - 1]


def test_sample_batch_metrics_control_round_trips() -> None:
    assert DECODERS["sample"](m.encode_sample_request("l", K, B)) == ("l", K, B, -1, -1)
    assert DECODERS["sample"](m.encode_sample_request("l", K, B, 7)) == ("l", K, B, 7, -1)
    assert DECODERS["sample"](m.encode_sample_request("l", K, B, 7, 640)).norm_count == 640
    assert "norm_count" not in msgpack.unpackb(m.encode_sample_request("l", K, B, 7))
    assert m.decode_sample_request(m.encode_sample_request("l", K, m.MAX_BATCH), K)[2] == 65536
    batch, norm = batch_parts()
    p = m.encode_batch(batch, norm, {"waited_s": 0.5, "tag": "x"})
    assert p == batch_msg()
    got, gnorm, info = DECODERS["batch"](p)
    for a, b in zip((*got.transitions, got.weights), (*batch.transitions, batch.weights),
                    strict=True):
        np.testing.assert_array_equal(a, b)
        assert a.dtype == b.dtype
    for side, n in (("o", 10.0), ("g", 7.0)):
        np.testing.assert_array_equal(gnorm[side]["sum"], norm[f"{side}_sum"])
        np.testing.assert_array_equal(gnorm[side]["sumsq"], norm[f"{side}_sumsq"])
        assert gnorm[side]["count"] == n
    assert info["waited_s"] == 0.5 and "tag" not in info  # the learner reads numbers only
    assert DECODERS["batch"](batch_msg({"o_count": 0, "g_count": 0.0}))[1]["o"]["count"] == 0
    # statistics the learner holds are left out: the batch alone, its norm None
    unchanged = m.encode_batch(batch, None, {"waited_s": 0.5})
    assert "norm" not in msgpack.unpackb(unchanged) and DECODERS["batch"](unchanged)[1] is None
    values = {"loss": 0.25, "step": 3, "env": "Point2D", "big": -1e300}
    assert DECODERS["metrics"](m.encode_metrics("l", "epoch", values)) == ("l", "epoch", values)
    assert DECODERS["metrics"](m.encode_metrics("a", "e", {}))[2] == {}
    assert DECODERS["control"](m.encode_control("stop")) == "stop"


def test_weights_round_trip() -> None:
    p = m.encode_weights("policy", 4, 1, PARAMS, NORM)
    assert p == weights_msg()
    w = DECODERS["weights"](p)
    assert (w.kind, w.version, w.epoch, w.instance) == ("policy", 4, 1, "")
    assert DECODERS["weights"](m.encode_weights("policy", 4, 1, PARAMS, NORM, "L1")).instance \
        == "L1"
    assert all(torch.equal(w.params[k], v) for k, v in PARAMS.items()) and len(w.params) == 4
    NET.load_state_dict(w.params)
    InputNorm(3, 2, 200.0, 5.0).load_state_dict(w.norm)
    w.params["0.bias"] += 1  # a private, writable copy
    critic = m.encode_weights("critic", 0, 0, PARAMS, {})  # its reader holds the statistics
    assert m.decode_weights(critic, "critic", PARAMS, {}).kind == "critic"
    with pytest.raises(ProtocolError, match="norm names differ"):
        m.decode_weights(m.encode_weights("critic", 0, 0, PARAMS, NORM), "critic", PARAMS, {})


def test_weights_with_a_scalar_parameter() -> None:
    """A 0-d parameter arrives 0-d with the value sent, not the receiver's own; any other
    shape is refused."""
    like = {"scale": torch.tensor(1.5)}
    w = m.decode_weights(m.encode_weights("policy", 0, 0, {"scale": torch.tensor(-2.0)}, {}),
                         "policy", like, {})
    assert w.params["scale"].shape == () and w.params["scale"].item() == -2.0
    raises("bad_shape", m.decode_weights,
           m.encode_weights("policy", 0, 0, {"scale": torch.tensor([1.5])}, {}), "policy", like, {})


def case(name: str, payload: bytes, code: str, bug: str = ""):
    """`bug` names the (fixed) bug a case once exposed."""
    return pytest.param(name, payload, code, id=f"{name}-{code}")


def poison(shape: tuple[int, ...], value: float, dtype: type = F32) -> np.ndarray:
    x = np.zeros(shape, dtype)
    x.flat[-1] = value  # only the last element: a check of x[0] alone would miss it
    return x


def fields(name: str, good: dict, changes: list[dict]) -> list:
    return [case(name, encode(name, over(good, kv)),
                 "missing_field" if DROP in kv.values() else "bad_field") for kv in changes]


EP = {"o": (2, 5, 3), "ag": (2, 5, 2), "g": (2, 4, 2), "u": (2, 4, 2), "success": (2,)}
TR = {"o": (K, B, 3), "g": (K, B, 2), "u": (K, B, 2), "r": (K, B), "o2": (K, B, 3),
      "weights": (K, B)}
CASES = [
    *[case("insert", insert_msg(**{n: np.zeros(s[:i] + (s[i] + d,) + s[i + 1:], F32)}),
           "bad_shape") for n, s in EP.items() for i in range(len(s)) for d in (-1, 1)],
    *[case("insert", insert_msg(**{n: np.zeros(s[1:], F32)}), "bad_shape") for n, s in EP.items()],
    *[case("insert", insert_msg(**{n: np.zeros(s)}), "bad_array") for n, s in EP.items()],
    *[case("insert", insert_msg(**{n: poison(s, x)}), "not_finite") for n, s in EP.items()
      for x in (np.nan, np.inf, -np.inf)],
    *[case("insert", insert_msg(u=poison((2, 4, 2), x)), "out_of_range") for x in (2.01, -2.5)],
    *[case("insert", insert_msg(heads=h), "bad_shape") for h in ([0, 1, 2], [0])],
    *[case("insert", insert_msg(heads=h), "bad_field") for h in (
        [], [0, K], [-1, 0], [True, 0], [0.0, 1], ["0", 1], 2, {"0": 1})],
    case("insert", insert_msg(MAX_EP + 1), "bad_field"),  # more than one cycle's episodes
    *[case("insert", insert_msg(**kv), "missing_field" if DROP in kv.values() else "bad_field")
      for kv in ({"actor": 1}, {"actor": ""}, {"actor": "a" * 65}, {"instance": ""},
                 {"instance": 3}, {"seq": -1}, {"seq": True}, {"seq": 1.0}, {"version": "3"},
                 {"version": None}, *({n: DROP} for n in [*EP, "actor", "instance", "seq",
                                                          "heads", "version"]))],
    *fields("sample", {"learner": "l", "heads": K, "batch_size": B}, [
        {"heads": K - 1}, {"heads": K + 1}, {"heads": 0}, {"heads": float(K)},
        {"batch_size": 0}, {"batch_size": -1}, {"batch_size": m.MAX_BATCH + 1},
        {"batch_size": True}, {"batch_size": 5.0}, {"learner": b"l"}, {"learner": DROP},
        {"heads": DROP}, {"batch_size": DROP}, {"norm_count": -1}, {"norm_count": 1.5},
        {"norm_count": True}, {"norm_count": "3"}]),
    *[case("batch", batch_msg(**{n: np.zeros(bad, F32)}), "bad_shape") for n, s in TR.items()
      for bad in (s[:-1] + (s[-1] + 1,), (K + 1,) + s[1:], s[1:])],
    *[case("batch", batch_msg(**{n: poison(s, np.nan)}), "not_finite") for n, s in TR.items()],
    *[case("batch", batch_msg(**{n: np.zeros(s)}), "bad_array") for n, s in TR.items()],
    # norm may be left out (the learner holds it)
    *[case("batch", batch_msg(**{n: DROP}), "missing_field") for n in [*TR, "relabeled"]],
    case("batch", batch_msg(relabeled=np.zeros((K, B), F32)), "bad_array"),
    case("batch", batch_msg(relabeled=np.zeros((K, B - 1), bool)), "bad_shape"),
    case("batch", batch_msg(norm=[1]), "bad_field"),
    *[case("batch", batch_msg(kv), code) for kv, code in (
        ({"o_count": -1}, "bad_field"), ({"g_count": -0.5}, "bad_field"),
        ({"o_count": "3"}, "bad_field"), ({"g_count": True}, "bad_field"),
        ({"o_count": DROP}, "missing_field"), ({"g_sum": DROP}, "missing_field"),
        ({"o_sum": np.zeros(3, F32)}, "bad_array"), ({"o_sumsq": np.zeros(2)}, "bad_shape"),
        ({"g_sumsq": poison(2, np.nan, float)}, "not_finite"),
        ({"o_sum": poison(3, np.inf, float)}, "not_finite"))],
    case("batch", batch_msg({"o_count": float("nan")}), "bad_field",
         "decode_norm: `count < 0` is False for NaN, so a NaN count is accepted"),
    case("batch", batch_msg({"g_count": float("inf")}), "bad_field",
         "decode_norm: an infinite normalizer count is accepted"),
    *[case("batch", batch_msg(**info), "bad_field", "the learner computes with these counters")
      for info in ({"inserted": -1}, {"inserted": 2.5}, {"inserted": 3, "succeeded": 4},
                   {"inserted": 3, "succeeded": float("nan")}, {"succeeded": -1.0},
                   {"goal_cells": -1}, {"goal_cells": 1.5})],
    *[case("weights", weights_msg(*args), code) for args, code in (
        (({"kind": "critic"},), "wrong_type"), (({"kind": 1},), "bad_field"),
        ((None, {"2.bias": DROP}), "bad_field"), ((None, {"3.w": np.zeros(2, F32)}), "bad_field"),
        ((None, {"2.bias": DROP, "2.b": np.zeros(2, F32)}), "bad_field"),
        ((None, {"0.weight": np.zeros((3, 4), F32)}), "bad_shape"),
        ((None, {"0.bias": np.zeros(4)}), "bad_array"), ((None, {"0.bias": [0.0]}), "bad_field"),
        ((None, {"0.weight": np.zeros((4, 3), np.int32)}), "bad_array"),
        ((None, {"0.bias": poison(4, np.nan)}), "not_finite"),
        ((None, None, {"g_std": DROP}), "bad_field"),
        ((None, None, {"o_mean": poison(3, np.inf)}), "not_finite"),
        (({"params": [1]},), "bad_field"), (({"norm": DROP},), "missing_field"),
        (({"version": True},), "bad_field"), (({"epoch": DROP},), "missing_field"),
        (({"epoch": 1.0},), "bad_field"))],
    case("weights", weights_msg(None, {"x": 1, b"y": 2}), "bad_field",
         "decode_weights: sorted() of unexpected names mixing str and bytes keys raises "
         "TypeError instead of ProtocolError('bad_field')"),
    *fields("metrics", {"who": "a", "event": "e", "values": {}}, [
        *({"values": {k: v}} for k, v in (("a", None), ("a", [1.0]), ("a", {"b": 1}),
                                          ("a", True), ("a", b"x"), (b"a", 1.0))),
        {"values": [1.0]}, {"values": "x"}, {"who": 1}, {"event": None}, {"values": DROP},
        {"who": DROP}, {"event": DROP}]),
    *fields("control", {}, [{"command": c} for c in ("STOP", "", "stop ", 1, None, DROP)]),
    *[case(name, m.encode_metrics("a", "e", {}) if name == "control" else m.encode_control("stop"),
           "wrong_type") for name in DECODERS],
]


@pytest.mark.parametrize("name,payload,code", CASES)
def test_bad_input(name: str, payload: bytes, code: str) -> None:
    raises(code, DECODERS[name], payload)


# -- properties: anything either decodes or raises ProtocolError ------------------------------

FAST = settings(max_examples=200, deadline=None, derandomize=True, database=None,
                suppress_health_check=list(HealthCheck))
SCALARS = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats()
           | st.text(max_size=6) | st.binary(max_size=12))
ARRAYS = hnp.arrays(st.sampled_from(sorted(codec.ALLOWED_DTYPES)).map(np.dtype),
                    st.sampled_from([(), (0,), (2,), (3,), *TR.values(), *EP.values(), (4, 3)]))
HEADERS = st.fixed_dictionaries({
    "__nd__": st.just(1), "dtype": st.sampled_from([*codec.ALLOWED_DTYPES, "|O", ">f4", 3]),
    "shape": st.lists(st.integers(-1, 2**31) | SCALARS, max_size=3) | SCALARS,
    "data": st.binary(max_size=64) | SCALARS})
VALUES = st.recursive(SCALARS | ARRAYS | HEADERS, lambda c: st.lists(c, max_size=4)
                      | st.dictionaries(st.text(max_size=8), c, max_size=4), max_leaves=10)
VALID = {name: msgpack.unpackb(p, raw=False) for name, p in [
    ("insert", insert_msg(2)), ("sample", m.encode_sample_request("l", K, B)),
    ("batch", batch_msg()), ("weights", weights_msg()),
    ("metrics", m.encode_metrics("a", "e", {"x": 1})), ("control", m.encode_control("stop"))]}
NAMES = sorted({*EP, *TR, "actor", "instance", "seq", "heads", "version", "relabeled", "norm",
                "kind", "epoch", "params", "learner", "batch_size", "who", "event", "values",
                "command"})


def decode_everywhere(payload: bytes) -> None:
    for decoder in DECODERS.values():
        try:
            decoder(payload)
        except ProtocolError:
            pass


@FAST
@given(st.data())
def test_random_and_mutated_maps(data: st.DataObject) -> None:
    """From a valid message or a bare envelope, set or delete up to 6 random fields."""
    name = data.draw(st.sampled_from(sorted(VALID)))
    msg = copy.deepcopy(VALID[name]) if data.draw(st.booleans()) else {"v": 1, "type": name}
    for _ in range(data.draw(st.integers(1, 6))):
        target = msg
        nested = sorted(k for k, v in msg.items() if isinstance(v, dict) and "__nd__" not in v)
        if nested and data.draw(st.booleans()):
            target = msg[data.draw(st.sampled_from(nested))]
        key = data.draw(st.sampled_from(sorted(target) + NAMES) | st.text(max_size=4))
        if key in target and data.draw(st.booleans()):
            del target[key]
        else:  # str keys and scalar "v"/"type" only: those known bugs are pinned above
            target[key] = data.draw(SCALARS if key in ("v", "type") else VALUES)
    decode_everywhere(msgpack.packb(msg, default=codec._default))


def corrupt(name: str, flips: list[tuple[int, int]]) -> bytes:
    payload = bytearray(msgpack.packb(VALID[name]))
    for pos, byte in flips:
        payload[pos % len(payload)] = byte
    return bytes(payload)


@FAST
@given(st.binary(max_size=300) | st.builds(corrupt, st.sampled_from(sorted(VALID)), st.lists(
    st.tuples(st.integers(0), st.integers(0, 255)), min_size=1, max_size=4)))
def test_random_and_corrupted_bytes(payload: bytes) -> None:
    decode_everywhere(payload)


@pytest.mark.parametrize("event,values", [
    ("eval", {"epoch": math.inf, "success_rate": 0.5}),
    ("eval", {"epoch": 2**63, "success_rate": 0.5}),
    ("eval", {"epoch": 1.5, "success_rate": 0.5}),
    ("eval", {"epoch": 0, "success_rate": 0.5}),
    ("eval", {"epoch": 3, "success_rate": math.nan}),
    ("eval", {"epoch": 3, "success_rate": 1.5}),
    ("eval", {"epoch": 3}),
    ("cycle", {"epoch": -1, "updates": 4}),
    ("cycle", {"epoch": 2, "updates": math.inf}),
    ("episodes", {"steps_per_s": -math.inf}),
    ("epoch", {"updates": 2**64 - 1}),
])
def test_metrics_fields_a_receiver_reads_are_validated(event: str, values: dict) -> None:
    """The learner and `bher run` read these fields: anything they cannot use is refused with
    a ProtocolError (a handler catches it), never an OverflowError deep in a handler."""
    with pytest.raises(ProtocolError):
        m.decode_metrics(m.encode_metrics("evaluator", event, values))


def test_metrics_sender_is_the_key_not_the_payload() -> None:
    payload = m.encode_metrics("evaluator", "eval", {"epoch": 2, "success_rate": 1.0})
    assert m.decode_metrics(payload, "actor-3")[0] == "actor-3"
    assert m.decode_metrics(payload)[0] == "evaluator"
    who, event, values = m.decode_metrics(payload, "evaluator")
    assert (event, values) == ("eval", {"epoch": 2, "success_rate": 1.0})
    # numbers that only inform (NaN: "not measured") still pass
    row = m.decode_metrics(m.encode_metrics("learner", "epoch", {"critic_loss": math.nan}))
    assert math.isnan(row[2]["critic_loss"])
