"""Checks on vision_mscp/data/replay.py that the mutation run (scripts/mutation.sh replay) showed missing.

The buffers are a few frames of 2-vector states (or 2x2x3 uint8 frames) whose values say where they came from."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vision_mscp.data.replay import ReplayBuffer
from vision_mscp.errors import UserError


def _obs(*values, dtype=np.float32):
    """One observation per worker: worker i's is [values[i], values[i]]."""
    return np.array([[v, v] for v in values], dtype)


def _episodes(rb: ReplayBuffer, lengths, action=lambda e, t: 10 * e + t):
    """One worker: episodes of ``lengths`` frames; frame t of episode e holds 100 e + t."""
    rb.begin(_obs(0))
    for e, n in enumerate(lengths):
        for t in range(1, n):
            done = t == n - 1
            nxt = 100 * (e + 1) if done else 100 * e + t
            rb.add(np.array([action(e, t - 1)]), _obs(nxt), np.array([done]), _obs(100 * e + t) if done else None)


def _state_buffer(capacity=50, **kwargs):
    return ReplayBuffer(capacity, (2,), 1, obs_dtype=np.float32, **kwargs)


def test_the_default_seed_is_zero():
    a, b = _state_buffer(), _state_buffer(seed=0)
    for rb in (a, b):
        _episodes(rb, [4, 6, 5])
    np.testing.assert_array_equal(a.sample(32)[0].idx, b.sample(32)[0].idx)


def test_the_seed_sets_the_batches():
    a, b, c = _state_buffer(seed=5), _state_buffer(seed=5), _state_buffer(seed=6)
    for rb in (a, b, c):
        _episodes(rb, [4, 6, 5])
    ia, ib, ic = (rb.sample(32)[0].idx for rb in (a, b, c))
    np.testing.assert_array_equal(ia, ib)
    assert not np.array_equal(ia, ic)


def test_a_two_frame_capacity_holds_a_one_step_episode_and_its_action():
    rb = _state_buffer(capacity=2)
    _episodes(rb, [2], action=lambda e, t: 7)
    assert rb.num_frames == 2 and rb.can_sample
    np.testing.assert_array_equal(rb.actions_at(np.array([0, 1])), [7, -1])
    with pytest.raises(ValueError, match=r"^replay capacity must be >= 2 frames, got 1$"):
        _state_buffer(capacity=1)


def test_an_episode_of_exactly_the_capacity_fits_and_a_full_ring_evicts_nothing():
    rb = _state_buffer(capacity=4)
    _episodes(rb, [4])
    assert (rb.num_frames, rb.episodes_evicted) == (4, 0)
    rb = _state_buffer(capacity=6)
    _episodes(rb, [3, 3])
    assert (rb.num_frames, rb.num_episodes, rb.episodes_evicted) == (6, 2, 0)
    rb = ReplayBuffer(3, (2,), 1, obs_dtype=np.float32)
    rb.begin(_obs(0))
    with pytest.raises(UserError, match=r"an episode of 4 frames does not fit in online.replay_capacity=3; "
                                        r"raise the capacity or lower online.max_episode_steps$"):
        for t in range(3):
            rb.add(np.array([0]), _obs(t + 1), np.array([t == 2]), _obs(t + 1))


def test_continuous_actions_keep_their_values_and_the_last_frame_holds_zero():
    rb = ReplayBuffer(20, (2,), 1, obs_dtype=np.float32, action_shape=(2,), action_dtype=np.float32)
    _episodes(rb, [3], action=lambda e, t: [0.25 + t, -0.5])
    acts = rb.actions_at(np.arange(3))
    assert acts.dtype == np.float32
    np.testing.assert_array_equal(acts, [[0.25, -0.5], [1.25, -0.5], [0.0, 0.0]])


def test_counters_count_episodes_and_steps():
    rb = ReplayBuffer(50, (2,), 2, obs_dtype=np.float32)
    assert (rb.episodes_added, rb.transitions_added) == (0, 0)
    rb.begin(_obs(0, 0))
    for t in range(4):  # worker 0 ends an episode every 2 steps, worker 1 after 4
        done = np.array([t % 2 == 1, t == 3])
        rb.add(np.array([0, 0]), _obs(t + 1, t + 1), done, _obs(t + 1, t + 1))
    assert (rb.episodes_added, rb.transitions_added, rb.num_episodes) == (3, 8, 3)


def test_the_sampler_gets_the_buffers_relabelling_settings():
    rb = _state_buffer(gamma=0.5, p_current=0.1, p_future=0.6, p_random=0.3, value_n_step=3,
                       future_offset="truncated_geometric")
    _episodes(rb, [9, 9])
    s = rb.sampler
    assert (s.gamma, s.p_current, s.p_future, s.p_random) == (0.5, 0.1, 0.6, 0.3)
    assert (s.value_n_step, s.future_offset) == (3, "truncated_geometric")
    b, _ = rb.sample(256)
    assert (b.value_next_idx - b.idx).max() == 3
    assert set(np.unique(b.value_discounts).round(6)) <= {0.5, 0.25, 0.125}


def test_on_commit_receives_each_episodes_frames_and_actions_in_the_buffers_dtypes():
    seen = []
    rb = ReplayBuffer(30, (2, 2, 3), 1, obs_dtype=np.uint8, on_commit=lambda f, a: seen.append((f, a)))
    frame = lambda v: np.full((1, 2, 2, 3), v, np.uint8)  # noqa: E731
    rb.begin(frame(1))
    rb.add(np.array([3]), frame(2), np.array([False]))
    rb.add(np.array([4]), frame(9), np.array([True]), final_obs=[[[[3] * 3] * 2] * 2])  # a list, not an array
    assert len(seen) == 1
    frames, actions = seen[0]
    assert frames.dtype == np.uint8 and actions.dtype == np.int64
    np.testing.assert_array_equal(frames[:, 0, 0, 0], [1, 2, 3])
    np.testing.assert_array_equal(actions, [3, 4, -1])


def test_begin_for_some_workers_leaves_the_others_running():
    rb = ReplayBuffer(30, (2,), 2, obs_dtype=np.float32)
    rb.begin(_obs(0, 50))
    rb.add(np.array([0, 0]), _obs(1, 51), np.array([False, False]))
    rb.begin(_obs(-1, 60), envs=[1])  # worker 1 restarts at 60; worker 0 keeps 0, 1
    rb.add(np.array([0, 0]), _obs(2, 61), np.array([True, True]), final_obs=_obs(2, 61))
    frames = rb.frames_at(np.arange(rb.num_frames))[:, 0]
    np.testing.assert_array_equal(frames, [0, 1, 2, 60, 61])


def test_a_scalar_done_works_for_one_worker():
    rb = _state_buffer()
    rb.begin(_obs(0))
    rb.add(np.array(1), _obs(5), True, final_obs=_obs(1))
    assert rb.num_episodes == 1


def test_misuse_is_refused_with_its_message():
    rb = ReplayBuffer(30, (2,), 2, obs_dtype=np.float32)
    with pytest.raises(ValueError, match=r"^expected observations of shape \(2, 2\), got \(1, 2\)$"):
        rb.begin(_obs(0))
    with pytest.raises(RuntimeError, match=r"^worker 0: add\(\) before begin\(\)$"):
        rb.add(np.array([0, 0]), _obs(1, 1), np.array([False, False]))
    rb.begin(_obs(0, 0))
    with pytest.raises(ValueError, match=r"^final_obs is needed where an episode ended$"):
        rb.add(np.array([0, 0]), _obs(1, 1), np.array([True, False]))


@pytest.mark.parametrize("when", ["before begin", "right after begin"])
def test_a_buffer_with_nothing_staged_saves_and_loads(tmp_path, when):
    rb = ReplayBuffer(30, (2,), 2, obs_dtype=np.float32)
    if when == "right after begin":
        rb.begin(_obs(0, 1))
    rb.save(tmp_path / "r")
    loaded = ReplayBuffer.load(tmp_path / "r")
    assert loaded.staging_started == (when == "right after begin") and loaded.num_frames == 0


def test_load_gives_back_the_frames_actions_dtypes_settings_and_each_workers_staging(tmp_path):
    rb = ReplayBuffer(40, (2, 2, 3), 3, obs_dtype=np.uint8, action_shape=(2,), action_dtype=np.float32,
                      gamma=0.5, value_n_step=2, future_offset="truncated_geometric", seed=3)
    frame = lambda *v: np.stack([np.full((2, 2, 3), x, np.uint8) for x in v])  # noqa: E731
    rb.begin(frame(0, 100, 200))
    for t in range(1, 6):  # worker 0 ends at t = 3; workers 1 and 2 stay staged with 6 and 4 frames
        done = np.array([t == 3, False, False])
        rb.add(np.full((3, 2), t + 0.5), frame(t, 100 + t, 200 + t), done, frame(t, 0, 0))
        if t == 2:
            rb.begin(frame(0, 0, 250), envs=[2])
    rb.save(tmp_path / "r")
    loaded = ReplayBuffer.load(tmp_path / "r")
    assert loaded._obs.dtype == np.uint8 and loaded._actions.dtype == np.float32
    n = rb.num_frames
    np.testing.assert_array_equal(loaded.frames_at(np.arange(n)), rb.frames_at(np.arange(n)))
    np.testing.assert_array_equal(loaded.actions_at(np.arange(n)), rb.actions_at(np.arange(n)))
    s = loaded.sampler
    assert (s.gamma, s.value_n_step, s.future_offset) == (0.5, 2, "truncated_geometric")
    # the staged episodes commit with their own frames and actions
    for buf in (rb, loaded):
        buf.add(np.full((3, 2), 9.0), frame(7, 107, 207), np.array([True, True, True]), frame(6, 106, 206))
    m = rb.num_frames
    assert m == n + 7 + 5 + 4
    np.testing.assert_array_equal(loaded.frames_at(np.arange(m)), rb.frames_at(np.arange(m)))
    np.testing.assert_array_equal(loaded.actions_at(np.arange(m)), rb.actions_at(np.arange(m)))


def test_a_worker_staged_at_its_first_frame_does_not_shift_the_next_workers_actions(tmp_path):
    """Worker 0 has just restarted (one staged frame, no action) when the buffer is saved; worker 1's
    staged actions must still load as its own."""
    rb = ReplayBuffer(30, (2,), 2, obs_dtype=np.float32)
    rb.begin(_obs(0, 100))
    rb.add(np.array([1, 11]), _obs(1, 101), np.array([False, False]))
    rb.add(np.array([2, 12]), _obs(50, 102), np.array([True, False]), _obs(2, 0))  # worker 0 restarts at 50
    rb.save(tmp_path / "r")
    loaded = ReplayBuffer.load(tmp_path / "r")
    for buf in (rb, loaded):
        buf.add(np.array([3, 13]), _obs(0, 0), np.array([True, True]), _obs(51, 103))
    m = rb.num_frames
    assert m == 3 + 2 + 4
    np.testing.assert_array_equal(loaded.actions_at(np.arange(m)), rb.actions_at(np.arange(m)))
    np.testing.assert_array_equal(loaded.actions_at(np.arange(m)), [1, 2, -1, 3, -1, 11, 12, 13, -1])
    np.testing.assert_array_equal(loaded.frames_at(np.arange(m)), rb.frames_at(np.arange(m)))


def _saved(tmp_path, capacity=10, lengths=(3, 4)):
    rb = _state_buffer(capacity=capacity)
    _episodes(rb, lengths)
    rb.save(tmp_path / "r")
    return tmp_path / "r"


def test_a_full_ring_loads(tmp_path):
    d = _saved(tmp_path, capacity=7)
    loaded = ReplayBuffer.load(d)
    assert loaded.num_frames == 7
    np.testing.assert_array_equal(loaded.frames_at(np.arange(7))[:, 0], [0, 1, 2, 100, 101, 102, 103])


def test_load_refuses_disagreeing_arrays_with_their_sizes(tmp_path):
    d = _saved(tmp_path)
    np.save(d / "lengths.npy", np.array([3, 5]))
    with pytest.raises(UserError, match=r"replay arrays disagree \(frames 7, episodes sum 8\)$"):
        ReplayBuffer.load(d)
    d = _saved(tmp_path / "b")
    meta = json.loads((d / "replay.json").read_text())
    meta["capacity"] = 5
    (d / "replay.json").write_text(json.dumps(meta))
    with pytest.raises(UserError, match=r"replay arrays disagree \(frames 7, episodes sum 7\)$"):
        ReplayBuffer.load(d)


def test_load_refuses_an_unknown_format_and_a_missing_file_naming_them(tmp_path):
    d = _saved(tmp_path)
    meta = json.loads((d / "replay.json").read_text())
    meta["format"] = 99
    (d / "replay.json").write_text(json.dumps(meta))
    with pytest.raises(UserError, match=r"r: unknown replay format 99$"):
        ReplayBuffer.load(d)
    (d / "obs.npy").unlink()
    with pytest.raises(UserError, match=r"r: not a complete replay buffer \(.*obs\.npy.*\); resume without it$"):
        ReplayBuffer.load(d)
