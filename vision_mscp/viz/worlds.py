"""Ground truth for the visualisations: every state of a level rendered, where it is, how far from the goal.

A *world* is one level of one of our environments with a start and a goal:

* :class:`MazeWorld`: a Procgen-style maze level; a position is a ``(row, col)`` tile, every free
  tile is a candidate state, the true distance is the BFS maze distance in moves;
* :class:`MujocoWorld`: a MuJoCo point/ant maze; a position is ``(x, y)``, the candidate states are
  the agent (canonical pose, at rest) placed on a ``grid x grid`` lattice inside every free cell,
  the true distance is the cell-BFS distance times the cell size (Euclidean inside the goal's cell).

Positions are ``(2,)`` float arrays everywhere (NaN where unknown) so that maze and MuJoCo code can
share the figures. Ground truth is for display only: nothing here reaches a network.
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vision_mscp.envs import ALL_ENV_IDS, PROCGEN_MAZE_ID
from vision_mscp.errors import UserError

WALL_MAP_RGB = np.array([190, 150, 90], dtype=np.uint8)
FLOOR_MAP_RGB = np.array([28, 32, 44], dtype=np.uint8)


@dataclass
class CandidateSet:
    """States a latent can be matched to (by phi([x ; s])): frames, true positions and distances to the goal.

    Attributes:
        name: ``"level"`` (every rendered state of the level) or ``"dataset"``.
        frames: ``(K, H, W, 3)`` uint8.
        positions: ``(K, 2)`` float, NaN where unknown.
        distances: ``(K,)`` float true distance to the goal, NaN where unknown.
        source_indices: dataset frame indices (``name == "dataset"``), else None.
    """

    name: str
    frames: np.ndarray
    positions: np.ndarray
    distances: np.ndarray
    source_indices: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.frames.shape[0])


def parse_cell(text: str | Sequence[int] | None, what: str = "cell") -> tuple[int, int] | None:
    """``"3,5"`` (or ``"3 5"``, ``"(3, 5)"``) -> ``(3, 5)``; None stays None."""
    if text is None:
        return None
    if not isinstance(text, str):
        r, c = (int(v) for v in text)
        return r, c
    parts = [p for p in re.split(r"[\s,()\[\]]+", text.strip()) if p]
    if len(parts) != 2 or not all(re.fullmatch(r"-?\d+", p) for p in parts):
        raise UserError(f"{what} {text!r}: expected ROW,COL (two integers, e.g. 3,5)")
    return int(parts[0]), int(parts[1])


class VizWorld(ABC):
    """One level of one of our environments, with a start and a goal, fully rendered."""

    env_id: str
    start_position: np.ndarray
    goal_position: np.ndarray
    start_frame: np.ndarray
    goal_frame: np.ndarray
    candidates: CandidateSet

    @property
    def frame_shape(self) -> tuple[int, ...]:
        return tuple(self.goal_frame.shape)

    @abstractmethod
    def true_distance(self, positions: np.ndarray) -> np.ndarray:
        """True distance to the goal of ``(N, 2)`` positions: ``(N,)`` float, NaN where unknown."""

    @abstractmethod
    def pair_distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """True distance between ``a[i]`` and ``b[i]`` (both ``(N, 2)``, this level): ``(N,)`` float."""

    @abstractmethod
    def reached(self, position: np.ndarray) -> bool:
        """True when ``position`` counts as being at the goal (the env's success test)."""

    @abstractmethod
    def position_label(self, position: np.ndarray) -> str:
        """A short human label, e.g. ``"(3, 5)"`` or ``"(1.2, -0.4)"``."""

    @abstractmethod
    def frame_box(self, position: np.ndarray) -> tuple[float, float, float, float] | None:
        """Where ``position`` is on any frame of this level, as ``(x0, y0, w, h)`` pixels; None if it is not fixed."""

    @abstractmethod
    def own_frame_marker(self, position: np.ndarray) -> tuple[str, tuple[float, ...]]:
        """Marker of the agent on the frame rendered at ``position``: ``("box", (x0, y0, w, h))`` or ``("point", (x, y))``."""

    @abstractmethod
    def map_image(self) -> tuple[np.ndarray, tuple[float, float, float, float], str]:
        """A top-down map: ``(rgb, extent (left, right, bottom, top), origin)`` for ``imshow`` in map units."""

    @abstractmethod
    def map_xy(self, positions: np.ndarray) -> np.ndarray:
        """Map coordinates ``(N, 2)`` (x right, y as the map's extent) of ``(N, 2)`` positions."""

    @property
    @abstractmethod
    def map_tile(self) -> float:
        """Size of one cell in map units."""

    @property
    def map_marker(self) -> float:
        """Spacing of the candidate states in map units (the size a marker of one may take)."""
        return self.map_tile

    @abstractmethod
    def value_map_cells(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(cells (K, 2) int, frames (K, H, W, 3), walls (R, C) bool)``: one state per free cell, for value maps."""

    @abstractmethod
    def cell_positions(self, cells: np.ndarray) -> np.ndarray:
        """Positions ``(K, 2)`` of the states :meth:`value_map_cells` renders."""

    @abstractmethod
    def wall_blind_distance(self, positions: np.ndarray) -> np.ndarray:
        """A distance to the goal that ignores walls (Manhattan in tiles, Euclidean in MuJoCo): the baseline."""

    @abstractmethod
    def env_reset_options(self) -> dict[str, Any]:
        """``env.reset(options=...)`` that starts an episode at this start with this goal."""

    @abstractmethod
    def make_env(self) -> Any:
        """A fresh (unwrapped) env of this world's id, configured like the world."""

    @abstractmethod
    def position_from_info(self, info: dict[str, Any]) -> np.ndarray:
        """The true position in an env's ``info``."""

    @abstractmethod
    def describe(self) -> str:
        """One line: env, level, start and goal."""


# ---------------------------------------------------------------------------------------------- maze


class MazeWorld(VizWorld):
    """A Procgen-style maze level: positions are ``(row, col)`` tiles of the world grid."""

    def __init__(
        self,
        level_seed: int,
        frame_size: int = 64,
        start: Sequence[int] | None = None,
        goal: Sequence[int] | None = None,
        distribution_mode: str = "easy",
    ) -> None:
        from vision_mscp.envs.maze_core import WORLD_DIM, generate_level, get_renderer

        if distribution_mode not in WORLD_DIM:
            raise UserError(f"--distribution {distribution_mode!r}: unknown; use one of {', '.join(WORLD_DIM)}")
        if frame_size < WORLD_DIM[distribution_mode]:
            raise UserError(
                f"frame size {frame_size}: smaller than the {WORLD_DIM[distribution_mode]}-tile maze; "
                "the run was trained on frames too small for this maze"
            )
        try:
            self.level = generate_level(int(level_seed), distribution_mode)
        except ValueError as exc:
            raise UserError(f"--level {level_seed}: {exc}") from None
        self.env_id = PROCGEN_MAZE_ID
        self.distribution_mode = distribution_mode
        self.frame_size = int(frame_size)
        self.renderer = get_renderer(self.frame_size, self.level.world_dim)
        lv = self.level
        start_cell = lv.start_cell if start is None else self._free(start, "start")
        if goal is None:
            ends = lv.dead_end_far_cells(start=start_cell)
            d = lv.bfs_distances(start_cell)[ends[:, 0], ends[:, 1]]
            goal_cell = tuple(int(v) for v in ends[int(np.argmax(d))])  # the farthest dead end
        else:
            goal_cell = self._free(goal, "goal")
        if goal_cell == start_cell:
            raise UserError(f"--goal {goal_cell}: same cell as the start; choose another goal or --start")
        self.start_cell, self.goal_cell = tuple(start_cell), tuple(goal_cell)
        self.start_position = np.asarray(self.start_cell, dtype=np.float64)
        self.goal_position = np.asarray(self.goal_cell, dtype=np.float64)
        self._goal_dist = lv.bfs_distances(self.goal_cell)
        cells = lv.free_cells()
        frames = self.renderer.render_cells(lv, cells)
        self.start_frame = self.renderer.render(lv, self.start_cell)
        self.goal_frame = self.renderer.render(lv, self.goal_cell)
        positions = cells.astype(np.float64)
        self.candidates = CandidateSet("level", frames, positions, self.true_distance(positions))

    def _free(self, cell: Sequence[int], what: str) -> tuple[int, int]:
        r, c = int(cell[0]), int(cell[1])
        if not self.level.is_free((r, c)):
            free = self.level.free_cells()
            raise UserError(
                f"--{what} {r},{c}: not a free cell of level {self.level.seed} (a wall or outside the "
                f"{self.level.world_dim}x{self.level.world_dim} grid); free cells include "
                f"{', '.join(f'{a},{b}' for a, b in free[:: max(1, len(free) // 5)][:5].tolist())}"
            )
        return r, c

    def _cells(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        w = self.level.world_dim
        ok = np.isfinite(p).all(axis=1)
        cells = np.where(ok[:, None], p, 0).astype(np.int64)
        ok &= (cells >= 0).all(axis=1) & (cells < w).all(axis=1)
        cells = np.where(ok[:, None], cells, 0)
        ok &= ~self.level.walls[cells[:, 0], cells[:, 1]]
        return cells, ok

    def true_distance(self, positions: np.ndarray) -> np.ndarray:
        cells, ok = self._cells(positions)
        d = self._goal_dist[cells[:, 0], cells[:, 1]].astype(np.float64)
        return np.where(ok, d, np.nan)

    def pair_distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        ca, oka = self._cells(a)
        cb, okb = self._cells(b)
        out = np.full(len(ca), np.nan)
        for i in np.flatnonzero(oka & okb).tolist():
            out[i] = self.level.bfs_distances(cb[i])[ca[i, 0], ca[i, 1]]
        return out

    def reached(self, position: np.ndarray) -> bool:
        p = np.asarray(position, dtype=np.float64)
        return bool(np.isfinite(p).all() and tuple(p.astype(int)) == self.goal_cell)

    def position_label(self, position: np.ndarray) -> str:
        p = np.asarray(position, dtype=np.float64)
        if not np.isfinite(p).all():
            return "?"
        return f"({int(p[0])}, {int(p[1])})"

    def frame_box(self, position: np.ndarray) -> tuple[float, float, float, float] | None:
        p = np.asarray(position, dtype=np.float64)
        if not np.isfinite(p).all():
            return None
        r, c = int(p[0]), int(p[1])
        e = self.renderer.tile_edges
        return float(e[c]), float(e[r]), float(e[c + 1] - e[c]), float(e[r + 1] - e[r])

    def frame_centre(self, position: np.ndarray) -> tuple[float, float] | None:
        """Pixel centre ``(x, y)`` of a tile on the frame (None for an unknown position)."""
        box = self.frame_box(position)
        if box is None:
            return None
        return box[0] + box[2] / 2, box[1] + box[3] / 2

    def own_frame_marker(self, position: np.ndarray) -> tuple[str, tuple[float, ...]]:
        box = self.frame_box(position)
        return ("box", box) if box is not None else ("none", ())

    def map_image(self) -> tuple[np.ndarray, tuple[float, float, float, float], str]:
        w = float(self.level.world_dim)
        return np.asarray(self.renderer.background(self.level)), (0.0, w, w, 0.0), "upper"

    def map_xy(self, positions: np.ndarray) -> np.ndarray:
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        return np.stack([p[:, 1] + 0.5, p[:, 0] + 0.5], axis=1)

    @property
    def map_tile(self) -> float:
        return 1.0

    def value_map_cells(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.level.free_cells().copy(), self.candidates.frames, np.asarray(self.level.walls)

    def cell_positions(self, cells: np.ndarray) -> np.ndarray:
        return np.asarray(cells, dtype=np.float64).reshape(-1, 2)

    def wall_blind_distance(self, positions: np.ndarray) -> np.ndarray:
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        return np.abs(p - self.goal_position).sum(axis=1)

    def env_reset_options(self) -> dict[str, Any]:
        return {"level_seed": self.level.seed, "start_cell": self.start_cell, "goal_cell": self.goal_cell}

    def make_env(self) -> Any:
        from vision_mscp.envs.procgen_maze import ProcgenMazeEnv

        return ProcgenMazeEnv(distribution_mode=self.distribution_mode, frame_size=self.frame_size)

    def position_from_info(self, info: dict[str, Any]) -> np.ndarray:
        return np.asarray(info["agent_cell"], dtype=np.float64).reshape(2)

    def describe(self) -> str:
        return (
            f"{self.env_id} level {self.level.seed} ({self.distribution_mode}, {self.level.maze_dim}x"
            f"{self.level.maze_dim} maze), start {self.start_cell}, goal {self.goal_cell} "
            f"({int(self._goal_dist[self.start_cell])} moves apart)"
        )


# ---------------------------------------------------------------------------------------------- MuJoCo


def _mujoco_layout_of(env_id: str) -> str | None:
    m = re.search(r"Maze-(UMaze|Medium|Large)-v\d+$", env_id or "")
    return m.group(1).lower() if m else None


class MujocoWorld(VizWorld):
    """A MuJoCo point/ant maze: positions are ``(x, y)``; candidates are a ``grid x grid`` lattice per free cell."""

    def __init__(
        self,
        env_id: str,
        frame_size: int = 64,
        start: Sequence[int] | None = None,
        goal: Sequence[int] | None = None,
        grid: int = 3,
    ) -> None:
        import gymnasium as gym

        import vision_mscp.envs  # noqa: F401  (registers the ids)

        if grid < 1:
            raise UserError(f"--grid {grid}: use at least 1 (states per cell side)")
        self.env_id = env_id
        self.grid = int(grid)
        self.frame_size = int(frame_size)
        self.env = gym.make(env_id, frame_size=self.frame_size).unwrapped
        self.maze = self.env.maze
        unit = self.maze.unit
        task = self.env.tasks[0]
        start_cell = task.start_cell if start is None else self._free(start, "start")
        if goal is None:
            goal_cell = task.goal_cell
            if goal_cell == start_cell:
                dist = self.maze.bfs_distances(start_cell)
                goal_cell = tuple(int(v) for v in np.unravel_index(int(np.argmax(dist)), dist.shape))
        else:
            goal_cell = self._free(goal, "goal")
        if goal_cell == start_cell:
            raise UserError(f"--goal {goal_cell}: same cell as the start; choose another goal or --start")
        self.start_cell, self.goal_cell = tuple(start_cell), tuple(goal_cell)
        self.start_position = self.maze.cell_to_xy(self.start_cell).astype(np.float64)
        self.goal_position = self.maze.cell_to_xy(self.goal_cell).astype(np.float64)
        self.success_radius = float(self.env.success_radius)
        self._goal_bfs = self.maze.bfs_distances(self.goal_cell)
        offsets = np.linspace(-unit / 3, unit / 3, grid) if grid > 1 else np.zeros(1)
        positions = [
            self.maze.cell_to_xy(cell) + np.array([dx, dy])
            for cell in self.maze.free_cells()
            for dy in offsets
            for dx in offsets
        ]
        for p in (self.start_position, self.goal_position):  # both are states of the level too
            if not any(np.allclose(p, q) for q in positions):
                positions.append(p.copy())
        pos = np.asarray(positions, dtype=np.float64)
        frames = np.stack([self.env.render_at(p) for p in pos])
        self.start_frame = self.env.render_at(self.start_position)
        self.goal_frame = self.env.render_at(self.goal_position)
        self.candidates = CandidateSet("level", frames, pos, self.true_distance(pos))

    def _free(self, cell: Sequence[int], what: str) -> tuple[int, int]:
        r, c = int(cell[0]), int(cell[1])
        if not self.maze.is_free((r, c)):
            raise UserError(
                f"--{what} {r},{c}: not a free cell of the {self.env.layout_name} layout; free cells: "
                f"{', '.join(f'{a},{b}' for a, b in self.maze.free_cells()[:8])}"
            )
        return r, c

    def _cells(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        ok = np.isfinite(p).all(axis=1)
        cells = np.array(
            [self.maze.xy_to_cell(q) if f else (0, 0) for q, f in zip(p, ok, strict=True)], dtype=np.int64
        ).reshape(-1, 2)
        ok &= np.array([self.maze.is_free((int(a), int(b))) for a, b in cells], dtype=bool).reshape(-1)
        return cells, ok

    def true_distance(self, positions: np.ndarray) -> np.ndarray:
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        cells, ok = self._cells(p)
        steps = self._goal_bfs[cells[:, 0], cells[:, 1]].astype(np.float64)
        same = (cells == np.asarray(self.goal_cell)).all(axis=1)
        euclid = np.linalg.norm(p - self.goal_position, axis=1)
        d = np.where(same, euclid, steps * self.maze.unit)
        return np.where(ok & (steps >= 0), d, np.nan)

    def pair_distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
        b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
        ca, oka = self._cells(a)
        cb, okb = self._cells(b)
        out = np.full(len(a), np.nan)
        for i in np.flatnonzero(oka & okb).tolist():
            if (ca[i] == cb[i]).all():
                out[i] = float(np.linalg.norm(a[i] - b[i]))
            else:
                steps = self.maze.bfs_distances((int(cb[i, 0]), int(cb[i, 1])))[ca[i, 0], ca[i, 1]]
                out[i] = float(steps) * self.maze.unit if steps >= 0 else np.nan
        return out

    def reached(self, position: np.ndarray) -> bool:
        p = np.asarray(position, dtype=np.float64)
        return bool(np.isfinite(p).all() and np.linalg.norm(p - self.goal_position) <= self.success_radius)

    def position_label(self, position: np.ndarray) -> str:
        p = np.asarray(position, dtype=np.float64)
        if not np.isfinite(p).all():
            return "?"
        return f"({p[0]:.1f}, {p[1]:.1f})"

    def frame_box(self, position: np.ndarray) -> tuple[float, float, float, float] | None:
        return None  # the tracking camera moves with the agent

    def own_frame_marker(self, position: np.ndarray) -> tuple[str, tuple[float, ...]]:
        # the trackcom camera projects the agent's centre of mass onto the image centre
        h, w = self.frame_shape[:2]
        return "point", (w / 2.0, h / 2.0)

    def map_image(self) -> tuple[np.ndarray, tuple[float, float, float, float], str]:
        grid = self.maze.grid.astype(bool)
        rgb = np.where(grid[..., None], WALL_MAP_RGB, FLOOR_MAP_RGB).astype(np.uint8)
        low, high = self.maze.bounds_xy()
        # grid row i is y = (i - 1) * unit: row 0 at the bottom of the map
        return rgb, (float(low[0]), float(high[0]), float(low[1]), float(high[1])), "lower"

    def map_xy(self, positions: np.ndarray) -> np.ndarray:
        return np.asarray(positions, dtype=np.float64).reshape(-1, 2)

    @property
    def map_tile(self) -> float:
        return float(self.maze.unit)

    @property
    def map_marker(self) -> float:
        return float(self.maze.unit) / self.grid

    def value_map_cells(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cells = np.asarray(self.maze.free_cells(), dtype=np.int64)
        frames = np.stack([self.env.render_at(self.maze.cell_to_xy(tuple(c))) for c in cells.tolist()])
        return cells, frames, self.maze.grid.astype(bool)

    def cell_positions(self, cells: np.ndarray) -> np.ndarray:
        return np.stack([self.maze.cell_to_xy((int(r), int(c))) for r, c in np.asarray(cells).reshape(-1, 2)])

    def wall_blind_distance(self, positions: np.ndarray) -> np.ndarray:
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        return np.linalg.norm(p - self.goal_position, axis=1)

    def env_reset_options(self) -> dict[str, Any]:
        return {
            "start_cell": self.start_cell, "goal_cell": self.goal_cell,
            "start_xy": self.start_position.copy(), "goal_xy": self.goal_position.copy(),
        }

    def make_env(self) -> Any:
        import gymnasium as gym

        return gym.make(self.env_id, frame_size=self.frame_size).unwrapped

    def position_from_info(self, info: dict[str, Any]) -> np.ndarray:
        return np.asarray(info["agent_xy"], dtype=np.float64).reshape(2)

    def describe(self) -> str:
        d = self._goal_bfs[self.start_cell]
        return (
            f"{self.env_id} ({self.env.layout_name} layout), start cell {self.start_cell}, goal cell "
            f"{self.goal_cell} ({int(d)} cells apart)"
        )

    def close(self) -> None:
        self.env.close()


def make_world(
    env_id: str,
    level: int | None = None,
    frame_size: int = 64,
    start: Sequence[int] | None = None,
    goal: Sequence[int] | None = None,
    distribution_mode: str = "easy",
    grid: int = 3,
) -> VizWorld:
    """The world of an env id: a maze level (``level`` required) or a MuJoCo maze (``level`` unused)."""
    if env_id == PROCGEN_MAZE_ID:
        if level is None:
            raise UserError(f"--env {env_id}: give --level L (a level seed; held-out test levels start at 1000000)")
        return MazeWorld(int(level), frame_size, start, goal, distribution_mode)
    if env_id in ALL_ENV_IDS:
        if level is not None:
            raise UserError(f"--level {level}: applies to {PROCGEN_MAZE_ID} only; {env_id} has one fixed layout")
        return MujocoWorld(env_id, frame_size, start, goal, grid)
    raise UserError(f"--env {env_id!r}: not one of our environments; use one of {', '.join(ALL_ENV_IDS)}")


# ---------------------------------------------------------------------------------------------- datasets


class DatasetTruth:
    """The ground truth of a dataset's frames, where its sidecar has it, in a world's terms.

    Maze: ``agent_cell`` (+ ``level_id`` for distances); MuJoCo: ``agent_xy`` (distances only when the
    dataset was collected in the same layout). Without a sidecar every position is NaN.
    """

    def __init__(self, dataset: Any, world: VizWorld) -> None:
        self.dataset = dataset
        self.world = world
        names = set(dataset.sidecar_names)
        collect = (dataset.info.get("extra") or {}).get("collect") or {}
        self.kind: str | None = None
        self.level_ids: np.ndarray | None = None
        self.same_layout = False
        if isinstance(world, MazeWorld) and "agent_cell" in names:
            self.kind = "cell"
            self.positions_all = np.asarray(dataset.sidecar("agent_cell"), dtype=np.float64).reshape(-1, 2)
            if "level_id" in names:
                self.level_ids = np.asarray(dataset.sidecar("level_id"), dtype=np.int64).reshape(-1)
            self.distribution_mode = str(collect.get("distribution", world.distribution_mode))
        elif isinstance(world, MujocoWorld) and "agent_xy" in names:
            self.kind = "xy"
            self.positions_all = np.asarray(dataset.sidecar("agent_xy"), dtype=np.float64).reshape(-1, 2)
            layout = _mujoco_layout_of(str(collect.get("env", "")))
            self.same_layout = layout is not None and layout == _mujoco_layout_of(world.env_id)

    def positions(self, idx: np.ndarray) -> np.ndarray:
        """True positions of dataset frames ``idx``: ``(N, 2)``, NaN when unknown."""
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        if self.kind is None:
            return np.full((len(idx), 2), np.nan)
        return self.positions_all[idx]

    def in_world(self, idx: np.ndarray) -> np.ndarray:
        """Which frames ``idx`` show this world's level (so their distance to its goal means something)."""
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        if self.kind == "cell":
            if self.level_ids is None:
                return np.zeros(len(idx), dtype=bool)
            return self.level_ids[idx] == self.world.level.seed  # type: ignore[attr-defined]
        if self.kind == "xy":
            return np.full(len(idx), self.same_layout)
        return np.zeros(len(idx), dtype=bool)

    def distance_to_goal(self, idx: np.ndarray) -> np.ndarray:
        """True distance of frames ``idx`` to the world's goal (NaN for frames of other levels/layouts)."""
        d = self.world.true_distance(self.positions(idx))
        return np.where(self.in_world(idx), d, np.nan)

    def pair_distance(self, state_idx: np.ndarray, goal_idx: np.ndarray) -> np.ndarray:
        """True distance between dataset frames ``state_idx[i]`` and ``goal_idx[i]`` of the same episode."""
        s = np.asarray(state_idx, dtype=np.int64).reshape(-1)
        g = np.asarray(goal_idx, dtype=np.int64).reshape(-1)
        out = np.full(len(s), np.nan)
        if self.kind == "cell" and self.level_ids is not None:
            from vision_mscp.envs.maze_core import generate_level

            cells = self.positions_all.astype(np.int64)
            for i in range(len(s)):
                level = generate_level(int(self.level_ids[s[i]]), self.distribution_mode)
                a, b = cells[s[i]], cells[g[i]]
                if level.is_free(a) and level.is_free(b):
                    out[i] = level.bfs_distances(b)[a[0], a[1]]
        elif self.kind == "xy" and self.same_layout:
            out = self.world.pair_distance(self.positions_all[s], self.positions_all[g])
        return out


def dataset_candidates(dataset: Any, world: VizWorld, max_candidates: int = 2048, seed: int = 0) -> CandidateSet:
    """Dataset frames as neighbour candidates: the frames of the world's level where the sidecar says which
    (maze ``level_id``), otherwise every frame; at most ``max_candidates`` (a seeded random subset)."""
    truth = DatasetTruth(dataset, world)
    n = dataset.num_frames
    idx = np.arange(n)
    if truth.kind == "cell" and truth.level_ids is not None:
        idx = idx[truth.in_world(idx)]
        if len(idx) == 0:
            raise UserError(
                f"{dataset.root}: no frame of level {world.level.seed} in the dataset; "  # type: ignore[attr-defined]
                "use --neighbours level, or a --level the dataset covers"
            )
    if len(idx) > max_candidates:
        idx = np.sort(np.random.default_rng(seed).choice(idx, size=max_candidates, replace=False))
    frames = np.asarray(dataset.frames[idx])
    if frames.shape[1:] != world.frame_shape:
        raise UserError(
            f"{dataset.root}: frames are {frames.shape[1:]}, the env renders {world.frame_shape}; use --neighbours level"
        )
    return CandidateSet("dataset", frames, truth.positions(idx), truth.distance_to_goal(idx), idx)
