"""Hindsight relabeling (its goal-selection strategies) and the original buffer's wrap-around."""

import numpy as np
import pytest

from bher.common.types import Episodes
from bher.replay.episodes import EpisodeBuffer
from bher.replay.relabel import Relabeler, future_p
from bher.replay.samplers import UniformEpisodes, draw_transitions

T, OD, GD, AD = 5, 3, 2, 2


def reward(ag: np.ndarray, g: np.ndarray) -> np.ndarray:
    return -(np.linalg.norm(ag - g, axis=-1) > 0.5).astype(np.float32)


def make_episodes(first_id: int, n: int) -> Episodes:
    """Episode e, step t holds achieved goal (e, t) so every goal tells where it came from."""
    e = np.arange(first_id, first_id + n, dtype=np.float32)[:, None]
    t = np.arange(T + 1, dtype=np.float32)[None, :]
    ag = np.stack([np.broadcast_to(e, (n, T + 1)), np.broadcast_to(t, (n, T + 1))], axis=-1)
    o = np.concatenate([ag, np.zeros((n, T + 1, 1), np.float32)], axis=-1)
    g = np.full((n, T, GD), -100.0, np.float32)  # desired goals never reached
    u = np.zeros((n, T, AD), np.float32)
    return Episodes(o=o, ag=ag.copy(), g=g, u=u, success=np.zeros(n, np.float32))


def sample_future(buf: EpisodeBuffer, n: int, k: int, reward_fn, rng: np.random.Generator,
                  relabel_all: bool = False, strategy: str = "future"):
    relabeler = Relabeler.of(strategy, k, reward_fn, relabel_all)
    return draw_transitions(buf, n, UniformEpisodes(), relabeler, rng)[0]


def test_future_goals_come_from_later_steps_of_the_same_episode() -> None:
    buf = EpisodeBuffer(T * 10, T, OD, GD, AD)
    buf.store(make_episodes(0, 10))
    tr = sample_future(buf, 20_000, 4, reward, np.random.default_rng(0))
    ep, t = tr.o[:, 0], tr.o[:, 1]
    rel = tr.relabeled
    assert np.all(tr.g[rel, 0] == ep[rel]), "relabeled goal from another episode"
    assert np.all(tr.g[rel, 1] > t[rel]), "relabeled goal not from a later step"
    assert np.all(tr.g[rel, 1] <= T)
    assert np.all(tr.g[~rel] == -100.0), "original transitions must keep their desired goal"
    assert abs(rel.mean() - future_p(4)) < 0.01  # 0.8 relabeled
    # every later step is reachable: t' = T is the episode's last achieved goal
    assert set(np.unique(tr.g[rel, 1] - t[rel])) == set(range(1, T + 1))


def test_rewards_are_recomputed_from_next_achieved_goal() -> None:
    buf = EpisodeBuffer(T * 4, T, OD, GD, AD)
    buf.store(make_episodes(0, 4))
    tr = sample_future(buf, 5_000, 4, reward, np.random.default_rng(1))
    ag_next = tr.o2[:, :2]
    np.testing.assert_array_equal(tr.r, reward(ag_next, tr.g))
    # relabeled with t' = t + 1 is a success, with t' > t + 1 a failure (goals 1 apart)
    rel = tr.relabeled
    hit = tr.g[:, 1] == tr.o[:, 1] + 1
    assert np.all(tr.r[rel & hit] == 0.0) and np.all(tr.r[rel & ~hit] == -1.0)
    assert np.all(tr.r[~rel] == -1.0)


def test_relabel_all_relabels_every_transition() -> None:
    buf = EpisodeBuffer(T * 4, T, OD, GD, AD)
    buf.store(make_episodes(0, 4))
    tr = sample_future(buf, 1000, 4, reward, np.random.default_rng(2), relabel_all=True)
    assert tr.relabeled.all()


def test_final_and_episode_strategies_pick_their_achieved_goals() -> None:
    buf = EpisodeBuffer(T * 10, T, OD, GD, AD)
    buf.store(make_episodes(0, 10))
    final = sample_future(buf, 5_000, 4, reward, np.random.default_rng(4), strategy="final")
    rel = final.relabeled
    assert np.all(final.g[rel, 0] == final.o[rel, 0]) and np.all(final.g[rel, 1] == T)
    episode = sample_future(buf, 20_000, 4, reward, np.random.default_rng(5),
                            strategy="episode")
    rel = episode.relabeled
    assert np.all(episode.g[rel, 0] == episode.o[rel, 0]), "goal from another episode"
    # any step after the first, earlier ones included: not 'future'
    assert set(np.unique(episode.g[rel, 1])) == set(range(1, T + 1))
    assert (episode.g[rel, 1] <= episode.o[rel, 1]).any()
    np.testing.assert_array_equal(episode.r, reward(episode.o2[:, :2], episode.g))
    with pytest.raises(ValueError, match="future, final, episode"):
        Relabeler.of("last", 4, reward)


def test_episode_buffer_wraps_around_fifo() -> None:
    buf = EpisodeBuffer(T * 3, T, OD, GD, AD)  # 3 episodes
    buf.store(make_episodes(0, 2))
    slots = buf.store(make_episodes(2, 2))  # episode 3 overwrites episode 0
    assert list(slots) == [2, 0]
    assert buf.size == 3 and buf.next == 1 and buf.total_episodes == 4
    assert sorted(buf.ag[:, 0, 0].tolist()) == [1.0, 2.0, 3.0]
    buf.store(make_episodes(4, 4))  # more than capacity at once: the newest three remain
    assert sorted(buf.ag[:, 0, 0].tolist()) == [5.0, 6.0, 7.0]
    tr = sample_future(buf, 3000, 4, reward, np.random.default_rng(3))
    assert set(np.unique(tr.o[:, 0])) == {5.0, 6.0, 7.0}


def test_episode_buffer_rejects_bad_episodes_and_stays_unchanged() -> None:
    buf = EpisodeBuffer(T * 3, T, OD, GD, AD)
    good = make_episodes(0, 1)
    with pytest.raises(ValueError, match="shape"):
        buf.store(good._replace(u=np.zeros((1, T + 1, AD), np.float32)))
    bad = good.o.copy()
    bad[0, 2, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        buf.store(good._replace(o=bad))
    assert buf.size == 0 and buf.total_episodes == 0
    with pytest.raises(ValueError, match="empty"):
        sample_future(buf, 1, 4, reward, np.random.default_rng(0))
