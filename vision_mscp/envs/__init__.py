"""Environments that render 64x64x3 uint8 frames and exact goal frames.

Importing this package registers the gymnasium ids below (entry points are lazy strings, so
MuJoCo is only imported when a MuJoCo maze is made).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from vision_mscp.errors import UserError

PROCGEN_MAZE_ID = "vision_mscp/ProcgenMaze-v0"
MUJOCO_MAZE_LAYOUTS = ("UMaze", "Medium", "Large")
POINT_MAZE_IDS = tuple(f"vision_mscp/PointMaze-{name}-v0" for name in MUJOCO_MAZE_LAYOUTS)
ANT_MAZE_IDS = tuple(f"vision_mscp/AntMaze-{name}-v0" for name in MUJOCO_MAZE_LAYOUTS)
# Episode lengths (env steps at 10 Hz) of the MuJoCo maze ids, after D4RL / OGBench; gym.make applies
# them as a TimeLimit (override with gym.make(id, max_episode_steps=N)).
MUJOCO_MAZE_MAX_EPISODE_STEPS = {
    ("point", "umaze"): 700,
    ("point", "medium"): 1000,
    ("point", "large"): 1000,
    ("ant", "umaze"): 700,
    ("ant", "medium"): 1000,
    ("ant", "large"): 1000,
}
ALL_ENV_IDS = (PROCGEN_MAZE_ID, *POINT_MAZE_IDS, *ANT_MAZE_IDS)


def mujoco_observation_kwargs(obs_shape: tuple[int, ...]) -> dict[str, Any]:
    """``gym.make`` kwargs that give a MuJoCo maze the observations of an agent of ``obs_shape``.

    A 1-d shape is the state vector (``obs_type="state"``); an (H, W, 3) shape is frames rendered at
    H x H (``obs_type="pixels"``, ``frame_size=H``), the size the agent was trained on.
    """
    shape = tuple(int(n) for n in obs_shape)
    if len(shape) == 1:
        return {"obs_type": "state"}
    if len(shape) == 3 and shape[0] == shape[1] and shape[2] == 3:
        return {"obs_type": "pixels", "frame_size": shape[0]}
    raise UserError(f"agent observations of shape {shape}: the MuJoCo mazes give state vectors or square RGB frames; "
                    "pretrain on one of those")


def _register() -> None:
    registry = gym.envs.registration.registry
    if PROCGEN_MAZE_ID not in registry:
        gym.register(
            id=PROCGEN_MAZE_ID,
            entry_point="vision_mscp.envs.procgen_maze:ProcgenMazeEnv",
            vector_entry_point="vision_mscp.envs.procgen_vector:ProcgenMazeVectorEnv",
        )
    for name in MUJOCO_MAZE_LAYOUTS:
        for robot, ids in (("point", POINT_MAZE_IDS), ("ant", ANT_MAZE_IDS)):
            env_id = next(i for i in ids if f"-{name}-" in i)
            if env_id not in registry:
                gym.register(
                    id=env_id,
                    entry_point="vision_mscp.envs.mujoco_maze:MujocoMazeEnv",
                    kwargs={"robot": robot, "layout": name.lower()},
                    max_episode_steps=MUJOCO_MAZE_MAX_EPISODE_STEPS[(robot, name.lower())],
                )


_register()
