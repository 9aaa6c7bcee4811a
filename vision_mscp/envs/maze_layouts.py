"""Maze layouts and tasks of the MuJoCo mazes: the grids, the fixed evaluation tasks, and
:class:`MazeLayout` (cell <-> world conversion, BFS / geodesic distances, shortest cell paths).

Pure NumPy (no MuJoCo import): the env (:mod:`vision_mscp.envs.mujoco_maze`), the MJCF builder
(:mod:`vision_mscp.envs.mujoco_model`), the waypoint oracle and the evaluation all read these.
Cell ``(i, j)`` (row, column) has its centre at ``x = (j - 1) * unit, y = (i - 1) * unit``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vision_mscp.errors import UserError

Cell = tuple[int, int]

MAZE_UNIT = 4.0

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

    def free_neighbours(self, cell: Cell) -> list[Cell]:
        """The free cells one grid step from ``cell`` (up, left, down, right)."""
        i, j = cell
        return [c for c in ((i - 1, j), (i, j - 1), (i + 1, j), (i, j + 1)) if self.is_free(c)]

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
            cell = queue.popleft()
            for nxt in self.free_neighbours(cell):
                if dist[nxt] < 0:
                    dist[nxt] = dist[cell] + 1
                    queue.append(nxt)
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
        best = cell
        for nxt in self.free_neighbours(cell):
            if 0 <= dist_to_goal[nxt] < dist_to_goal[best]:
                best = nxt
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

    # ----- continuous geometry: straight lines and shortest paths of a point through the free cells

    #: how far (a share of a cell) the continuous geometry keeps a point from the walls: it closes the seams
    #: between neighbouring wall cells and the zero-width gaps where two walls touch at a corner
    WALL_CLEARANCE = 0.01

    def wall_boxes(self) -> np.ndarray:
        """(B, 4) world rectangles ``[x_low, y_low, x_high, y_high]`` of the wall cells, each grown by
        ``WALL_CLEARANCE`` of a cell on every side."""
        if not hasattr(self, "_wall_boxes"):
            centres = np.array([self.cell_to_xy((int(i), int(j))) for i, j in zip(*np.nonzero(self.grid == 1),
                                                                                    strict=True)])
            half = self.unit * (0.5 + self.WALL_CLEARANCE)
            self._wall_boxes = np.concatenate([centres - half, centres + half], axis=1)
        return self._wall_boxes

    def line_of_sight(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether the straight segment from each ``a`` to each ``b`` (broadcast, ``(..., 2)``) stays out of
        every (grown) wall box's interior; grazing a box's edge or corner is clear. Liang-Barsky clipping."""
        a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        boxes = self.wall_boxes() + np.array([1, 1, -1, -1]) * 1e-9 * self.unit  # open interiors
        start, delta = a[..., None, :], (b - a)[..., None, :]  # (..., 1, 2), against (B, 2) bounds
        low, high = boxes[:, :2], boxes[:, 2:]
        inside = (start > low) & (start < high)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_low, t_high = (low - start) / delta, (high - start) / delta
        still = delta == 0  # no motion on an axis: inside the slab for all t, or never
        t_enter = np.where(still, np.where(inside, -np.inf, np.inf), np.minimum(t_low, t_high)).max(-1)
        t_leave = np.where(still, np.where(inside, np.inf, -np.inf), np.maximum(t_low, t_high)).min(-1)
        hits = np.maximum(t_enter, 0.0) < np.minimum(t_leave, 1.0)
        return ~hits.any(-1)

    def wall_corners(self) -> np.ndarray:
        """(C, 2) the convex corners of the walls (grown boxes): the corners with wall in one of the four
        quadrants around them and free space in the other three, the only places where a shortest path
        of a point through the maze bends."""
        if not hasattr(self, "_wall_corners"):
            b = self.wall_boxes()
            corners = np.unique(np.concatenate([b[:, [0, 1]], b[:, [0, 3]], b[:, [2, 1]], b[:, [2, 3]]]), axis=0)
            probes = corners[:, None] + 1e-3 * self.unit * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
            in_wall = ((probes[..., None, :] > b[:, :2]) & (probes[..., None, :] < b[:, 2:])).all(-1).any(-1)
            self._wall_corners = corners[in_wall.sum(-1) == 1]
        return self._wall_corners

    def any_angle_distances(self, xy_a: np.ndarray, xy_b: np.ndarray, chunk: int = 1024) -> np.ndarray:
        """The exact geodesic: the length of the shortest path of a point from each ``xy_a[k]`` to
        ``xy_b[k]`` (``(N, 2)`` each) through the free cells, in world units; inf if none. The path is
        straight where the segment is clear, else it bends only at wall corners (a visibility graph).
        :meth:`geodesic_distance` counts cells instead, so it is constant within a cell and can differ
        from this by up to a few units."""
        xy_a, xy_b = np.atleast_2d(np.asarray(xy_a, np.float64)), np.atleast_2d(np.asarray(xy_b, np.float64))
        corners = self.wall_corners()
        if not hasattr(self, "_corner_paths"):
            d = np.linalg.norm(corners[:, None] - corners[None], axis=-1)
            d = np.where(self.line_of_sight(corners[:, None], corners[None]), d, np.inf)
            for k in range(len(corners)):  # Floyd-Warshall over the visibility graph
                d = np.minimum(d, d[:, k : k + 1] + d[k : k + 1, :])
            self._corner_paths = d
        out = np.empty(len(xy_a))
        for lo in range(0, len(xy_a), chunk):
            a, b = xy_a[lo : lo + chunk], xy_b[lo : lo + chunk]
            to_a = np.where(self.line_of_sight(a[:, None], corners[None]), np.linalg.norm(a[:, None] - corners, axis=-1), np.inf)
            to_b = np.where(self.line_of_sight(b[:, None], corners[None]), np.linalg.norm(b[:, None] - corners, axis=-1), np.inf)
            via = (to_a[:, :, None] + self._corner_paths[None] + to_b[:, None, :]).min(axis=(1, 2))
            out[lo : lo + chunk] = np.where(self.line_of_sight(a, b), np.linalg.norm(a - b, axis=-1), via)
        return out


def maze_layout(name: str) -> MazeLayout:
    """The named layout (``umaze``, ``medium`` or ``large``)."""
    if name not in MAZE_LAYOUTS:
        raise UserError(f"maze layout {name!r}: unknown; use one of {', '.join(MAZE_LAYOUTS)}")
    return MazeLayout(MAZE_LAYOUTS[name])
