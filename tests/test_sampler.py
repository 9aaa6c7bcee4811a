"""The goal-relabelling sampler's invariants, on datasets built here."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic import frame_index, index_frames

from vision_mscp.data import EpisodeIndex, GoalSampler, write_dataset

LENGTHS = (40, 1, 3, 120, 2, 60)


@pytest.fixture
def dataset(tmp_path):
    eps, start = [], 0
    for n in LENGTHS:
        eps.append(index_frames(n, start=start))
        start += n
    return write_dataset(tmp_path / "ds", eps)


def episode_of(ds, idx):
    return np.searchsorted(ds.episodes.stops, idx, side="right")


def test_indices_stay_in_episode_and_follow_the_scheme(dataset):
    s = GoalSampler.from_dataset(dataset, gamma=0.9, seed=0)
    b = s.sample_indices(20000, ks=(1, 3, 25))
    ep = episode_of(dataset, b.idx)
    last = dataset.episodes.stops[ep] - 1
    assert np.all(b.idx < last), "t must have a successor in its episode"
    assert np.all(episode_of(dataset, b.next_idx) == ep) and np.all(b.next_idx == b.idx + 1)
    # episodes of length 1 can never provide a transition
    one = dataset.episodes.starts[np.asarray(LENGTHS) == 1]
    assert not np.isin(b.idx, one).any()
    # planner goals: uniform over the future (t, last] of the same episode
    assert np.all(b.planner_goal_idx > b.idx) and np.all(b.planner_goal_idx <= last)
    for k, tgt in b.target_idx.items():
        np.testing.assert_array_equal(tgt, np.minimum(b.idx + k, b.planner_goal_idx))
        assert np.all(episode_of(dataset, tgt) == ep)
    # reward 0 iff goal index == current index, mask 0 there
    success = b.value_goal_idx == b.idx
    np.testing.assert_array_equal(b.rewards, np.where(success, 0.0, -1.0).astype(np.float32))
    np.testing.assert_array_equal(b.masks, np.where(success, 0.0, 1.0).astype(np.float32))


def test_value_goal_mixture_proportions(dataset):
    s = GoalSampler.from_dataset(dataset, gamma=0.9, seed=1)
    b = s.sample_indices(40000)
    ep = episode_of(dataset, b.idx)
    same_ep_future = (episode_of(dataset, b.value_goal_idx) == ep) & (b.value_goal_idx > b.idx)
    current = b.value_goal_idx == b.idx
    assert abs(current.mean() - 0.2) < 0.02  # 0.2 current (+ a tiny chance from random goals)
    # future goals w.p. 0.5, plus random goals that happen to land in the same future
    assert 0.5 <= same_ep_future.mean() < 0.5 + 0.3 * 0.25
    elsewhere = ~current & ~same_ep_future
    assert abs(elsewhere.mean() - 0.3) < 0.08
    assert (episode_of(dataset, b.value_goal_idx[elsewhere]) != ep[elsewhere]).mean() > 0.5


def test_future_offsets_are_geometric(tmp_path):
    ds = write_dataset(tmp_path / "long", [index_frames(5000)])
    s = GoalSampler.from_dataset(ds, gamma=0.9, p_current=0.0, p_future=1.0, p_random=0.0, seed=2)
    b = s.sample_indices(20000)
    offsets = b.value_goal_idx - b.idx
    unclipped = b.idx < 4000  # far from the episode end, the geometric offset is not clipped
    assert offsets.min() >= 1
    assert abs(offsets[unclipped].mean() - 1 / (1 - 0.9)) < 0.5  # mean of Geometric(p = 1 - gamma)


def test_frames_match_indices(dataset):
    s = GoalSampler.from_dataset(dataset, seed=3)
    b = s.sample(256, ks=(1, 3))
    np.testing.assert_array_equal(frame_index(b.observations), b.idx)
    np.testing.assert_array_equal(frame_index(b.next_observations), b.next_idx)
    np.testing.assert_array_equal(frame_index(b.value_goals), b.value_goal_idx)
    np.testing.assert_array_equal(frame_index(b.planner_goals), b.planner_goal_idx)
    for k in (1, 3):
        np.testing.assert_array_equal(frame_index(b.targets[k]), b.target_idx[k])
    assert b.observations.dtype == np.uint8 and b.rewards.dtype == np.float32


def test_reproducible_from_seed(dataset):
    a = GoalSampler.from_dataset(dataset, seed=7).sample(64, ks=(3,))
    b = GoalSampler.from_dataset(dataset, seed=7).sample(64, ks=(3,))
    c = GoalSampler.from_dataset(dataset, seed=8).sample(64, ks=(3,))
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.target_idx[3], b.target_idx[3])
    assert not np.array_equal(a.idx, c.idx)


def test_works_on_in_memory_arrays_of_states_for_replay():
    states = np.arange(30, dtype=np.float32)[:, None].repeat(4, axis=1)
    eps = EpisodeIndex(np.array([0, 10]), np.array([10, 30]))
    b = GoalSampler(states, eps, seed=0).sample(500, ks=(2,))
    np.testing.assert_array_equal(b.observations[:, 0], b.idx)
    assert np.all((b.idx < 10) == (b.targets[2][:, 0] < 10))


def test_rejects_data_without_transitions(tmp_path):
    ds = write_dataset(tmp_path / "singletons", [index_frames(1), index_frames(1, start=1)])
    with pytest.raises(ValueError, match="two or more frames"):
        GoalSampler.from_dataset(ds)


def test_one_step_value_targets_bootstrap_from_the_next_frame(dataset):
    b = GoalSampler.from_dataset(dataset, gamma=0.9, seed=4).sample(256)
    np.testing.assert_array_equal(b.value_next_idx, b.next_idx)
    assert b.value_next_observations is b.next_observations  # no second gather
    np.testing.assert_allclose(b.value_discounts, 0.9)


def test_n_step_value_targets_stop_at_the_goal_and_the_episode_end(dataset):
    gamma, n = 0.9, 5
    s = GoalSampler.from_dataset(dataset, gamma=gamma, seed=5, value_n_step=n)
    b = s.sample(4000)
    ep = episode_of(dataset, b.idx)
    last = dataset.episodes.stops[ep] - 1
    ahead = b.value_goal_idx - b.idx
    m = b.value_next_idx - b.idx
    goal_ahead = (ahead >= 1) & (ahead <= np.minimum(n, last - b.idx))
    np.testing.assert_array_equal(m, np.where(goal_ahead, ahead, np.minimum(n, last - b.idx)))
    assert np.all(episode_of(dataset, b.value_next_idx) == ep), "the bootstrap frame left the episode"
    np.testing.assert_array_equal(frame_index(b.value_next_observations), b.value_next_idx)
    success = b.value_goal_idx == b.idx
    expected = np.where(success, 0.0, -sum(gamma**j * (j < m) for j in range(n)))  # m rewards of -1
    np.testing.assert_allclose(b.rewards, expected, rtol=1e-6)
    np.testing.assert_allclose(b.value_discounts, gamma ** m.astype(float), rtol=1e-6)
    np.testing.assert_array_equal(b.masks, np.where(success, 0.0, 1.0))
    # both kinds of truncation happen in this batch, and full n-step targets too
    assert (goal_ahead & (ahead < n)).any() and ((last - b.idx < n) & ~goal_ahead).any() and (m == n).any()


def test_n_step_target_of_the_true_value_is_the_true_value_on_a_chain(tmp_path):
    """On one deterministic chain, V(s, g) = -(1 - gamma^d) / (1 - gamma) with d = g - s is the fixed
    point of the n-step target r + discount * mask * V(s_{t+m}, g), for goals ahead."""
    gamma = 0.95
    ds = write_dataset(tmp_path / "chain", [index_frames(300)])
    true_v = lambda s, g: -(1 - gamma ** (g - s)) / (1 - gamma)  # noqa: E731
    for n in (1, 4, 16):
        b = GoalSampler.from_dataset(ds, gamma=gamma, p_current=0.2, p_future=0.8, p_random=0.0, seed=n,
                                     value_n_step=n).sample_indices(3000)
        q = b.rewards + b.value_discounts * b.masks * true_v(b.value_next_idx, b.value_goal_idx)
        np.testing.assert_allclose(q, true_v(b.idx, b.value_goal_idx), rtol=1e-5, atol=1e-4)


def test_rejects_a_non_positive_n_step(dataset):
    with pytest.raises(ValueError, match="value_n_step"):
        GoalSampler.from_dataset(dataset, value_n_step=0)


def marked_frames(n: int, size: int = 8, start: int = 0) -> np.ndarray:
    """:func:`index_frames` with one marker pixel at (0, 1), which each symmetry of the square moves elsewhere."""
    frames = index_frames(n, size=size, start=start)
    frames[:, 0, 1, 2] = 255
    return frames


def marker_position(frames: np.ndarray) -> np.ndarray:
    """(B,) flat position of each frame's marker pixel."""
    flat = (frames[..., 2] == 255).reshape(len(frames), -1)
    assert np.all(flat.sum(1) == 1), "one marker a frame"
    return flat.argmax(1)


@pytest.mark.parametrize("n_step", [1, 3])
def test_d4_turns_every_frame_of_a_sample_alike_and_keeps_the_indices(tmp_path, n_step):
    eps, start = [], 0
    for n in LENGTHS:
        eps.append(marked_frames(n, start=start))
        start += n
    ds = write_dataset(tmp_path / "ds", eps)
    plain = GoalSampler.from_dataset(ds, seed=5, with_previous=True, value_n_step=n_step).sample(2000, ks=(1, 3))
    s = GoalSampler.from_dataset(ds, seed=5, with_previous=True, value_n_step=n_step, augment="d4")
    b = s.sample(2000, ks=(1, 3))
    np.testing.assert_array_equal(b.idx, plain.idx)  # the symmetry is drawn after the indices
    fields = {"observations": b.idx, "next_observations": b.next_idx, "value_next_observations": b.value_next_idx,
              "value_goals": b.value_goal_idx, "planner_goals": b.planner_goal_idx, "previous_observations":
              b.previous_idx, "target 1": b.target_idx[1], "target 3": b.target_idx[3]}
    frames = {name: getattr(b, name) if not name.startswith("target") else b.targets[int(name[-1])] for name in fields}
    where = marker_position(b.observations)
    for name, idx in fields.items():
        np.testing.assert_array_equal(frame_index(frames[name]), idx, err_msg=name)  # the frames the indices name
        np.testing.assert_array_equal(marker_position(frames[name]), where, err_msg=name)  # turned alike
    counts = np.bincount(where, minlength=64)[np.unique(where)]
    assert len(counts) == 8 and counts.min() > 2000 / 8 * 0.7  # all 8 symmetries, about equally often
    assert np.all(marker_position(plain.observations) == 1)


def test_d4_needs_square_frames():
    with pytest.raises(ValueError, match="square frames"):
        GoalSampler(np.zeros((10, 8, 6, 3), np.uint8), EpisodeIndex(np.array([0]), np.array([10])), augment="d4")
    with pytest.raises(ValueError, match="augment must be one of"):
        GoalSampler(np.zeros((10, 8, 8, 3), np.uint8), EpisodeIndex(np.array([0]), np.array([10])), augment="flip")
