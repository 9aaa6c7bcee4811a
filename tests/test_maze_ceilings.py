"""The MuJoCo mazes' value ceiling: the cell-by-cell walker reaches the fixed tasks by the exact distance."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vision_mscp.envs import mujoco_observation_kwargs
from vision_mscp.envs.maze_layouts import maze_layout
from vision_mscp.errors import UserError
from vision_mscp.training.maze_ceilings import (
    cell_step_accuracy,
    exact_scorer,
    lookahead_success,
    slow_subgoal_scorer,
    subgoal_line_of_sight,
    value_scorer,
)

#: the agents' observation shapes: the point's and the ant's state vectors
POINT_STATE, ANT_STATE = (4,), (29,)


def test_envs_give_the_observations_of_the_agents_shape():
    assert mujoco_observation_kwargs(POINT_STATE) == {"obs_type": "state"}
    assert mujoco_observation_kwargs((32, 32, 3)) == {"obs_type": "pixels", "frame_size": 32}
    for bad in ((32, 24, 3), (32, 32), (32, 32, 1)):
        with pytest.raises(UserError, match=r"square RGB frames"):
            mujoco_observation_kwargs(bad)


def test_free_neighbours_are_the_free_cells_one_step_away():
    maze = maze_layout("umaze")
    for cell in maze.free_cells():
        got = maze.free_neighbours(cell)
        assert all(maze.is_free(c) and abs(c[0] - cell[0]) + abs(c[1] - cell[1]) == 1 for c in got)
        assert len(got) == sum(maze.is_free((cell[0] + di, cell[1] + dj))
                               for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)))


@pytest.mark.parametrize("layout", ["Medium", "Large"])
def test_the_exact_distance_reaches_every_fixed_task(layout):
    r = lookahead_success(exact_scorer, f"vision_mscp/PointMaze-{layout}-v0", POINT_STATE, episodes=5)
    assert r["success_rate"] == 1.0 and r["task_success_rates"] == [1.0] * 5
    assert r["mean_steps"] > 50  # it walked there: the tasks' goals are several cells away


def test_the_exact_distance_walks_the_ant_to_every_umaze_task():
    # in the goal's cell the walker hands over to the env's goal without restarting the ant's gait: a restart at
    # every step there froze the legs, and the ant stood still beside its goal (0% of the tasks)
    r = lookahead_success(exact_scorer, "vision_mscp/AntMaze-UMaze-v0", ANT_STATE, episodes=5)
    assert r["success_rate"] == 1.0 and r["task_success_rates"] == [1.0] * 5


def test_a_value_that_points_away_never_arrives_and_a_time_limit_holds():
    away = lambda env, cells, goal: -exact_scorer(env, cells, goal)  # noqa: E731
    r = lookahead_success(away, "vision_mscp/PointMaze-Medium-v0", POINT_STATE, episodes=5, max_steps=300)
    assert r["success_rate"] == 0.0 and r["mean_steps"] is None


class _GeodesicAgent:
    """V(x, g) = minus the geodesic distance between the states' positions, as an agent's ``value``."""

    def __init__(self, layout: str):
        self.maze = maze_layout(layout)
        self.obs_shape = POINT_STATE
        self.calls: list[tuple[np.ndarray, np.ndarray]] = []

    def value(self, obs, goals):
        self.calls.append((np.asarray(obs), np.asarray(goals)))
        return torch.tensor([-self.maze.geodesic_distance(s[:2], g[:2]) for s, g in zip(obs, goals, strict=True)])


def test_the_value_scorer_asks_v_of_the_neighbours_at_rest_against_the_envs_goal():
    agent = _GeodesicAgent("medium")
    r = lookahead_success(value_scorer(agent), "vision_mscp/PointMaze-Medium-v0", POINT_STATE, episodes=5)
    assert r["success_rate"] == 1.0
    obs, goals = agent.calls[0]
    assert obs.shape[1] == 4 and np.all(obs[:, 2:] == 0)  # candidate states: cell centres, at rest
    assert np.all(goals == goals[0]) and np.all(goals[:, 2:] == 0)  # the env's goal, the same for each


def test_pixel_ceilings_render_at_the_frame_size_the_agent_was_trained_on():
    # an agent pretrained on 32 px frames must be scored on 32 px frames, not the env's default 64
    shapes = []

    def scorer(env, cells, goal):
        frames = np.stack([env.render_at(env.maze.cell_to_xy(c)) for c in cells])
        shapes.append((frames.shape[1:], np.asarray(goal).shape))
        return exact_scorer(env, cells, goal)

    r = lookahead_success(scorer, "vision_mscp/PointMaze-UMaze-v0", (32, 32, 3), episodes=1, max_steps=40)
    assert shapes and set(shapes) == {((32, 32, 3), (32, 32, 3))}
    assert r["episodes"] == 1
    shapes.clear()
    cell_step_accuracy(scorer, "vision_mscp/PointMaze-UMaze-v0", (24, 24, 3))
    assert shapes and set(shapes) == {((24, 24, 3), (24, 24, 3))}


def test_the_step_accuracy_names_the_cells_whose_best_neighbour_leaves_every_shortest_path():
    env_id = "vision_mscp/PointMaze-Medium-v0"
    exact = cell_step_accuracy(value_scorer(_GeodesicAgent("medium")), env_id, POINT_STATE)
    assert exact["step_accuracy"] == 1.0 and exact["wrong_cells"] == [[]] * 5

    def dead_end_first(env, cells, goal):  # exact, except that the dead end (6, 5) always looks best
        return np.where([c == (6, 5) for c in cells], np.inf, exact_scorer(env, cells, goal))

    r = cell_step_accuracy(dead_end_first, env_id, POINT_STATE)
    # only (6, 6) has (6, 5) as a neighbour: it turns into the dead end for every goal but its own (task 1's)
    assert r["wrong_cells"] == [[], [[6, 6]], [[6, 6]], [[6, 6]], [[6, 6]]]
    task4 = r["wrong_steps"][3][0]  # goal (6, 1): from (6, 6), 9 steps, the way goes on to (5, 6)
    assert task4["cell"] == [6, 6] and task4["chosen"] == [6, 5] and task4["chosen_score"] == np.inf
    assert task4["on_path"] == [5, 6] and task4["steps_to_goal"] == 9 and task4["chosen_steps"] == 10
    assert task4["on_path_score"] == -8
    free = len(maze_layout("medium").free_cells())
    assert r["task_step_accuracy"] == [1.0] + [1 - 1 / (free - 1)] * 4
    assert r["step_accuracy"] == pytest.approx(1 - 4 / (5 * (free - 1)))


class _PlannerAgent(_GeodesicAgent):
    """phi([x ; s]) = x's position; the slow SCP's latent = the centre of a cell one step from s's cell,
    toward the goal (``toward=True``) or away from it; V = minus the cell geodesic (as the parent)."""

    def __init__(self, layout: str, toward: bool):
        super().__init__(layout)
        self.toward = toward

    def goal_rep(self, g, s):
        return torch.as_tensor(np.asarray(g)[:, :2], dtype=torch.float32)

    def plan(self, s, g, which="slow"):
        assert which == "slow"
        out = []
        for here, goal in zip(np.asarray(s), np.asarray(g), strict=True):
            dist = self.maze.bfs_distances(self.maze.xy_to_cell(goal[:2]))
            cells = self.maze.free_neighbours(self.maze.xy_to_cell(here[:2]))
            pick = min if self.toward else max
            out.append(self.maze.cell_to_xy(pick(cells, key=lambda c: dist[c])))
        return torch.as_tensor(np.stack(out), dtype=torch.float32)


def test_the_slow_subgoal_walker_goes_where_the_planner_points():
    env_id = "vision_mscp/PointMaze-Medium-v0"
    good = cell_step_accuracy(slow_subgoal_scorer(_PlannerAgent("medium", toward=True)), env_id, POINT_STATE)
    assert good["step_accuracy"] == 1.0  # the subgoal is read at the cell the robot stands in
    assert lookahead_success(slow_subgoal_scorer(_PlannerAgent("medium", toward=True)), env_id, POINT_STATE,
                             episodes=5)["success_rate"] == 1.0
    bad = cell_step_accuracy(slow_subgoal_scorer(_PlannerAgent("medium", toward=False)), env_id, POINT_STATE)
    assert bad["step_accuracy"] < 0.5  # V toward a subgoal behind the robot leads away, however good V is


class _GoalPlannerAgent(_PlannerAgent):
    """The slow SCP's latent = the goal's own position: usable only where the goal is in plain sight."""

    def plan(self, s, g, which="slow"):
        return torch.as_tensor(np.asarray(g)[:, :2], dtype=torch.float32)


def test_subgoals_are_usable_where_a_straight_walk_reaches_them_and_gets_nearer_the_goal():
    env_id = "vision_mscp/PointMaze-Medium-v0"
    toward = subgoal_line_of_sight(_PlannerAgent("medium", toward=True), env_id, states_per_cell=8)
    # the next cell's centre on a shortest path: in sight from anywhere in this cell, and nearer the goal
    assert toward["usable"] == 1.0 and toward["start_usable"] == [1.0] * 5
    away = subgoal_line_of_sight(_PlannerAgent("medium", toward=False), env_id, states_per_cell=8)
    # in sight, but farther from the goal, except in a dead end, whose one neighbour is the way on
    assert away["usable"] < 0.2
    goal = subgoal_line_of_sight(_GoalPlannerAgent("medium", toward=True), env_id, states_per_cell=8)
    # task 3: the goal (4, 2) is a diagonal neighbour of the start (5, 3) across a wall corner; task 4: the goal
    # (6, 1) is behind the wall (6, 4), straight west of the start (6, 5)
    assert goal["start_usable"][2] == 0.0 and goal["start_usable"][3] == 0.0
    assert goal["cell_usable"][2]["4,1"] == 1.0  # the goal's row, a clear line: always usable
    assert 0.1 < goal["usable"] < 0.5  # the cells that see their goal
    assert set(goal["cell_usable"][0]) == {f"{i},{j}" for i, j in maze_layout("medium").free_cells()} - {"6,6"}  # task 1: goal (6, 6)
