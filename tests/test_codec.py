"""The wire codec (msgpack + numpy array headers) and the key expressions: pure functions."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from bher.common.bus import codec
from bher.common.bus.codec import ProtocolError, array, decode, encode, error_reply, field
from bher.common.bus.keys import Keys, check_name

DTYPES = sorted(codec.ALLOWED_DTYPES)
SHAPES = [(0,), (3,), (2, 3), (0, 4), (2, 0, 3), (1, 1, 1, 2)]


def pack(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def nd(dtype: object = "<f4", shape: object = (2,), data: object = b"\0" * 8) -> dict:
    shape = list(shape) if isinstance(shape, tuple) else shape
    return {"__nd__": 1, "dtype": dtype, "shape": shape, "data": data}


def raises(code: str, fn, *args, **kwargs) -> ProtocolError:
    with pytest.raises(ProtocolError) as exc:
        fn(*args, **kwargs)
    assert exc.value.code == code, f"code {exc.value.code!r}: {exc.value}"
    return exc.value


def bug(reason: str, *values: object):
    """A case that once exposed a bug (fixed); `reason` says which."""
    return pytest.param(*values)


def sample(dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    x = np.arange(int(np.prod(shape)), dtype=np.int64).reshape(shape) - 2
    return np.asarray((x % 2 == 0) if dtype == "|b1" else (x % 200).astype(dtype))


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_round_trip_every_dtype_and_shape(dtype: str, shape: tuple[int, ...]) -> None:
    x = sample(dtype, shape)
    out = decode(encode("t", {"a": x, "n": 3, "s": "x"}), "t")
    y = out["a"]
    assert (y.dtype.str, y.shape) == (dtype, shape)
    np.testing.assert_array_equal(y, x)
    assert out["v"] == codec.PROTOCOL_VERSION and out["type"] == "t" and out["n"] == 3
    assert not y.flags.writeable  # np.frombuffer over the message bytes, no copy
    with pytest.raises(ValueError):
        y[...] = 0


@pytest.mark.parametrize("dtype", DTYPES)
def test_round_trip_zero_dim(dtype: str) -> None:
    x = sample(dtype, ())
    y = decode(encode("t", {"a": x}))["a"]
    assert (y.dtype.str, y.shape) == (dtype, ())
    np.testing.assert_array_equal(y, x)


def test_zero_dim_header_on_the_wire_decodes() -> None:
    y = decode(pack({"v": 1, "type": "t", "a": nd("<i8", [], np.int64(7).tobytes())}))["a"]
    assert y.shape == () and y == 7


def test_non_contiguous_and_scalars() -> None:
    x = np.arange(12, dtype=np.float32).reshape(3, 4)
    out = decode(encode("t", {"a": x.T, "b": x[:, ::2], "f": np.float32(1.5), "i": np.int64(4)}))
    np.testing.assert_array_equal(out["a"], x.T)
    np.testing.assert_array_equal(out["b"], x[:, ::2])
    assert out["f"] == 1.5 and out["i"] == 4 and type(out["i"]) is int


@pytest.mark.parametrize("dtype", [">f4", ">f8", ">i4", ">i8"])
def test_big_endian_is_sent_little_endian(dtype: str) -> None:
    x = (np.arange(6).reshape(2, 3) * 3 - 5).astype(dtype)
    payload = encode("t", {"a": x})
    header = msgpack.unpackb(payload, raw=False)["a"]
    little = "<" + dtype[1:]
    assert header["dtype"] == little and header["shape"] == [2, 3]
    assert header["data"] == x.astype(little).tobytes()
    y = decode(payload)["a"]
    assert y.dtype.str == little
    np.testing.assert_array_equal(y, x)


def test_unencodable_object_is_not_pickled() -> None:
    with pytest.raises(TypeError):
        encode("t", {"a": {1, 2}})


@pytest.mark.parametrize("x", [np.array([1, "a"], dtype=object), np.zeros(2, np.complex64),
                               np.zeros(2, np.complex128), np.array(["abc"], "<U3"),
                               np.zeros(2, np.float16), np.zeros(2, np.uint16),
                               np.zeros(2, np.int8), np.zeros(1, "V4")])
def test_disallowed_dtype_rejected(x: np.ndarray) -> None:
    raises("bad_array", lambda: decode(encode("t", {"a": x})))


@pytest.mark.parametrize("dtype", ["|O", "<c8", "<U3", ">f4", ">i8", "f4", "float32", "<f2",
                                   "<u4", "|V4", "|S4", "", None, 4,
                                   bug("codec._hook: `dtype not in ALLOWED_DTYPES` raises "
                                       "TypeError for an unhashable dtype -> 'malformed'",
                                       ["<f4"])])
def test_disallowed_dtype_on_the_wire(dtype: object) -> None:
    raises("bad_array", decode, pack({"v": 1, "type": "t", "a": nd(dtype, [1], b"\0" * 4)}))


@pytest.mark.parametrize("dtype,shape,nbytes", [
    ("<f4", [2, 3], 23), ("<f4", [2, 3], 25), ("<f4", [2, 3], 0), ("<f8", [2], 8),
    ("<i4", [], 0), ("<i8", [], 4), ("|u1", [0], 1), ("|b1", [3, 0], 3), ("<f4", [1], 3)])
def test_byte_length_must_match_shape(dtype: str, shape: list, nbytes: int) -> None:
    raises("bad_array", decode, pack({"v": 1, "type": "t", "a": nd(dtype, shape, b"\0" * nbytes)}))


@pytest.mark.parametrize("shape,nbytes", [
    *[(s, 8) for s in [[-1], [2, -3], [2**31], [2**40, 0], [1.5], [2.0], ["2"], [None], [[2]],
                       [1] * 9, "2", 2, None, {"a": 1}]],
    ([2**31 - 1, 2**31 - 1], 0), ([-1, 0], 0), ([-2, -2], 16),  # lengths that would match
    bug("codec._hook: isinstance(d, int) accepts bool; reshape then fails -> 'malformed'",
        [True, 2], 8),
    bug("codec._hook: np.prod(shape, dtype=int64) wraps to 0 for [2**30]*3, the length check "
        "passes with 0 bytes and reshape fails -> 'malformed'", [2**30] * 3, 0)])
def test_bad_shapes(shape: object, nbytes: int) -> None:
    msg = nd("<f4", shape, b"\0" * nbytes)
    raises("bad_array", decode, pack({"v": 1, "type": "t", "a": msg}))


@pytest.mark.parametrize("data", ["\0" * 8, [0] * 8, None, 8])
def test_array_data_must_be_bytes(data: object) -> None:
    raises("bad_array", decode, pack({"v": 1, "type": "t", "a": nd("<f4", [2], data)}))
    bare = {k: v for k, v in nd().items() if k != "data"}
    raises("bad_array", decode, pack({"v": 1, "type": "t", "a": bare}))


def test_other_markers_are_plain_maps() -> None:
    out = decode(pack({"v": 1, "type": "t", "a": {"__nd__": 2, "dtype": "|O"}}))
    assert out["a"] == {"__nd__": 2, "dtype": "|O"}


def test_garbage_truncated_and_non_map() -> None:
    good = encode("t", {"a": np.arange(5, dtype=np.float32), "s": "text"})
    for cut in range(1, len(good)):
        raises("malformed", decode, good[:cut])
    for bad in [b"", b"\xc1", good + b"\x00", b"\x81\xa1v", b"\xa4\xff\xfe\xfd\xfc",
                pack([1, 2]), pack(1), pack("x"), pack(None), pack(b"v"), pack({1: 2}),
                pack(nd("<f4", [2]))]:
        raises("malformed", decode, bad)
    raises("malformed", decode, [1, 2])  # not bytes at all


@pytest.mark.parametrize("body", [
    {}, {"v": 2}, {"v": 0}, {"v": "1"}, {"v": None}, {"v": [1]}, {"v": b"\x01"}, {"v": True},
    {"v": 1.0}, {"v": nd("<f4", [2])}, {"v": nd("<i8", [1], np.int64(1).tobytes())}])
def test_version(body: dict) -> None:
    raises("version", decode, pack({"type": "t", **body}))
    raises("version", decode, {"type": "t", **body})


def test_array_valued_type() -> None:
    raises("wrong_type", decode, pack({"v": 1, "type": nd("<f4", [2])}), "t")


def test_message_type() -> None:
    p = encode("insert", {})
    assert decode(p, "insert")["type"] == "insert"
    assert decode(p, ("sample", "insert"))["type"] == "insert"
    assert decode(p)["type"] == "insert"
    raises("wrong_type", decode, p, "sample")
    raises("wrong_type", decode, p, ("sample", "batch"))
    raises("wrong_type", decode, pack({"v": 1}), "insert")
    raises("wrong_type", decode, pack({"v": 1, "type": None}), "insert")
    raises("wrong_type", decode, {"v": 1, "type": "x"}, "insert")


def test_too_large(monkeypatch: pytest.MonkeyPatch) -> None:
    p = encode("t", {"s": "x" * 80})
    monkeypatch.setattr(codec, "MAX_MESSAGE_BYTES", len(p))
    assert decode(p)["s"] == "x" * 80
    raises("too_large", decode, p + b"\0")
    raises("too_large", decode, b"\xc1" * (len(p) + 1))  # checked before parsing


def test_error_reply() -> None:
    out = decode(error_reply("bad_field", "why"), "error")
    assert (out["code"], out["error"]) == ("bad_field", "why")


def test_field() -> None:
    m = {"i": 3, "b": True, "f": 2.5, "s": "x", "l": [1], "d": {}, "n": None}
    assert field(m, "i", int) == 3 and field(m, "b", bool) is True
    assert field(m, "i", (int, float)) == 3 and field(m, "f", (int, float)) == 2.5
    assert field(m, "l", list) == [1] and field(m, "d", dict) == {}
    raises("missing_field", field, m, "nope", int)
    for name, kind in [("b", int), ("b", (int, float)), ("f", int), ("s", int), ("i", str),
                       ("i", float), ("i", bool), ("n", str), ("l", dict), ("d", list)]:
        raises("bad_field", field, m, name, kind)


def test_array() -> None:
    x = np.arange(6, dtype=np.float32).reshape(2, 3)
    m = decode(encode("t", {"x": x, "i": x.astype("<i4"), "l": [1.0] * 6, "bad": x.T.copy()}))
    assert array(m, "x", (2, 3)).shape == (2, 3)
    assert array(m, "i", (2, 3), "<i4").dtype.str == "<i4"
    raises("missing_field", array, m, "nope", (2, 3))
    raises("bad_field", array, m, "l", (6,))
    raises("bad_array", array, m, "x", (2, 3), "<f8")
    raises("bad_array", array, m, "i", (2, 3))
    for shape in [(3, 2), (6,), (2, 3, 1), (1, 2, 3), ()]:
        raises("bad_shape", array, m, "x", shape)
    raises("bad_shape", array, m, "bad", (2, 3))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("dtype", ["<f4", "<f8"])
def test_array_not_finite(bad: float, dtype: str) -> None:
    x = np.zeros((2, 3), dtype)
    x[1, 2] = bad
    m = decode(encode("t", {"x": x}))
    raises("not_finite", array, m, "x", (2, 3), dtype)
    assert array(m, "x", (2, 3), dtype, finite=False).shape == (2, 3)


@pytest.mark.parametrize("name", ["a", "run1", "Z9", "my-run_2.b", "0", "x" * 64, "a.."])
def test_valid_names(name: str) -> None:
    k = Keys(name)
    keys = [k.insert("h0"), k.all_inserts, k.sample, k.stats, k.policy_weights,
            k.critic_weights, k.metrics("actor-0"), k.all_metrics, k.control,
            k.alive("actor", "3"), k.all_alive(), k.all_alive("replay")]
    assert all(key.startswith(f"bher/{name}/") for key in keys) and k.root == f"bher/{name}"
    assert len(set(keys)) == len(keys)
    assert check_name(name, "x") == name
    with pytest.raises(ValueError):
        k.alive("boss", "1")  # not a role


@pytest.mark.parametrize("name", ["", "a/b", "/a", "a*", "**", "$x", "a$b", "a b", " a", "a?",
                                  "a#", "-a", ".a", "_a", "x" * 65, "é", "a\tb", "a\\b",
                                  bug("keys.check_name: _NAME.match with '$' accepts a trailing "
                                      "newline; needs fullmatch or \\Z", "abc\n")])
def test_invalid_names(name: str) -> None:
    with pytest.raises(ValueError):
        Keys(name)
    with pytest.raises(ValueError):
        Keys("ok").metrics(name)
    with pytest.raises(ValueError):
        Keys("ok").alive("actor", name)

