"""Vector envs for the online loop and evaluation, behind one small array interface.

:class:`VectorRollout` hides the difference between the batched NumPy maze
(:class:`~vision_mscp.envs.procgen_vector.ProcgenMazeVectorEnv`) and gymnasium vector envs of the
MuJoCo mazes: ``reset()`` gives (obs, goal) arrays, ``step(actions)`` a :class:`StepResult` with
same-step autoreset (the ended episode's last observation in ``final_obs``). The observation key
follows the agent: frames ("image") or state vectors ("state").
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode

from vision_mscp.config import RunConfig
from vision_mscp.envs import mujoco_observation_kwargs
from vision_mscp.errors import UserError


def is_procgen_maze(env_id: str) -> bool:
    """True for the goal-conditioned Procgen-style maze id."""
    return "ProcgenMaze" in env_id


def make_mujoco_env(env_id: str, kwargs: dict[str, Any]) -> gym.Env:
    import vision_mscp.envs  # noqa: F401  (registers the ids, also in a fresh worker process)

    return gym.make(env_id, **kwargs)


def random_actions(space: Any, rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` uniformly random actions of a Discrete or Box space."""
    if hasattr(space, "n"):
        return rng.integers(0, int(space.n), size=n)
    return rng.uniform(space.low, space.high, size=(n, *space.shape)).astype(np.float32)


def mujoco_kwargs(cfg: RunConfig, obs_shape: tuple[int, ...], **extra: Any) -> dict[str, Any]:
    """gym.make kwargs of a MuJoCo maze for an agent of ``obs_shape`` (state vectors or frames)."""
    kw = mujoco_observation_kwargs(obs_shape)
    if cfg.online.max_episode_steps:
        kw["max_episode_steps"] = int(cfg.online.max_episode_steps)
    kw.update(extra)
    return kw


def maze_kwargs(cfg: RunConfig, obs_shape: tuple[int, ...]) -> dict[str, Any]:
    """ProcgenMazeVectorEnv kwargs of the online config for an agent of ``obs_shape``."""
    o = cfg.online
    if len(obs_shape) != 3 or obs_shape[0] != obs_shape[1]:
        raise UserError(f"online.env_id {o.env_id}: the maze renders square frames, the agent sees {obs_shape}")
    return {
        "num_levels": o.num_levels,
        "start_level": o.start_level,
        "distribution_mode": o.distribution_mode,
        "frame_size": int(obs_shape[0]),
        "action_space_kind": o.action_space_kind,
        "max_episode_steps": o.max_episode_steps or 500,
        "goal_mode": o.goal_mode,
    }


@dataclass
class StepResult:
    """One step of every worker. ``obs``/``goal`` already belong to the new episode where ``done``."""

    obs: np.ndarray
    goal: np.ndarray
    done: np.ndarray
    success: np.ndarray
    final_obs: np.ndarray | None
    lengths: np.ndarray
    """Length of the episode that just ended (valid where ``done``)."""


def _final_obs_array(info: dict[str, Any], key: str, done: np.ndarray, like: np.ndarray) -> np.ndarray:
    """The ended episodes' last observations from a gymnasium same-step info (dict or object array)."""
    final = info.get("final_obs")
    out = like.copy()
    if final is None:
        raise RuntimeError("a vector env ended an episode without info['final_obs']")
    for i in np.flatnonzero(done).tolist():
        out[i] = final[key][i] if isinstance(final, dict) else final[i][key]
    return out


class VectorRollout:
    """``num_envs`` workers of the online env (same-step autoreset) as plain arrays.

    Args:
        cfg: the run's config (the ``online`` section picks the env and its options).
        obs_shape: the agent's observation shape (frames (S, S, 3) or a state vector (D,)).
        num_envs: workers.
    """

    def __init__(self, cfg: RunConfig, obs_shape: tuple[int, ...], num_envs: int):
        self.cfg = cfg
        self.env_id = cfg.online.env_id
        self.num_envs = int(num_envs)
        self.obs_key = "state" if len(obs_shape) == 1 else "image"
        self.is_maze = is_procgen_maze(self.env_id)
        if self.is_maze:
            from vision_mscp.envs.procgen_vector import ProcgenMazeVectorEnv

            self.env: Any = ProcgenMazeVectorEnv(self.num_envs, autoreset_mode=AutoresetMode.SAME_STEP,
                                                 **maze_kwargs(cfg, obs_shape))
        else:
            import vision_mscp.envs  # noqa: F401

            if self.env_id not in gym.envs.registration.registry:
                raise UserError(f"online.env_id {self.env_id}: unknown environment id")
            fn = functools.partial(make_mujoco_env, self.env_id, mujoco_kwargs(cfg, obs_shape))
            mode = cfg.online.vector_env
            if mode == "auto":
                mode = "sync" if self.obs_key == "state" else "async"
            if mode == "sync":
                self.env = gym.vector.SyncVectorEnv([fn] * self.num_envs, autoreset_mode=AutoresetMode.SAME_STEP)
            else:
                self.env = gym.vector.AsyncVectorEnv([fn] * self.num_envs, context="forkserver",
                                                     autoreset_mode=AutoresetMode.SAME_STEP)
        self.single_action_space = self.env.single_action_space
        self._lengths = np.zeros(self.num_envs, dtype=np.int64)
        self._obs: np.ndarray | None = None
        self._goal: np.ndarray | None = None

    def reset(self, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Start every worker's first episode (worker i seeded with ``seed + i``)."""
        obs, _ = self.env.reset(seed=int(seed))
        self._lengths[:] = 0
        self._obs, self._goal = np.asarray(obs[self.obs_key]), np.asarray(obs["goal"])
        return self._obs, self._goal

    @property
    def current(self) -> tuple[np.ndarray, np.ndarray]:
        """The latest (obs, goal) arrays."""
        if self._obs is None or self._goal is None:
            raise RuntimeError("reset() first")
        return self._obs, self._goal

    def step(self, actions: np.ndarray) -> StepResult:
        obs, _, terminated, truncated, info = self.env.step(actions)
        terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
        done = terminated | truncated
        self._lengths += 1
        lengths = self._lengths.copy()
        self._lengths[done] = 0
        o, g = np.asarray(obs[self.obs_key]), np.asarray(obs["goal"])
        final = _final_obs_array(info, self.obs_key, done, o) if done.any() else None
        self._obs, self._goal = o, g
        return StepResult(o, g, done, terminated, final, lengths)

    def get_state(self) -> dict[str, Any] | None:
        """The whole env state for an exact resume, as plain data (the maze), or None where it cannot be
        saved (MuJoCo): the maze's :meth:`~vision_mscp.envs.procgen_vector.ProcgenMazeVectorEnv.get_state`,
        the running episodes' lengths and the latest observation and goal frames (uint8 tensors)."""
        if not self.is_maze:
            return None
        return {
            "env": self.env.get_state(),
            "lengths": [int(x) for x in self._lengths],
            "obs": None if self._obs is None else torch.from_numpy(np.ascontiguousarray(self._obs).copy()),
            "goal": None if self._goal is None else torch.from_numpy(np.ascontiguousarray(self._goal).copy()),
        }

    def set_state(self, state: dict[str, Any], source: str | os.PathLike = "checkpoint") -> None:
        """Restore what :meth:`get_state` returned; ``source`` names the file in a one-line error."""
        if isinstance(state, bytes | bytearray):
            raise UserError(f"{source}: its env state was written by an earlier vision-mscp as a pickle, which is never "
                            "loaded (it could run code); start the online run again in a new --out")
        if not self.is_maze:
            raise UserError(f"{source}: holds a maze env state, but online.env_id is {self.env_id}")
        try:
            self.env.set_state(state["env"])
            lengths = np.asarray(state["lengths"], dtype=np.int64)
            obs = None if state["obs"] is None else state["obs"].numpy().copy()
            goal = None if state["goal"] is None else state["goal"].numpy().copy()
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise UserError(f"{source}: the saved env state does not fit this run ({exc}); resume with the config "
                            "the run was made with") from None
        if lengths.shape != (self.num_envs,):
            raise UserError(f"{source}: the saved env state has {lengths.size} workers, the config {self.num_envs}")
        self._lengths, self._obs, self._goal = lengths, obs, goal

    def close(self) -> None:
        self.env.close()


def single_action_space(cfg: RunConfig, obs_shape: tuple[int, ...]) -> gym.Space:
    """One worker's action space of the online env (without stepping it)."""
    if is_procgen_maze(cfg.online.env_id):
        from gymnasium import spaces

        from vision_mscp.envs.maze_core import action_deltas

        return spaces.Discrete(len(action_deltas(cfg.online.action_space_kind)))
    env = make_mujoco_env(cfg.online.env_id, mujoco_kwargs(cfg, obs_shape))
    try:
        return env.action_space
    finally:
        env.close()


def probe_state_shape(cfg: RunConfig) -> tuple[int, ...]:
    """The state-vector shape of a MuJoCo maze (for an agent built without a dataset or a model)."""
    env = make_mujoco_env(cfg.online.env_id, {"obs_type": "state"})
    try:
        return tuple(env.observation_space["state"].shape)
    finally:
        env.close()
