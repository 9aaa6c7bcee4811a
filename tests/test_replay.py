"""The online replay buffer: whole contiguous episodes, FIFO eviction, GoalSampler relabelling, save/load."""

from __future__ import annotations

import numpy as np
import pytest

from vision_mscp.data.replay import ReplayBuffer
from vision_mscp.errors import UserError


class FakeWorkers:
    """``n`` workers whose observations encode (worker, episode, t) and whose actions encode the same.

    Episode lengths are random, so workers end their episodes at different steps (interleaving).
    """

    def __init__(self, n: int, seed: int = 0, min_len: int = 2, max_len: int = 9):
        self.n, self.rng = n, np.random.default_rng(seed)
        self.min_len, self.max_len = min_len, max_len
        self.episode = np.arange(n) * 1000  # unique episode ids per worker
        self.t = np.zeros(n, np.int64)
        self.limit = self.rng.integers(min_len, max_len, size=n)
        self.finished: list[tuple[int, int]] = []  # (episode id, number of frames)

    def obs(self) -> np.ndarray:
        return np.stack([np.arange(self.n), self.episode, self.t, np.zeros(self.n)], axis=1).astype(np.float32)

    def step(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        actions = self.episode * 100 + self.t  # action taken at (episode, t)
        self.t += 1
        done = self.t >= self.limit
        final = self.obs()
        for i in np.flatnonzero(done):
            self.finished.append((int(self.episode[i]), int(self.t[i]) + 1))
            self.episode[i] += 1
            self.t[i] = 0
            self.limit[i] = self.rng.integers(self.min_len, self.max_len)
        return actions, self.obs(), done, final


def fill(rb: ReplayBuffer, workers: FakeWorkers, steps: int) -> None:
    for _ in range(steps):
        rb.add(*workers.step())


def make(capacity: int = 500, n: int = 3, seed: int = 0) -> tuple[ReplayBuffer, FakeWorkers]:
    rb = ReplayBuffer(capacity, obs_shape=(4,), num_envs=n, obs_dtype=np.float32, seed=seed)
    w = FakeWorkers(n, seed=seed)
    rb.begin(w.obs())
    return rb, w


def test_episodes_are_committed_whole_and_contiguous():
    rb, w = make()
    fill(rb, w, 40)
    assert rb.num_episodes == len(w.finished) > 5
    frames = rb.frames_at(np.arange(rb.num_frames))
    ep = rb.episode_index()
    for (eid, length), start, stop in zip(w.finished, ep.starts, ep.stops, strict=True):
        block = frames[start:stop]
        assert stop - start == length
        assert (block[:, 1] == eid).all(), "an episode's frames are not contiguous"
        np.testing.assert_array_equal(block[:, 2], np.arange(length))  # t = 0 .. T, final frame included
        acts = rb.actions_at(np.arange(start, stop))
        np.testing.assert_array_equal(acts[:-1], eid * 100 + np.arange(length - 1))
        assert acts[-1] == -1  # no action at the last frame


def test_sampled_transitions_never_cross_episodes_and_actions_align():
    rb, w = make()
    fill(rb, w, 60)
    batch, actions = rb.sample(512, ks=(1, 3))
    s, s1 = batch.observations, batch.next_observations
    assert (s[:, 1] == s1[:, 1]).all() and (s1[:, 2] == s[:, 2] + 1).all()  # same episode, t -> t+1
    np.testing.assert_array_equal(actions, s[:, 1] * 100 + s[:, 2])  # the action taken at s_t
    for k, target in batch.targets.items():
        assert (target[:, 1] == s[:, 1]).all()
        assert ((target[:, 2] - s[:, 2] <= k) & (target[:, 2] > s[:, 2])).all()
    g = batch.planner_goals
    assert (g[:, 1] == s[:, 1]).all() and (g[:, 2] > s[:, 2]).all()  # planner goal in the episode's future
    # goal relabelling as on the offline data: reward 0 and mask 0 exactly when the goal is s_t itself
    same = batch.value_goal_idx == batch.idx
    np.testing.assert_array_equal(batch.rewards, np.where(same, 0.0, -1.0))
    np.testing.assert_array_equal(batch.masks, np.where(same, 0.0, 1.0))
    assert 0.1 < same.mean() < 0.35  # p_current = 0.2


def test_running_episodes_are_not_sampled_before_they_end():
    rb, w = make(n=2)
    assert not rb.can_sample
    with pytest.raises(RuntimeError, match="no finished episode with a transition yet"):
        rb.sample(4)
    while not rb.can_sample:
        rb.add(*w.step())
    batch, _ = rb.sample(256)
    finished = {eid for eid, _ in w.finished}
    assert set(np.unique(batch.observations[:, 1]).astype(int)) <= finished


def test_fifo_eviction_drops_whole_oldest_episodes():
    rb, w = make(capacity=40, n=3)
    fill(rb, w, 200)
    assert rb.num_frames <= 40 and rb.episodes_evicted > 10
    kept = w.finished[rb.episodes_evicted :]
    assert rb.num_episodes == len(kept)
    frames = rb.frames_at(np.arange(rb.num_frames))
    ep = rb.episode_index()
    for (eid, length), start, stop in zip(kept, ep.starts, ep.stops, strict=True):
        assert stop - start == length and (frames[start:stop, 1] == eid).all()
        np.testing.assert_array_equal(frames[start:stop, 2], np.arange(length))
    # the ring wrapped around, and batches still come from whole episodes
    batch, actions = rb.sample(256, ks=(1,))
    np.testing.assert_array_equal(actions, batch.observations[:, 1] * 100 + batch.observations[:, 2])


def test_an_episode_longer_than_the_capacity_is_a_user_error():
    rb = ReplayBuffer(4, obs_shape=(4,), num_envs=1, obs_dtype=np.float32)
    w = FakeWorkers(1, min_len=6, max_len=7)
    rb.begin(w.obs())
    with pytest.raises(UserError, match="replay_capacity"):
        fill(rb, w, 6)


def test_save_and_load_continue_exactly(tmp_path):
    rb, w = make(capacity=60, n=3, seed=3)
    fill(rb, w, 50)  # wrapped ring, partly staged episodes
    rb.sample(16)  # the sampler's RNG has moved
    rb.save(tmp_path / "replay")
    loaded = ReplayBuffer.load(tmp_path / "replay")
    w_state = (w.episode.copy(), w.t.copy(), w.limit.copy(), w.rng.bit_generator.state, list(w.finished))
    fill(rb, w, 30)
    a, a_act = rb.sample(64, ks=(1, 2))
    w.episode, w.t, w.limit, w.finished = w_state[0], w_state[1], w_state[2], w_state[4]
    w.rng.bit_generator.state = w_state[3]
    fill(loaded, w, 30)  # staged episodes continue where they were
    b, b_act = loaded.sample(64, ks=(1, 2))
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.targets[2], b.targets[2])
    np.testing.assert_array_equal(a_act, b_act)
    assert (rb.num_frames, rb.num_episodes, rb.episodes_evicted) == (
        loaded.num_frames, loaded.num_episodes, loaded.episodes_evicted)


def test_uint8_frames_keep_their_dtype_and_pixels():
    rb = ReplayBuffer(100, obs_shape=(8, 8, 3), num_envs=2, obs_dtype=np.uint8)
    rng = np.random.default_rng(0)
    first = rng.integers(0, 256, (2, 8, 8, 3), dtype=np.uint8)
    rb.begin(first)
    frames = [first]
    for t in range(5):
        nxt = rng.integers(0, 256, (2, 8, 8, 3), dtype=np.uint8)
        done = np.array([t == 4, t == 4])
        rb.add(np.array([1, 2]), nxt, done, final_obs=nxt if t == 4 else None)
        frames.append(nxt)
    assert rb._obs.dtype == np.uint8 and rb.num_episodes == 2
    stored = rb.frames_at(np.arange(6))
    np.testing.assert_array_equal(stored, np.stack([f[0] for f in frames]))  # worker 0's episode, in order
