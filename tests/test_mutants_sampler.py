"""Checks on vision_mscp/data/sampler.py that the mutation run (scripts/mutation.sh sampler) showed missing.

Each test names the behaviour it pins; the data are a few in-memory frames (their value is their index)."""

from __future__ import annotations

import numpy as np
import pytest

from vision_mscp.data.dataset import EpisodeIndex
from vision_mscp.data.sampler import GoalSampler, truncated_geometric


class _ConstantRng:
    """A stand-in generator whose uniform draws are all ``u`` (a value rng.random may return)."""

    def __init__(self, u: float):
        self.u = u

    def random(self, shape):
        return np.full(shape, self.u)


def _chain(lengths, **kwargs) -> GoalSampler:
    """Frames 0..N-1 whose value is their index, cut into episodes of ``lengths``."""
    stops = np.cumsum(lengths)
    starts = stops - np.asarray(lengths)
    frames = np.arange(stops[-1], dtype=np.float32)[:, None]
    return GoalSampler(frames, EpisodeIndex(starts, stops), **kwargs)


def test_truncated_geometric_at_p_one_is_the_next_frame_without_drawing():
    rng = np.random.default_rng(3)
    limit = np.array([3, 1, 7])
    with np.errstate(all="raise"):  # log1p(-1) would divide by zero
        k = truncated_geometric(rng, 1.0, limit)
    assert k.dtype == np.int64 and k.shape == (3,)
    np.testing.assert_array_equal(k, [1, 1, 1])
    assert rng.random() == np.random.default_rng(3).random()  # p = 1 draws nothing


def test_truncated_geometric_clips_its_float_rounding_to_one_and_the_limit():
    # u = 0 (rng.random can return it) gives ceil(0) = 0 before the clip
    np.testing.assert_array_equal(truncated_geometric(_ConstantRng(0.0), 0.3, np.array([1, 4, 9])), [1, 1, 1])
    # the largest u below 1 is the limit itself; by rounding, the inverse CDF lands one past some limits
    # before the clip (which ones depends on the libm: p = 0.083 at 3, 6, 13 on one machine, p = 0.01 at 53
    # on another), so a sweep of limits at three rates checks the clip wherever it is needed
    u = np.nextafter(1.0, 0.0)
    limits = np.arange(1, 201)
    for p in (0.001, 0.01, 0.083):
        np.testing.assert_array_equal(truncated_geometric(_ConstantRng(u), p, limits), limits)


def test_the_default_seed_is_zero():
    a = _chain([5, 7]).sample_indices(64)
    b = _chain([5, 7], seed=0).sample_indices(64)
    np.testing.assert_array_equal(a.idx, b.idx)
    np.testing.assert_array_equal(a.value_goal_idx, b.value_goal_idx)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"future_offset": "uniform"}, r"future_offset must be one of .*got 'uniform'"),
        ({"p_current": 0.5}, r"value-goal probabilities must sum to 1, got 0.5 \+ 0.5 \+ 0.3"),
        ({"gamma": 1.0}, r"gamma must be in \[0, 1\), got 1.0"),
        ({"gamma": -0.1}, r"gamma must be in \[0, 1\), got -0.1"),
    ],
)
def test_bad_arguments_are_refused_naming_the_value(kwargs, match):
    with pytest.raises(ValueError, match=match):
        _chain([5, 7], **kwargs)


def test_no_transition_and_a_zero_target_offset_are_refused_with_their_message():
    with pytest.raises(ValueError, match=r"^no episode has two or more frames: nothing to sample transitions from$"):
        _chain([1, 1])
    with pytest.raises(ValueError, match=r"^target offsets must be >= 1, got 0$"):
        _chain([5, 7]).sample_indices(4, ks=(1, 0))


def test_set_episodes_keeps_the_new_index():
    s = _chain([5, 7])
    eps = EpisodeIndex(np.array([0, 3]), np.array([3, 12]))
    s.set_episodes(eps, 12)
    assert s.episodes is eps and s.num_frames == 12
    np.testing.assert_array_equal(s.valid_idx, [0, 1, 3, 4, 5, 6, 7, 8, 9, 10])


def test_gamma_zero_is_allowed_and_its_future_goal_is_the_next_frame():
    s = _chain([6, 9], gamma=0.0, p_current=0.0, p_future=1.0, p_random=0.0, seed=1)
    b = s.sample_indices(200)
    assert b.value_goal_idx.dtype == np.int64
    np.testing.assert_array_equal(b.value_goal_idx, b.idx + 1)
    np.testing.assert_array_equal(b.value_discounts, np.zeros(200, np.float32))


def test_every_transition_and_every_frame_can_be_drawn():
    # episodes of 3 and 2 frames: transitions start at 0, 1 and 3; frame 0 is a random goal too
    b = _chain([3, 2], p_current=0.0, p_future=0.0, p_random=1.0, seed=0).sample_indices(400)
    assert set(b.idx.tolist()) == {0, 1, 3}
    assert set(b.value_goal_idx.tolist()) == {0, 1, 2, 3, 4}
    assert ((b.value_goal_idx == 0) & (b.idx != 0)).any()  # frame 0 drawn as a random goal


def test_random_goals_and_planner_goals_are_drawn_per_sample():
    b = _chain([50, 50], p_current=0.0, p_future=0.0, p_random=1.0, seed=2).sample_indices(300)
    assert len(np.unique(b.value_goal_idx)) > 40  # one draw each, not one for the whole batch
    b = _chain([20], seed=2).sample_indices(400)
    for t in range(15):  # ~21 samples of each t: their planner goals spread over (t, 19]
        assert len(np.unique(b.planner_goal_idx[b.idx == t])) > 1, t


@pytest.mark.parametrize("n_step", [1, 3])
def test_batch_arrays_are_float32(n_step):
    b = _chain([8, 12], gamma=0.9, value_n_step=n_step, seed=4).sample_indices(64)
    for name in ("rewards", "masks", "value_discounts", "value_bounds"):
        assert getattr(b, name).dtype == np.float32, name


def test_a_two_step_value_target_bootstraps_two_frames_ahead():
    gamma = 0.9
    s = _chain([30], gamma=gamma, p_current=0.0, p_future=0.0, p_random=1.0, value_n_step=2, seed=5)
    b = s.sample_indices(500)
    ahead = b.value_goal_idx - b.idx
    m = np.where(ahead == 1, 1, np.minimum(2, 29 - b.idx))
    np.testing.assert_array_equal(b.value_next_idx, b.idx + m)
    far = (m == 2) & (ahead != 0)
    assert far.any()
    np.testing.assert_allclose(b.rewards[far], -(1 + gamma), rtol=1e-6)
    np.testing.assert_allclose(b.value_discounts[far], gamma**2, rtol=1e-6)
