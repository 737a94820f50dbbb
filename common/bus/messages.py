"""Message schemas of the bus: one encode/decode pair per message, every input validated.

Decoders take what the receiver already knows (the environment's dimensions, K) and reject
anything that does not fit with `ProtocolError`, before any state is touched.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

if TYPE_CHECKING:
    import torch

from bher.common.bus.codec import ProtocolError, array, decode, encode, field
from bher.common.bus.keys import NAME_RULE, is_name
from bher.common.types import Batch, EnvSpec, Episodes, Transitions

MAX_BATCH = 65_536


class InsertRequest(NamedTuple):
    actor: str  # the actor's id (its heads by default)
    instance: str  # one per actor process: a restarted actor's seq restarts at 0
    seq: int  # 0, 1, 2, ... per (actor, instance); a resend repeats it
    heads: list[int]
    episodes: Episodes
    version: int
    warmup: bool = False  # random-action episodes of the authors' random_init


def encode_insert(actor: str, instance: str, seq: int, heads: list[int], ep: Episodes,
                  version: int, warmup: bool = False) -> bytes:
    msg = {"actor": actor, "instance": instance, "seq": seq, "heads": heads,
           "version": version, "o": ep.o, "ag": ep.ag, "g": ep.g, "u": ep.u,
           "success": ep.success}
    if warmup:  # absent otherwise: an ordinary insert is byte-for-byte what it was
        msg["warmup"] = True
    return encode("insert", msg)


def decode_insert(payload: bytes | dict[str, Any], spec: EnvSpec, n_heads: int,
                  max_episodes: int) -> InsertRequest:
    """`heads` names the head that played each episode; at most one cycle's episodes."""
    msg = decode(payload, "insert")
    actor, instance = field(msg, "actor", str), field(msg, "instance", str)
    for what, value in (("actor", actor), ("instance", instance)):
        if not is_name(value):  # a key chunk: no wildcard, no id without a key of its own
            raise ProtocolError("bad_field", f"{what} {value[:70]!r} must be {NAME_RULE}")
    seq, version = field(msg, "seq", int), field(msg, "version", int)
    if seq < 0:
        raise ProtocolError("bad_field", f"seq must be >= 0, got {seq}")
    warmup = field(msg, "warmup", bool) if "warmup" in msg else False
    heads = field(msg, "heads", list)
    if not 1 <= len(heads) <= max_episodes:
        raise ProtocolError("bad_field", f"an insert carries 1..{max_episodes} episodes (one "
                            f"cycle), got {len(heads)}")
    if not all(isinstance(h, int) and not isinstance(h, bool) and 0 <= h < n_heads
               for h in heads):
        raise ProtocolError("bad_field", f"heads must be integers in [0, {n_heads})")
    e, t = len(heads), spec.horizon
    ep = Episodes(
        o=array(msg, "o", (e, t + 1, spec.obs_dim)),
        ag=array(msg, "ag", (e, t + 1, spec.goal_dim)),
        g=array(msg, "g", (e, t, spec.goal_dim)),
        u=array(msg, "u", (e, t, spec.act_dim)),
        success=array(msg, "success", (e,)),
    )
    if np.any(np.abs(ep.u) > spec.max_u * (1 + 1e-5)):
        raise ProtocolError("out_of_range", f"actions outside [-{spec.max_u}, {spec.max_u}]")
    return InsertRequest(actor, instance, seq, heads, ep, version, warmup)


def insert_bytes_bound(spec: EnvSpec, max_episodes: int) -> int:
    """Twice the size of the largest valid insert (longest ids, `max_episodes` episodes): the
    replay refuses a bigger one before it is copied."""
    e, t = max_episodes, spec.horizon
    ep = Episodes(np.zeros((e, t + 1, spec.obs_dim), np.float32),
                  np.zeros((e, t + 1, spec.goal_dim), np.float32),
                  np.zeros((e, t, spec.goal_dim), np.float32),
                  np.zeros((e, t, spec.act_dim), np.float32), np.zeros(e, np.float32))
    return 2 * len(encode_insert("a" * 64, "i" * 64, 2**62, [0] * e, ep, 2**62, True)) + 4096


def batch_bytes_bound(spec: EnvSpec, heads: int, batch_size: int) -> int:
    """Twice the size of a valid `batch` reply (K x B transitions, the normalizer, the
    counters): the learner's transport refuses a bigger message."""
    per_row = 4 * (2 * spec.obs_dim + spec.goal_dim + spec.act_dim + 2) + 1
    norm = 16 * (spec.obs_dim + spec.goal_dim) + 256
    return 2 * (heads * batch_size * per_row + norm) + (64 << 10)


class SampleRequest(NamedTuple):
    learner: str
    heads: int
    batch_size: int
    version: int = -1  # the learner's weights version now; -1: not said
    norm_count: int = -1  # the observation count of the statistics it holds; -1: none


def encode_sample_request(learner: str, heads: int, batch_size: int,
                          version: int = -1, norm_count: int = -1) -> bytes:
    msg: dict[str, Any] = {"learner": learner, "heads": heads, "batch_size": batch_size}
    if version >= 0:  # absent otherwise: the request is byte-for-byte what it was
        msg["version"] = version
    if norm_count >= 0:  # the reply leaves out statistics of this count (those it holds)
        msg["norm_count"] = norm_count
    return encode("sample", msg)


def decode_sample_request(payload: bytes, n_heads: int) -> SampleRequest:
    msg = decode(payload, "sample")
    learner, heads = field(msg, "learner", str), field(msg, "heads", int)
    batch_size = field(msg, "batch_size", int)
    version = -1  # not said: a request from before the field
    if "version" in msg:
        version = field(msg, "version", int)
        if version < 0:
            raise ProtocolError("bad_field", f"version must be >= 0, got {version}")
    norm_count = field(msg, "norm_count", int) if "norm_count" in msg else -1
    if "norm_count" in msg and norm_count < 0:
        raise ProtocolError("bad_field", f"norm_count must be >= 0, got {norm_count}")
    req = SampleRequest(learner, heads, batch_size, version, norm_count)
    if req.heads != n_heads:
        raise ProtocolError("bad_field", f"heads {req.heads}, this replay serves {n_heads}")
    if not 1 <= req.batch_size <= MAX_BATCH:
        raise ProtocolError("bad_field", f"batch_size must be in [1, {MAX_BATCH}]")
    return req


BATCH_ARRAYS = ("o", "g", "u", "r", "o2", "relabeled", "weights", "norm")


def encode_batch(batch: Batch, norm: dict[str, Any] | None, info: dict[str, Any]) -> bytes:
    """`norm` None: the learner holds the replay's statistics as they are (one-way, sent only
    when they changed)."""
    tr = batch.transitions
    return encode("batch", {"o": tr.o, "g": tr.g, "u": tr.u, "r": tr.r, "o2": tr.o2,
                            "relabeled": tr.relabeled, "weights": batch.weights,
                            **({"norm": norm} if norm is not None else {}), **info})


def decode_batch(payload: bytes | dict[str, Any], spec: EnvSpec, heads: int,
                 batch_size: int) -> tuple[Batch, dict[str, Any] | None, dict[str, Any]]:
    """The minibatch, the replay's input statistics (None: unchanged since the request's
    `norm_count`) and its counters."""
    msg = decode(payload, "batch")
    k, b = heads, batch_size
    tr = Transitions(o=array(msg, "o", (k, b, spec.obs_dim)),
                     g=array(msg, "g", (k, b, spec.goal_dim)),
                     u=array(msg, "u", (k, b, spec.act_dim)), r=array(msg, "r", (k, b)),
                     o2=array(msg, "o2", (k, b, spec.obs_dim)),
                     relabeled=array(msg, "relabeled", (k, b), dtype="|b1"))
    weights = array(msg, "weights", (k, b))
    norm = decode_norm(field(msg, "norm", dict), spec) if "norm" in msg else None
    # the replay's counters: numbers only, and those the learner computes with are checked
    info = {key: v for key, v in msg.items() if key not in BATCH_ARRAYS
            and isinstance(v, int | float) and not isinstance(v, bool)}
    inserted, succeeded = info.get("inserted", 0), info.get("succeeded", 0.0)
    if not isinstance(inserted, int) or inserted < 0:
        raise ProtocolError("bad_field", f"inserted must be an integer >= 0, got {inserted!r}")
    if not (math.isfinite(succeeded) and 0 <= succeeded <= inserted):
        raise ProtocolError("bad_field", f"succeeded must be in [0, inserted], got {succeeded!r}")
    cells = info.get("goal_cells", 0)
    if not isinstance(cells, int) or cells < 0:
        raise ProtocolError("bad_field", f"goal_cells must be an integer >= 0, got {cells!r}")
    return Batch(tr, weights), norm, info


def encode_norm(o_state: dict, g_state: dict) -> dict[str, Any]:
    return {"o_sum": o_state["sum"], "o_sumsq": o_state["sumsq"], "o_count": o_state["count"],
            "g_sum": g_state["sum"], "g_sumsq": g_state["sumsq"], "g_count": g_state["count"]}


def decode_norm(norm: dict[str, Any], spec: EnvSpec) -> dict[str, Any]:
    o = {"sum": array(norm, "o_sum", (spec.obs_dim,), "<f8"),
         "sumsq": array(norm, "o_sumsq", (spec.obs_dim,), "<f8"),
         "count": float(field(norm, "o_count", (int, float)))}
    g = {"sum": array(norm, "g_sum", (spec.goal_dim,), "<f8"),
         "sumsq": array(norm, "g_sumsq", (spec.goal_dim,), "<f8"),
         "count": float(field(norm, "g_count", (int, float)))}
    if not all(math.isfinite(c) and c >= 0 for c in (o["count"], g["count"])):
        raise ProtocolError("bad_field", "normalizer counts must be finite and >= 0")
    return {"o": o, "g": g}


class Weights(NamedTuple):
    kind: str  # "policy" or "critic"
    version: int  # completed learner cycles
    epoch: int  # the epoch (1-based) this publication completes, or 0
    params: dict[str, torch.Tensor]
    norm: dict[str, torch.Tensor]
    instance: str = ""  # the learner process; a resumed learner restarts from its checkpoint
    part: str = ""  # a policy part (`TRUNK`, `head_part(k)`); "": the whole network


TRUNK = "trunk"
"""The policy part that holds the shared trunk and the input normalizer."""


def head_part(k: int) -> str:
    """The policy part that holds head k's layers (each head tensor's k-th slice)."""
    return f"h{k}"


def is_head_tensor(name: str) -> bool:
    """A parameter stacked over the heads (its first dimension is K): the heads' layers."""
    return ".head_" in name


def policy_parts(params: dict[str, torch.Tensor], heads: int) -> dict[str, dict[str, torch.Tensor]]:
    """The policy's parameters as `TRUNK` and one part per head, each its own message (a
    process fetches the trunk and the heads it plays); every tensor is a view, none copied."""
    parts = {TRUNK: {k: v for k, v in params.items() if not is_head_tensor(k)}}
    for h in range(heads):
        parts[head_part(h)] = {k: v[h] for k, v in params.items() if is_head_tensor(k)}
    return parts


def encode_weights(kind: str, version: int, epoch: int, params: dict[str, torch.Tensor],
                   norm: dict[str, torch.Tensor], instance: str = "", part: str = "") -> bytes:
    def arrays(d: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        return {k: v.detach().cpu().numpy() for k, v in d.items()}

    return encode("weights", {"kind": kind, "version": version, "epoch": epoch,
                              "instance": instance, "params": arrays(params),
                              "norm": arrays(norm), **({"part": part} if part else {})})


def weights_bytes_bound(params_like: dict[str, torch.Tensor],
                        norm_like: dict[str, torch.Tensor]) -> int:
    """Twice the size of a valid weights message for these networks."""
    return 2 * len(encode_weights("critic", 2**62, 2**62, params_like, norm_like,
                                  "i" * 64)) + 4096


def decode_weights(payload: bytes, kind: str, params_like: dict[str, torch.Tensor],
                   norm_like: dict[str, torch.Tensor], expect_part: str = "") -> Weights:
    """Check every tensor against the receiver's own network (names, shapes, finite)."""
    msg = decode(payload, "weights")
    if field(msg, "kind", str) != kind:
        raise ProtocolError("wrong_type", f"weights of kind {msg['kind']!r}, expected {kind!r}")
    version, epoch = field(msg, "version", int), field(msg, "epoch", int)

    import torch  # here only: the launcher reads metrics without loading torch (1.6 s)

    def tensors(name: str, like: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        given = field(msg, name, dict)
        if set(given) != set(like):
            extra = sorted(repr(k) for k in set(given) - set(like))[:5]
            raise ProtocolError("bad_field", f"{name} names differ from this network's: "
                                f"missing {sorted(set(like) - set(given))}, unexpected {extra}")
        return {k: torch.from_numpy(array(given, k, tuple(v.shape)).copy())
                for k, v in like.items()}

    instance = field(msg, "instance", str) if "instance" in msg else ""
    part = field(msg, "part", str) if "part" in msg else ""
    if part != expect_part:
        raise ProtocolError("bad_field", f"part {part[:20]!r}, expected {expect_part!r}")
    return Weights(kind, version, epoch, tensors("params", params_like),
                   tensors("norm", norm_like), instance, part)


def encode_metrics(who: str, event: str, values: dict[str, Any]) -> bytes:
    return encode("metrics", {"who": who, "event": event, "values": values})


# The fields a receiver reads, per event: (type, lowest, highest). Other fields are
# informational: numbers (NaN allowed: "not measured") or strings.
_METRIC_FIELDS: dict[str, dict[str, tuple[type, float, float]]] = {
    "eval": {"epoch": (int, 1, 1e9), "success_rate": (float, 0.0, 1.0)},
    "cycle": {"epoch": (int, 1, 1e9), "updates": (int, 0, 2.0**62)},
    "episodes": {"steps_per_s": (float, 0.0, 1e12)},
}


def decode_metrics(payload: bytes,
                   source: str | None = None) -> tuple[str, str, dict[str, float | int | str]]:
    """(who, event, values). `source` is the sender's name taken from the message's key
    (metrics/<who>); when given it is returned as `who`, whatever the payload says."""
    msg = decode(payload, "metrics")
    values = field(msg, "values", dict)
    event = field(msg, "event", str)
    for k, v in values.items():
        if not isinstance(k, str) or not isinstance(v, int | float | str) or isinstance(v, bool):
            raise ProtocolError("bad_field", f"metric {k!r} must be a number or a string")
        if isinstance(v, int) and not -(2**63) <= v < 2**63:
            raise ProtocolError("bad_field", f"metric {k!r} is out of the int64 range")
    for name, (kind, lo, hi) in _METRIC_FIELDS.get(event, {}).items():
        v = values.get(name)
        ok = isinstance(v, int) and not isinstance(v, bool) if kind is int else (
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v))
        if not ok or not lo <= v <= hi:  # type: ignore[operator]
            raise ProtocolError("bad_field", f"{event} metric {name!r} must be "
                                f"{'an integer' if kind is int else 'a finite number'} in "
                                f"[{lo:g}, {hi:g}], got {v!r}")
        values[name] = int(v) if kind is int else float(v)  # type: ignore[arg-type]
    who = source if source is not None else field(msg, "who", str)
    return who, event, values


def encode_control(command: str) -> bytes:
    return encode("control", {"command": command})


def decode_control(payload: bytes) -> str:
    command = field(decode(payload, "control"), "command", str)
    if command not in ("stop",):
        raise ProtocolError("bad_field", f"unknown control command {command!r}")
    return command
