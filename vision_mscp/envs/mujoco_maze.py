"""MuJoCo point and ant mazes rendered offscreen at 64x64, with exact goal frames.

Gymnasium ids (registered in :mod:`vision_mscp.envs`): ``vision_mscp/PointMaze-{UMaze,Medium,Large}-v0``
(a 2-DoF ball driven by two force actuators) and ``vision_mscp/AntMaze-{UMaze,Medium,Large}-v0``
(an 8-DoF quadruped). The scene is generated MJCF:

- the maze is a D4RL-style grid (``1`` = wall, ``0`` = free); each wall cell is a box of side
  ``MAZE_UNIT`` (4.0, as in OGBench), and cell ``(i, j)`` (row, column) has its centre at
  ``x = (j - 1) * unit, y = (i - 1) * unit`` so the first free cell of every layout is the origin;
- the floor carries a procedurally generated texture stretched once over the whole maze: red grows
  with x, green grows with y (as in OGBench's visual mazes) and the blue channel alternates per
  cell (a checkerboard), so the floor colour around the agent tells where it is;
- a ``trackcom`` camera (world-fixed orientation, looking down at ~63 degrees from behind) follows the
  agent's centre of mass, which projects onto the image centre;
- visual settings are chosen for speed: ``offsamples=0`` (no multisampling), ``shadowsize=0`` and no
  shadow-casting lights, coarser sphere/capsule meshes, an offscreen buffer of exactly the frame
  size, and a floor drawn as one quad per cell.

Observations (``obs_type``):

- ``"pixels"`` (default): ``{"image": uint8 (S, S, 3), "goal": uint8 (S, S, 3)}``; ``goal`` is the
  frame rendered with the agent placed (in its canonical pose, at rest) at the goal position, by
  the same render path as ``image``.
- ``"state"``: ``{"state": float32 (D,), "goal": float32 (D,)}`` with ``state = [qpos, qvel]``
  (point: ``D = 4``: x, y, vx, vy; ant: ``D = 29``: torso xyz, torso quaternion wxyz, 8 joint angles,
  6 torso velocities, 8 joint velocities); ``goal`` is the canonical state at the goal position.

Reward is ``0`` on success and ``-1`` otherwise (the goal-reaching reward, docs/algorithm.md); success is
``||agent_xy - goal_xy|| <= success_radius`` and terminates the episode (``terminate_at_goal``). The
``info`` dict carries ground truth: ``agent_xy``, ``goal_xy``, ``success``, ``distance`` (Euclidean),
``geodesic_distance`` (BFS steps between the agent's cell and the goal cell, times the cell size),
``agent_cell``, ``goal_cell`` and ``task_id`` (0 when the task is not one of the fixed ones).

Episodes: the registered ids truncate through gymnasium's ``TimeLimit`` after
``DEFAULT_MAX_EPISODE_STEPS`` (700 steps on UMaze, 1000 on Medium and Large, at 10 Hz; override with
``gym.make(id, max_episode_steps=N)``); a directly constructed env truncates only when given
``max_episode_steps``.

Tasks: ``task_id`` in ``1..5`` picks an OGBench-style fixed evaluation task (start cell, goal cell);
``task_id=None`` draws random distinct start and goal cells; ``goal_cell`` / ``start_cell`` fix one of
them. ``reset(options=...)`` accepts the same keys. Start and goal positions get uniform noise of
``+-position_noise`` around the cell centre (``MAZE_UNIT / 4`` by default, as in OGBench).

The renderer is created lazily in the process that renders, so an env can be built in a parent
process and rendered in a worker; :func:`make_vector_env` builds a gymnasium ``AsyncVectorEnv``
whose workers (``forkserver`` or ``spawn``) each make their own env and renderer.

Modules: the grids, tasks and BFS distances are in :mod:`vision_mscp.envs.maze_layouts`, the MJCF
and model building in :mod:`vision_mscp.envs.mujoco_model`, and the scripted waypoint oracle in
:mod:`vision_mscp.envs.waypoints`; this module holds the env and :func:`make_vector_env`.
"""

from __future__ import annotations

import atexit
import functools
import os
import weakref
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vision_mscp.envs import MUJOCO_MAZE_MAX_EPISODE_STEPS
from vision_mscp.envs.gl_backend import ensure_gl_backend
from vision_mscp.envs.maze_layouts import EVAL_TASKS, MAZE_LAYOUTS, Cell, MazeTask, maze_layout
from vision_mscp.envs.mujoco_model import (
    ANT_FRAME_SKIP,
    ANT_STANDING_ANKLE,
    ANT_TORSO_HEIGHT,
    CAMERA_NAME,
    POINT_FRAME_SKIP,
    POINT_RADIUS,
    build_maze_model,
    refresh_render_kinematics,
)
from vision_mscp.envs.waypoints import WaypointController
from vision_mscp.errors import UserError

ensure_gl_backend()

import mujoco  # noqa: E402  (imported after MUJOCO_GL is chosen)

__all__ = [
    "DEFAULT_MAX_EPISODE_STEPS",
    "DEFAULT_SUCCESS_RADIUS",
    "MujocoMazeEnv",
    "make_vector_env",
    # re-exported: reached as mujoco_maze.<name> by the tests and benchmarks
    "MAZE_LAYOUTS",
    "POINT_RADIUS",
    "WaypointController",
    "maze_layout",
]

# Episode lengths in env steps (10 Hz control for both robots), after D4RL / OGBench; the registered
# ids apply them through gymnasium's TimeLimit.
DEFAULT_MAX_EPISODE_STEPS: dict[tuple[str, str], int] = dict(MUJOCO_MAZE_MAX_EPISODE_STEPS)
DEFAULT_SUCCESS_RADIUS = {"point": 1.0, "ant": 0.5}  # OGBench's goal tolerances


# ---------------------------------------------------------------------------------------------
# The environment
# ---------------------------------------------------------------------------------------------

_ENVS_WITH_RENDERER: weakref.WeakSet[MujocoMazeEnv] = weakref.WeakSet()


@atexit.register
def _close_renderers_at_exit() -> None:
    # Free GL contexts while Python can still run their cleanup (osmesa complains otherwise).
    for env in list(_ENVS_WITH_RENDERER):
        env.close()


class MujocoMazeEnv(gym.Env):
    """Goal-conditioned MuJoCo maze (point or ant), pixel or state observations. See the module doc."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        robot: str = "point",
        layout: str = "medium",
        obs_type: str = "pixels",
        frame_size: int = 64,
        max_episode_steps: int | None = None,
        task_id: int | None = None,
        goal_cell: Cell | None = None,
        start_cell: Cell | None = None,
        success_radius: float | None = None,
        position_noise: float | None = None,
        terminate_at_goal: bool = True,
        fast_visuals: bool = True,
        render_mode: str | None = None,
        seed: int | None = None,
    ) -> None:
        """Build the maze model (the renderer comes later, in the process that renders).

        Args:
            robot: ``"point"`` or ``"ant"``.
            layout: ``"umaze"``, ``"medium"`` or ``"large"``.
            obs_type: ``"pixels"`` (frames) or ``"state"`` (qpos and qvel).
            frame_size: side of the square frames, in pixels.
            max_episode_steps: own truncation limit (None: none; the registered ids use TimeLimit).
            task_id: a fixed evaluation task ``1..5``; None draws random start and goal cells.
            goal_cell, start_cell: fix the goal or start cell when ``task_id`` is None.
            success_radius: success distance (default 1.0 for the point, 0.5 for the ant).
            position_noise: half-width of the uniform noise on start and goal positions.
            terminate_at_goal: end the episode on success.
            fast_visuals: our fast visual settings (True) or MuJoCo's defaults (False).
            render_mode: None or ``"rgb_array"`` (``render()`` returns the current frame).
            seed: seed used by the first ``reset()`` when that is called without one.
        """
        if robot not in ("point", "ant"):
            raise UserError(f"maze robot {robot!r}: unknown; use 'point' or 'ant'")
        if obs_type not in ("pixels", "state"):
            raise UserError(f"maze obs_type {obs_type!r}: unknown; use 'pixels' or 'state'")
        if render_mode not in (None, "rgb_array"):
            raise UserError(f"maze render_mode {render_mode!r}: unsupported; use 'rgb_array' or None")
        if frame_size < 8:
            raise UserError(f"maze frame_size {frame_size}: too small; use at least 8 (64 by default)")
        self.robot = robot
        self.layout_name = layout
        self.maze = maze_layout(layout)
        self.obs_type = obs_type
        self.frame_size = int(frame_size)
        self.render_mode = render_mode
        self.default_max_episode_steps = DEFAULT_MAX_EPISODE_STEPS[(robot, layout)]
        # Own truncation only when asked for: through gym.make, TimeLimit truncates instead.
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.success_radius = float(
            success_radius if success_radius is not None else DEFAULT_SUCCESS_RADIUS[robot]
        )
        self.position_noise = float(position_noise if position_noise is not None else self.maze.unit / 4)
        self.terminate_at_goal = bool(terminate_at_goal)
        self.tasks = tuple(MazeTask(s, g) for s, g in EVAL_TASKS[layout])
        self._default_task_id = task_id
        self._default_goal_cell = self._checked_cell(goal_cell, "goal_cell")
        self._default_start_cell = self._checked_cell(start_cell, "start_cell")
        if task_id is not None:
            self._checked_task_id(task_id)

        self.model = build_maze_model(robot, self.maze, self.frame_size, fast_visuals)
        self.data = mujoco.MjData(self.model)
        self._render_data = mujoco.MjData(self.model)  # scratch state for render_at (goal frames)
        self.frame_skip = POINT_FRAME_SKIP if robot == "point" else ANT_FRAME_SKIP
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA_NAME)
        self._renderer: mujoco.Renderer | None = None
        self._renderer_pid: int | None = None

        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.model.nu,), dtype=np.float32)
        if obs_type == "pixels":
            frame_space = spaces.Box(0, 255, shape=(self.frame_size, self.frame_size, 3), dtype=np.uint8)
            self.observation_space = spaces.Dict({"image": frame_space, "goal": frame_space})
        else:
            dim = self.model.nq + self.model.nv
            state_space = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
            self.observation_space = spaces.Dict({"state": state_space, "goal": state_space})

        self._init_seed = seed
        self._goal_xy = np.zeros(2)
        self._goal_cell: Cell = (1, 1)
        self._goal_obs: np.ndarray | None = None
        self._goal_bfs = self.maze.bfs_distances((1, 1))
        self._task_id = 0
        self._steps = 0

    # ----- configuration helpers -----

    def _checked_cell(self, cell: Sequence[int] | None, what: str) -> Cell | None:
        if cell is None:
            return None
        cell = (int(cell[0]), int(cell[1]))
        if not self.maze.is_free(cell):
            raise UserError(f"maze {what} {cell}: not a free cell of layout {self.layout_name!r}")
        return cell

    def _checked_task_id(self, task_id: int) -> int:
        if not 1 <= int(task_id) <= len(self.tasks):
            raise UserError(
                f"maze task_id {task_id}: out of range; use 1..{len(self.tasks)} or None (random)"
            )
        return int(task_id)

    # ----- state access -----

    @property
    def agent_xy(self) -> np.ndarray:
        """The agent's position (x, y): the ball's centre, or the ant's torso."""
        return self.data.qpos[:2].copy()

    @property
    def goal_xy(self) -> np.ndarray:
        """The current episode's goal position (x, y)."""
        return self._goal_xy.copy()

    @property
    def goal_cell(self) -> Cell:
        """The cell containing the goal."""
        return self._goal_cell

    @property
    def goal_bfs_distances(self) -> np.ndarray:
        """BFS step counts from every cell to the goal cell (-1 for walls); do not modify."""
        return self._goal_bfs

    def canonical_qpos(self, xy: Sequence[float] | np.ndarray) -> np.ndarray:
        """The robot's canonical pose (upright, legs standing) with its centre at ``xy``."""
        qpos = np.zeros(self.model.nq)
        qpos[:2] = xy
        if self.robot == "ant":
            qpos[2] = ANT_TORSO_HEIGHT
            qpos[3] = 1.0  # identity quaternion (w, x, y, z)
            qpos[8::2] = ANT_STANDING_ANKLE  # joints are hip_1, ankle_1, hip_2, ankle_2, ...
        return qpos

    def canonical_state(self, xy: Sequence[float] | np.ndarray) -> np.ndarray:
        """``[qpos, qvel]`` (float32) of the canonical pose at rest at ``xy``: the state-variant goal."""
        return np.concatenate([self.canonical_qpos(xy), np.zeros(self.model.nv)]).astype(np.float32)

    def set_agent_state(self, qpos: np.ndarray, qvel: np.ndarray | None = None) -> None:
        """Overwrite the simulator state (teleport), e.g. for tests or data collection."""
        self.data.qpos[:] = qpos
        self.data.qvel[:] = 0.0 if qvel is None else qvel
        mujoco.mj_forward(self.model, self.data)

    def set_agent_xy(self, xy: Sequence[float] | np.ndarray) -> None:
        """Teleport the agent to ``xy`` in its canonical pose, at rest."""
        self.set_agent_state(self.canonical_qpos(xy))

    # ----- rendering -----

    def _get_renderer(self) -> mujoco.Renderer:
        # Created lazily, and again after a fork: a GL context belongs to the process that made it.
        if self._renderer is None or self._renderer_pid != os.getpid():
            self._renderer = mujoco.Renderer(self.model, self.frame_size, self.frame_size)
            self._renderer_pid = os.getpid()
            _ENVS_WITH_RENDERER.add(self)
        return self._renderer

    def _render_data_frame(self, data: mujoco.MjData) -> np.ndarray:
        renderer = self._get_renderer()
        renderer.update_scene(data, camera=self._camera)
        return renderer.render()

    def render_at(self, xy: Sequence[float] | np.ndarray, qpos: np.ndarray | None = None) -> np.ndarray:
        """Render the frame seen with the agent at ``xy`` (canonical pose, or ``qpos`` if given),
        without touching the simulation state. Same render path as the observations."""
        scratch = self._render_data
        scratch.qpos[:] = self.canonical_qpos(xy) if qpos is None else qpos
        scratch.qvel[:] = 0.0
        refresh_render_kinematics(self.model, scratch)
        return self._render_data_frame(scratch)

    def render(self) -> np.ndarray | None:
        """The current camera frame (uint8, S x S x 3) when ``render_mode="rgb_array"``."""
        if self.render_mode != "rgb_array":
            return None
        return self._render_data_frame(self.data)

    # ----- gymnasium API -----

    def _observation(self) -> dict[str, np.ndarray]:
        assert self._goal_obs is not None
        if self.obs_type == "pixels":
            return {"image": self._render_data_frame(self.data), "goal": self._goal_obs.copy()}
        state = np.concatenate([self.data.qpos, self.data.qvel]).astype(np.float32)
        return {"state": state, "goal": self._goal_obs.copy()}

    def _info(self) -> dict[str, Any]:
        agent_xy = self.agent_xy
        agent_cell = self.maze.xy_to_cell(agent_xy)
        distance = float(np.linalg.norm(agent_xy - self._goal_xy))
        steps = self._goal_bfs[agent_cell] if self.maze.is_free(agent_cell) else -1
        return {
            "agent_xy": agent_xy,
            "goal_xy": self._goal_xy.copy(),
            "success": distance <= self.success_radius,
            "distance": distance,
            "geodesic_distance": float(steps) * self.maze.unit if steps >= 0 else float("inf"),
            "agent_cell": np.array(agent_cell),
            "goal_cell": np.array(self._goal_cell),
            "task_id": self._task_id,
        }

    def _noisy(self, xy: np.ndarray) -> np.ndarray:
        return xy + self.np_random.uniform(-self.position_noise, self.position_noise, size=2)

    def _choose_task(self, options: dict[str, Any]) -> tuple[Cell, Cell, int]:
        task_id = options.get("task_id", self._default_task_id)
        if task_id is not None:
            task = self.tasks[self._checked_task_id(task_id) - 1]
            return task.start_cell, task.goal_cell, int(task_id)
        free = self.maze.free_cells()
        goal = self._checked_cell(options.get("goal_cell"), "goal_cell") or self._default_goal_cell
        if goal is None:
            goal = free[int(self.np_random.integers(len(free)))]
        start = self._checked_cell(options.get("start_cell"), "start_cell") or self._default_start_cell
        if start is None:
            others = [c for c in free if c != goal]
            start = others[int(self.np_random.integers(len(others)))]
        return start, goal, 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode. ``options`` may hold ``task_id``, ``start_cell``, ``goal_cell``, and
        ``start_xy`` / ``goal_xy`` (exact positions, no noise)."""
        if seed is None and self._init_seed is not None and self._np_random is None:
            seed = self._init_seed
        super().reset(seed=seed)
        options = dict(options or {})
        start_cell, goal_cell, self._task_id = self._choose_task(options)
        start_xy = options.get("start_xy")
        start_xy = (
            self._noisy(self.maze.cell_to_xy(start_cell)) if start_xy is None else np.asarray(start_xy, float)
        )
        goal_xy = options.get("goal_xy")
        goal_xy = (
            self._noisy(self.maze.cell_to_xy(goal_cell)) if goal_xy is None else np.asarray(goal_xy, float)
        )
        self._goal_xy = np.asarray(goal_xy, dtype=np.float64)
        self._goal_cell = self.maze.xy_to_cell(self._goal_xy)
        self._goal_bfs = self.maze.bfs_distances(self._goal_cell)

        mujoco.mj_resetData(self.model, self.data)
        qpos = self.canonical_qpos(start_xy)
        qvel = np.zeros(self.model.nv)
        if self.robot == "ant":  # gymnasium's ant reset noise, on everything but the position
            qpos[2:] += self.np_random.uniform(-0.1, 0.1, size=self.model.nq - 2)
            qvel += 0.1 * self.np_random.standard_normal(self.model.nv)
        self.set_agent_state(qpos, qvel)
        self._goal_obs = (
            self.render_at(self._goal_xy)
            if self.obs_type == "pixels"
            else self.canonical_state(self._goal_xy)
        )
        self._steps = 0
        return self._observation(), self._info()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self._goal_obs is None:
            raise RuntimeError("MujocoMazeEnv.step called before reset")
        self.data.ctrl[:] = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1.0, 1.0)
        mujoco.mj_step(self.model, self.data, nstep=self.frame_skip)
        refresh_render_kinematics(self.model, self.data)
        self._steps += 1
        info = self._info()
        success = bool(info["success"])
        reward = 0.0 if success else -1.0  # goal-reaching reward: 0 at the goal, -1 elsewhere
        terminated = success and self.terminate_at_goal
        truncated = (
            self.max_episode_steps is not None and self._steps >= self.max_episode_steps and not terminated
        )
        return self._observation(), reward, terminated, truncated, info

    def close(self) -> None:
        if self._renderer is not None and self._renderer_pid == os.getpid():
            self._renderer.close()
        self._renderer = None
        self._renderer_pid = None


# ---------------------------------------------------------------------------------------------
# Vector envs
# ---------------------------------------------------------------------------------------------


def _make_registered_env(env_id: str, kwargs: dict[str, Any]) -> gym.Env:
    import vision_mscp.envs  # noqa: F401  (registers the ids in a fresh worker process)

    return gym.make(env_id, **kwargs)


def make_vector_env(
    env_id: str, num_envs: int, context: str = "forkserver", **kwargs: Any
) -> gym.vector.AsyncVectorEnv:
    """An ``AsyncVectorEnv`` of ``num_envs`` copies of ``env_id``; each worker (started with
    ``context``: ``"forkserver"`` or ``"spawn"``) builds its own env and renderer."""
    if context not in ("forkserver", "spawn"):
        raise UserError(
            f"make_vector_env context {context!r}: use 'forkserver' or 'spawn' (a GL context must not be forked)"
        )
    if num_envs < 1:
        raise UserError(f"make_vector_env num_envs {num_envs}: use at least 1")
    env_fn = functools.partial(_make_registered_env, env_id, dict(kwargs))
    return gym.vector.AsyncVectorEnv([env_fn] * num_envs, context=context)
