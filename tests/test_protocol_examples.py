"""Every byte-exact example of docs/protocol.md, produced by the code and compared with the page.

Each case builds the message the page describes and checks the size (and bytes, where the page
spells them out) against the text of the page itself, so the page and the code cannot drift.
"""

from __future__ import annotations

from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch

from bher.common.bus.codec import ProtocolError, decode, encode
from bher.common.bus.messages import (
    decode_insert,
    encode_insert,
    encode_sample_request,
    encode_weights,
)
from bher.common.config.settings import AgentConfig
from bher.common.types import EnvSpec, Episodes
from bher.learner.ddpg import MultiHeadDDPG

PAGE = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
FETCH = EnvSpec(obs_dim=10, goal_dim=3, act_dim=4, max_u=1.0, horizon=50)


def _size(n: int) -> str:
    """The page writes 4 324 and 2 416 556 with spaces between thousands."""
    return f"{n:,}".replace(",", " ")


def _episodes(e: int, o_steps: int = 51) -> Episodes:
    return Episodes(o=np.zeros((e, o_steps, 10), np.float32), ag=np.zeros((e, 51, 3), np.float32),
                    g=np.zeros((e, 50, 3), np.float32), u=np.zeros((e, 50, 4), np.float32),
                    success=np.zeros(e, np.float32))


def test_array_encoding_is_the_bytes_on_the_page() -> None:
    one = msgpack.packb(msgpack.unpackb(encode("x", {"a": np.zeros(1, np.float32)}),
                                        raw=False)["a"], use_bin_type=True)
    expected = (b"\x84\xa6__nd__\x01\xa5dtype\xa3<f4\xa5shape\x91\x01\xa4data\xc4\x04"
                + bytes(4))
    assert one == expected and len(one) == 38
    assert '`84 a6 "__nd__" 01 a5 "dtype" a3 "<f4" a5 "shape" 91 01 a4 "data" c4 04 00 00 00 00`' \
        " (38 bytes)" in PAGE.replace("\n", " ")
    scalar = msgpack.packb(msgpack.unpackb(encode("x", {"a": np.zeros((), np.float32)}),
                                           raw=False)["a"], use_bin_type=True)
    assert len(scalar) == 37 and scalar == expected.replace(b"\x91\x01", b"\x90")
    assert "`np.zeros((), np.float32)` (37 bytes)" in PAGE


def test_a_bool_is_no_array_marker() -> None:
    msg = decode(msgpack.packb({"v": 1, "type": "x", "m": {"__nd__": True, "k": 1}}))
    assert msg["m"] == {"__nd__": True, "k": 1}


def test_stats_request_size() -> None:
    assert len(encode("stats", {"norm": True})) == 21
    assert '`{"v":1,"type":"stats","norm":true}` (21 bytes)' in PAGE


def test_insert_round_trip_sizes() -> None:
    req = encode_insert("h0", "3f2a9c0b1d4e", 0, [0], _episodes(1), 3)
    assert f"The request is {_size(len(req))} bytes" in PAGE.replace("\n", " ")
    ok = encode("insert_ok", {"stored": 1, "duplicate": False, "seq": 0, "total_episodes": 1,
                              "waited_s": 0.0004})
    assert f"({len(ok)} bytes):" in PAGE
    busy = encode("busy", {"waited_s": 2.0})
    assert f'`{{"v":1,"type":"busy","waited_s":2.0…}}` ({len(busy)} bytes)' in PAGE
    bad = encode_insert("h0", "3f2a9c0b1d4e", 0, [0], _episodes(1, o_steps=50), 3)
    with pytest.raises(ProtocolError) as info:
        decode_insert(bad, FETCH, 8, 8)
    err = encode("error", {"code": info.value.code, "error": str(info.value)})
    text = f'`{{"v":1,"type":"error","code":"{info.value.code}","error":"{info.value}"}}`'
    assert text in PAGE.replace("\n", "") and f"({len(err)} bytes)" in PAGE


def test_training_cycle_sizes() -> None:
    torch.manual_seed(0)
    agent = MultiHeadDDPG(FETCH, AgentConfig(heads=8), gamma=0.98)
    policy = encode_weights("policy", 0, 0, agent.actor_state(), agent.norm_state(),
                            "3f2a9c0b1d4e")
    critic = encode_weights("critic", 0, 0, agent.critic_state(), {}, "3f2a9c0b1d4e")
    flat = " ".join(PAGE.split())
    assert f"`weights/policy` ({_size(len(policy))} bytes)" in flat
    assert f"`weights/critic` ({_size(len(critic))} bytes)" in flat
    from bher.common.bus.messages import TRUNK, policy_parts

    parts = {p: len(encode_weights("policy", 0, 0, t, agent.norm_state() if p == TRUNK else {},
                                   "3f2a9c0b1d4e", p))
             for p, t in policy_parts(agent.actor_state(), 8).items()}
    assert f"`weights/policy/trunk`, {_size(parts[TRUNK])} bytes" in flat
    assert f"`h7`, {_size(parts['h7'])} bytes each" in flat
    assert f"({_size(parts[TRUNK] + 4 * parts['h0'])} bytes in all)" in flat
    four = encode_insert("h0-3", "3f2a9c0b1d4e", 0, [0, 1, 2, 3], _episodes(4), 0)  # its id
    assert f"E = 4 ({_size(len(four))} bytes)" in flat
    her = encode_insert("h0", "3f2a9c0b1d4e", 0, [0] * 8, _episodes(8), 0)
    assert f"`heads [0,0,0,0,0,0,0,0]` ({_size(len(her))} bytes)" in flat
    assert len(encode_sample_request("0", 8, 64)) < 64  # small; the page gives no size
