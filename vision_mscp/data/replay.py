"""The online replay buffer: whole episodes of frames (uint8) and actions, sampled by :class:`GoalSampler`.

One sampler serves offline data and replay: the buffer shows the sampler a
*logical* array of its committed frames, oldest first, and the episode boundaries in that order,
so goal relabelling (value goals, planner goals, k-step targets) works exactly as on a dataset and
never crosses an episode boundary.

Layout:

* a ring of ``capacity`` observations (uint8 frames, or float32 state vectors) and the actions
  aligned with them: ``actions[t]`` is the action taken at frame ``t``; the last frame of an episode
  holds ``fill_action`` (-1 for discrete actions, 0 for continuous ones), as data-tools collect does;
* per-worker *staging*: the running episode of each of the ``num_envs`` workers is kept aside and
  copied into the ring, contiguously, when the episode ends; so a sampled transition is always
  from a finished episode, and no episode is ever split;
* FIFO eviction of whole oldest episodes when a new one does not fit.

``save(dir)`` writes everything (ring in logical order, staging, counters, the sampler's RNG) into
a directory that appears atomically; ``ReplayBuffer.load(dir)`` gives back a buffer that samples
the same batches as the saved one would have.

    rb = ReplayBuffer(capacity, obs_shape=(64, 64, 3), num_envs=8, action_shape=(), action_dtype=np.int64)
    rb.begin(first_obs)                                    # after env.reset()
    rb.add(actions, next_obs, done, final_obs)             # after every vector-env step (same-step autoreset)
    batch, actions = rb.sample(256, ks=(1, 3))             # GoalBatch + actions[batch.idx]
"""

from __future__ import annotations

import json
import os
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vision_mscp.atomic import make_temp_dir_beside, replace_dir
from vision_mscp.config import AgentConfig, DataConfig
from vision_mscp.data.dataset import EpisodeIndex
from vision_mscp.data.sampler import GoalBatch, GoalSampler
from vision_mscp.errors import UserError

META_FILE = "replay.json"
_FORMAT = 1


class _LogicalFrames:
    """The committed frames of a :class:`ReplayBuffer` as an array, oldest first (fancy indexing only)."""

    def __init__(self, buffer: ReplayBuffer):
        self._buffer = buffer

    def __len__(self) -> int:
        return self._buffer.num_frames

    def __getitem__(self, idx: np.ndarray) -> np.ndarray:
        return self._buffer._obs[self._buffer._physical(np.asarray(idx))]


class ReplayBuffer:
    """Episodes of observations and actions in a ring of ``capacity`` frames, relabelled by GoalSampler.

    Args:
        capacity: frames the ring holds (Table 6: 300K); at least one whole episode.
        obs_shape: one observation's shape ((H, W, C) frames or (D,) states).
        num_envs: number of workers whose running episodes are staged.
        obs_dtype: uint8 for frames, float32 for states.
        action_shape: () for discrete actions, (A,) for continuous ones.
        action_dtype: int64 / float32.
        gamma, p_current, p_future, p_random: the sampler's goal mixture (as the offline data).
        value_n_step: the sampler's n-step value targets (``agent.value_n_step``).
        future_offset: the sampler's law of future-goal offsets (``data.future_offset``).
        seed: seed of the sampler's generator.
        on_commit: called with (frames (n, ...), actions (n, ...)) of every episode as it is committed
            (``actions[n - 1]`` is the fill action); the frozen-trunk online mode caches latents there.
    """

    def __init__(
        self,
        capacity: int,
        obs_shape: Sequence[int],
        num_envs: int,
        obs_dtype: Any = np.uint8,
        action_shape: Sequence[int] = (),
        action_dtype: Any = np.int64,
        gamma: float = AgentConfig.discount,
        p_current: float = DataConfig.p_current,
        p_future: float = DataConfig.p_future,
        p_random: float = DataConfig.p_random,
        seed: int | None = 0,
        value_n_step: int = AgentConfig.value_n_step,
        future_offset: str = DataConfig.future_offset,
        on_commit: Callable[[np.ndarray, np.ndarray], None] | None = None,
    ):
        if capacity < 2:
            raise ValueError(f"replay capacity must be >= 2 frames, got {capacity}")
        self.capacity = int(capacity)
        self.obs_shape = tuple(int(d) for d in obs_shape)
        self.obs_dtype = np.dtype(obs_dtype)
        self.action_shape = tuple(int(d) for d in action_shape)
        self.action_dtype = np.dtype(action_dtype)
        self.fill_action = -1 if self.action_dtype.kind in "iu" else 0
        self.num_envs = int(num_envs)
        self._obs = np.zeros((self.capacity, *self.obs_shape), dtype=self.obs_dtype)
        self._actions = np.full((self.capacity, *self.action_shape), self.fill_action, dtype=self.action_dtype)
        self._head = 0  # physical index of the oldest committed frame
        self._size = 0  # committed frames
        self._lengths: deque[int] = deque()  # committed episode lengths, oldest first
        self._staged_obs: list[list[np.ndarray]] = [[] for _ in range(self.num_envs)]
        self._staged_actions: list[list[np.ndarray]] = [[] for _ in range(self.num_envs)]
        self.episodes_added = 0
        self.episodes_evicted = 0
        self.transitions_added = 0  # env steps recorded (staged or committed)
        self._sampler_kwargs = dict(gamma=gamma, p_current=p_current, p_future=p_future, p_random=p_random,
                                    value_n_step=value_n_step, future_offset=future_offset)
        self._rng = np.random.default_rng(seed)  # the sampler's generator, made before the sampler
        self._sampler: GoalSampler | None = None
        self._dirty = True
        self._view = _LogicalFrames(self)
        self.on_commit = on_commit

    # ------------------------------------------------------------------ sizes

    @property
    def num_frames(self) -> int:
        """Committed frames (what the sampler sees)."""
        return self._size

    @property
    def num_episodes(self) -> int:
        """Committed episodes."""
        return len(self._lengths)

    @property
    def num_transitions(self) -> int:
        """Committed transitions (frames with a successor in their episode)."""
        return self._size - len(self._lengths)

    @property
    def can_sample(self) -> bool:
        """True once a committed episode has a transition."""
        return self.num_transitions > 0

    @property
    def staging_started(self) -> bool:
        """True once :meth:`begin` has given every worker a first observation."""
        return all(len(s) > 0 for s in self._staged_obs)

    def episode_index(self) -> EpisodeIndex:
        """Boundaries of the committed episodes in logical order (tiling [0, num_frames))."""
        lengths = np.fromiter(self._lengths, dtype=np.int64, count=len(self._lengths))
        stops = np.cumsum(lengths)
        return EpisodeIndex(stops - lengths, stops)

    def _physical(self, idx: np.ndarray) -> np.ndarray:
        return (self._head + idx) % self.capacity

    # ------------------------------------------------------------------ insertion

    def begin(self, obs: np.ndarray, envs: Sequence[int] | None = None) -> None:
        """Start staging a new episode at ``obs[i]`` for every worker i (or those in ``envs``)."""
        obs = self._check_obs(obs)
        for i in range(self.num_envs) if envs is None else envs:
            self._staged_obs[i] = [obs[i].copy()]
            self._staged_actions[i] = []

    def add(self, actions: np.ndarray, next_obs: np.ndarray, done: np.ndarray,
            final_obs: np.ndarray | None = None) -> None:
        """Record one step of every worker (a vector env with same-step autoreset).

        ``next_obs[i]`` is the observation after the step, or the new episode's first one where
        ``done[i]``; then ``final_obs[i]`` is the ended episode's last observation. An ended
        episode is committed to the ring and worker i starts staging at ``next_obs[i]``.
        """
        actions = np.asarray(actions, dtype=self.action_dtype).reshape(self.num_envs, *self.action_shape)
        next_obs = self._check_obs(next_obs)
        done = np.asarray(done, dtype=bool).reshape(self.num_envs)
        if done.any() and final_obs is None:
            raise ValueError("final_obs is needed where an episode ended")
        for i in range(self.num_envs):
            if not self._staged_obs[i]:
                raise RuntimeError(f"worker {i}: add() before begin()")
            self._staged_actions[i].append(actions[i].copy())
            if done[i]:
                self._staged_obs[i].append(np.asarray(final_obs[i], dtype=self.obs_dtype).copy())
                self._commit(i)
                self._staged_obs[i] = [next_obs[i].copy()]
                self._staged_actions[i] = []
            else:
                self._staged_obs[i].append(next_obs[i].copy())
        self.transitions_added += self.num_envs

    def _check_obs(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs)
        if obs.shape != (self.num_envs, *self.obs_shape):
            raise ValueError(f"expected observations of shape {(self.num_envs, *self.obs_shape)}, got {obs.shape}")
        return obs.astype(self.obs_dtype, copy=False)

    def _commit(self, i: int) -> None:
        frames = np.stack(self._staged_obs[i])
        n = len(frames)
        if n > self.capacity:
            raise UserError(
                f"replay: an episode of {n} frames does not fit in online.replay_capacity={self.capacity}; "
                "raise the capacity or lower online.max_episode_steps"
            )
        actions = np.full((n, *self.action_shape), self.fill_action, dtype=self.action_dtype)
        if n > 1:
            actions[:-1] = np.stack(self._staged_actions[i])
        while self._size + n > self.capacity:  # FIFO: evict whole oldest episodes
            old = self._lengths.popleft()
            self._head = (self._head + old) % self.capacity
            self._size -= old
            self.episodes_evicted += 1
        where = self._physical(np.arange(self._size, self._size + n))
        self._obs[where] = frames
        self._actions[where] = actions
        self._size += n
        self._lengths.append(n)
        self.episodes_added += 1
        self._dirty = True
        if self.on_commit is not None:
            self.on_commit(frames, actions)

    # ------------------------------------------------------------------ sampling

    @property
    def sampler(self) -> GoalSampler:
        """The GoalSampler over the committed episodes (re-indexed after new commits)."""
        if not self.can_sample:
            raise RuntimeError("the replay buffer has no finished episode with a transition yet")
        if self._sampler is None:
            self._sampler = GoalSampler(self._view, self.episode_index(), seed=None, **self._sampler_kwargs)
            self._sampler.rng = self._rng
        elif self._dirty:
            self._sampler.set_episodes(self.episode_index(), self._size)
        self._dirty = False
        return self._sampler

    def sample(self, batch_size: int, ks: Sequence[int] = (1,)) -> tuple[GoalBatch, np.ndarray]:
        """A goal-relabelled batch (indices are logical) and the actions taken at ``batch.idx``."""
        batch = self.sampler.sample(batch_size, ks=ks)
        return batch, self.actions_at(batch.idx)

    def actions_at(self, idx: np.ndarray) -> np.ndarray:
        """Actions at logical frame indices."""
        return self._actions[self._physical(np.asarray(idx))]

    def frames_at(self, idx: np.ndarray) -> np.ndarray:
        """Observations at logical frame indices."""
        return self._view[idx]

    @property
    def rng(self) -> np.random.Generator:
        """The sampler's generator (its state is saved with the buffer)."""
        return self._rng

    # ------------------------------------------------------------------ persistence

    def save(self, directory: str | os.PathLike) -> None:
        """Write the buffer into ``directory`` atomically (replacing what is there)."""
        directory = Path(directory)
        tmp = make_temp_dir_beside(directory)
        logical = np.arange(self._size)
        np.save(tmp / "obs.npy", self._obs[self._physical(logical)])
        np.save(tmp / "actions.npy", self._actions[self._physical(logical)])
        np.save(tmp / "lengths.npy", np.fromiter(self._lengths, dtype=np.int64, count=len(self._lengths)))
        staged_n = np.array([len(s) for s in self._staged_obs], dtype=np.int64)
        staged_obs = [np.stack(s) for s in self._staged_obs if s]
        staged_act = [np.stack(a) for a in self._staged_actions if a]
        np.save(tmp / "staged_counts.npy", staged_n)
        np.save(tmp / "staged_obs.npy", np.concatenate(staged_obs) if staged_obs
                else np.zeros((0, *self.obs_shape), self.obs_dtype))
        np.save(tmp / "staged_actions.npy", np.concatenate(staged_act) if staged_act
                else np.zeros((0, *self.action_shape), self.action_dtype))
        meta = {
            "format": _FORMAT,
            "capacity": self.capacity,
            "obs_shape": list(self.obs_shape),
            "obs_dtype": self.obs_dtype.str,
            "action_shape": list(self.action_shape),
            "action_dtype": self.action_dtype.str,
            "num_envs": self.num_envs,
            "sampler_kwargs": self._sampler_kwargs,
            "episodes_added": self.episodes_added,
            "episodes_evicted": self.episodes_evicted,
            "transitions_added": self.transitions_added,
            "rng_state": self._rng.bit_generator.state,
        }
        (tmp / META_FILE).write_text(json.dumps(meta))
        replace_dir(tmp, directory)

    @classmethod
    def load(cls, directory: str | os.PathLike) -> ReplayBuffer:
        """The buffer :meth:`save` wrote (UserError when the directory is not a complete replay)."""
        directory = Path(directory)
        try:
            meta = json.loads((directory / META_FILE).read_text())
            obs = np.load(directory / "obs.npy")
            actions = np.load(directory / "actions.npy")
            lengths = np.load(directory / "lengths.npy")
            staged_n = np.load(directory / "staged_counts.npy")
            staged_obs = np.load(directory / "staged_obs.npy")
            staged_act = np.load(directory / "staged_actions.npy")
        except (OSError, ValueError, json.JSONDecodeError) as exc:
            raise UserError(f"{directory}: not a complete replay buffer ({exc}); resume without it") from None
        if meta.get("format") != _FORMAT:
            raise UserError(f"{directory}: unknown replay format {meta.get('format')!r}")
        rb = cls(meta["capacity"], meta["obs_shape"], meta["num_envs"], np.dtype(meta["obs_dtype"]),
                 meta["action_shape"], np.dtype(meta["action_dtype"]), seed=None, **meta["sampler_kwargs"])
        n = len(obs)
        if int(lengths.sum()) != n or len(actions) != n or n > rb.capacity:
            raise UserError(f"{directory}: replay arrays disagree (frames {n}, episodes sum {int(lengths.sum())})")
        rb._obs[:n] = obs
        rb._actions[:n] = actions
        rb._head, rb._size = 0, n
        rb._lengths = deque(int(x) for x in lengths)
        o = a = 0
        for i, k in enumerate(staged_n.tolist()):
            rb._staged_obs[i] = [staged_obs[j] for j in range(o, o + k)]
            rb._staged_actions[i] = [staged_act[j] for j in range(a, a + max(k - 1, 0))]
            o, a = o + k, a + max(k - 1, 0)
        rb.episodes_added = int(meta["episodes_added"])
        rb.episodes_evicted = int(meta["episodes_evicted"])
        rb.transitions_added = int(meta["transitions_added"])
        rb._rng.bit_generator.state = meta["rng_state"]
        return rb
