"""MuJoCo point/ant mazes: gymnasium API, determinism, exact goal frames, floor colours, camera,
walls, the GL backend chooser, the waypoint controllers and the vector env."""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import vision_mscp.envs as envs
from vision_mscp.envs import gl_backend
from vision_mscp.envs import mujoco_maze as mm
from vision_mscp.envs.mujoco_model import POINT_DAMPING, POINT_FRAME_SKIP, POINT_GEAR, POINT_TIMESTEP
from vision_mscp.errors import UserError


@pytest.fixture
def make_env():
    made: list[mm.MujocoMazeEnv] = []

    def _make(robot: str = "point", layout: str = "umaze", **kwargs) -> mm.MujocoMazeEnv:
        env = mm.MujocoMazeEnv(robot=robot, layout=layout, **kwargs)
        made.append(env)
        return env

    yield _make
    for env in made:
        env.close()


def _ring_median_rgb(frame: np.ndarray, inner: float = 9.0, outer: float = 12.0) -> np.ndarray:
    """Median colour of an annulus around the image centre (the floor just around the agent)."""
    size = frame.shape[0]
    yy, xx = np.mgrid[:size, :size]
    radius = np.hypot(yy - (size - 1) / 2, xx - (size - 1) / 2)
    ring = (radius >= inner) & (radius <= outer)
    return np.median(frame[ring].astype(np.float64), axis=0)


# ----- gymnasium API -----


@pytest.mark.parametrize("env_id", envs.POINT_MAZE_IDS + envs.ANT_MAZE_IDS)
def test_check_env_passes_for_every_pixel_id(env_id):
    env = gym.make(env_id)
    try:
        check_env(env.unwrapped)
        obs, _ = env.reset(seed=0)
        assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
    finally:
        env.close()


@pytest.mark.parametrize("env_id", [envs.POINT_MAZE_IDS[0], envs.ANT_MAZE_IDS[1]])
def test_check_env_passes_for_state_variant(env_id):
    env = gym.make(env_id, obs_type="state")
    try:
        check_env(env.unwrapped)
        obs, info = env.reset(seed=3)
        np.testing.assert_allclose(obs["state"][:2], info["agent_xy"], atol=1e-5)
        np.testing.assert_allclose(obs["goal"][:2], info["goal_xy"], atol=1e-5)
        assert env.unwrapped._renderer is None  # the state variant never creates a GL context
    finally:
        env.close()


# ----- determinism -----


@pytest.mark.parametrize("robot", ["point", "ant"])
def test_same_seed_gives_same_frames_and_other_seed_differs(make_env, robot):
    env_a, env_b, env_c = (make_env(robot, "medium") for _ in range(3))
    obs_a, _ = env_a.reset(seed=7)
    obs_b, _ = env_b.reset(seed=7)
    obs_c, _ = env_c.reset(seed=8)
    np.testing.assert_array_equal(obs_a["image"], obs_b["image"])
    np.testing.assert_array_equal(obs_a["goal"], obs_b["goal"])
    assert not np.array_equal(obs_a["goal"], obs_c["goal"])
    actions = np.random.default_rng(0).uniform(-1, 1, size=(8, env_a.action_space.shape[0]))
    for action in actions:
        obs_a, *_ = env_a.step(action)
        obs_b, *_ = env_b.step(action)
        np.testing.assert_array_equal(obs_a["image"], obs_b["image"])
    np.testing.assert_array_equal(env_a.data.qpos, env_b.data.qpos)


# ----- goal frames -----


def test_goal_frame_equals_frame_when_point_really_stands_on_goal(make_env):
    env = make_env("point", "medium")
    obs, info = env.reset(seed=1, options={"task_id": 2})
    assert not np.array_equal(obs["image"], obs["goal"])
    env.set_agent_xy(info["goal_xy"])
    obs, reward, terminated, _, info = env.step(np.zeros(2))  # at rest, no force: it stays put
    np.testing.assert_array_equal(env.agent_xy, info["goal_xy"])
    np.testing.assert_array_equal(obs["image"], obs["goal"])
    assert terminated and info["success"] and reward == 0.0


def test_ant_goal_frame_equals_rendered_frame_at_goal_and_render_at_keeps_state(make_env):
    env = make_env("ant", "umaze", render_mode="rgb_array")
    obs, info = env.reset(seed=2)
    qpos_before, qvel_before = env.data.qpos.copy(), env.data.qvel.copy()
    env.render_at(info["goal_xy"] + 1.0)
    np.testing.assert_array_equal(env.data.qpos, qpos_before)
    np.testing.assert_array_equal(env.data.qvel, qvel_before)
    np.testing.assert_array_equal(env.render(), obs["image"])
    env.set_agent_xy(info["goal_xy"])
    np.testing.assert_array_equal(env.render(), obs["goal"])
    # After real steps, the observation shows the current state, not the one a substep before.
    for action in np.random.default_rng(1).uniform(-1, 1, size=(3, 8)):
        obs, *_ = env.step(action)
    np.testing.assert_array_equal(obs["image"], env.render_at(env.agent_xy, qpos=env.data.qpos))


# ----- floor colour, camera, walls -----


def test_floor_colour_reveals_position(make_env):
    env = make_env("point", "medium")
    env.reset(seed=0)
    centre = env.maze.cell_to_xy((2, 4))
    here = _ring_median_rgb(env.render_at(centre))
    right = _ring_median_rgb(env.render_at(centre + [1.0, 0.0]))
    up = _ring_median_rgb(env.render_at(centre + [0.0, 1.0]))
    assert right[0] >= here[0] + 3 and abs(right[1] - here[1]) <= 1  # red grows with x
    assert up[1] >= here[1] + 3 and abs(up[0] - here[0]) <= 1  # green grows with y
    far = _ring_median_rgb(env.render_at(env.maze.cell_to_xy((6, 6))))
    assert far[0] > here[0] + 20 and far[1] > here[1] + 20


def test_tracking_camera_keeps_point_at_image_centre(make_env):
    env = make_env("point", "large")
    env.reset(seed=0)
    yy, xx = np.mgrid[:64, :64]
    for cell in [(1, 1), (7, 10), (3, 4)]:
        frame = env.render_at(env.maze.cell_to_xy(cell) + [0.7, -0.4]).astype(int)
        orange = (frame[..., 0] > 180) & (frame[..., 1] < 160) & (frame[..., 2] < 80)
        assert orange.sum() > 50
        assert abs(yy[orange].mean() - 31.5) < 2.0 and abs(xx[orange].mean() - 31.5) < 2.0


@pytest.mark.parametrize("push", [(0.0, -1.0), (-1.0, 0.0)])
def test_walls_block_the_point(make_env, push):
    env = make_env("point", "umaze", obs_type="state")
    env.reset(seed=0, options={"start_xy": [0.0, 0.0], "goal_cell": (3, 1)})
    # Cell (1, 1) is at the origin; walls fill cells (0, 1) and (1, 0): faces at y = -2 and x = -2.
    for _ in range(60):
        env.step(np.array(push))
    axis = 0 if push[0] else 1
    position = env.agent_xy[axis]
    assert position < -1.3  # it did reach the wall
    assert position > -2.0 + mm.POINT_RADIUS - 0.05  # and did not pass into it


def test_the_point_slides_along_a_wall_it_is_pushed_into_at_an_angle(make_env):
    """The point's contacts are frictionless (its geom's friction 0 outranks the walls' default 1), so a push
    at 45 degrees into a wall keeps its tangential part, as OGBench's point slides along walls; with the walls'
    friction it would stick where it touches."""
    env = make_env("point", "umaze", obs_type="state")
    env.reset(seed=0, options={"start_xy": [0.0, 0.0], "goal_cell": (3, 1)})
    # Cell (1, 1) is at the origin, the wall cell (0, 1) below it (face at y = -2), cells (1, 2), (1, 3) free.
    for _ in range(20):
        env.step(np.array([0.0, -1.0]))  # to the wall
    x0 = env.agent_xy[0]
    steps = 10
    for _ in range(steps):
        env.step(np.array([0.7, -0.7]))
    terminal_speed = 0.7 * POINT_GEAR / POINT_DAMPING * POINT_TIMESTEP * POINT_FRAME_SKIP  # units a step
    assert env.agent_xy[0] - x0 > 0.6 * steps * terminal_speed  # slid along the face
    assert env.agent_xy[1] > -2.0 + mm.POINT_RADIUS - 0.05  # and stayed out of the wall


# ----- success, truncation, info -----


def test_success_within_radius_terminates(make_env):
    env = make_env("point", "medium", obs_type="state")
    _, info = env.reset(seed=4)
    goal = info["goal_xy"]
    env.set_agent_xy(goal + [1.5 * env.success_radius, 0.0])
    _, reward, terminated, _, info = env.step(np.zeros(2))
    assert not terminated and not info["success"] and reward == -1.0
    env.set_agent_xy(goal + [0.5 * env.success_radius, 0.0])
    _, reward, terminated, _, info = env.step(np.zeros(2))
    assert terminated and info["success"] and reward == 0.0


def test_registered_ids_truncate_at_the_layout_default():
    env = gym.make(envs.POINT_MAZE_IDS[0], obs_type="state")
    short = gym.make(envs.POINT_MAZE_IDS[0], obs_type="state", max_episode_steps=2)
    try:
        assert env.spec.max_episode_steps == mm.DEFAULT_MAX_EPISODE_STEPS[("point", "umaze")]
        short.reset(seed=0, options={"start_cell": (1, 1), "goal_cell": (3, 1)})
        assert [short.step(np.zeros(2))[3] for _ in range(2)] == [False, True]
    finally:
        env.close()
        short.close()


def test_truncation_and_ground_truth_distances(make_env):
    env = make_env("point", "medium", obs_type="state", max_episode_steps=3)
    _, info = env.reset(seed=0, options={"task_id": 1})
    bfs = env.maze.bfs_distances(tuple(info["goal_cell"]))
    assert info["geodesic_distance"] == bfs[tuple(info["agent_cell"])] * env.maze.unit
    assert info["distance"] == pytest.approx(np.linalg.norm(info["agent_xy"] - info["goal_xy"]))
    assert info["geodesic_distance"] > info["distance"]  # medium task 1 has to go around walls
    truncated = [env.step(np.zeros(2))[3] for _ in range(3)]
    assert truncated == [False, False, True]


def test_fixed_tasks_start_and_goal_in_their_cells(make_env):
    env = make_env("ant", "large", obs_type="state")
    for task_id, task in enumerate(env.tasks, start=1):
        _, info = env.reset(seed=task_id, options={"task_id": task_id})
        assert tuple(info["agent_cell"]) == task.start_cell
        assert tuple(info["goal_cell"]) == task.goal_cell and info["task_id"] == task_id
    with pytest.raises(UserError, match="task_id 6: out of range; use 1..5"):
        env.reset(options={"task_id": 6})
    with pytest.raises(UserError, match=r"goal_cell \(0, 0\): not a free cell of layout 'large'"):
        env.reset(options={"goal_cell": (0, 0)})  # a wall


# ----- maze helpers -----


@pytest.mark.parametrize("layout", ["umaze", "medium", "large"])
def test_cell_xy_round_trip_and_bfs_paths(layout):
    maze = mm.maze_layout(layout)
    free = maze.free_cells()
    for cell in free:
        assert maze.xy_to_cell(maze.cell_to_xy(cell)) == cell
        assert maze.xy_to_cell(maze.cell_to_xy(cell) + [1.9, -1.9]) == cell
    start, goal = free[0], free[-1]
    path = maze.shortest_path(start, goal)
    assert path[0] == start and path[-1] == goal
    assert len(path) == maze.bfs_distances(start)[goal] + 1
    for a, b in zip(path, path[1:], strict=False):
        assert maze.is_free(b) and abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1
    goal_xy = maze.cell_to_xy(goal) + [0.3, 0.2]
    waypoints = maze.waypoints_xy(maze.cell_to_xy(start), goal_xy)
    assert len(waypoints) == len(path) - 1
    np.testing.assert_allclose(waypoints[-1], goal_xy)


def test_umaze_is_a_u():
    maze = mm.maze_layout("umaze")
    # (1, 1) and (3, 1) are neighbours but for the wall between them: the way round is 6 steps.
    assert maze.bfs_distances((1, 1))[3, 1] == 6
    assert maze.geodesic_distance(maze.cell_to_xy((1, 1)), maze.cell_to_xy((3, 1))) == 6 * maze.unit


def test_the_exact_geodesic_bends_at_the_wall_corners_of_the_umaze():
    maze = mm.maze_layout("umaze")
    grown = maze.unit * (0.5 + maze.WALL_CLEARANCE)  # the walls' half width with the clearance
    corner_low, corner_high = np.array([4 + grown, 4 - grown]), np.array([4 + grown, 4 + grown])  # wall (2, 2)'s corners
    start, across, diagonal = maze.cell_to_xy((1, 1)), maze.cell_to_xy((3, 1)), maze.cell_to_xy((3, 3))
    to_across = (np.linalg.norm(start - corner_low) + np.linalg.norm(corner_high - corner_low)
                 + np.linalg.norm(across - corner_high))  # round both corners of the wall's end
    to_diagonal = np.linalg.norm(start - corner_low) + np.linalg.norm(diagonal - corner_low)  # one bend
    along = maze.cell_to_xy((1, 3))  # same row, nothing in the way
    got = maze.any_angle_distances(np.stack([start, start, start]), np.stack([across, diagonal, along]))
    np.testing.assert_allclose(got, [to_across, to_diagonal, 2 * maze.unit])
    np.testing.assert_array_equal(maze.line_of_sight(np.stack([start] * 3), np.stack([across, diagonal, along])),
                                  [False, False, True])
    # shorter than walking cell centre to cell centre, never shorter than the straight line
    assert got[0] < maze.geodesic_distance(start, across) and got[0] > np.linalg.norm(start - across)
    assert maze.any_angle_distances(across[None], start[None])[0] == pytest.approx(to_across)  # symmetric


def test_the_straight_line_is_blocked_along_the_seam_of_two_walls_and_between_walls_touching_at_a_corner():
    # walls (2, 2) and (3, 3) touch at one corner; walls (2, 1) and (2, 2) share an edge
    from vision_mscp.envs.maze_layouts import MazeLayout

    maze = MazeLayout(["111111", "100001", "111001", "100101", "100001", "111111"])
    seam = maze.cell_to_xy((2, 1)) + [maze.unit / 2, 0]  # the middle of the shared edge
    assert not maze.line_of_sight(seam - [0, maze.unit], seam + [0, maze.unit])  # along the seam, inside the walls
    touch = (maze.cell_to_xy((2, 2)) + maze.cell_to_xy((3, 3))) / 2  # the corner the two walls share
    ne, sw = maze.cell_to_xy((2, 3)), maze.cell_to_xy((3, 2))  # the free cells either side of that corner
    assert not maze.line_of_sight(ne, sw)  # through the zero-width gap: no way
    assert np.linalg.norm(touch - (ne + sw) / 2) < 1e-9
    assert maze.any_angle_distances(ne[None], sw[None])[0] > maze.unit * 2  # round a wall, not through the corner
    assert maze.line_of_sight(maze.cell_to_xy((1, 1)), maze.cell_to_xy((1, 4)))  # a free row


# ----- waypoint controllers -----


@pytest.mark.parametrize(("robot", "layout", "task_id"), [("point", "medium", 1), ("ant", "umaze", 3)])
def test_waypoint_controller_reaches_goal(make_env, robot, layout, task_id):
    env = make_env(robot, layout, obs_type="state")
    controller = mm.WaypointController(env, action_noise=0.2, rng=np.random.default_rng(0))
    env.reset(seed=0, options={"task_id": task_id})
    controller.reset()
    for _ in range(env.default_max_episode_steps):
        _, _, terminated, truncated, info = env.step(controller())
        if terminated or truncated:
            break
    assert terminated and info["success"]


# ----- GL backend chooser -----


def _failing_probe(backend: str) -> str:
    raise AssertionError(f"probe must not run, was asked for {backend}")


def test_backend_chooser_respects_user_mujoco_gl(monkeypatch):
    monkeypatch.setattr(gl_backend, "_chosen_backend", None)
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert gl_backend.ensure_gl_backend(probe=_failing_probe) == "osmesa"


def test_backend_chooser_falls_back_to_osmesa(monkeypatch):
    monkeypatch.setattr(gl_backend, "_chosen_backend", None)
    monkeypatch.setattr(gl_backend, "_repoint_imported_mujoco", lambda backend: None)
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    asked: list[str] = []

    def probe(backend: str) -> str | None:
        asked.append(backend)
        return "eglInitialize failed" if backend == "egl" else None

    assert gl_backend.ensure_gl_backend(probe=probe) == "osmesa"
    assert asked == ["egl", "osmesa"]
    assert os.environ["MUJOCO_GL"] == "osmesa" and os.environ["PYOPENGL_PLATFORM"] == "osmesa"


def test_backend_chooser_error_names_both_failures_and_packages(monkeypatch):
    monkeypatch.setattr(gl_backend, "_chosen_backend", None)
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    failures = {"egl": "libEGL.so.1: cannot open shared object file", "osmesa": "libOSMesa.so.8 not found"}
    with pytest.raises(UserError, match="MUJOCO_GL=egl failed") as raised:
        gl_backend.ensure_gl_backend(probe=failures.get)
    message = str(raised.value)
    assert "\n" not in message
    assert f"MUJOCO_GL=egl failed: {failures['egl']}" in message
    assert f"MUJOCO_GL=osmesa failed: {failures['osmesa']}" in message
    for package in ("libegl1", "libegl-mesa0", "libgl1-mesa-dri", "libosmesa6"):
        assert package in message
    assert "MUJOCO_GL" not in os.environ


def test_real_probe_reports_a_broken_backend():
    failure = gl_backend.probe_backend("not-a-backend")
    assert failure is not None and "not-a-backend" in failure


# ----- vector env -----


@pytest.mark.slow
def test_async_vector_env_two_workers_match_single_envs(make_env):
    vec = mm.make_vector_env(envs.POINT_MAZE_IDS[0], num_envs=2, context="forkserver")
    try:
        obs, infos = vec.reset(seed=10)
        assert obs["image"].shape == (2, 64, 64, 3) and obs["goal"].dtype == np.uint8
        actions = np.array([[1.0, 0.0], [0.0, 1.0]], dtype=np.float32)
        for _ in range(3):
            obs, rewards, terminated, truncated, infos = vec.step(actions)
        for worker in range(2):  # worker i was seeded with 10 + i
            env = make_env("point", "umaze")
            single, _ = env.reset(seed=10 + worker)
            for _ in range(3):
                single, *_ = env.step(actions[worker])
            np.testing.assert_array_equal(obs["image"][worker], single["image"])
            np.testing.assert_array_equal(obs["goal"][worker], single["goal"])
    finally:
        vec.close()
