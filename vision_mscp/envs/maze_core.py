"""Procgen-style maze: level generation, ground-truth geometry and a fast NumPy renderer.

The rules follow Procgen's ``maze`` game (``procgen/src/games/maze.cpp`` and ``mazegen.cpp``):

- The world is a square of ``world_dim`` tiles: 15 in "easy", 25 in "hard". A level draws an odd
  ``maze_dim`` uniformly from {3, 5, ..., world_dim} (3..15 easy, 3..25 hard), carves a perfect
  maze of ``maze_dim x maze_dim`` tiles with randomised Kruskal, and centres it in the world; every
  tile outside the maze is wall, as is everything beyond the world's edge.
- Kruskal's nodes are the tiles at even maze coordinates; the tile between two nodes is a wall
  until Kruskal removes it. The result is a tree: one path between any two free tiles.
- The agent starts on the maze's bottom-left tile on screen (Procgen's maze tile (0, 0), whose y
  axis points up) and each action moves it one tile; a move into a wall does nothing.

Representation used everywhere in this package: ``walls`` is a ``(world_dim, world_dim)`` bool
array indexed ``[row, col]`` with row 0 at the top of the frame; a *cell* is a ``(row, col)``
tuple of world-tile coordinates (the same coordinates the frame shows, margin included).

Actions (Procgen's 15 combos, ``set_action_xy`` with the maze's "horizontal wins" rule):
0 LEFT+DOWN, 1 LEFT, 2 LEFT+UP -> col - 1; 3 DOWN -> row + 1; 4 no-op; 5 UP -> row - 1;
6 RIGHT+DOWN, 7 RIGHT, 8 RIGHT+UP -> col + 1; 9..14 (Procgen's D, A, W, S, Q, E keys) -> no-op.
The compact 5-action space maps 0 no-op, 1 left, 2 right, 3 up, 4 down (``COMPACT5_TO_PROCGEN15``).

Frames: the whole world is drawn into ``frame_size x frame_size`` pixels (tile ``t`` covers pixels
``[ceil(t*S/W), ceil((t+1)*S/W))``), walls in sand, floor dark, the agent as a top-down mouse
sprite. No goal marker is drawn: the goal is given as a frame of the agent standing on the goal
tile, so a frame depends on (level, agent cell) only and a goal frame is exactly the frame the env
shows when the agent stands there. The sprite has no facing direction for the same reason.
"""

from __future__ import annotations

import functools
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

Cell = tuple[int, int]

WORLD_DIM: dict[str, int] = {"easy": 15, "hard": 25, "small": 15}
# "small" is ours, not Procgen's: mazes of 5..9 cells drawn in the easy world (same pixels per
# tile), for pretraining that finishes on a 2-core CPU (configs/procgen_maze_cpu.yaml).
SMALL_MAZE_DIMS = (5, 7, 9)
DISTRIBUTION_MODES = tuple(WORLD_DIM)

# Held-out test levels start here; unlimited training levels (num_levels=0) stay below it.
TEST_LEVEL_START = 1_000_000
MAX_LEVEL_SEED = 2**31 - 1

NUM_PROCGEN_ACTIONS = 15
NOOP_PROCGEN = 4
LEFT_PROCGEN, DOWN_PROCGEN, UP_PROCGEN, RIGHT_PROCGEN = 1, 3, 5, 7
# (d_row, d_col) per Procgen action: row grows downwards on screen.
PROCGEN15_DELTAS = np.zeros((NUM_PROCGEN_ACTIONS, 2), dtype=np.int64)
PROCGEN15_DELTAS[[0, 1, 2], 1] = -1
PROCGEN15_DELTAS[3, 0] = 1
PROCGEN15_DELTAS[5, 0] = -1
PROCGEN15_DELTAS[[6, 7, 8], 1] = 1
PROCGEN15_DELTAS.setflags(write=False)

# compact action k == Procgen action COMPACT5_TO_PROCGEN15[k]: no-op, left, right, up, down.
COMPACT5_TO_PROCGEN15 = np.array([NOOP_PROCGEN, LEFT_PROCGEN, RIGHT_PROCGEN, UP_PROCGEN, DOWN_PROCGEN])
COMPACT5_TO_PROCGEN15.setflags(write=False)
COMPACT5_DELTAS = PROCGEN15_DELTAS[COMPACT5_TO_PROCGEN15]
COMPACT5_DELTAS.setflags(write=False)
ACTION_SPACE_KINDS = ("procgen15", "compact5")
GOAL_MODES = ("dead_end_far", "random")

# Colours (RGB uint8).
WALL_RGB = np.array([190, 150, 90], dtype=np.uint8)
FLOOR_RGB = np.array([28, 32, 44], dtype=np.uint8)
MOUSE_BODY_RGB = np.array([235, 235, 240], dtype=np.float64)
MOUSE_EAR_RGB = np.array([255, 140, 170], dtype=np.float64)
MOUSE_EYE_RGB = np.array([20, 20, 20], dtype=np.float64)

#: The four moves as (d_row, d_col): left, down, up, right.
MOVE_DELTAS = ((0, -1), (1, 0), (-1, 0), (0, 1))


def action_deltas(action_space_kind: str) -> np.ndarray:
    """The ``(n_actions, 2)`` table of ``(d_row, d_col)`` moves for an action-space kind."""
    if action_space_kind == "procgen15":
        return PROCGEN15_DELTAS
    if action_space_kind == "compact5":
        return COMPACT5_DELTAS
    raise ValueError(f"action_space_kind must be one of {ACTION_SPACE_KINDS}, got {action_space_kind!r}")


def _delta_to_action(action_space_kind: str) -> dict[tuple[int, int], int]:
    table = action_deltas(action_space_kind)
    # The first action with each delta: LEFT=1, DOWN=3, NOOP=4, UP=5, RIGHT=7 for procgen15 (ties
    # such as 0/1/2 resolve to the pure direction, which comes first among 1, 3, 4, 5, 7).
    out: dict[tuple[int, int], int] = {}
    preferred = (1, 3, 4, 5, 7) if action_space_kind == "procgen15" else range(len(table))
    for a in preferred:
        out.setdefault((int(table[a, 0]), int(table[a, 1])), int(a))
    return out


_DELTA_TO_ACTION = {kind: _delta_to_action(kind) for kind in ACTION_SPACE_KINDS}


def move_action(action_space_kind: str, delta: Sequence[int]) -> int:
    """The action that moves by ``delta`` = (d_row, d_col) (a pure direction; (0, 0) is the no-op)."""
    return _DELTA_TO_ACTION[action_space_kind][(int(delta[0]), int(delta[1]))]


def moving_actions(action_space_kind: str) -> np.ndarray:
    """One action per direction of move, left, down, up, right (Procgen's 1, 3, 5, 7; the compact 1..4).

    Random moves drawn from these go each way w.p. 1/4; of Procgen's 15 actions, 7 do nothing and 3 each
    go left and right, 1 each up and down.
    """
    return np.array([move_action(action_space_kind, d) for d in MOVE_DELTAS])


def level_seeds(split: str, num_levels: int, start: int = 0) -> np.ndarray:
    """Level seeds of a split: train = ``[start, start+N)``, test = ``TEST_LEVEL_START + [start, start+N)``.

    Training levels use seeds below ``TEST_LEVEL_START`` (``num_levels`` levels from ``start_level``
    as in Procgen); held-out test levels come from the disjoint range at and above it. An env made
    with ``start_level=TEST_LEVEL_START, num_levels=N`` plays exactly ``level_seeds("test", N)``.
    """
    if num_levels <= 0:
        raise ValueError(f"num_levels must be positive, got {num_levels}")
    if start < 0:
        raise ValueError(f"start must be >= 0, got {start}")
    if split == "train":
        if start + num_levels > TEST_LEVEL_START:
            raise ValueError(f"train levels must stay below TEST_LEVEL_START={TEST_LEVEL_START}")
        return np.arange(start, start + num_levels, dtype=np.int64)
    if split == "test":
        if TEST_LEVEL_START + start + num_levels > MAX_LEVEL_SEED:
            raise ValueError("test level range exceeds MAX_LEVEL_SEED")
        return np.arange(TEST_LEVEL_START + start, TEST_LEVEL_START + start + num_levels, dtype=np.int64)
    raise ValueError(f"split must be 'train' or 'test', got {split!r}")


def level_seed_range(num_levels: int, start_level: int) -> tuple[int, int]:
    """The half-open range ``[lo, hi)`` that an env with these Procgen-style options draws levels from.

    ``num_levels > 0``: ``[start_level, start_level + num_levels)``. ``num_levels == 0`` (unlimited):
    up to ``TEST_LEVEL_START`` when ``start_level`` is a training seed (so unlimited training never
    meets a test level), otherwise up to ``MAX_LEVEL_SEED``.
    """
    if num_levels < 0 or start_level < 0:
        raise ValueError(f"num_levels and start_level must be >= 0, got {num_levels}, {start_level}")
    if num_levels > 0:
        hi = start_level + num_levels
    else:
        hi = TEST_LEVEL_START if start_level < TEST_LEVEL_START else MAX_LEVEL_SEED
    if hi > MAX_LEVEL_SEED or hi <= start_level:
        raise ValueError(f"empty or too large level range [{start_level}, {hi})")
    return start_level, hi


@dataclass(eq=False)
class MazeLevel:
    """One maze level: its walls plus ground-truth geometry (for evaluation, the oracle and data only).

    Attributes:
        seed: the level seed that generated it.
        distribution_mode: "easy" or "hard".
        walls: ``(world_dim, world_dim)`` bool, True where a tile is wall.
        maze_dim: side of the carved maze in tiles (odd).
        margin: tiles of wall between the world's edge and the maze.
        start_cell: the agent's start, the maze's bottom-left tile on screen.
    """

    seed: int
    distribution_mode: str
    walls: np.ndarray
    maze_dim: int
    margin: int
    start_cell: Cell
    _free_cells: np.ndarray = field(init=False, repr=False)
    _neighbours: dict[int, tuple[int, ...]] = field(init=False, repr=False)
    _dist_cache: dict[int, np.ndarray] = field(init=False, repr=False, default_factory=dict)
    _padded_walls: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.walls.setflags(write=False)
        free = np.argwhere(~self.walls)
        free.setflags(write=False)
        self._free_cells = free
        w = self.world_dim
        padded = np.ones((w + 2, w + 2), dtype=bool)
        padded[1:-1, 1:-1] = self.walls
        padded.setflags(write=False)
        self._padded_walls = padded
        neighbours: dict[int, tuple[int, ...]] = {}
        for r, c in free.tolist():
            neighbours[r * w + c] = tuple(
                (r + dr) * w + (c + dc) for dr, dc in MOVE_DELTAS if not padded[r + dr + 1, c + dc + 1]
            )
        self._neighbours = neighbours

    @property
    def world_dim(self) -> int:
        """Side of the world in tiles (15 easy, 25 hard)."""
        return int(self.walls.shape[0])

    @property
    def padded_walls(self) -> np.ndarray:
        """``walls`` with a one-tile wall border: ``padded_walls[r + 1, c + 1] == walls[r, c]``."""
        return self._padded_walls

    def free_cells(self) -> np.ndarray:
        """All free tiles as an ``(K, 2)`` int array of ``(row, col)``, in row-major order."""
        return self._free_cells

    def is_free(self, cell: Sequence[int]) -> bool:
        """True when ``cell`` lies in the world and is not a wall."""
        r, c = int(cell[0]), int(cell[1])
        if 0 <= r < self.world_dim and 0 <= c < self.world_dim:
            return not bool(self.walls[r, c])
        return False

    def _check_free(self, cell: Sequence[int]) -> Cell:
        r, c = int(cell[0]), int(cell[1])
        if not (0 <= r < self.world_dim and 0 <= c < self.world_dim) or self.walls[r, c]:
            raise ValueError(f"cell {(r, c)} is not a free tile of level {self.seed}")
        return r, c

    def neighbours(self, cell: Sequence[int]) -> list[Cell]:
        """Free tiles one move away from ``cell``."""
        r, c = self._check_free(cell)
        w = self.world_dim
        return [divmod(i, w) for i in self._neighbours[r * w + c]]

    def bfs_distances(self, cell: Sequence[int]) -> np.ndarray:
        """Shortest-path lengths (in moves) from ``cell`` to every tile: ``(world_dim, world_dim)`` int32, -1 on walls.

        The result is cached per level and read-only.
        """
        r, c = self._check_free(cell)
        w = self.world_dim
        src = r * w + c
        cached = self._dist_cache.get(src)
        if cached is not None:
            return cached
        dist = [-1] * (w * w)
        dist[src] = 0
        queue = [src]
        nbrs = self._neighbours
        for u in queue:  # the list grows while it is walked: a FIFO queue
            du = dist[u] + 1
            for v in nbrs[u]:
                if dist[v] < 0:
                    dist[v] = du
                    queue.append(v)
        out = np.asarray(dist, dtype=np.int32).reshape(w, w)
        out.setflags(write=False)
        self._dist_cache[src] = out
        return out

    def distance(self, a: Sequence[int], b: Sequence[int]) -> int:
        """Shortest-path length in moves between two free tiles."""
        return int(self.bfs_distances(b)[int(a[0]), int(a[1])])

    def all_pairs_distances(self) -> np.ndarray:
        """``(K, K)`` int32 matrix of distances between ``free_cells()[i]`` and ``free_cells()[j]``."""
        free = self._free_cells
        return np.stack([self.bfs_distances(cell)[free[:, 0], free[:, 1]] for cell in free.tolist()])

    def next_cell(self, cell: Sequence[int], action: int, action_space_kind: str = "procgen15") -> Cell:
        """The tile the agent is on after taking ``action`` from ``cell`` (walls block the move)."""
        r, c = int(cell[0]), int(cell[1])
        dr, dc = action_deltas(action_space_kind)[int(action)]
        nr, nc = r + int(dr), c + int(dc)
        if self._padded_walls[nr + 1, nc + 1]:
            return r, c
        return nr, nc

    def shortest_path_action(
        self, cell: Sequence[int], goal: Sequence[int], action_space_kind: str = "procgen15"
    ) -> int:
        """An action that takes ``cell`` one move closer to ``goal`` (the no-op when already there).

        In a perfect maze the next tile on the shortest path is unique, so the action is too
        (as a pure direction: Procgen's 1, 3, 5 or 7, or the compact 1..4).
        """
        r, c = self._check_free(cell)
        dist = self.bfs_distances(goal)
        d = int(dist[r, c])
        delta_to_action = _DELTA_TO_ACTION[action_space_kind]
        if d == 0:
            return delta_to_action[(0, 0)]
        for dr, dc in MOVE_DELTAS:
            nr, nc = r + dr, c + dc
            if not self._padded_walls[nr + 1, nc + 1] and dist[nr, nc] == d - 1:
                return delta_to_action[(dr, dc)]
        raise AssertionError(
            "unreachable: a free tile of a connected maze has a neighbour closer to the goal"
        )

    def dead_end_cells(self) -> np.ndarray:
        """Free tiles with exactly one free neighbour, as ``(M, 2)`` ``(row, col)`` (row-major)."""
        w = self.world_dim
        free = self._free_cells
        degree = np.array([len(self._neighbours[r * w + c]) for r, c in free.tolist()])
        return free[degree == 1]

    def dead_end_far_cells(self, far_fraction: float = 0.5, start: Sequence[int] | None = None) -> np.ndarray:
        """Evaluation goal candidates: dead ends other than ``start`` that lie far from it.

        Keeps the dead ends whose maze distance from ``start`` (default: the level's start) is at
        least ``far_fraction`` times that of the farthest dead end. Never empty: a tree with two or
        more tiles has at least two leaves, so one is left after removing the start.
        """
        start = self.start_cell if start is None else self._check_free(start)
        ends = self.dead_end_cells()
        ends = ends[(ends[:, 0] != start[0]) | (ends[:, 1] != start[1])]
        d = self.bfs_distances(start)[ends[:, 0], ends[:, 1]]
        return ends[d >= far_fraction * d.max()]

    def goal_candidates(
        self, goal_mode: str, far_fraction: float = 0.5, start: Sequence[int] | None = None
    ) -> np.ndarray:
        """Cells a goal is drawn from: far dead ends, or (``"random"``) every free tile but ``start``."""
        if goal_mode == "dead_end_far":
            return self.dead_end_far_cells(far_fraction, start)
        if goal_mode == "random":
            start = self.start_cell if start is None else self._check_free(start)
            free = self._free_cells
            return free[(free[:, 0] != start[0]) | (free[:, 1] != start[1])]
        raise ValueError(f"goal_mode must be one of {GOAL_MODES}, got {goal_mode!r}")

    def render_agent_at(self, cell: Sequence[int], frame_size: int = 64) -> np.ndarray:
        """The frame with the agent standing on ``cell``: ``(frame_size, frame_size, 3)`` uint8."""
        return get_renderer(frame_size, self.world_dim).render(self, self._check_free(cell))


def carve_kruskal_maze(rng: np.random.Generator, maze_dim: int) -> np.ndarray:
    """Randomised Kruskal on a ``maze_dim x maze_dim`` tile grid (odd side): True where a tile is wall.

    Nodes are the tiles at even (row, col); every wall tile between two nodes is a candidate edge,
    visited in a random order (as Procgen's repeated uniform pick-and-erase), and removed when
    it joins two different components. All nodes end up free and joined in one spanning tree.
    """
    if maze_dim < 3 or maze_dim % 2 == 0:
        raise ValueError(f"maze_dim must be odd and >= 3, got {maze_dim}")
    n = (maze_dim + 1) // 2
    walls = np.ones((maze_dim, maze_dim), dtype=bool)
    walls[::2, ::2] = False
    # Candidate edges: node (i, j) -- (i, j + 1) and node (i, j) -- (i + 1, j).
    edges = [(i * n + j, i * n + j + 1, 2 * i, 2 * j + 1) for i in range(n) for j in range(n - 1)]
    edges += [(i * n + j, (i + 1) * n + j, 2 * i + 1, 2 * j) for i in range(n - 1) for j in range(n)]
    parent = list(range(n * n))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    remaining = n * n - 1
    for k in rng.permutation(len(edges)).tolist():
        a, b, wr, wc = edges[k]
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
            walls[wr, wc] = False
            remaining -= 1
            if remaining == 0:
                break
    return walls


def _generate_level(seed: int, distribution_mode: str) -> MazeLevel:
    if distribution_mode not in WORLD_DIM:
        raise ValueError(f"distribution_mode must be one of {DISTRIBUTION_MODES}, got {distribution_mode!r}")
    if not 0 <= int(seed) <= MAX_LEVEL_SEED:
        raise ValueError(f"level seed must lie in [0, {MAX_LEVEL_SEED}], got {seed}")
    world_dim = WORLD_DIM[distribution_mode]
    rng = np.random.default_rng(int(seed))
    if distribution_mode == "small":
        maze_dim = int(SMALL_MAZE_DIMS[int(rng.integers(len(SMALL_MAZE_DIMS)))])
    else:
        maze_dim = int(rng.integers((world_dim - 1) // 2)) * 2 + 3  # as Procgen: randn((W - 1) / 2) * 2 + 3
    margin = (world_dim - maze_dim) // 2
    walls = np.ones((world_dim, world_dim), dtype=bool)
    walls[margin : margin + maze_dim, margin : margin + maze_dim] = carve_kruskal_maze(rng, maze_dim)
    start = (margin + maze_dim - 1, margin)
    return MazeLevel(int(seed), distribution_mode, walls, maze_dim, margin, start)


@functools.lru_cache(maxsize=1024)
def generate_level(seed: int, distribution_mode: str = "easy") -> MazeLevel:
    """The level of a seed (cached). The same seed and mode always give the same maze."""
    return _generate_level(int(seed), distribution_mode)


# ---------------------------------------------------------------------------------------------- rendering


def _mouse_sprite(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Colour and coverage of a top-down mouse at tile-relative points (u = down, v = right, in [0, 1))."""
    rgb = np.zeros((*u.shape, 3))
    alpha = np.zeros(u.shape, dtype=bool)
    layers = (
        (MOUSE_EAR_RGB, ((u - 0.24) / 0.17) ** 2 + ((v - 0.25) / 0.17) ** 2 <= 1.0),
        (MOUSE_EAR_RGB, ((u - 0.24) / 0.17) ** 2 + ((v - 0.75) / 0.17) ** 2 <= 1.0),
        (MOUSE_BODY_RGB, ((u - 0.58) / 0.36) ** 2 + ((v - 0.5) / 0.34) ** 2 <= 1.0),
        (MOUSE_EYE_RGB, ((u - 0.46) / 0.07) ** 2 + ((v - 0.38) / 0.07) ** 2 <= 1.0),
        (MOUSE_EYE_RGB, ((u - 0.46) / 0.07) ** 2 + ((v - 0.62) / 0.07) ** 2 <= 1.0),
    )
    for colour, inside in layers:
        rgb[inside] = colour
        alpha |= inside
    return rgb, alpha


class MazeRenderer:
    """Draws levels into ``frame_size x frame_size`` RGB frames; one per (frame_size, world_dim).

    A level's background (walls and floor) is drawn once and cached; a frame is that background
    plus a precomputed agent patch pasted at the agent's tile. ``render_batch`` pastes all agents
    of a batch with one fancy-indexed assignment.
    """

    _SUPERSAMPLE = 4

    def __init__(self, frame_size: int, world_dim: int, background_cache_bytes: int = 16 << 20) -> None:
        if frame_size < world_dim:
            raise ValueError(
                f"frame_size must be >= world_dim ({world_dim}) so every tile has a pixel, got {frame_size}"
            )
        self.frame_size = s = int(frame_size)
        self.world_dim = w = int(world_dim)
        t = np.arange(w + 1)
        self.tile_edges = -((-t * s) // w)  # ceil(t * S / W): tile t covers [edges[t], edges[t+1])
        self.tile_of_pixel = np.searchsorted(self.tile_edges, np.arange(s), side="right") - 1
        heights = np.diff(self.tile_edges)
        p = int(heights.max())  # the side of every tile's patch
        j = np.arange(p)
        # Pixel index of slot j in tile t's patch; slots past the tile's size repeat its last pixel
        # (and carry the same colour), so a fixed-size patch can be pasted with fancy indexing.
        clipped = np.minimum(j[None, :], heights[:, None] - 1)
        self.patch_pixels = self.tile_edges[:-1, None] + clipped  # (W, P)
        # Supersampled tile-relative coordinates of every patch pixel: (W, P, Q).
        q = self._SUPERSAMPLE
        pix = self.patch_pixels[:, :, None] + (np.arange(q)[None, None, :] + 0.5) / q
        frac = pix * w / s - t[:-1, None, None]
        u = frac[:, :, :, None, None, None]
        v = frac[None, None, None, :, :, :]
        u, v = np.broadcast_arrays(u, v)  # (W, P, Q, W, P, Q)
        rgb, alpha = _mouse_sprite(u, v)
        rgb = np.where(alpha[..., None], rgb, FLOOR_RGB.astype(np.float64))
        patch = rgb.mean(axis=(2, 5))  # (W, P, W, P, 3)
        self.agent_patches = np.ascontiguousarray(np.rint(patch).astype(np.uint8).transpose(0, 2, 1, 3, 4))
        self.agent_patches.setflags(write=False)  # (W_row, W_col, P, P, 3)
        self._bg_cache: OrderedDict[tuple[int, str], np.ndarray] = OrderedDict()
        self._bg_cache_size = max(16, background_cache_bytes // (s * s * 3))

    def background(self, level: MazeLevel) -> np.ndarray:
        """The level drawn without the agent (read-only, cached)."""
        key = (level.seed, level.distribution_mode)
        bg = self._bg_cache.get(key)
        if bg is not None:
            self._bg_cache.move_to_end(key)
            return bg
        if level.world_dim != self.world_dim:
            raise ValueError(f"renderer is for world_dim {self.world_dim}, level has {level.world_dim}")
        wall_px = level.walls[self.tile_of_pixel[:, None], self.tile_of_pixel[None, :]]
        bg = np.where(wall_px[..., None], WALL_RGB, FLOOR_RGB)
        bg.setflags(write=False)
        self._bg_cache[key] = bg
        if len(self._bg_cache) > self._bg_cache_size:
            self._bg_cache.popitem(last=False)
        return bg

    def paste_agent(self, frame: np.ndarray, cell: Sequence[int]) -> None:
        """Draw the agent into ``frame`` (in place) on tile ``cell``."""
        r, c = int(cell[0]), int(cell[1])
        e = self.tile_edges
        h, w = e[r + 1] - e[r], e[c + 1] - e[c]
        frame[e[r] : e[r + 1], e[c] : e[c + 1]] = self.agent_patches[r, c, :h, :w]

    def render(self, level: MazeLevel, cell: Sequence[int]) -> np.ndarray:
        """A new frame of ``level`` with the agent on ``cell``."""
        frame = self.background(level).copy()
        self.paste_agent(frame, cell)
        return frame

    def render_batch(
        self, backgrounds: np.ndarray, cells: np.ndarray, out: np.ndarray | None = None
    ) -> np.ndarray:
        """Frames for a batch: ``backgrounds`` ``(N, S, S, 3)`` with agent ``cells`` ``(N, 2)`` pasted in."""
        if out is None:
            out = backgrounds.copy()
        else:
            np.copyto(out, backgrounds)
        self.paste_agents(out, cells)
        return out

    def paste_agents(self, frames: np.ndarray, cells: np.ndarray) -> None:
        """Paste the agent of frame i at ``cells[i]`` into ``frames`` ``(N, S, S, 3)`` in place."""
        rows, cols = cells[:, 0], cells[:, 1]
        ys = self.patch_pixels[rows]  # (N, P)
        xs = self.patch_pixels[cols]
        n = np.arange(len(cells))[:, None, None]
        frames[n, ys[:, :, None], xs[:, None, :]] = self.agent_patches[rows, cols]

    def render_cells(self, level: MazeLevel, cells: Iterable[Sequence[int]] | np.ndarray) -> np.ndarray:
        """Frames of ``level`` with the agent on each of ``cells``: ``(len(cells), S, S, 3)``."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        if cells.size and level.walls[cells[:, 0], cells[:, 1]].any():
            raise ValueError("render_cells: some cells are walls")
        bg = self.background(level)
        frames = np.repeat(bg[None], len(cells), axis=0)
        self.paste_agents(frames, cells)
        return frames


@functools.lru_cache(maxsize=32)
def get_renderer(frame_size: int, world_dim: int) -> MazeRenderer:
    """The shared renderer for a frame size and world size."""
    return MazeRenderer(frame_size, world_dim)
