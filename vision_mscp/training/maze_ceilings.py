"""The MuJoCo mazes' value ceiling: walk up V from cell to cell with the scripted waypoint controller.

The Procgen maze's ceilings (:mod:`vision_mscp.training.ceilings`) move one grid step at a time. In the
MuJoCo mazes a move is a walk, so the agent here decides per cell: in cell c it scores each free
neighbouring cell n by V(x_n, g), where x_n is the observation with the robot at rest at n's centre
(the canonical state, or the frame rendered there) and g the env's goal observation; the waypoint
controller (:class:`~vision_mscp.envs.waypoints.WaypointController`) then walks to the best one's
centre, and the agent decides again once there (or after ``leg_steps``). In the goal's cell the
controller walks to the goal itself. Success is the env's, within its time limit, on the fixed tasks.

The agent knows the maze's cells and how to walk between neighbouring ones, and nothing else of the
truth: a value with local maxima traps it, as greedy descent on the pixel maze. Scored with minus the
BFS distance (``exact_greedy``) it reaches every task, the yardstick beside ``value_greedy``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from vision_mscp.envs.maze_layouts import Cell

#: world units between a cell's borders and the positions :func:`subgoal_line_of_sight` draws in it (the point's
#: radius is 0.5, so it can stand there even where the border is a wall)
CLEARANCE = 0.6
#: how much nearer the goal along the exact geodesic (world units) a usable subgoal in a cell as many steps from the
#: goal as the robot's must be
PROGRESS = 0.5

#: scores the candidate cells for the env's current goal: (env, cells, goal observation) -> (N,) scores
CellScorer = Callable[[Any, list[Cell], np.ndarray], np.ndarray]


def _obs_at(env: Any, cells: list[Cell]) -> np.ndarray:
    """The observations with the robot at rest at each cell's centre (canonical states, or rendered frames)."""
    return _obs_at_xy(env, np.array([env.maze.cell_to_xy(c) for c in cells]))


def _obs_at_xy(env: Any, xys: np.ndarray) -> np.ndarray:
    """The observations with the robot at rest at each world position (canonical states, or rendered frames)."""
    if env.obs_type == "state":
        return np.stack([env.canonical_state(xy) for xy in xys])
    return np.stack([env.render_at(xy) for xy in xys])


def _make_maze_env(env_id: str, obs_shape: tuple[int, ...], **kwargs: Any) -> Any:
    """``gym.make`` of a MuJoCo maze that gives the observations of an agent of ``obs_shape`` (state vectors, or
    frames at the size the agent was trained on)."""
    import gymnasium as gym

    from vision_mscp.envs import mujoco_observation_kwargs

    return gym.make(env_id, **mujoco_observation_kwargs(obs_shape), **kwargs)


def _candidate_latents(agent: Any, candidates: np.ndarray, states: np.ndarray, rows: int = 2048) -> np.ndarray:
    """phi([x ; s]) of every candidate observation x for every state s: (S, C, latent_dim), ``rows`` pairs a pass."""
    tile = (1,) * (candidates.ndim - 1)
    return np.concatenate([
        agent.goal_rep(np.tile(candidates, (len(chunk), *tile)), np.repeat(chunk, len(candidates), axis=0))
        .float().cpu().numpy().reshape(len(chunk), len(candidates), -1)
        for chunk in np.array_split(states, max(1, len(states) * len(candidates) // rows))])


def _nearest_candidate(latents: np.ndarray, w: np.ndarray) -> np.ndarray:
    """For each state, the candidate whose latent (``latents``, (S, C, d)) is nearest the planned w ((S, d)):
    the decoding of a latent subgoal into an observation."""
    return np.argmin(((latents - w[:, None]) ** 2).sum(axis=2), axis=1)


def value_scorer(agent: Any) -> CellScorer:
    """V(x_n, g) of ``agent`` (an :class:`~vision_mscp.agents.mscp.MSCPAgent`) for each candidate cell n."""

    def score(env: Any, cells: list[Cell], goal_obs: np.ndarray) -> np.ndarray:
        goals = np.repeat(np.asarray(goal_obs)[None], len(cells), axis=0)
        return agent.value(_obs_at(env, cells), goals).float().cpu().numpy()

    return score


def slow_subgoal_scorer(agent: Any) -> CellScorer:
    """V(x_n, w) toward the slow SCP's subgoal for each candidate cell n, as the Procgen maze's ``slow_greedy``.

    With the robot in cell c (at rest at its centre, s), the slow SCP plans w = SCP(s, g); w is decoded to
    the free cell x whose phi([x ; s]) is nearest, and the candidates are scored by V(x_n, x). A walker
    following it goes where the planner's subgoals lead, which is what the hierarchical policies learn to do.
    """
    candidates: dict[tuple[str, str], np.ndarray] = {}  # (layout, obs type) -> every free cell's observation

    def score(env: Any, cells: list[Cell], goal_obs: np.ndarray) -> np.ndarray:
        key = (env.layout_name, env.obs_type)
        if key not in candidates:
            candidates[key] = _obs_at(env, env.maze.free_cells())
        cand = candidates[key]
        here = _obs_at(env, [env.maze.xy_to_cell(env.agent_xy)])
        w = agent.plan(here, np.asarray(goal_obs)[None], "slow").float().cpu().numpy()
        subgoal = cand[_nearest_candidate(_candidate_latents(agent, cand, here), w)[0]]
        return agent.value(_obs_at(env, cells), np.repeat(subgoal[None], len(cells), axis=0)).float().cpu().numpy()

    return score


def exact_scorer(env: Any, cells: list[Cell], goal_obs: np.ndarray) -> np.ndarray:
    """Minus the BFS distance of each candidate cell to the goal's cell: the exact value's order."""
    dist = env.goal_bfs_distances
    return np.array([-dist[c] if dist[c] >= 0 else -np.inf for c in cells], dtype=np.float64)


def lookahead_success(
    scorer: CellScorer,
    env_id: str,
    obs_shape: tuple[int, ...],
    episodes: int = 50,
    seed: int = 0,
    max_steps: int | None = None,
    leg_steps: int = 100,
) -> dict[str, Any]:
    """Success of the cell-by-cell walker that follows ``scorer`` on the fixed tasks 1..5 (in turn).

    ``max_steps``: the episode's time limit (None: the id's). ``leg_steps``: steps of walking toward one
    chosen cell before the walker decides again, so a controller that cannot reach it does not stall.
    ``obs_shape``: the observations the scorer reads, the agent's input (its ``obs_shape``).
    Returns ``success_rate``, ``episodes``, ``mean_steps`` of the successful episodes,
    ``task_success_rates`` (tasks 1..5) and ``seconds``.
    """
    from vision_mscp.envs.waypoints import WaypointController

    t0 = time.perf_counter()
    env = _make_maze_env(env_id, obs_shape, **({"max_episode_steps": max_steps} if max_steps else {}))
    base = env.unwrapped
    walker = WaypointController(base)
    steps_to_goal, per_task = [], np.zeros((2, 5), dtype=np.int64)  # per task: successes, episodes
    try:
        for e in range(episodes):
            obs, _ = env.reset(seed=seed + e, options={"task_id": 1 + e % 5})
            walker.reset()
            target: Cell | None = None
            leg, t, done, success = 0, 0, False, False
            while not done:
                cell = base.maze.xy_to_cell(base.agent_xy)
                if cell == base.goal_cell:
                    walker.follow_env_goal()  # the env's goal itself (a reset would freeze the ant's gait)
                    target = None
                elif base.maze.is_free(cell) and (target is None or cell == target or leg >= leg_steps):
                    cells = base.maze.free_neighbours(cell)
                    target = cells[int(np.argmax(scorer(base, cells, obs["goal"])))]
                    walker.set_goal(base.maze.cell_to_xy(target))
                    leg = 0
                obs, _, terminated, truncated, info = env.step(walker())
                leg, t = leg + 1, t + 1
                success = bool(info["success"])
                done = terminated or truncated or success
            per_task[:, e % 5] += (success, 1)
            if success:
                steps_to_goal.append(t)
    finally:
        env.close()
    return {
        "success_rate": int(per_task[0].sum()) / max(episodes, 1),
        "episodes": episodes,
        "mean_steps": float(np.mean(steps_to_goal)) if steps_to_goal else None,
        "task_success_rates": [float(k / n) if n else None for k, n in per_task.T],
        "seconds": round(time.perf_counter() - t0, 2),
    }


def cell_step_accuracy(scorer: CellScorer, env_id: str, obs_shape: tuple[int, ...]) -> dict[str, Any]:
    """Where following ``scorer`` goes wrong, without walking: for each fixed task's goal cell (goal at its
    centre) and every other free cell (the robot set down at rest at its centre), whether the neighbour
    with the best score lies on a shortest path.

    The MuJoCo mazes' ``value_step_accuracy``: the local order that :func:`lookahead_success`'s walker
    needs, cell by cell. Returns ``step_accuracy`` (over every cell and task goal), ``task_step_accuracy``
    (tasks 1..5), ``wrong_cells`` (per task, the cells whose best neighbour by the score is off every
    shortest path: where the walker leaves the way or loops) and ``wrong_steps`` (per task, for each of
    those cells: its BFS steps to the goal, the neighbour chosen with its steps and score, and the best
    neighbour on a shortest path with its score).
    """
    env = _make_maze_env(env_id, obs_shape)
    base = env.unwrapped
    per_task, wrong_cells = [], []
    try:
        for task_id, task in enumerate(base.tasks, start=1):
            obs, _ = env.reset(seed=0, options={"task_id": task_id, "goal_xy": base.maze.cell_to_xy(task.goal_cell)})
            dist = base.goal_bfs_distances
            right, wrong = 0, []
            for cell in base.maze.free_cells():
                if dist[cell] <= 0:  # the goal's cell, or one that cannot reach it
                    continue
                base.set_agent_xy(base.maze.cell_to_xy(cell))  # the robot stands there, for scorers that ask
                cells = base.maze.free_neighbours(cell)
                scores = np.asarray(scorer(base, cells, obs["goal"]), dtype=np.float64)
                best = int(np.argmax(scores))
                if dist[cells[best]] == dist[cell] - 1:
                    right += 1
                    continue
                on_path = max((k for k, c in enumerate(cells) if dist[c] == dist[cell] - 1), key=lambda k: scores[k])
                wrong.append({"cell": list(cell), "steps_to_goal": int(dist[cell]),
                              "chosen": list(cells[best]), "chosen_steps": int(dist[cells[best]]),
                              "chosen_score": float(scores[best]),
                              "on_path": list(cells[on_path]), "on_path_score": float(scores[on_path])})
            per_task.append(right / max(right + len(wrong), 1))
            wrong_cells.append(wrong)
    finally:
        env.close()
    return {"step_accuracy": float(np.mean(per_task)) if per_task else float("nan"),
            "task_step_accuracy": per_task, "wrong_cells": [[w["cell"] for w in ws] for ws in wrong_cells],
            "wrong_steps": wrong_cells}


def subgoal_line_of_sight(agent: Any, env_id: str, states_per_cell: int = 20, candidates_per_side: int = 3,
                          seed: int = 0) -> dict[str, Any]:
    """Whether the slow SCP's subgoals can be walked to in a straight line, from anywhere in the maze.

    A low-level policy trained on hindsight subgoals about h steps ahead mostly learns to head straight for its
    subgoal. For each fixed task's goal and ``states_per_cell`` positions drawn uniformly in each free cell (the
    robot at rest, ``CLEARANCE`` inside the cell's borders), the slow SCP plans w for (s, g); w is decoded to the
    candidate position x (a ``candidates_per_side``-square grid in each free cell) whose phi([x ; s]) is nearest.
    The goal's own cell is left out. The subgoal is *usable* when the straight segment from s to x is clear of
    walls and x is nearer the goal than s: fewer cell steps (BFS) from its cell, or as many and nearer along the
    exact geodesic by ``PROGRESS`` world units or more (cell steps first, as :func:`slow_subgoal_scorer`'s walker:
    where two routes tie in steps, the exact geodesic picks one and would call the other a step back). Unlike
    that walker, which knows the cells and routes round the walls by V, a policy that heads straight for an
    unusable subgoal runs into a wall.

    Returns ``usable`` (mean over the tasks), ``task_usable`` (tasks 1..5), ``start_usable`` (per task, the
    positions in its start cell only), ``cell_usable`` (per task, {"i,j": share} for every free cell) and
    ``seconds``.
    """
    t0 = time.perf_counter()
    env = _make_maze_env(env_id, tuple(agent.obs_shape))
    base, rng = env.unwrapped, np.random.default_rng(seed)
    maze = base.maze
    half = maze.unit / 2 - CLEARANCE
    offsets = np.linspace(-half, half, candidates_per_side) if candidates_per_side > 1 else np.zeros(1)
    free = maze.free_cells()
    cand_xy = np.array([maze.cell_to_xy(c) + (dx, dy) for c in free for dx in offsets for dy in offsets])
    state_cell = np.repeat(np.arange(len(free)), states_per_cell)
    s_xy = np.array([maze.cell_to_xy(free[k]) for k in state_cell]) + rng.uniform(-half, half, (len(state_cell), 2))
    try:
        cand, states = _obs_at_xy(base, cand_xy), _obs_at_xy(base, s_xy)
        latents = _candidate_latents(agent, cand, states)  # once: the decoding depends on s, not on the task
        per_task, starts, cells_usable = [], [], []
        for task_id, task in enumerate(base.tasks, start=1):
            obs, _ = env.reset(seed=0, options={"task_id": task_id, "goal_xy": maze.cell_to_xy(task.goal_cell)})
            goal_xy = np.asarray(base.goal_xy, np.float64)
            w = agent.plan(states, np.repeat(np.asarray(obs["goal"])[None], len(states), axis=0), "slow")
            w = w.float().cpu().numpy()
            sub = cand_xy[_nearest_candidate(latents, w)]
            dist = base.goal_bfs_distances
            steps = np.array([dist[maze.xy_to_cell(p)] for p in np.concatenate([s_xy, sub])])
            to_goal = maze.any_angle_distances(np.concatenate([s_xy, sub]), np.repeat(goal_xy[None], 2 * len(sub), 0))
            n = len(sub)
            nearer = (steps[n:] < steps[:n]) | ((steps[n:] == steps[:n]) & (to_goal[n:] <= to_goal[:n] - PROGRESS))
            usable = maze.line_of_sight(s_xy, sub) & nearer
            per_task.append(float(usable[state_cell != free.index(task.goal_cell)].mean()))  # the goal's cell: arrived
            start = state_cell == free.index(task.start_cell)
            starts.append(float(usable[start].mean()))
            cells_usable.append({f"{c[0]},{c[1]}": float(usable[state_cell == k].mean()) for k, c in enumerate(free)
                                 if c != task.goal_cell})
    finally:
        env.close()
    return {"usable": float(np.mean(per_task)), "task_usable": per_task, "start_usable": starts,
            "cell_usable": cells_usable, "seconds": round(time.perf_counter() - t0, 2)}


