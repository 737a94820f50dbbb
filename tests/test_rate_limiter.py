"""The cycle rate limiter: lock-step in sync mode, bounded lead with a tolerance."""

import pytest

from bher.replay.rate_limiter import RateLimiter


def test_sync_is_lock_step_algorithm_2() -> None:
    rl = RateLimiter(cycle_episodes=8, cycle_samples=5, tolerance=0)
    assert not rl.can_sample()
    for _ in range(8):
        assert rl.can_insert(1)
        rl.insert(1)
        if rl.inserted < 8:
            assert not rl.can_sample(), "learner sampled before the cycle's episodes were in"
    assert not rl.can_insert(1), "actors ran into the next cycle before the learner"
    for _ in range(5):
        assert rl.can_sample()
        rl.sample()
    assert not rl.can_sample() and rl.can_insert(8)
    rl.insert(4)
    assert not rl.can_sample() and rl.can_insert(4) and not rl.can_insert(5)


def test_tolerance_bounds_the_lead_of_each_side() -> None:
    rl = RateLimiter(cycle_episodes=4, cycle_samples=10, tolerance=1.0)
    n = 0
    while rl.can_insert(1):
        rl.insert(1)
        n += 1
    assert n == 8  # the current cycle plus one cycle ahead
    s = 0
    while rl.can_sample():
        rl.sample()
        s += 1
    assert s == 30  # 2 cycles of data plus one cycle of lead
    assert rl.can_insert(4)


def test_ratio_is_kept_over_a_long_run() -> None:
    """Whatever order the two sides try in, samples / inserts stays at n_batches / K."""
    import random

    rng = random.Random(0)
    rl = RateLimiter(cycle_episodes=8, cycle_samples=5, tolerance=0.5)
    for _ in range(20_000):
        if rng.random() < 0.5:
            if rl.can_insert(2):
                rl.insert(2)
        elif rl.can_sample():
            rl.sample()
        lead = rl.inserted / 8 - rl.sampled / 5
        assert -1.5 - 1e-9 <= lead <= 1.5 + 1e-9
    assert rl.sampled / rl.inserted == pytest.approx(5 / 8, rel=0.02)


def test_bad_settings() -> None:
    with pytest.raises(ValueError):
        RateLimiter(0, 5)
    with pytest.raises(ValueError):
        RateLimiter(8, 5, tolerance=-1)
