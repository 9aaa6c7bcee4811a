"""Procgen-style maze: rules, ground truth, frames, the batched env and gymnasium compliance."""

from __future__ import annotations

import re
import warnings
from collections import deque

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import vision_mscp.envs  # noqa: F401  (registers the ids)
from vision_mscp.envs import PROCGEN_MAZE_ID
from vision_mscp.envs.maze_core import (
    COMPACT5_DELTAS,
    FLOOR_RGB,
    PROCGEN15_DELTAS,
    TEST_LEVEL_START,
    WALL_RGB,
    MazeLevel,
    generate_level,
    get_renderer,
    level_seeds,
)
from vision_mscp.envs.procgen_maze import ProcgenMazeEnv
from vision_mscp.envs.procgen_vector import ProcgenMazeVectorEnv

MOVES = ((0, -1), (1, 0), (-1, 0), (0, 1))


def free_neighbours(walls: np.ndarray, r: int, c: int) -> list[tuple[int, int]]:
    w = walls.shape[0]
    return [
        (r + dr, c + dc)
        for dr, dc in MOVES
        if 0 <= r + dr < w and 0 <= c + dc < w and not walls[r + dr, c + dc]
    ]


def reference_bfs(walls: np.ndarray, src: tuple[int, int]) -> dict[tuple[int, int], int]:
    dist = {src: 0}
    queue = deque([src])
    while queue:
        u = queue.popleft()
        for v in free_neighbours(walls, *u):
            if v not in dist:
                dist[v] = dist[u] + 1
                queue.append(v)
    return dist


# ---------------------------------------------------------------------------------------------- gymnasium


@pytest.mark.parametrize("kind", ["procgen15", "compact5"])
def test_check_env_passes_without_warnings(kind):
    env = gym.make(PROCGEN_MAZE_ID, action_space_kind=kind, num_levels=20, render_mode="rgb_array").unwrapped
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=False)
    assert [str(w.message) for w in caught] == []
    assert env.action_space.n == (15 if kind == "procgen15" else 5)


def test_registered_ids_make_both_envs():
    env = gym.make(PROCGEN_MAZE_ID, distribution_mode="hard", frame_size=48)
    assert isinstance(env.unwrapped, ProcgenMazeEnv)
    obs, _ = env.reset(seed=1)
    assert obs["image"].shape == (48, 48, 3) and obs["image"].dtype == np.uint8
    venv = gym.make_vec(PROCGEN_MAZE_ID, num_envs=3)
    assert isinstance(venv, ProcgenMazeVectorEnv)
    obs, info = venv.reset(seed=0)
    assert obs["image"].shape == (3, 64, 64, 3) and obs["goal"].shape == (3, 64, 64, 3)
    assert venv.observation_space.contains(obs)
    assert info["agent_cell"].shape == (3, 2)


def test_same_seed_same_frames_and_different_seed_different_levels():
    def rollout(seed):
        env = ProcgenMazeEnv(goal_mode="random", max_episode_steps=40)
        obs, info = env.reset(seed=seed)
        rng = np.random.default_rng(7)
        frames, infos = [obs["image"], obs["goal"]], [info]
        for _ in range(120):  # spans several episodes (autoreset by hand, unseeded)
            obs, _, term, trunc, info = env.step(int(rng.integers(15)))
            frames += [obs["image"], obs["goal"]]
            infos.append(info)
            if term or trunc:
                obs, info = env.reset()
                frames += [obs["image"], obs["goal"]]
                infos.append(info)
        return np.stack(frames), infos

    a, ia = rollout(123)
    b, ib = rollout(123)
    c, ic = rollout(124)
    assert np.array_equal(a, b) and ia == ib
    assert ia[0]["level_seed"] != ic[0]["level_seed"]
    assert len({i["level_seed"] for i in ia}) >= 3  # episodes changed levels


# ---------------------------------------------------------------------------------------------- levels


@pytest.mark.parametrize("mode", ["easy", "hard"])
def test_kruskal_mazes_are_perfect(mode):
    for seed in range(150):
        level = generate_level(seed, mode)
        walls = level.walls
        free = [tuple(x) for x in np.argwhere(~walls).tolist()]
        open_edges = int((~walls[:, :-1] & ~walls[:, 1:]).sum() + (~walls[:-1, :] & ~walls[1:, :]).sum())
        reached = reference_bfs(walls, level.start_cell)
        assert open_edges == len(free) - 1  # a tree: connected with |V| - 1 edges, one path per pair
        assert len(reached) == len(free)
        m, k = level.margin, level.maze_dim
        maze = walls[m : m + k, m : m + k]
        assert not maze[::2, ::2].any()  # every Kruskal node is free
        assert maze[1::2, 1::2].all()  # tiles between four nodes stay wall
        outside = walls.copy()
        outside[m : m + k, m : m + k] = True
        assert outside.all()  # everything outside the centred maze is wall
        assert level.start_cell == (m + k - 1, m)  # bottom-left corner on screen


@pytest.mark.parametrize(("mode", "hi"), [("easy", 15), ("hard", 25)])
def test_maze_sizes_cover_the_distribution_range(mode, hi):
    sizes = {generate_level(seed, mode).maze_dim for seed in range(400)}
    assert sizes == set(range(3, hi + 1, 2))
    assert generate_level(5, mode).world_dim == hi


def test_bfs_matches_floyd_warshall_on_small_mazes():
    seeds = [s for s in range(200) if generate_level(s, "easy").maze_dim in (5, 7)][:4]
    assert seeds
    for seed in seeds:
        level = generate_level(seed, "easy")
        free = level.free_cells()
        k = len(free)
        d = np.full((k, k), 10**6)
        np.fill_diagonal(d, 0)
        index = {tuple(x): i for i, x in enumerate(free.tolist())}
        for (r, c), i in index.items():
            for nb in free_neighbours(level.walls, r, c):
                d[i, index[nb]] = 1
        for m in range(k):
            d = np.minimum(d, d[:, m : m + 1] + d[m : m + 1, :])
        assert np.array_equal(level.all_pairs_distances(), d)
        src = tuple(free[k // 2])
        grid = level.bfs_distances(src)
        assert (grid[level.walls] == -1).all()
        assert level.distance(src, tuple(free[0])) == d[k // 2, 0]


@pytest.mark.parametrize("kind", ["procgen15", "compact5"])
def test_shortest_path_action_decreases_distance(kind):
    level = generate_level(11, "hard")
    goal = tuple(level.dead_end_far_cells()[0])
    dist = level.bfs_distances(goal)
    for cell in map(tuple, level.free_cells().tolist()):
        action = level.shortest_path_action(cell, goal, kind)
        nxt = level.next_cell(cell, action, kind)
        if cell == goal:
            assert nxt == goal
        else:
            assert dist[nxt] == dist[cell] - 1


def test_action_mapping_matches_procgen():
    # Procgen: move = a (a < 9) else 4; vx = move // 3 - 1, vy = move % 3 - 1 (y points up); the maze
    # zeroes vy when vx != 0. Screen rows grow downwards, so d_row = -vy, d_col = vx.
    for a in range(15):
        move = a if a < 9 else 4
        vx, vy = move // 3 - 1, move % 3 - 1
        if vx != 0:
            vy = 0
        assert tuple(PROCGEN15_DELTAS[a]) == (-vy, vx), a
    assert [tuple(x) for x in COMPACT5_DELTAS.tolist()] == [(0, 0), (0, -1), (0, 1), (-1, 0), (1, 0)]
    # On an open floor every action lands where the table says.
    walls = np.ones((15, 15), dtype=bool)
    walls[1:-1, 1:-1] = False
    open_level = MazeLevel(0, "easy", walls, 13, 1, (13, 1))
    expected = {0: (7, 6), 1: (7, 6), 2: (7, 6), 3: (8, 7), 5: (6, 7), 6: (7, 8), 7: (7, 8), 8: (7, 8)}
    for a in range(15):
        assert open_level.next_cell((7, 7), a) == expected.get(a, (7, 7))
    assert open_level.next_cell((1, 1), 1) == (1, 1)  # walls block


def test_env_moves_follow_the_table_and_down_is_down_on_screen():
    env = ProcgenMazeEnv(distribution_mode="hard", frame_size=100)
    env.reset(seed=3)
    level = env.level
    rng = np.random.default_rng(0)
    cell = env.agent_cell
    for _ in range(300):
        a = int(rng.integers(15))
        _, _, term, trunc, info = env.step(a)
        cell = level.next_cell(cell, a)
        assert info["agent_cell"] == cell
        if term or trunc:
            break
    # Find a tile whose lower neighbour is free, stand there, press DOWN (3): the sprite moves down.
    r, c = next((r, c) for r, c in level.free_cells().tolist() if level.is_free((r + 1, c)))
    bg = env.renderer.background(level)
    before = env.set_agent_cell((r, c))["image"]
    after = env.step(3)[0]["image"]
    rows_before = np.flatnonzero((before != bg).any(axis=(1, 2)))
    rows_after = np.flatnonzero((after != bg).any(axis=(1, 2)))
    assert env.agent_cell == (r + 1, c)
    assert rows_after.mean() > rows_before.mean()


# ---------------------------------------------------------------------------------------------- goals


def test_dead_end_goals_are_dead_ends_far_from_start():
    env = ProcgenMazeEnv(num_levels=200, goal_mode="dead_end_far")
    for seed in range(60):
        _, info = env.reset(seed=seed)
        level = env.level
        goal = info["goal_cell"]
        assert len(free_neighbours(level.walls, *goal)) == 1
        assert goal != level.start_cell
        dist = reference_bfs(level.walls, level.start_cell)
        ends = [
            cell
            for cell in dist
            if cell != level.start_cell and len(free_neighbours(level.walls, *cell)) == 1
        ]
        assert dist[goal] >= 0.5 * max(dist[e] for e in ends)
        assert info["distance"] == dist[goal]


def test_random_goals_cover_non_dead_ends_and_never_the_start():
    env = ProcgenMazeEnv(goal_mode="random")
    degrees = set()
    for seed in range(40):
        _, info = env.reset(seed=seed, options={"level_seed": 5})
        assert info["goal_cell"] != env.level.start_cell
        degrees.add(len(free_neighbours(env.level.walls, *info["goal_cell"])))
    assert degrees - {1}


def test_goal_frame_is_the_frame_shown_at_the_goal_and_reaching_it_succeeds():
    for mode, size in (("easy", 64), ("hard", 64), ("easy", 40)):
        env = ProcgenMazeEnv(distribution_mode=mode, frame_size=size)
        obs, info = env.reset(seed=9)
        goal_frame = obs["goal"].copy()
        assert np.array_equal(goal_frame, env.render_agent_at(info["goal_cell"]))
        assert not np.array_equal(obs["image"], goal_frame)
        steps = 0
        while True:
            obs, reward, term, trunc, info = env.step(env.oracle_action())
            steps += 1
            assert not trunc
            if term:
                break
            assert reward == 0.0 and not info["success"]
        assert steps == env.level.distance(env.level.start_cell, info["goal_cell"])
        assert reward == 1.0 and info["success"] and info["distance"] == 0
        assert np.array_equal(obs["image"], goal_frame)
        assert np.array_equal(obs["goal"], goal_frame)
        # Teleporting onto the goal shows the same frame again.
        assert np.array_equal(env.set_agent_cell(info["goal_cell"])["image"], goal_frame)


def test_time_limit_truncates_at_500_steps():
    env = ProcgenMazeEnv()
    env.reset(seed=0)
    for t in range(1, 501):
        _, _, term, trunc, info = env.step(4)  # no-op: the agent never reaches a goal != start
        assert not term
        assert trunc == (t == 500)
    assert info["elapsed_steps"] == 500
    short = ProcgenMazeEnv(max_episode_steps=3)
    short.reset(seed=0)
    assert [short.step(9)[3] for _ in range(3)] == [False, False, True]


# ---------------------------------------------------------------------------------------------- levels split


def test_train_and_test_levels_are_disjoint():
    train, test = level_seeds("train", 500), level_seeds("test", 500)
    assert np.array_equal(train, np.arange(500))
    assert not set(train.tolist()) & set(test.tolist())
    assert test.min() == TEST_LEVEL_START
    train_env = ProcgenMazeEnv(num_levels=10, start_level=0)
    test_env = ProcgenMazeEnv(num_levels=10, start_level=TEST_LEVEL_START)
    unlimited = ProcgenMazeEnv(num_levels=0)
    train_seen, test_seen, unlimited_seen = set(), set(), set()
    for seed in range(80):
        train_seen.add(train_env.reset(seed=seed)[1]["level_seed"])
        test_seen.add(test_env.reset(seed=seed)[1]["level_seed"])
        unlimited_seen.add(unlimited.reset(seed=seed)[1]["level_seed"])
    assert train_seen == set(range(10))
    assert test_seen == set(level_seeds("test", 10).tolist())
    assert max(unlimited_seen) < TEST_LEVEL_START and len(unlimited_seen) == 80
    with pytest.raises(ValueError, match="train levels must stay below TEST_LEVEL_START"):
        level_seeds("train", TEST_LEVEL_START + 1)


def test_reset_options_pin_level_start_and_goal():
    env = ProcgenMazeEnv()
    level = generate_level(TEST_LEVEL_START + 3, "easy")
    cells = level.free_cells()
    start, goal = tuple(cells[1]), tuple(cells[-1])
    obs, info = env.reset(seed=0, options={"level_seed": level.seed, "start_cell": start, "goal_cell": goal})
    assert info["level_seed"] == level.seed and info["agent_cell"] == start and info["goal_cell"] == goal
    assert info["distance"] == level.distance(start, goal)
    assert np.array_equal(obs["image"], level.render_agent_at(start))
    wall = tuple(np.argwhere(level.walls)[0])
    with pytest.raises(ValueError, match=rf"goal_cell {re.escape(str(tuple(map(int, wall))))} is not a free tile of level {level.seed}"):
        env.reset(options={"level_seed": level.seed, "goal_cell": wall})
    with pytest.raises(ValueError, match="goal_cell and start_cell are the same tile"):
        env.reset(options={"level_seed": level.seed, "start_cell": goal, "goal_cell": goal})


# ---------------------------------------------------------------------------------------------- frames


@pytest.mark.parametrize(("mode", "size"), [("easy", 64), ("hard", 64), ("easy", 96), ("hard", 25)])
def test_frames_show_walls_floor_and_one_agent(mode, size):
    env = ProcgenMazeEnv(distribution_mode=mode, frame_size=size)
    obs, info = env.reset(seed=2)
    level, frame = env.level, obs["image"]
    renderer = env.renderer
    edges = renderer.tile_edges
    w = level.world_dim
    ar, ac = info["agent_cell"]
    for r in range(w):
        for c in range(w):
            tile = frame[edges[r] : edges[r + 1], edges[c] : edges[c + 1]]
            assert tile.size > 0
            if (r, c) == (ar, ac):
                assert (tile != FLOOR_RGB).any(axis=-1).any()  # the sprite is visible
            else:
                expected = WALL_RGB if level.walls[r, c] else FLOOR_RGB
                assert (tile == expected).all()


def test_render_cells_matches_single_renders_and_goal_frames():
    env = ProcgenMazeEnv(distribution_mode="hard")
    env.reset(seed=4)
    cells, frames = env.render_cells()
    assert len(cells) == len(env.level.free_cells())
    for i in (0, len(cells) // 2, len(cells) - 1):
        assert np.array_equal(frames[i], env.render_agent_at(cells[i]))
    assert len({f.tobytes() for f in frames}) == len(cells)  # every cell gives a distinct frame
    renderer = get_renderer(64, 25)
    bgs = np.stack([renderer.background(env.level)] * len(cells))
    assert np.array_equal(renderer.render_batch(bgs, cells), frames)


# ---------------------------------------------------------------------------------------------- batched


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_batched_env_matches_single_envs_step_for_step(mode):
    n, seed, steps = 4, 17, 160
    kwargs = dict(num_levels=6, goal_mode="random", max_episode_steps=25, action_space_kind="compact5")
    venv = ProcgenMazeVectorEnv(num_envs=n, autoreset_mode=mode, **kwargs)
    singles = [ProcgenMazeEnv(**kwargs) for _ in range(n)]
    vobs, vinfo = venv.reset(seed=seed)
    pending = [False] * n
    for i, env in enumerate(singles):
        obs, info = env.reset(seed=seed + i)
        assert np.array_equal(vobs["image"][i], obs["image"]) and np.array_equal(vobs["goal"][i], obs["goal"])
        assert tuple(vinfo["goal_cell"][i]) == info["goal_cell"]
    rng = np.random.default_rng(0)
    n_term = n_trunc = 0
    for _ in range(steps):
        # Envs 0 and 1 follow the oracle (they reach goals), 2 and 3 act at random (they time out).
        actions = venv.oracle_actions()
        actions[2:] = rng.integers(5, size=n - 2)
        vobs, vrew, vterm, vtrunc, vinfo = venv.step(actions)
        for i, env in enumerate(singles):
            if pending[i]:  # NEXT_STEP: this step resets the sub-env
                obs, info = env.reset()
                rew, term, trunc = 0.0, False, False
                pending[i] = False
            else:
                obs, rew, term, trunc, info = env.step(int(actions[i]))
                if term or trunc:
                    if mode == AutoresetMode.NEXT_STEP:
                        pending[i] = True
                    else:
                        assert vinfo["_final_obs"][i]
                        assert np.array_equal(vinfo["final_obs"]["image"][i], obs["image"])
                        assert tuple(vinfo["final_info"]["agent_cell"][i]) == info["agent_cell"]
                        obs, info = env.reset()
            n_term += term
            n_trunc += trunc
            assert np.array_equal(vobs["image"][i], obs["image"])
            assert np.array_equal(vobs["goal"][i], obs["goal"])
            assert (vrew[i], vterm[i], vtrunc[i]) == (rew, term, trunc)
            assert tuple(vinfo["agent_cell"][i]) == info["agent_cell"]
            assert tuple(vinfo["goal_cell"][i]) == info["goal_cell"]
            assert vinfo["distance"][i] == info["distance"]
            assert vinfo["level_seed"][i] == info["level_seed"]
    assert n_term >= 4 and n_trunc >= 4  # both kinds of episode end were exercised


def test_batched_env_partial_reset_and_level_seed_options():
    venv = ProcgenMazeVectorEnv(num_envs=3)
    _, info = venv.reset(seed=0, options={"level_seeds": [7, None, TEST_LEVEL_START]})
    assert info["level_seed"][0] == 7 and info["level_seed"][2] == TEST_LEVEL_START
    before = info["level_seed"].copy()
    venv.step(np.array([4, 4, 4]))
    _, info = venv.reset(options={"reset_mask": [False, True, False], "level_seeds": [None, 9, None]})
    assert info["level_seed"].tolist() == [before[0], 9, before[2]]
    assert info["elapsed_steps"].tolist() == [1, 0, 1]


@pytest.mark.parametrize("size, crop", [(64, 40), (30, 18)])
def test_small_mazes_change_only_the_central_crop(size, crop):
    """configs/procgen_maze_cpu.yaml crops 30x30 frames to their central 18x18 (network.frame_crop; 64x64 frames
    to 40x40): outside it, every small-maze frame is wall, and within it every free cell's frame is its own."""
    lo, hi = (size - crop) // 2, (size + crop) // 2
    outside = np.ones((size, size), bool)
    outside[lo:hi, lo:hi] = False
    levels = [generate_level(seed, "small") for seed in (*range(40), TEST_LEVEL_START, TEST_LEVEL_START + 1)]
    assert {lv.maze_dim for lv in levels} == {5, 7, 9}  # the largest small maze is among them
    for level in levels:
        cells = level.free_cells()
        for cell in cells[:: max(1, len(cells) // 6)]:
            frame = level.render_agent_at(cell, size)
            assert (frame[outside] == WALL_RGB).all()
        inside = {level.render_agent_at(cell, size)[lo:hi, lo:hi].tobytes() for cell in cells}
        assert len(inside) == len(cells)  # at 2 px a tile the agent still tells every cell apart
