"""The batched goal-conditioned Procgen-style maze: :class:`ProcgenMazeVectorEnv` (``gym.make_vec``
of ``vision_mscp/ProcgenMaze-v0``), ``num_envs`` mazes stepped together in NumPy with autoreset and
a plain-data :meth:`~ProcgenMazeVectorEnv.get_state` / :meth:`~ProcgenMazeVectorEnv.set_state`,
and the RNG-state helpers that state uses.

Observations, rewards, levels and goals follow :mod:`vision_mscp.envs.procgen_maze` (whose episode
sampler and option checks it shares); the class is also importable from there.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from vision_mscp.envs.maze_core import WORLD_DIM, MazeLevel, action_deltas, generate_level, get_renderer
from vision_mscp.envs.procgen_maze import SUCCESS_REWARD, _check_options, _EpisodeSampler, _frame_space

__all__ = ["ProcgenMazeVectorEnv"]

_BIT_GENERATORS = {"PCG64": np.random.PCG64, "PCG64DXSM": np.random.PCG64DXSM, "MT19937": np.random.MT19937,
                   "Philox": np.random.Philox, "SFC64": np.random.SFC64}


def _plain_bit_generator_state(rng: np.random.Generator) -> dict[str, Any]:
    """A Generator's bit-generator state with NumPy arrays (MT19937's key, Philox's counter) as lists."""

    def plain(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, np.ndarray):
            return {"array": v.tolist(), "dtype": v.dtype.str}
        return v.item() if isinstance(v, np.generic) else v

    return plain(rng.bit_generator.state)


def _generator_from_plain(state: dict[str, Any]) -> np.random.Generator:
    """The Generator :func:`_plain_bit_generator_state` describes."""

    def arrays(v: Any) -> Any:
        if isinstance(v, dict):
            if set(v) == {"array", "dtype"}:
                return np.asarray(v["array"], dtype=np.dtype(v["dtype"]))
            return {k: arrays(x) for k, x in v.items()}
        return v

    name = state.get("bit_generator")
    if name not in _BIT_GENERATORS:
        raise ValueError(f"unknown bit generator {name!r}")
    bit_generator = _BIT_GENERATORS[name]()
    bit_generator.state = arrays(state)
    return np.random.Generator(bit_generator)



class ProcgenMazeVectorEnv(VectorEnv):
    """``num_envs`` mazes stepped together in NumPy, with autoreset (gymnasium's NEXT_STEP by default).

    Sub-env ``i`` behaves exactly like a :class:`ProcgenMazeEnv` reset with ``seed + i`` (same
    levels, goals, frames, rewards and flags step for step). ``autoreset_mode`` is
    ``AutoresetMode.NEXT_STEP`` (the step after an episode ends resets that sub-env, ignoring its
    action, with reward 0) or ``AutoresetMode.SAME_STEP`` (the ending step returns the new
    episode's first observation; the last one is in ``info["final_obs"]``/``info["final_info"]``,
    masked by ``info["_final_obs"]``). ``info`` holds arrays: ``agent_cell`` (N, 2), ``goal_cell``
    (N, 2), ``distance``, ``level_seed``, ``success``, ``elapsed_steps`` (N,).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        num_levels: int = 0,
        start_level: int = 0,
        distribution_mode: str = "easy",
        frame_size: int = 64,
        action_space_kind: str = "procgen15",
        max_episode_steps: int = 500,
        goal_mode: str = "dead_end_far",
        goal_far_fraction: float = 0.5,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
    ) -> None:
        _check_options(
            distribution_mode, frame_size, action_space_kind, max_episode_steps, goal_mode, goal_far_fraction
        )
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        autoreset_mode = AutoresetMode(autoreset_mode)
        if autoreset_mode == AutoresetMode.DISABLED:
            raise ValueError("autoreset_mode DISABLED is not supported; use NEXT_STEP or SAME_STEP")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.metadata = {**self.metadata, "autoreset_mode": autoreset_mode}
        self.autoreset_mode = autoreset_mode
        self.render_mode = render_mode
        self.num_envs = n = int(num_envs)
        self.num_levels = int(num_levels)
        self.start_level = int(start_level)
        self.distribution_mode = distribution_mode
        self.frame_size = s = int(frame_size)
        self.action_space_kind = action_space_kind
        self.max_episode_steps = int(max_episode_steps)
        self.goal_mode = goal_mode
        self.goal_far_fraction = float(goal_far_fraction)
        self._sampler = _EpisodeSampler(
            num_levels, start_level, distribution_mode, goal_mode, goal_far_fraction
        )
        self._deltas = action_deltas(action_space_kind)
        self.world_dim = w = WORLD_DIM[distribution_mode]
        self.renderer = get_renderer(s, w)
        self.single_observation_space = _frame_space(s)
        self.single_action_space = spaces.Discrete(len(self._deltas))
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(self.single_action_space, n)
        self._rngs: list[np.random.Generator] = [np.random.default_rng() for _ in range(n)]
        self._levels: list[MazeLevel | None] = [None] * n
        self._padded = np.ones((n, w + 2, w + 2), dtype=bool)
        self._backgrounds = np.zeros((n, s, s, 3), dtype=np.uint8)
        self._goal_frames = np.zeros((n, s, s, 3), dtype=np.uint8)
        self._goal_dist = np.zeros((n, w, w), dtype=np.int32)
        self._agent = np.zeros((n, 2), dtype=np.int64)
        self._goal = np.zeros((n, 2), dtype=np.int64)
        self._level_seed = np.zeros(n, dtype=np.int64)
        self._elapsed = np.zeros(n, dtype=np.int64)
        self._success = np.zeros(n, dtype=bool)
        self._needs_reset = np.zeros(n, dtype=bool)
        self._frames: np.ndarray | None = None
        self._arange = np.arange(n)
        self._has_reset = False

    # ------------------------------------------------------------------------------ gymnasium API

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict, dict]:
        """Reset sub-envs (all, or those in ``options["reset_mask"]``); sub-env i is seeded with ``seed + i``.

        ``options["level_seeds"]``: a level seed per sub-env (``None`` entries draw as usual).
        """
        n = self.num_envs
        if isinstance(seed, int | np.integer):
            seeds: list[int | None] = [int(seed) + i for i in range(n)]
        elif seed is None:
            seeds = [None] * n
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise ValueError(f"expected {n} seeds, got {len(seeds)}")
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        mask = np.ones(n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        if not self._has_reset and not mask.all():
            raise ValueError("the first reset must reset every sub-env")
        level_seeds_opt = options.pop("level_seeds", None)
        if isinstance(seed, int | np.integer) and mask.all():
            self._np_random, self._np_random_seed = gym.utils.seeding.np_random(int(seed))
        for i in np.flatnonzero(mask).tolist():
            if seeds[i] is not None:
                self._rngs[i] = gym.utils.seeding.np_random(seeds[i])[0]
            sub_options = dict(options)
            if level_seeds_opt is not None and level_seeds_opt[i] is not None:
                sub_options["level_seed"] = int(level_seeds_opt[i])
            self._reset_one(i, sub_options)
        self._has_reset = True
        self._needs_reset[mask] = False
        obs = self._observe()
        return obs, self._info()

    def step(self, actions: np.ndarray) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Step every sub-env; ended ones autoreset as ``autoreset_mode`` says."""
        if not self._has_reset:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)
        if actions.min() < 0 or actions.max() >= len(self._deltas):
            raise ValueError(f"actions must lie in [0, {len(self._deltas)}), got {actions}")
        resetting = self._needs_reset
        agent = self._agent
        new = agent + self._deltas[actions]
        blocked = self._padded[self._arange, new[:, 0] + 1, new[:, 1] + 1]
        moving = ~blocked & ~resetting
        agent[moving] = new[moving]
        self._elapsed[~resetting] += 1
        success = (agent[:, 0] == self._goal[:, 0]) & (agent[:, 1] == self._goal[:, 1]) & ~resetting
        self._success = success
        terminated = success.copy()
        truncated = ~success & ~resetting & (self._elapsed >= self.max_episode_steps)
        rewards = np.where(success, SUCCESS_REWARD, 0.0)
        done = terminated | truncated

        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            for i in np.flatnonzero(resetting).tolist():
                self._reset_one(i, None)
            self._needs_reset = done
            return self._observe(), rewards, terminated, truncated, self._info()

        # SAME_STEP: report the final observation and info, then start the new episodes now.
        info: dict[str, Any]
        if done.any():
            final_obs = self._observe()
            final_info = self._info()
            for i in np.flatnonzero(done).tolist():
                self._reset_one(i, None)
            obs = self._observe()
            info = self._info()
            info["final_obs"] = final_obs
            info["_final_obs"] = done.copy()
            info["final_info"] = final_info
            info["_final_info"] = done.copy()
        else:
            obs = self._observe()
            info = self._info()
        return obs, rewards, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The current frames ``(N, S, S, 3)`` (``render_mode="rgb_array"``)."""
        if self.render_mode == "rgb_array" and self._frames is not None:
            return self._frames.copy()
        return None

    # ------------------------------------------------------------------------------ ground truth

    @property
    def levels(self) -> list[MazeLevel]:
        """The current level of each sub-env."""
        if not self._has_reset:
            raise RuntimeError("call reset() first")
        return list(self._levels)  # type: ignore[arg-type]

    @property
    def agent_cells(self) -> np.ndarray:
        """``(N, 2)`` agent tiles (a copy)."""
        return self._agent.copy()

    @property
    def goal_cells(self) -> np.ndarray:
        """``(N, 2)`` goal tiles (a copy)."""
        return self._goal.copy()

    def oracle_actions(self) -> np.ndarray:
        """The shortest-path action of every sub-env (ground truth, for the oracle only)."""
        return np.array(
            [
                lv.shortest_path_action(tuple(a), tuple(g), self.action_space_kind)
                for lv, a, g in zip(self._levels, self._agent.tolist(), self._goal.tolist(), strict=True)
            ]
        )

    # ------------------------------------------------------------------------------ saving and restoring

    def _options(self) -> dict[str, Any]:
        return {
            "num_envs": self.num_envs, "num_levels": self.num_levels, "start_level": self.start_level,
            "distribution_mode": self.distribution_mode, "frame_size": self.frame_size,
            "action_space_kind": self.action_space_kind, "max_episode_steps": self.max_episode_steps,
            "goal_mode": self.goal_mode, "goal_far_fraction": self.goal_far_fraction,
            "autoreset_mode": self.autoreset_mode.value,
        }

    def get_state(self) -> dict[str, Any]:
        """Everything the env's future depends on, as plain data (ints, floats, strings, lists, dicts).

        Per sub-env: its RNG's bit-generator state, level seed, agent and goal cells, elapsed steps
        and flags; levels, frames and distances are derived from those. :meth:`set_state` on an env
        made with the same options continues exactly where this one is.
        """
        sub_envs = []
        if self._has_reset:
            for i in range(self.num_envs):
                sub_envs.append({
                    "rng": _plain_bit_generator_state(self._rngs[i]),
                    "level_seed": int(self._level_seed[i]),
                    "agent_cell": [int(x) for x in self._agent[i]],
                    "goal_cell": [int(x) for x in self._goal[i]],
                    "elapsed_steps": int(self._elapsed[i]),
                    "success": bool(self._success[i]),
                    "needs_reset": bool(self._needs_reset[i]),
                })
        np_random = getattr(self, "_np_random", None)
        return {
            "format": "ProcgenMazeVectorEnv state",
            "version": 1,
            "options": self._options(),
            "has_reset": self._has_reset,
            "np_random": _plain_bit_generator_state(np_random) if np_random is not None else None,
            "np_random_seed": getattr(self, "_np_random_seed", None),
            "sub_envs": sub_envs,
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from what :meth:`get_state` returned (a ValueError if it does not fit this env)."""
        if not isinstance(state, dict) or state.get("format") != "ProcgenMazeVectorEnv state" or state.get("version") != 1:
            raise ValueError("not a ProcgenMazeVectorEnv state (version 1)")
        options = self._options()
        saved = state.get("options") or {}
        for key, value in options.items():
            if saved.get(key) != value:
                raise ValueError(f"the saved env has {key}={saved.get(key)!r}, this one {value!r}")
        sub_envs = state["sub_envs"] if state["has_reset"] else []
        if state["has_reset"] and len(sub_envs) != self.num_envs:
            raise ValueError(f"the saved env has {len(sub_envs)} sub-envs, this one {self.num_envs}")
        rngs, rows = [], []
        for i, sub in enumerate(sub_envs):  # check everything before changing anything
            level = generate_level(int(sub["level_seed"]), self.distribution_mode)
            agent, goal = tuple(int(x) for x in sub["agent_cell"]), tuple(int(x) for x in sub["goal_cell"])
            if not (level.is_free(agent) and level.is_free(goal)):
                raise ValueError(f"sub-env {i}: the saved agent {agent} or goal {goal} is not a free tile of level {level.seed}")
            rngs.append(_generator_from_plain(sub["rng"]))
            rows.append((level, agent, goal, sub))
        if state["np_random"] is not None:
            self._np_random = _generator_from_plain(state["np_random"])
            self._np_random_seed = state["np_random_seed"]
        for i, (level, agent, goal, sub) in enumerate(rows):
            self._rngs[i] = rngs[i]
            self._levels[i] = level
            self._padded[i] = level.padded_walls
            self._backgrounds[i] = self.renderer.background(level)
            self._goal_frames[i] = self.renderer.render(level, goal)
            self._goal_dist[i] = level.bfs_distances(goal)
            self._agent[i] = agent
            self._goal[i] = goal
            self._level_seed[i] = level.seed
            self._elapsed[i] = int(sub["elapsed_steps"])
            self._success[i] = bool(sub["success"])
            self._needs_reset[i] = bool(sub["needs_reset"])
        self._has_reset = bool(state["has_reset"])
        self._frames = self.renderer.render_batch(self._backgrounds, self._agent) if self._has_reset else None

    # ------------------------------------------------------------------------------ internals

    def _reset_one(self, i: int, options: dict[str, Any] | None) -> None:
        level, start, goal = self._sampler.sample(self._rngs[i], options)
        self._levels[i] = level
        self._padded[i] = level.padded_walls
        self._backgrounds[i] = self.renderer.background(level)
        self._goal_frames[i] = self.renderer.render(level, goal)
        self._goal_dist[i] = level.bfs_distances(goal)
        self._agent[i] = start
        self._goal[i] = goal
        self._level_seed[i] = level.seed
        self._elapsed[i] = 0
        self._success[i] = False

    def _observe(self) -> dict:
        frames = self.renderer.render_batch(self._backgrounds, self._agent)
        self._frames = frames
        return {"image": frames, "goal": self._goal_frames.copy()}

    def _info(self) -> dict:
        a = self._agent
        return {
            "agent_cell": a.copy(),
            "goal_cell": self._goal.copy(),
            "distance": self._goal_dist[self._arange, a[:, 0], a[:, 1]].astype(np.int64),
            "level_seed": self._level_seed.copy(),
            "success": self._success.copy(),
            "elapsed_steps": self._elapsed.copy(),
        }
