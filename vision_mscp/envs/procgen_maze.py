"""Goal-conditioned Procgen-style maze as a gymnasium Env and a batched gymnasium VectorEnv.

Gymnasium id ``vision_mscp/ProcgenMaze-v0`` (``gym.make`` gives :class:`ProcgenMazeEnv`,
``gym.make_vec`` gives :class:`ProcgenMazeVectorEnv`, defined in :mod:`vision_mscp.envs.procgen_vector`
and importable from here too). The game rules and frames are described in
:mod:`vision_mscp.envs.maze_core`.

Observation: ``Dict({"image": Box(0, 255, (S, S, 3), uint8), "goal": Box(0, 255, (S, S, 3), uint8)})``
with ``S = frame_size``: the current frame and the goal frame (the exact frame of the agent standing
on the goal tile, fixed for the episode). Reward: 1.0 on the step that reaches the goal, else 0.0.
The episode terminates on reaching the goal and is truncated after ``max_episode_steps`` (500, as
Procgen's timeout). ``info`` holds the ground truth: ``agent_cell``, ``goal_cell`` ((row, col) world
tiles), ``distance`` (maze distance from agent to goal), ``level_seed``, ``success``, ``elapsed_steps``.

Levels (Procgen's options): ``num_levels`` levels from ``start_level``; ``num_levels=0`` means
unlimited (see :func:`maze_core.level_seed_range`). Held-out test levels start at
``TEST_LEVEL_START`` (1,000,000): make a test env with ``start_level=TEST_LEVEL_START`` or pin a
level with ``reset(options={"level_seed": s})`` and ``level_seeds("test", N)``.

Goals (``goal_mode``): ``"dead_end_far"`` draws the goal uniformly among the dead ends whose maze
distance from the start is at least ``goal_far_fraction`` (0.5) of the farthest dead end's, as the
references evaluate; ``"random"`` draws any free tile except the start (like Procgen's cheese).
Either way the draw uses the env's RNG, so ``reset(seed=...)`` fixes level and goal.

Reset options: ``level_seed`` (int), ``goal_cell`` and ``start_cell`` ((row, col), must be free
and differ).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vision_mscp.envs import maze_core
from vision_mscp.envs.maze_core import (
    ACTION_SPACE_KINDS,
    GOAL_MODES,
    WORLD_DIM,
    Cell,
    MazeLevel,
    action_deltas,
    generate_level,
    get_renderer,
    level_seed_range,
)

TEST_LEVEL_START = maze_core.TEST_LEVEL_START
level_seeds = maze_core.level_seeds

__all__ = ["ProcgenMazeEnv", "TEST_LEVEL_START", "level_seeds"]

SUCCESS_REWARD = 1.0


def _check_options(
    distribution_mode: str,
    frame_size: int,
    action_space_kind: str,
    max_episode_steps: int,
    goal_mode: str,
    goal_far_fraction: float,
) -> None:
    if distribution_mode not in WORLD_DIM:
        raise ValueError(f"distribution_mode must be one of {tuple(WORLD_DIM)}, got {distribution_mode!r}")
    if action_space_kind not in ACTION_SPACE_KINDS:
        raise ValueError(f"action_space_kind must be one of {ACTION_SPACE_KINDS}, got {action_space_kind!r}")
    if goal_mode not in GOAL_MODES:
        raise ValueError(f"goal_mode must be one of {GOAL_MODES}, got {goal_mode!r}")
    if max_episode_steps <= 0:
        raise ValueError(f"max_episode_steps must be positive, got {max_episode_steps}")
    if not 0.0 <= goal_far_fraction <= 1.0:
        raise ValueError(f"goal_far_fraction must lie in [0, 1], got {goal_far_fraction}")
    if frame_size < WORLD_DIM[distribution_mode]:
        raise ValueError(f"frame_size must be >= {WORLD_DIM[distribution_mode]}, got {frame_size}")


def _frame_space(frame_size: int) -> spaces.Dict:
    box = spaces.Box(0, 255, (frame_size, frame_size, 3), np.uint8)
    return spaces.Dict({"image": box, "goal": spaces.Box(0, 255, (frame_size, frame_size, 3), np.uint8)})


def _cell_option(options: dict[str, Any], key: str) -> Cell | None:
    value = options.get(key)
    if value is None:
        return None
    r, c = (int(x) for x in value)
    return r, c


class _EpisodeSampler:
    """Draws an episode's level and goal from an RNG, identically for the single and batched envs."""

    def __init__(
        self, num_levels: int, start_level: int, distribution_mode: str, goal_mode: str, far: float
    ) -> None:
        self.lo, self.hi = level_seed_range(num_levels, start_level)
        self.distribution_mode = distribution_mode
        self.goal_mode = goal_mode
        self.far = far

    def sample(
        self, rng: np.random.Generator, options: dict[str, Any] | None
    ) -> tuple[MazeLevel, Cell, Cell]:
        options = options or {}
        seed = options.get("level_seed")
        if seed is None:
            seed = int(rng.integers(self.lo, self.hi))
        level = generate_level(int(seed), self.distribution_mode)
        start = _cell_option(options, "start_cell") or level.start_cell
        if not level.is_free(start):
            raise ValueError(f"start_cell {start} is not a free tile of level {level.seed}")
        goal = _cell_option(options, "goal_cell")
        if goal is None:
            candidates = level.goal_candidates(self.goal_mode, self.far, start)
            r, c = candidates[int(rng.integers(len(candidates)))].tolist()
            goal = (r, c)
        elif not level.is_free(goal):
            raise ValueError(f"goal_cell {goal} is not a free tile of level {level.seed}")
        if goal == start:
            raise ValueError(f"goal_cell and start_cell are the same tile {goal}")
        return level, start, goal


class ProcgenMazeEnv(gym.Env):
    """One goal-conditioned Procgen-style maze (see the module docstring for the full contract).

    Ground truth for evaluation, the oracle and data collection: :attr:`level` (a
    :class:`~vision_mscp.envs.maze_core.MazeLevel` with ``free_cells()``, ``bfs_distances(cell)``,
    ``shortest_path_action(cell, goal)``, ``render_agent_at(cell)``), :meth:`oracle_action`,
    :meth:`set_agent_cell` and :meth:`render_cells`.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(
        self,
        num_levels: int = 0,
        start_level: int = 0,
        distribution_mode: str = "easy",
        frame_size: int = 64,
        action_space_kind: str = "procgen15",
        max_episode_steps: int = 500,
        goal_mode: str = "dead_end_far",
        goal_far_fraction: float = 0.5,
        render_mode: str | None = None,
    ) -> None:
        _check_options(
            distribution_mode, frame_size, action_space_kind, max_episode_steps, goal_mode, goal_far_fraction
        )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.num_levels = int(num_levels)
        self.start_level = int(start_level)
        self.distribution_mode = distribution_mode
        self.frame_size = int(frame_size)
        self.action_space_kind = action_space_kind
        self.max_episode_steps = int(max_episode_steps)
        self.goal_mode = goal_mode
        self.goal_far_fraction = float(goal_far_fraction)
        self.render_mode = render_mode
        self._sampler = _EpisodeSampler(
            num_levels, start_level, distribution_mode, goal_mode, goal_far_fraction
        )
        self._deltas = action_deltas(action_space_kind)
        self._deltas_list = self._deltas.tolist()
        self.renderer = get_renderer(self.frame_size, WORLD_DIM[distribution_mode])
        self.observation_space = _frame_space(self.frame_size)
        self.action_space = spaces.Discrete(len(self._deltas))
        self._level: MazeLevel | None = None
        self._agent: Cell = (0, 0)
        self._goal: Cell = (0, 0)
        self._goal_frame: np.ndarray | None = None
        self._goal_dist: np.ndarray | None = None
        self._padded: np.ndarray | None = None
        self._background: np.ndarray | None = None
        self._frame: np.ndarray | None = None
        self._elapsed = 0

    # ------------------------------------------------------------------------------ gymnasium API

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        """Start an episode: draw a level (unless ``options["level_seed"]``) and a goal, agent at the start."""
        super().reset(seed=seed)
        level, start, goal = self._sampler.sample(self.np_random, options)
        self._level = level
        self._padded = level.padded_walls
        self._background = self.renderer.background(level)
        self._goal = goal
        self._goal_dist = level.bfs_distances(goal)
        goal_frame = self.renderer.render(level, goal)
        goal_frame.setflags(write=False)
        self._goal_frame = goal_frame
        self._agent = start
        self._elapsed = 0
        return self._observe(), self._info(False)

    def step(self, action: int) -> tuple[dict, float, bool, bool, dict]:
        """Move one tile (walls block); success when the agent stands on the goal tile."""
        if self._level is None:
            raise RuntimeError("call reset() before step()")
        dr, dc = self._deltas_list[int(action)]
        r, c = self._agent
        if not self._padded[r + dr + 1, c + dc + 1]:
            self._agent = (r + dr, c + dc)
        self._elapsed += 1
        success = self._agent == self._goal
        truncated = (not success) and self._elapsed >= self.max_episode_steps
        return self._observe(), SUCCESS_REWARD if success else 0.0, success, truncated, self._info(success)

    def render(self) -> np.ndarray | None:
        """The current frame (``render_mode="rgb_array"``)."""
        if self.render_mode == "rgb_array" and self._frame is not None:
            return self._frame.copy()
        return None

    # ------------------------------------------------------------------------------ ground truth

    @property
    def level(self) -> MazeLevel:
        """The current level (ground truth: free cells, BFS distances, shortest-path actions)."""
        if self._level is None:
            raise RuntimeError("call reset() first")
        return self._level

    @property
    def agent_cell(self) -> Cell:
        """The agent's (row, col) tile."""
        return self._agent

    @property
    def goal_cell(self) -> Cell:
        """The goal's (row, col) tile."""
        return self._goal

    @property
    def goal_frame(self) -> np.ndarray:
        """The episode's goal frame (read-only)."""
        if self._goal_frame is None:
            raise RuntimeError("call reset() first")
        return self._goal_frame

    def oracle_action(self) -> int:
        """The shortest-path action from the agent to the goal (ground truth, for the oracle only)."""
        return self.level.shortest_path_action(self._agent, self._goal, self.action_space_kind)

    def set_agent_cell(self, cell: Sequence[int]) -> dict:
        """Teleport the agent to a free tile (no step counted) and return the new observation."""
        if not self.level.is_free(cell):
            raise ValueError(f"cell {tuple(cell)} is not a free tile of level {self.level.seed}")
        self._agent = (int(cell[0]), int(cell[1]))
        return self._observe()

    def render_agent_at(self, cell: Sequence[int]) -> np.ndarray:
        """The frame this env shows with the agent on ``cell`` (the goal frame when ``cell`` is the goal)."""
        return self.level.render_agent_at(cell, self.frame_size)

    def render_cells(
        self, cells: Sequence[Sequence[int]] | np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Frames of the agent on each of ``cells`` (default: every free tile): ``(cells (K, 2), frames (K, S, S, 3))``."""
        cells_arr = (
            self.level.free_cells() if cells is None else np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        )
        return cells_arr, self.renderer.render_cells(self.level, cells_arr)

    # ------------------------------------------------------------------------------ internals

    def _observe(self) -> dict:
        frame = self._background.copy()
        self.renderer.paste_agent(frame, self._agent)
        self._frame = frame
        return {"image": frame, "goal": self._goal_frame.copy()}

    def _info(self, success: bool) -> dict:
        r, c = self._agent
        return {
            "agent_cell": self._agent,
            "goal_cell": self._goal,
            "distance": int(self._goal_dist[r, c]),
            "level_seed": self._level.seed,
            "success": success,
            "elapsed_steps": self._elapsed,
        }
