"""MuJoCo maze render and step throughput at 64x64, ours against MuJoCo's default visual settings.

For the point and the ant maze it measures, each for a few seconds:

- render frames/s with our settings (``offsamples=0``, ``shadowsize=0``, coarse sphere/capsule
  meshes, frame-sized offscreen buffer, no shadow-casting light) and with MuJoCo's default visual
  settings on the same scene, and their ratio;
- env steps/s of the pixel env (physics + render of the observation) and of the state variant
  (physics only).

Usage: .venv/bin/python benchmarks/bench_mujoco_render.py [--seconds 2] [--layout medium]

The figures depend on the CPU and on what else runs on it: on a shared machine, compare only
numbers taken in the same run.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np

from vision_mscp.envs import mujoco_maze as mm


def rate(fn: Callable[[int], None], seconds: float, warmup: int = 20) -> float:
    """Calls of ``fn(i)`` per second over about ``seconds`` (after ``warmup`` calls)."""
    for i in range(warmup):
        fn(i)
    count, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        for _ in range(20):
            fn(count)
            count += 1
    return count / elapsed


def render_rate(robot: str, layout: str, frame_size: int, fast_visuals: bool, seconds: float) -> float:
    env = mm.MujocoMazeEnv(robot=robot, layout=layout, frame_size=frame_size, fast_visuals=fast_visuals)
    env.reset(seed=0)
    free = [env.maze.cell_to_xy(c) for c in env.maze.free_cells()]
    offsets = np.random.default_rng(0).uniform(-1.0, 1.0, size=(997, 2))
    try:
        return rate(lambda i: env.render_at(free[i % len(free)] + offsets[i % len(offsets)]), seconds)
    finally:
        env.close()


def step_rate(robot: str, layout: str, frame_size: int, obs_type: str, seconds: float) -> float:
    env = mm.MujocoMazeEnv(robot=robot, layout=layout, frame_size=frame_size, obs_type=obs_type)
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(1000, env.action_space.shape[0]))

    def one_step(i: int) -> None:
        _, _, terminated, truncated, _ = env.step(actions[i % len(actions)])
        if terminated or truncated:
            env.reset()

    try:
        return rate(one_step, seconds)
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="length of each measurement")
    parser.add_argument("--layout", default="medium", choices=sorted(mm.MAZE_LAYOUTS))
    parser.add_argument("--frame-size", type=int, default=64)
    args = parser.parse_args()

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"MUJOCO_GL={os.environ.get('MUJOCO_GL')} cpus={os.cpu_count()} load1={load:.2f} "
        f"layout={args.layout} frame={args.frame_size}x{args.frame_size} seconds/measurement={args.seconds}"
    )
    header = f"{'robot':6s} {'ours fps':>10s} {'default fps':>12s} {'ratio':>7s} {'pixel steps/s':>14s} {'state steps/s':>14s}"
    print(header)
    for robot in ("point", "ant"):
        ours = render_rate(robot, args.layout, args.frame_size, True, args.seconds)
        default = render_rate(robot, args.layout, args.frame_size, False, args.seconds)
        pixel_steps = step_rate(robot, args.layout, args.frame_size, "pixels", args.seconds)
        state_steps = step_rate(robot, args.layout, args.frame_size, "state", args.seconds)
        print(
            f"{robot:6s} {ours:10.0f} {default:12.0f} {ours / default:6.1f}x {pixel_steps:14.0f} {state_steps:14.0f}",
            flush=True,
        )
    print(
        "note: 'default' = the same scene with MuJoCo's default visual settings (offsamples 4, shadowsize 4096,"
    )
    print(
        "      numslices 28, numstacks 16, 640x480 offscreen buffer, shadow-casting light); pixel steps include"
    )
    print("      physics and one rendered observation; the goal frame is rendered once per episode.")


if __name__ == "__main__":
    main()
