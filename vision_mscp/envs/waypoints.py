"""The scripted waypoint-following oracle of the MuJoCo mazes (:class:`WaypointController`, the
noisy-oracle policy of ``data_tools collect``), its wandering variant (:class:`NavigateController`,
the navigate policy), with the ant's gait constants and :func:`torso_yaw`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from vision_mscp.envs.mujoco_model import ANT_LEG_DIRECTIONS, POINT_DAMPING, POINT_GEAR

if TYPE_CHECKING:
    from vision_mscp.envs.maze_layouts import Cell
    from vision_mscp.envs.mujoco_maze import MujocoMazeEnv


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
        self._goal: tuple[np.ndarray, Cell, np.ndarray] | None = None  # own goal (xy, cell, BFS map); None: the env's

    def reset(self) -> None:
        """Call after each ``env.reset``: back to the env's goal, the ant's gait from its first phase."""
        self._t = 0
        self._goal = None

    def follow_env_goal(self) -> None:
        """Walk to the env's goal from now on, keeping the gait's phase (:meth:`reset` restarts it)."""
        self._goal = None

    def set_goal(self, goal_xy: np.ndarray) -> None:
        """Walk to ``goal_xy`` instead of the env's goal (until :meth:`reset`)."""
        maze = self.env.maze
        xy = np.asarray(goal_xy, dtype=np.float64).copy()
        cell = maze.xy_to_cell(xy)
        self._goal = (xy, cell, maze.bfs_distances(cell))

    @property
    def goal_xy(self) -> np.ndarray:
        """The position the controller walks to: its own goal, or the env's."""
        return self._goal[0].copy() if self._goal is not None else self.env.goal_xy

    @property
    def goal_cell(self) -> Cell:
        """The cell of :attr:`goal_xy`."""
        return self._goal[1] if self._goal is not None else self.env.goal_cell

    def target_xy(self) -> np.ndarray:
        """The current waypoint: the next cell centre on a shortest path, or the goal position."""
        env = self.env
        cell = env.maze.xy_to_cell(env.agent_xy)
        goal_dist = self._goal[2] if self._goal is not None else env.goal_bfs_distances
        if cell == self.goal_cell or not env.maze.is_free(cell) or goal_dist[cell] < 0:
            return self.goal_xy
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


class NavigateController(WaypointController):
    """:class:`WaypointController` that wanders: it walks to a goal, and once within the env's
    ``success_radius`` of it draws a new one, a uniformly random free cell other than the one just
    reached, its position jittered by the env's ``position_noise`` as the env's own goals are.

    The first goal is the env's (drawn by ``env.reset``); the env should be made with
    ``terminate_at_goal=False`` so that reaching it does not end the episode. The policy of
    ``data-tools collect --policy navigate``: long episodes that visit many goals, after OGBench's
    ``navigate`` datasets (which walk a trained low-level policy, not this scripted gait).
    ``goals_reached`` counts the goals reached since the last :meth:`reset`.
    """

    def __init__(
        self, env: MujocoMazeEnv, action_noise: float = 0.0, rng: np.random.Generator | None = None
    ) -> None:
        super().__init__(env, action_noise=action_noise, rng=rng)
        self.goals_reached = 0

    def reset(self) -> None:
        super().reset()
        self.goals_reached = 0

    def update_goal(self) -> bool:
        """Draw a new goal if the current one is reached; whether it was."""
        env = self.env
        if float(np.linalg.norm(env.agent_xy - self.goal_xy)) > env.success_radius:
            return False
        reached = self.goal_cell
        free = [c for c in env.maze.free_cells() if c != reached]
        cell = free[int(self.rng.integers(len(free)))]
        noise = self.rng.uniform(-env.position_noise, env.position_noise, size=2)
        self.set_goal(env.maze.cell_to_xy(cell) + noise)
        self.goals_reached += 1
        return True

    def __call__(self) -> np.ndarray:
        """The next action towards the current goal, after drawing a new goal if this one is reached."""
        self.update_goal()
        return super().__call__()
