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
"""

from __future__ import annotations

import atexit
import functools
import os
import weakref
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vision_mscp.envs import MUJOCO_MAZE_MAX_EPISODE_STEPS
from vision_mscp.envs.gl_backend import ensure_gl_backend
from vision_mscp.errors import UserError

ensure_gl_backend()

import mujoco  # noqa: E402  (imported after MUJOCO_GL is chosen)

Cell = tuple[int, int]

MAZE_UNIT = 4.0
WALL_HEIGHT = 2.0  # OGBench: maze_height 0.5 * unit
FLOOR_TEXELS_PER_CELL = 16
# Fast visuals: no multisampling, no shadow map, coarser sphere/capsule meshes (MuJoCo's defaults are
# offsamples 4, shadowsize 4096, numslices 28, numstacks 16), an offscreen buffer of the frame size.
FAST_NUMSLICES, FAST_NUMSTACKS = 12, 8

# D4RL-style layouts (1 = wall, 0 = free). UMaze is D4RL's U_MAZE; Medium and Large are D4RL's
# BIG_MAZE and HARDEST_MAZE, which OGBench also uses as "medium" and "large".
MAZE_LAYOUTS: dict[str, tuple[str, ...]] = {
    "umaze": (
        "11111",
        "10001",
        "11101",
        "10001",
        "11111",
    ),
    "medium": (
        "11111111",
        "10011001",
        "10010001",
        "11000111",
        "10010001",
        "10100101",
        "10001001",
        "11111111",
    ),
    "large": (
        "111111111111",
        "100001000001",
        "101101010101",
        "100000010001",
        "101111011101",
        "100101000001",
        "110101010111",
        "100100010001",
        "111111111111",
    ),
}

# Fixed evaluation tasks (start cell, goal cell). Medium and large are OGBench's navigate tasks
# 1..5; UMaze's first task is D4RL's (start (1, 1), goal (3, 1)), the others are ours.
EVAL_TASKS: dict[str, tuple[tuple[Cell, Cell], ...]] = {
    "umaze": (((1, 1), (3, 1)), ((3, 1), (1, 1)), ((1, 2), (3, 2)), ((3, 3), (1, 1)), ((1, 3), (3, 1))),
    "medium": (((1, 1), (6, 6)), ((6, 1), (1, 6)), ((5, 3), (4, 2)), ((6, 5), (6, 1)), ((2, 6), (1, 1))),
    "large": (((1, 1), (7, 10)), ((5, 4), (7, 1)), ((7, 4), (1, 10)), ((3, 8), (5, 4)), ((1, 1), (5, 4))),
}

# Episode lengths in env steps (10 Hz control for both robots), after D4RL / OGBench; the registered
# ids apply them through gymnasium's TimeLimit.
DEFAULT_MAX_EPISODE_STEPS: dict[tuple[str, str], int] = dict(MUJOCO_MAZE_MAX_EPISODE_STEPS)
DEFAULT_SUCCESS_RADIUS = {"point": 1.0, "ant": 0.5}  # OGBench's goal tolerances

CAMERA_NAME = "track"
# Camera offset from the agent (behind and above); its optical axis (0, 1, -2) passes through the
# agent's centre of mass, which therefore sits at the image centre. (OGBench's "back" camera.)
_CAMERA_XML = f'<camera name="{CAMERA_NAME}" mode="trackcom" pos="0 -2.5 5" xyaxes="1 0 0 0 2 1"/>'

# Point robot.
POINT_RADIUS = 0.5
POINT_MASS = 1.0
POINT_DAMPING = 4.0
POINT_GEAR = 10.0  # terminal speed gear / damping = 2.5 units/s, i.e. 0.25 units per env step
POINT_TIMESTEP, POINT_FRAME_SKIP = 0.01, 10

# Ant robot (gymnasium/dm_control ant proportions; OGBench's 10 Hz control).
ANT_TIMESTEP, ANT_FRAME_SKIP = 0.02, 5
ANT_TORSO_HEIGHT = 0.75
ANT_STANDING_ANKLE = 1.0  # rad; every ankle's range is [30, 70] degrees, leg pointing down
ANT_LEG_DIRECTIONS = ((1, 1), (-1, 1), (-1, -1), (1, -1))  # front-left, front-right, back-right, back-left


@dataclass(frozen=True)
class MazeTask:
    """A start cell and a goal cell (row, column)."""

    start_cell: Cell
    goal_cell: Cell


class MazeLayout:
    """A maze grid with cell <-> xy conversion, BFS distances and shortest cell paths.

    ``grid[i, j] == 1`` is a wall. Cell ``(i, j)`` has its centre at ``((j - 1) * unit, (i - 1) * unit)``.
    """

    def __init__(self, rows: Sequence[str] | np.ndarray, unit: float = MAZE_UNIT) -> None:
        if isinstance(rows, np.ndarray):
            grid = rows.astype(np.int8)
        else:
            grid = np.array([[int(c) for c in row] for row in rows], dtype=np.int8)
        if grid.ndim != 2 or not np.isin(grid, (0, 1)).all():
            raise ValueError("maze layout must be a 2-d grid of 0 (free) and 1 (wall)")
        if not (grid[0].all() and grid[-1].all() and grid[:, 0].all() and grid[:, -1].all()):
            raise ValueError("maze layout must be enclosed by walls")
        self.grid = grid
        self.unit = float(unit)
        self.offset = self.unit  # cell (1, 1) sits at the origin

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.grid.shape[0]), int(self.grid.shape[1])

    def is_free(self, cell: Cell) -> bool:
        i, j = cell
        return 0 <= i < self.grid.shape[0] and 0 <= j < self.grid.shape[1] and self.grid[i, j] == 0

    def free_cells(self) -> list[Cell]:
        """All free cells, in row-major order."""
        return [(int(i), int(j)) for i, j in zip(*np.nonzero(self.grid == 0), strict=True)]

    def cell_to_xy(self, cell: Cell) -> np.ndarray:
        """Centre of a cell in world coordinates."""
        i, j = cell
        return np.array([j * self.unit - self.offset, i * self.unit - self.offset])

    def xy_to_cell(self, xy: Sequence[float] | np.ndarray) -> Cell:
        """The cell containing a world position."""
        x, y = float(xy[0]), float(xy[1])
        return int(np.floor((y + self.offset) / self.unit + 0.5)), int(
            np.floor((x + self.offset) / self.unit + 0.5)
        )

    def bounds_xy(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) world corners of the whole grid, walls included."""
        rows, cols = self.shape
        low = np.array([-self.offset - self.unit / 2, -self.offset - self.unit / 2])
        high = low + np.array([cols * self.unit, rows * self.unit])
        return low, high

    def bfs_distances(self, source: Cell) -> np.ndarray:
        """BFS step counts from ``source`` to every cell (4-connected); -1 for walls and unreachable."""
        dist = np.full(self.grid.shape, -1, dtype=np.int64)
        if not self.is_free(source):
            return dist
        dist[source] = 0
        queue: deque[Cell] = deque([source])
        while queue:
            i, j = queue.popleft()
            for ni, nj in ((i - 1, j), (i, j - 1), (i + 1, j), (i, j + 1)):
                if self.is_free((ni, nj)) and dist[ni, nj] < 0:
                    dist[ni, nj] = dist[i, j] + 1
                    queue.append((ni, nj))
        return dist

    def shortest_path(self, start: Cell, goal: Cell) -> list[Cell]:
        """Cells of a shortest 4-connected path from ``start`` to ``goal``, both included ([] if none)."""
        dist = self.bfs_distances(goal)
        if not self.is_free(start) or dist[start] < 0:
            return []
        path = [start]
        while path[-1] != goal:
            path.append(self.next_cell_towards(path[-1], dist))
        return path

    def next_cell_towards(self, cell: Cell, dist_to_goal: np.ndarray) -> Cell:
        """The neighbour of ``cell`` one BFS step closer to the goal whose distance map is given."""
        i, j = cell
        best = cell
        for ni, nj in ((i - 1, j), (i, j - 1), (i + 1, j), (i, j + 1)):
            if self.is_free((ni, nj)) and 0 <= dist_to_goal[ni, nj] < dist_to_goal[best]:
                best = (ni, nj)
        return best

    def waypoints_xy(self, start_xy: np.ndarray, goal_xy: np.ndarray) -> np.ndarray:
        """Waypoints (N, 2) for going from ``start_xy`` to ``goal_xy``: the centres of the cells of a
        shortest path after the start cell, with the last one replaced by ``goal_xy`` itself."""
        path = self.shortest_path(self.xy_to_cell(start_xy), self.xy_to_cell(goal_xy))
        if not path:
            return np.zeros((0, 2))
        points = [self.cell_to_xy(c) for c in path[1:]] + [np.asarray(goal_xy, dtype=np.float64)]
        if len(path) > 1:
            points.pop(-2)
        return np.stack(points)

    def geodesic_distance(self, xy_a: np.ndarray, xy_b: np.ndarray) -> float:
        """Cell-BFS distance between two positions, in world units (inf if unreachable)."""
        steps = self.bfs_distances(self.xy_to_cell(xy_b))[self.xy_to_cell(xy_a)]
        return float(steps) * self.unit if steps >= 0 else float("inf")


def maze_layout(name: str) -> MazeLayout:
    """The named layout (``umaze``, ``medium`` or ``large``)."""
    if name not in MAZE_LAYOUTS:
        raise UserError(f"maze layout {name!r}: unknown; use one of {', '.join(MAZE_LAYOUTS)}")
    return MazeLayout(MAZE_LAYOUTS[name])


# ---------------------------------------------------------------------------------------------
# MJCF generation
# ---------------------------------------------------------------------------------------------


def _point_body_xml() -> tuple[str, str]:
    body = f"""
    <body name="agent" pos="0 0 {POINT_RADIUS}">
      {_CAMERA_XML}
      <joint name="slide_x" type="slide" axis="1 0 0" damping="{POINT_DAMPING}" limited="false"/>
      <joint name="slide_y" type="slide" axis="0 1 0" damping="{POINT_DAMPING}" limited="false"/>
      <geom name="agent_geom" type="sphere" size="{POINT_RADIUS}" mass="{POINT_MASS}"
            rgba=".95 .45 .1 1" contype="1" conaffinity="1" condim="3" friction="0 0 0"/>
    </body>"""
    actuators = f"""
    <motor name="force_x" joint="slide_x" gear="{POINT_GEAR}" ctrlrange="-1 1" ctrllimited="true"/>
    <motor name="force_y" joint="slide_y" gear="{POINT_GEAR}" ctrlrange="-1 1" ctrllimited="true"/>"""
    return body, actuators


def _ant_body_xml() -> tuple[str, str]:
    """A gymnasium-style ant: sphere torso, four legs of hip (yaw) and ankle (lift) hinges.

    The four legs are identical up to a rotation of 90 degrees about z: every ankle axis is the leg
    direction turned by +90 degrees, so a positive ankle angle points the foot down.
    """
    legs = []
    actuators = []
    for k, (dx, dy) in enumerate(ANT_LEG_DIRECTIONS, start=1):
        hip = (0.2 * dx, 0.2 * dy)
        foot = (0.4 * dx, 0.4 * dy)
        # One white leg breaks the ant's symmetry in pixels (as OGBench does).
        material = ' material="ant_white"' if k == 1 else ""
        legs.append(f"""
      <body name="leg_{k}" pos="0 0 0">
        <geom name="hip_geom_{k}" type="capsule" size="0.08" fromto="0 0 0 {hip[0]} {hip[1]} 0"{material}/>
        <body name="thigh_{k}" pos="{hip[0]} {hip[1]} 0">
          <joint name="hip_{k}" type="hinge" axis="0 0 1" range="-30 30"/>
          <geom name="thigh_geom_{k}" type="capsule" size="0.08" fromto="0 0 0 {hip[0]} {hip[1]} 0"{material}/>
          <body name="shin_{k}" pos="{hip[0]} {hip[1]} 0">
            <joint name="ankle_{k}" type="hinge" axis="{-dy} {dx} 0" range="30 70"/>
            <geom name="shin_geom_{k}" type="capsule" size="0.08" fromto="0 0 0 {foot[0]} {foot[1]} 0"{material}/>
          </body>
        </body>
      </body>""")
        actuators.append(
            f'<motor name="hip_{k}" joint="hip_{k}" gear="30" ctrlrange="-1 1" ctrllimited="true"/>'
        )
        actuators.append(
            f'<motor name="ankle_{k}" joint="ankle_{k}" gear="30" ctrlrange="-1 1" ctrllimited="true"/>'
        )
    body = f"""
    <body name="agent" pos="0 0 {ANT_TORSO_HEIGHT}">
      {_CAMERA_XML}
      <freejoint name="root"/>
      <geom name="torso_geom" type="sphere" size="0.25"/>
      {"".join(legs)}
    </body>"""
    return body, "\n    ".join(actuators)


def build_maze_mjcf(robot: str, layout: MazeLayout, frame_size: int = 64, fast_visuals: bool = True) -> str:
    """MJCF text of a maze with the given robot.

    ``fast_visuals=True`` sets ``offsamples=0``, ``shadowsize=0``, coarser sphere and capsule meshes,
    a frame-sized offscreen buffer and non-shadow-casting lights; ``False`` keeps MuJoCo's default
    visual settings (the render benchmark's baseline). The floor plane's third size (its render grid
    spacing) is one cell: MuJoCo's finer default-style grids cost most of the frame time at 64x64.
    """
    if robot == "point":
        body, actuators = _point_body_xml()
        option = f'<option timestep="{POINT_TIMESTEP}" integrator="implicitfast"/>'
        defaults = '<default><geom contype="1" conaffinity="1"/></default>'
        floor_collision = 'contype="0" conaffinity="0"'  # the ball floats at its radius: walls only
    elif robot == "ant":
        body, actuators = _ant_body_xml()
        option = f'<option timestep="{ANT_TIMESTEP}" integrator="RK4"/>'
        defaults = """<default>
      <joint limited="true" armature="1" damping="1"/>
      <geom condim="3" contype="1" conaffinity="0" margin="0.01" friction="1 0.5 0.5" solref=".02 1"
            solimp=".8 .8 .01" density="5.0" material="ant"/>
    </default>"""
        floor_collision = 'contype="1" conaffinity="1"'
    else:
        raise UserError(f"maze robot {robot!r}: unknown; use 'point' or 'ant'")

    low, high = layout.bounds_xy()
    centre, half = (low + high) / 2, (high - low) / 2
    rows, cols = layout.shape
    walls = []
    for i, j in zip(*np.nonzero(layout.grid == 1), strict=True):
        x, y = layout.cell_to_xy((int(i), int(j)))
        walls.append(
            f'<geom name="wall_{i}_{j}" type="box" pos="{x} {y} {WALL_HEIGHT / 2}" '
            f'size="{layout.unit / 2} {layout.unit / 2} {WALL_HEIGHT / 2}" material="wall" '
            'contype="1" conaffinity="1"/>'
        )
    if fast_visuals:
        quality = f'<quality offsamples="0" shadowsize="0" numslices="{FAST_NUMSLICES}" numstacks="{FAST_NUMSTACKS}"/>'
        offscreen = f'<global offwidth="{frame_size}" offheight="{frame_size}"/>'
        shadow = 'castshadow="false"'
    else:
        quality = offscreen = shadow = ""
    return f"""<mujoco model="{robot}_maze">
  <compiler angle="degree" inertiafromgeom="true"/>
  {option}
  <visual>
    {quality}
    {offscreen}
    <headlight ambient=".35 .35 .35" diffuse=".45 .45 .45" specular="0 0 0"/>
  </visual>
  {defaults}
  <asset>
    <texture name="floor_tex" type="2d" builtin="flat" rgb1=".5 .5 .5"
             width="{cols * FLOOR_TEXELS_PER_CELL}" height="{rows * FLOOR_TEXELS_PER_CELL}"/>
    <material name="floor" texture="floor_tex" texrepeat="1 1" texuniform="false"/>
    <material name="wall" rgba=".6 .6 .6 1"/>
    <material name="ant" rgba=".7 .5 .3 1"/>
    <material name="ant_white" rgba=".9 .9 .9 1"/>
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 10" dir="0.2 0.3 -1" diffuse=".5 .5 .5" specular="0 0 0" {shadow}/>
    <geom name="floor" type="plane" pos="{centre[0]} {centre[1]} 0" size="{half[0]} {half[1]} {layout.unit}"
          material="floor" {floor_collision}/>
    {"".join(walls)}
    {body}
  </worldbody>
  <actuator>
    {actuators}
  </actuator>
</mujoco>
"""


def floor_texture_rgb(layout: MazeLayout, texels_per_cell: int = FLOOR_TEXELS_PER_CELL) -> np.ndarray:
    """The floor texture, (rows * n, cols * n, 3) uint8, row 0 at the smallest y.

    Red rises with x and green with y (0..192, as OGBench's visual mazes); blue alternates
    between two levels from cell to cell.
    """
    rows, cols = layout.shape
    height, width = rows * texels_per_cell, cols * texels_per_cell
    u = (np.arange(width) + 0.5) / width  # along x
    v = (np.arange(height) + 0.5) / height  # along y
    red = np.broadcast_to((u * 192)[None, :], (height, width))
    green = np.broadcast_to((v * 192)[:, None], (height, width))
    cell_parity = (
        np.arange(height)[:, None] // texels_per_cell + np.arange(width)[None, :] // texels_per_cell
    ) % 2
    blue = np.where(cell_parity == 0, 96, 160)
    return np.stack([red, green, blue], axis=-1).astype(np.uint8)


def build_maze_model(
    robot: str, layout: MazeLayout, frame_size: int = 64, fast_visuals: bool = True
) -> mujoco.MjModel:
    """Compile the maze MJCF and write the position-coloured floor texture into the model."""
    model = mujoco.MjModel.from_xml_string(build_maze_mjcf(robot, layout, frame_size, fast_visuals))
    tex_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, "floor_tex")
    height, width = int(model.tex_height[tex_id]), int(model.tex_width[tex_id])
    nchannel = int(model.tex_nchannel[tex_id])
    adr = int(model.tex_adr[tex_id])
    rgb = floor_texture_rgb(layout)
    # MuJoCo maps texture row 0 to the plane's +y edge, so flip rows to put row 0 (small y) at -y.
    texels = np.ascontiguousarray(rgb[::-1])
    if nchannel == 4:
        texels = np.concatenate([texels, np.full((height, width, 1), 255, np.uint8)], axis=-1)
    model.tex_data[adr : adr + height * width * nchannel] = texels.reshape(-1)
    return model


def refresh_render_kinematics(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Compute what rendering reads (body/geom poses, subtree centres of mass, camera poses) for
    the current ``qpos``; ``mj_step`` leaves these one substep behind."""
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    mujoco.mj_camlight(model, data)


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
# Waypoint-following controllers (for a noisy-oracle data collector)
# ---------------------------------------------------------------------------------------------

# Ant gait parameters, found by a short random search on an open floor (about 1 unit/s there, i.e.
# a 4-unit cell in ~40 env steps): hip amplitude (rad), ankle centre and amplitude (rad), period
# (env steps), joint PD gains, ankle phase lead (rad).
ANT_GAIT = {
    "hip_amp": 0.5,
    "ankle_mid": 0.68,
    "ankle_amp": 0.42,
    "period": 9,
    "kp": 2.8,
    "kd": 0.28,
    "lead": -0.7,
}
_ANT_LEG_TANGENTS = np.array([(-dy, dx) for dx, dy in ANT_LEG_DIRECTIONS], dtype=np.float64) / np.sqrt(2.0)
_ANT_LEG_PHASES = np.array([0.0, np.pi, 0.0, np.pi])  # trot: diagonal legs move together


def torso_yaw(qpos: np.ndarray) -> float:
    """Heading (rad) of a free-joint body from its quaternion (w, x, y, z) at ``qpos[3:7]``."""
    w, x, y, z = qpos[3:7]
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


class WaypointController:
    """A scripted oracle that follows BFS waypoints to the goal, with optional Gaussian action noise.

    Each step it aims at the centre of the next cell on a shortest cell path (the goal position
    itself once in the goal cell). The point tracks a desired velocity (full speed 2.5 units/s).
    The ant uses a crude trot: an open-loop gait pattern whose hip swing is steered, in the torso
    frame, towards the waypoint, tracked by joint PD loops. It walks about 1.2 units/s, does not
    control its heading (it need not: the swing direction is recomputed from the current yaw), and
    cuts corners. Measured on this machine (state variant, 2 seeds x 5 fixed tasks, and 20 random
    tasks per layout): 100% success on UMaze, Medium and Large at action noise 0, 0.2 and 0.5, no
    flips; Large fixed tasks take 410-620 steps of the 1000 at noise 0 and up to ~750 at noise
    0.5. It is a scripted gait, not a learned policy: its motion is periodic and jerky, so ant
    data collected with it is less diverse than OGBench's (which used a trained low-level policy).
    """

    def __init__(
        self, env: MujocoMazeEnv, action_noise: float = 0.0, rng: np.random.Generator | None = None
    ) -> None:
        self.env = env
        self.action_noise = float(action_noise)
        self.rng = rng if rng is not None else np.random.default_rng()
        self._t = 0

    def reset(self) -> None:
        """Call after each ``env.reset``."""
        self._t = 0

    def target_xy(self) -> np.ndarray:
        """The current waypoint: the next cell centre on a shortest path, or the goal position."""
        env = self.env
        cell = env.maze.xy_to_cell(env.agent_xy)
        goal_dist = env.goal_bfs_distances
        if cell == env.goal_cell or not env.maze.is_free(cell) or goal_dist[cell] < 0:
            return env.goal_xy
        return env.maze.cell_to_xy(env.maze.next_cell_towards(cell, goal_dist))

    def clean_action(self) -> np.ndarray:
        """The noise-free action towards the current waypoint."""
        env = self.env
        offset = self.target_xy() - env.agent_xy
        if env.robot == "point":
            # Track a desired velocity (full speed beyond one unit, proportional inside it).
            max_speed = POINT_GEAR / POINT_DAMPING
            desired = max_speed * offset / max(float(np.linalg.norm(offset)), 1.0)
            velocity = env.data.qvel[:2]
            return np.clip((POINT_DAMPING * desired + 2.0 * (desired - velocity)) / POINT_GEAR, -1.0, 1.0)
        return self._ant_gait_action(offset)

    def _ant_gait_action(self, offset: np.ndarray) -> np.ndarray:
        gait = ANT_GAIT
        qpos, qvel = self.env.data.qpos, self.env.data.qvel
        yaw = torso_yaw(qpos)
        direction = offset / max(float(np.linalg.norm(offset)), 1.0)
        cos_yaw, sin_yaw = np.cos(yaw), np.sin(yaw)
        body_dir = np.array(
            [
                cos_yaw * direction[0] + sin_yaw * direction[1],
                -sin_yaw * direction[0] + cos_yaw * direction[1],
            ]
        )
        # A leg's hip swing moves its foot along the leg's tangent: swing it along the desired direction.
        swing = _ANT_LEG_TANGENTS @ body_dir
        phase = 2.0 * np.pi * self._t / gait["period"] + _ANT_LEG_PHASES
        target = np.empty(8)
        target[0::2] = gait["hip_amp"] * swing * np.cos(phase)
        target[1::2] = gait["ankle_mid"] + gait["ankle_amp"] * np.sin(phase + gait["lead"])
        return np.clip(gait["kp"] * (target - qpos[7:]) - gait["kd"] * qvel[6:], -1.0, 1.0)

    def __call__(self) -> np.ndarray:
        """The next action (float32), with noise of std ``action_noise``, clipped to [-1, 1]."""
        action = self.clean_action()
        self._t += 1
        if self.action_noise > 0:
            action = action + self.action_noise * self.rng.standard_normal(action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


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
