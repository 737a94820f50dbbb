"""The policy as parts (the trunk with the normalizer, each head): an actor fetches only the
heads it plays, and takes a version once all of its parts from one learner process are in."""

from __future__ import annotations

import pytest
import torch

from bher.common.bus.codec import ProtocolError
from bher.common.bus.keys import Keys
from bher.common.bus.messages import (
    TRUNK,
    encode_weights,
    head_part,
    policy_parts,
)
from bher.common.bus.weights import PolicyPartsFollower
from bher.common.config.settings import build_config
from bher.common.envs.registry import spec_for
from bher.common.nets.policy import Policy

K = 4


def _policy(seed: int) -> Policy:
    torch.manual_seed(seed)
    spec = spec_for("Point2DLargeEnv")
    cfg = build_config("Point2DLargeEnv", overrides={"agent": {"heads": K, "hidden": 16}})
    return Policy(spec, cfg.agent)


def _parts(p: Policy, version: int, instance: str = "L") -> dict[str, bytes]:
    params, norm = p.actor.state_dict(), p.norm.state_dict()
    return {part: encode_weights("policy", version, 0, tensors,
                                 norm if part == TRUNK else {}, instance, part)
            for part, tensors in policy_parts(params, K).items()}


def test_the_parts_hold_every_tensor_once_and_each_head_its_slice() -> None:
    params = _policy(0).actor.state_dict()
    parts = policy_parts(params, K)
    assert list(parts) == [TRUNK, *(head_part(h) for h in range(K))]
    for name, value in params.items():
        if ".head_" in name:
            for h in range(K):
                assert torch.equal(parts[head_part(h)][name], value[h])
        else:
            assert torch.equal(parts[TRUNK][name], value)
    total = sum(v.numel() for part in parts.values() for v in part.values())
    assert total == sum(v.numel() for v in params.values())


def test_an_actor_takes_a_version_once_its_parts_are_in_and_loads_only_its_heads() -> None:
    mine, learner = _policy(1), _policy(2)  # the actor's own start, and the learner's weights
    before = {k: v.clone() for k, v in mine.actor.state_dict().items()}
    loaded = []

    def load(w) -> None:
        mine.load_weights(w.params, w.norm, w.version)
        loaded.append(w.version)

    follower = PolicyPartsFollower(None, Keys("t"), [1, 3], mine.actor.state_dict(),
                                   mine.norm.state_dict(), mine.actor.state_dict, load)
    assert follower.parts == [TRUNK, "h1", "h3"]
    sent = _parts(learner, 5)
    assert not follower.offer("h3", sent["h3"]) and not follower.offer(TRUNK, sent[TRUNK])
    assert loaded == [] and follower.version == -1  # h1 still missing
    assert follower.offer("h1", sent["h1"]) and loaded == [5] and follower.received == 1
    now, theirs = mine.actor.state_dict(), learner.actor.state_dict()
    for name, value in now.items():
        if ".head_" in name:
            for h in range(K):  # its heads the learner's, the others as they were
                assert torch.equal(value[h], (theirs if h in (1, 3) else before)[name][h])
        else:
            assert torch.equal(value, theirs[name])
    assert all(torch.equal(mine.norm.state_dict()[k], v)
               for k, v in learner.norm.state_dict().items())
    # an older version is not taken; a new learner process's is, whatever its version
    old = _parts(learner, 4)
    assert not any(follower.offer(p, old[p]) for p in follower.parts)
    new = _parts(learner, 1, instance="M")
    assert [follower.offer(p, new[p]) for p in follower.parts] == [False, False, True]
    assert loaded == [5, 1] and follower.instance == "M"


def test_a_part_that_does_not_fit_its_key_is_refused() -> None:
    mine, learner = _policy(1), _policy(2)
    follower = PolicyPartsFollower(None, Keys("t"), [0], mine.actor.state_dict(),
                                   mine.norm.state_dict(), mine.actor.state_dict,
                                   lambda w: None)
    sent = _parts(learner, 3)
    with pytest.raises(ProtocolError, match="expected 'h0'"):
        follower.offer("h0", sent["h2"])  # another head's part on this head's key
    with pytest.raises(ProtocolError, match="not one this process plays"):
        follower.offer("h2", sent["h2"])
    whole = encode_weights("policy", 3, 0, learner.actor.state_dict(),
                           learner.norm.state_dict(), "L")
    with pytest.raises(ProtocolError):
        follower.offer(TRUNK, whole)
    assert follower.version == -1
