"""Paper eq. 2, its ablations, and that the sampler draws by those priorities."""

import numpy as np
import pytest
from scipy import stats

from bher.common.types import Transitions
from bher.replay.her_buffer import HERBuffer
from bher.replay.priority import (
    HighVariance,
    LowVariance,
    Uniform,
    loss_weights,
    make_priority,
    sample_indices,
)


def eq2_priority(variance: np.ndarray, temperature: float, eps: float = 1e-6) -> np.ndarray:
    """Paper eq. 2 literally, in float64, unnormalized after the power (the test's oracle)."""
    v = np.asarray(variance, np.float64)
    d = v.max() - v + eps
    return (d / d.sum()) ** temperature


def test_eq2_against_a_hand_computation() -> None:
    var = np.array([0.0, 1.0, 3.0])
    # s2_max = 3: d = (3 + e, 2 + e, e), sum = 5 + 3e
    e = 1e-6
    expected = np.array([(3 + e) / (5 + 3 * e), (2 + e) / (5 + 3 * e), e / (5 + 3 * e)]) ** 2
    np.testing.assert_allclose(eq2_priority(var, 2.0, e), expected, rtol=1e-12)
    np.testing.assert_allclose(eq2_priority(var, 2.0, e), [0.36, 0.16, 0.0], atol=1e-6)
    probs = LowVariance(2.0, e).probs(var)
    np.testing.assert_allclose(probs, expected / expected.sum(), rtol=1e-9)
    np.testing.assert_allclose(probs, [9 / 13, 4 / 13, 0.0], atol=1e-6)


def test_high_variance_and_uniform_modes() -> None:
    var = np.array([0.0, 1.0, 3.0])
    np.testing.assert_allclose(HighVariance(1.0).probs(var), [0, 0.25, 0.75], atol=1e-6)
    np.testing.assert_allclose(Uniform().probs(var), [1 / 3] * 3)
    assert make_priority("high-variance", 1.0) == HighVariance(1.0)
    assert make_priority("uniform", 9.0) == Uniform()
    assert make_priority("low-variance", 9.0, 1e-3) == LowVariance(9.0, 1e-3)
    with pytest.raises(ValueError, match="low-variance"):
        make_priority("lowest", 1.0)


def test_temperature_sharpens_and_large_buffers_do_not_underflow() -> None:
    var = np.random.default_rng(0).random(10_000)
    for t in (1.0, 3.0, 9.0):
        p = LowVariance(t).probs(var)
        assert np.isfinite(p).all() and abs(p.sum() - 1) < 1e-9
        assert p[np.argmin(var)] == p.max()
    assert LowVariance(9.0).probs(var).max() > LowVariance(1.0).probs(var).max()


def test_sampler_frequencies_match_the_priorities() -> None:
    rng = np.random.default_rng(42)
    var = rng.random(20)
    probs = LowVariance(3.0).probs(var)
    n = 200_000
    idx = sample_indices(probs, (n,), rng)
    counts = np.bincount(idx, minlength=probs.size)
    keep = probs * n >= 5  # chi-square needs expected counts >= 5
    expected = probs[keep] * n
    observed = counts[keep]
    expected *= observed.sum() / expected.sum()
    _, pvalue = stats.chisquare(observed, expected)
    assert pvalue > 1e-3, f"sampled frequencies differ from priorities (p={pvalue:.2g})"
    assert counts[~keep].sum() <= 10
    # and a wrong sampler (uniform) is rejected by the same test
    wrong = np.bincount(rng.integers(0, 20, n), minlength=20)[keep]
    _, p_wrong = stats.chisquare(wrong, expected * wrong.sum() / expected.sum())
    assert p_wrong < 1e-6


def _transitions(n: int) -> Transitions:
    return Transitions(o=np.arange(n, dtype=np.float32)[:, None], g=np.zeros((n, 1), np.float32),
                       u=np.zeros((n, 1), np.float32), r=np.zeros(n, np.float32),
                       o2=np.zeros((n, 1), np.float32), relabeled=np.arange(n) % 5 != 0)


def test_her_buffer_each_head_its_own_minibatch_and_weights() -> None:
    buf = HERBuffer(100, 1, 1, 1)
    buf.push(_transitions(100), np.linspace(0, 1, 100))
    batch = buf.sample(8, 64, LowVariance(9.0), np.random.default_rng(0))
    assert batch.transitions.o.shape == (8, 64, 1) and batch.weights.shape == (8, 64)
    ids = batch.transitions.o[..., 0]
    assert not all(np.array_equal(ids[0], ids[k]) for k in range(1, 8))
    assert ids.mean() < 20, "low variance (small ids) must dominate at T=9"
    np.testing.assert_allclose(batch.weights.mean(axis=1), 1.0, rtol=1e-5)
    high = buf.sample(8, 64, HighVariance(9.0), np.random.default_rng(0))
    assert high.transitions.o.mean() > 80


def test_her_buffer_is_fifo_and_rejects_bad_variances() -> None:
    buf = HERBuffer(10, 1, 1, 1)
    buf.push(_transitions(8), np.zeros(8))
    buf.push(_transitions(8), np.ones(8))  # wraps: 6 oldest overwritten
    assert buf.size == 10 and buf.next == 6
    assert (buf.variance == 1).sum() == 8
    with pytest.raises(ValueError):
        buf.push(_transitions(2), np.array([np.nan, 1.0]))
    with pytest.raises(ValueError):
        buf.push(_transitions(2), np.array([-1.0, 1.0]))
    assert (buf.variance == 1).sum() == 8 and buf.next == 6
    rel, orig = buf.variance_by_origin()
    assert np.isfinite(rel) and np.isfinite(orig)


def test_her_buffer_draws_by_its_current_variances() -> None:
    """The probabilities are computed once per change of B_h, not per draw: each draw must
    still follow the variances B_h holds now (after a push, and after a direct write)."""
    buf = HERBuffer(6, 1, 1, 1)

    def check() -> None:
        p = LowVariance(3.0).probs(buf.variance[: buf.size])
        got = buf.sample(2, 50, LowVariance(3.0), np.random.default_rng(1))
        idx = sample_indices(p, (2, 50), np.random.default_rng(1))
        np.testing.assert_array_equal(got.transitions.o, buf.o[idx])
        np.testing.assert_allclose(got.weights, loss_weights(p[idx]))

    buf.push(_transitions(4), np.array([0.0, 1.0, 2.0, 3.0]))
    check()
    buf.push(_transitions(4), np.array([3.0, 0.0, 0.0, 1.0]))  # wraps over the oldest two
    check()
    buf.variance[: buf.size] = buf.variance[: buf.size][::-1].copy()
    buf.changed()  # as a checkpoint's load does
    check()


def test_a_full_refill_of_her_buffer_takes_the_arrays_and_stays_correct() -> None:
    """A push of exactly B_h's capacity from slot 0 (the authors' every-cycle refill) keeps
    the pushed arrays instead of copying them; what B_h holds and draws is as a copy's."""
    buf, ref = HERBuffer(8, 1, 1, 1), HERBuffer(8, 1, 1, 1)
    tr, var = _transitions(8), np.arange(8.0)
    buf.push(tr, var)
    ref.push(Transitions(*(a.copy() for a in tr)), var)
    assert buf.o is tr.o and buf.variance is not var  # taken, and the variances copied
    for name in ("o", "g", "u", "r", "o2", "relabeled", "variance"):
        np.testing.assert_array_equal(getattr(buf, name), getattr(ref, name), err_msg=name)
    a = buf.sample(2, 16, LowVariance(2.0), np.random.default_rng(0))
    b = ref.sample(2, 16, LowVariance(2.0), np.random.default_rng(0))
    np.testing.assert_array_equal(a.transitions.o, b.transitions.o)
    assert buf.variance_by_origin() == ref.variance_by_origin()
    big, other = _transitions(12), HERBuffer(8, 1, 1, 1)
    other.push(big, np.arange(12.0))  # the newest 8 of a bigger push: copied, not kept
    assert not np.shares_memory(other.o, big.o)
    np.testing.assert_array_equal(other.o, big.o[-8:])
    buf.push(_transitions(3), np.ones(3))  # a partial push copies into the slots
    assert buf.next == 3 and buf.size == 8 and (buf.variance == 1).sum() == 3
    assert buf.variance_by_origin() != ref.variance_by_origin()  # recomputed after a change


def test_loss_weights_are_normalized_priorities() -> None:
    w = loss_weights(np.array([[1.0, 3.0], [2.0, 2.0]]))
    np.testing.assert_allclose(w, [[0.5, 1.5], [1.0, 1.0]])
