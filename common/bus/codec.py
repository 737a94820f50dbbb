"""Wire codec: msgpack maps, numpy arrays as {"__nd__": 1, "dtype", "shape", "data"}.

Arrays decode with `np.frombuffer` (no copy, read-only). Nothing is ever pickled. Every message
is a map with "v" (the protocol version) and "type"; `decode` checks both, the array headers
(allowed dtypes, shape against byte length) and the total size, and raises `ProtocolError` with a
short `code` for anything else.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 256 * 1024 * 1024
ALLOWED_DTYPES = {"<f4", "<f8", "<i4", "<i8", "|b1", "|u1"}


class ProtocolError(ValueError):
    """A message that cannot be accepted; `code` names the kind of fault."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj).reshape(obj.shape)  # keeps 0-d arrays 0-d
        dtype = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
        arr = arr.astype(dtype, copy=False)
        return {"__nd__": 1, "dtype": arr.dtype.str, "shape": list(arr.shape),
                "data": arr.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _hook(obj: dict) -> Any:
    marker = obj.get("__nd__")
    if type(marker) is not int or marker != 1:  # true == 1 is no array marker (§2.1: bools)
        return obj
    dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES:
        raise ProtocolError("bad_array", f"array dtype {dtype!r} not allowed")
    if (not isinstance(shape, list) or len(shape) > 8
            or not all(type(d) is int and 0 <= d < 2**31 for d in shape)):
        raise ProtocolError("bad_array", f"array shape {shape!r} is not a list of sizes")
    if not isinstance(data, bytes):
        raise ProtocolError("bad_array", "array data must be bytes")
    dt = np.dtype(dtype)
    need = math.prod(shape) * dt.itemsize  # Python ints: no overflow
    if len(data) != need:
        raise ProtocolError("bad_array", f"array of shape {shape} {dtype} needs {need} bytes, "
                            f"got {len(data)}")
    return np.frombuffer(data, dtype=dt).reshape(shape)


def encode(msg_type: str, body: dict[str, Any]) -> bytes:
    return msgpack.packb({"v": PROTOCOL_VERSION, "type": msg_type, **body}, default=_default,
                         use_bin_type=True)


def decode(payload: bytes | dict[str, Any],
           expect_type: str | tuple[str, ...] | None = None) -> dict[str, Any]:
    """Bytes -> a checked message map. An already decoded map is only checked again."""
    if isinstance(payload, dict):
        return _check(payload, expect_type)
    if len(payload) > MAX_MESSAGE_BYTES:
        raise ProtocolError("too_large", f"message of {len(payload)} bytes exceeds the limit")
    try:
        msg = msgpack.unpackb(payload, object_hook=_hook, raw=False, strict_map_key=True)
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises several types for garbage
        raise ProtocolError("malformed", f"not a msgpack message: {exc}") from None
    return _check(msg, expect_type)


def _check(msg: Any, expect_type: str | tuple[str, ...] | None) -> dict[str, Any]:
    if not isinstance(msg, dict):
        raise ProtocolError("malformed", "message must be a map")
    v = msg.get("v")
    if type(v) is not int or v != PROTOCOL_VERSION:  # True == 1 and 1.0 == 1 are not versions
        raise ProtocolError("version", f"protocol version {v!r}, "
                            f"this side speaks {PROTOCOL_VERSION}")
    if expect_type is not None:
        want = (expect_type,) if isinstance(expect_type, str) else expect_type
        if not isinstance(msg.get("type"), str) or msg["type"] not in want:
            raise ProtocolError("wrong_type", f"message type {msg.get('type')!r}, "
                                f"expected {' or '.join(want)}")
    return msg


def field(msg: dict[str, Any], name: str, kind: type | tuple[type, ...]) -> Any:
    """A required field of the given Python type (bool is not an int here)."""
    if name not in msg:
        raise ProtocolError("missing_field", f"field {name!r} is missing")
    value = msg[name]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(value, bool) and bool not in kinds:
        raise ProtocolError("bad_field", f"field {name!r} must be {kind}, got bool")
    if not isinstance(value, kinds):
        raise ProtocolError("bad_field", f"field {name!r} must be "
                            f"{'/'.join(k.__name__ for k in kinds)}, got {type(value).__name__}")
    return value


def array(msg: dict[str, Any], name: str, shape: tuple[int, ...], dtype: str = "<f4",
          finite: bool = True) -> np.ndarray:
    """A required array field with exactly this shape and dtype (and finite values)."""
    value = field(msg, name, np.ndarray)
    if value.dtype.str != dtype:
        raise ProtocolError("bad_array", f"{name} has dtype {value.dtype.str}, expected {dtype}")
    if value.shape != shape:
        raise ProtocolError("bad_shape", f"{name} has shape {value.shape}, expected {shape}")
    if finite and value.dtype.kind == "f" and not np.all(np.isfinite(value)):
        raise ProtocolError("not_finite", f"{name} holds NaN or infinite values")
    return value


def error_reply(code: str, message: str) -> bytes:
    return encode("error", {"code": code, "error": message})
