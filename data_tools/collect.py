"""``data-tools collect``: record what a camera would have seen in our environments.

Frames only go into the recordings; ground truth (agent cells or positions, actions, level ids)
goes into a separate sidecar. Output formats:

* ``dataset``: a passive dataset directly (ground truth in its sidecar);
* ``mp4`` / ``png``: a *collection* folder::

      OUT/collect.json              what was collected, and how
      OUT/frames/episode_00000.mp4  (or OUT/frames/episode_00000/frame_00000.png ...)
      OUT/ground_truth/episode_00000.npz

  ``data-tools ingest OUT`` reads a collection's frames and attaches its ground truth as the
  dataset's sidecar, so collect -> mp4 -> ingest keeps episodes and ground truth aligned.

Policies: ``random`` (uniform actions) and ``noisy-oracle``: in the maze a shortest-path walk
to random goal cells, re-targeted each time one is reached, with epsilon-random actions; in the
MuJoCo mazes the waypoint-following controller to a random goal with Gaussian action noise, the
episode ending at the goal. ``navigate`` (MuJoCo mazes only; after OGBench's ``navigate``
datasets): the same controller with the same noise, but reaching a goal (within the env's success
radius) draws a new random goal cell instead of ending the episode, so every episode runs its
``max_steps`` (1,000 by default for this policy) and wanders through many goals; the goal walked to
at each frame goes to the ``goal_cell`` sidecar. The Procgen maze's ``noisy-oracle`` already walks
that way, so ``navigate`` is refused there.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing as mp
import os
import re
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from vision_mscp import __version__
from vision_mscp.atomic import atomic_write_json, make_temp_dir_beside, replace_dir
from vision_mscp.data import DatasetWriter
from vision_mscp.data.checks import check_replaceable_dataset
from vision_mscp.errors import UserError
from vision_mscp.video import write_mp4

COLLECTION_MARKER = "collect.json"
FORMATS = ("dataset", "mp4", "png")
POLICIES = ("random", "noisy-oracle", "navigate")
#: ``max_steps`` when not given: navigate episodes are OGBench's 1,000 steps, the others end sooner
DEFAULT_MAX_STEPS = {"navigate": 1000}
DEFAULT_MAX_STEPS_OTHER = 200


@dataclass(frozen=True)
class CollectConfig:
    """What to collect (the command-line flags of ``data-tools collect``)."""

    env: str
    levels: int = 10
    episodes: int = 20
    max_steps: int | None = None  # None: DEFAULT_MAX_STEPS of the policy (1,000 for navigate, else 200)
    policy: str = "noisy-oracle"
    epsilon: float = 0.25
    action_noise: float = 0.3
    split: str = "train"
    start_level: int = 0
    seed: int = 0
    frame_size: int = 64
    fps: float = 15.0
    video_scale: int = 4
    distribution: str = "easy"

    def __post_init__(self) -> None:
        if self.max_steps is None:
            object.__setattr__(self, "max_steps", DEFAULT_MAX_STEPS.get(self.policy, DEFAULT_MAX_STEPS_OTHER))


def _is_maze(env_id: str) -> bool:
    return "ProcgenMaze" in env_id


def episode_level(cfg: CollectConfig, episode: int) -> int:
    """Level seed of an episode: the levels are visited round-robin."""
    from vision_mscp.envs.maze_core import level_seeds

    seeds = level_seeds(cfg.split, cfg.levels, cfg.start_level)
    return int(seeds[episode % len(seeds)])


def collect_maze_episode(cfg: CollectConfig, episode: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """One maze episode of ``max_steps`` moves: frames (T+1, S, S, 3) and its ground truth."""
    from vision_mscp.envs.maze_core import action_deltas, generate_level, get_renderer

    rng = np.random.default_rng([cfg.seed, episode])
    level = generate_level(episode_level(cfg, episode), cfg.distribution)
    renderer = get_renderer(cfg.frame_size, level.world_dim)
    n_actions = len(action_deltas("procgen15"))
    free = level.free_cells()
    cell = tuple(int(v) for v in level.start_cell)
    cells = [cell]
    actions = []
    target = None
    for _ in range(cfg.max_steps):
        if cfg.policy == "random" or rng.random() < cfg.epsilon:
            a = int(rng.integers(n_actions))
        else:
            while target is None or target == cell:
                target = tuple(int(v) for v in free[rng.integers(len(free))])
            a = int(level.shortest_path_action(cell, target, "procgen15"))
        cell = tuple(int(v) for v in level.next_cell(cell, a, "procgen15"))
        actions.append(a)
        cells.append(cell)
    cells_arr = np.asarray(cells, dtype=np.int16)
    frames = renderer.render_cells(level, cells_arr.astype(np.int64))
    truth = {
        "agent_cell": cells_arr,
        "actions": np.asarray(actions + [-1], dtype=np.int16),  # action taken at frame t; -1 on the last
        "level_id": np.full(len(cells), level.seed, dtype=np.int64),
    }
    return frames, truth


def collect_mujoco_episode(cfg: CollectConfig, episode: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """One MuJoCo-maze episode, frames and ground truth: to a random goal (or until ``max_steps``),
    or, for ``navigate``, ``max_steps`` steps from goal to goal (``max_steps + 1`` frames)."""
    import gymnasium as gym

    import vision_mscp.envs  # noqa: F401  (registers the ids)
    from vision_mscp.envs.waypoints import NavigateController, WaypointController

    rng = np.random.default_rng([cfg.seed, episode])
    navigate = cfg.policy == "navigate"
    kwargs = {"terminate_at_goal": False} if navigate else {}
    env = gym.make(cfg.env, frame_size=cfg.frame_size, max_episode_steps=cfg.max_steps, **kwargs).unwrapped
    try:
        obs, info = env.reset(seed=int(rng.integers(2**31)))
        controller = (NavigateController if navigate else WaypointController)(env, action_noise=cfg.action_noise,
                                                                              rng=rng)
        def state() -> np.ndarray:  # what the env's state variant observes: [qpos, qvel]
            return np.concatenate([env.data.qpos, env.data.qvel]).astype(np.float32)

        frames, xy, actions, states, goals = [obs["image"]], [info["agent_xy"]], [], [state()], []
        for _ in range(cfg.max_steps):
            a = env.action_space.sample() if cfg.policy == "random" else controller()
            if navigate:
                goals.append(controller.goal_cell)  # the goal this frame's action walks to (drawn anew once reached)
            obs, _, terminated, truncated, info = env.step(a)
            frames.append(obs["image"])
            xy.append(info["agent_xy"])
            states.append(state())
            actions.append(np.asarray(a, dtype=np.float32))
            if terminated or truncated:
                break
        actions.append(np.zeros_like(actions[-1]))  # no action at the last frame
        if navigate:
            controller.update_goal()
            goals.append(controller.goal_cell)
    finally:
        env.close()
    truth = {
        "agent_xy": np.asarray(xy, dtype=np.float32),
        "state": np.stack(states),
        "actions": np.stack(actions).astype(np.float32),
        "level_id": np.zeros(len(frames), dtype=np.int64),
    }
    if navigate:
        truth["goal_cell"] = np.asarray(goals, dtype=np.int16)  # (T+1, 2) row, column of the goal walked to
    return np.stack(frames).astype(np.uint8), truth


def collect_episode(cfg: CollectConfig, episode: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    if _is_maze(cfg.env):
        return collect_maze_episode(cfg, episode)
    return collect_mujoco_episode(cfg, episode)


def _write_mp4(path: Path, frames: np.ndarray, fps: float, scale: int = 4) -> None:
    """H.264 MP4 (:func:`vision_mscp.video.write_mp4`), upscaled ``scale`` times with nearest neighbour.

    Upscaling keeps the maze's cell edges away from the 4:2:0 chroma blocks and the codec's
    smallest transforms: at 64x64 a maze round trip keeps only ~27 dB PSNR, at 4x (256x256,
    area-resized back by ingest) ~51 dB (``tests/test_video.py``).
    """
    write_mp4(path, frames, fps, scale=scale)


def _write_pngs(folder: Path, frames: np.ndarray) -> None:
    folder.mkdir(parents=True)
    for t, f in enumerate(frames):
        if not cv2.imwrite(str(folder / f"frame_{t:05d}.png"), np.ascontiguousarray(f[:, :, ::-1])):
            raise UserError(f"{folder}: could not write frame {t}")


def collect(cfg: CollectConfig, out: str | os.PathLike, fmt: str = "mp4", workers: int = 1,
            overwrite: bool = False, progress: bool = True) -> dict:
    """Collect ``cfg.episodes`` episodes into ``out``; returns a summary dict."""
    import gymnasium as gym

    import vision_mscp.envs  # noqa: F401

    if cfg.env not in gym.envs.registration.registry:
        from vision_mscp.envs import ALL_ENV_IDS

        raise UserError(f"--env {cfg.env}: unknown environment; choose one of {', '.join(ALL_ENV_IDS)}")
    if fmt not in FORMATS:
        raise UserError(f"--format {fmt}: choose one of {', '.join(FORMATS)}")
    if cfg.policy not in POLICIES:
        raise UserError(f"--policy {cfg.policy}: choose one of {', '.join(POLICIES)}")
    if cfg.policy == "navigate" and _is_maze(cfg.env):
        raise UserError(f"--policy navigate: only for the MuJoCo mazes; in {cfg.env} use --policy noisy-oracle, "
                        "which already walks to a new random goal cell each time it reaches one")
    out = Path(out)
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise UserError(f"{out}: already exists; pass --overwrite to replace it")
        check_replaceable_output(out)
    t0 = time.perf_counter()
    tmp = make_temp_dir_beside(out)
    n_frames = 0
    try:
        writer = None
        if fmt == "dataset":
            writer = DatasetWriter(out, cfg.frame_size, cfg.frame_size, overwrite=True, fps=cfg.fps,
                                   extra_info={"collect": asdict(cfg)}, replaceable=check_replaceable_output)
            writer.open()
        else:
            (tmp / "frames").mkdir()
            (tmp / "ground_truth").mkdir()
        bar = tqdm(total=cfg.episodes, unit="episode", desc="collect", disable=None if progress else True)

        def consume(e: int, frames: np.ndarray, truth: dict[str, np.ndarray]) -> None:
            nonlocal n_frames
            n_frames += len(frames)
            name = f"episode_{e:05d}"
            if writer is not None:
                writer.add_episode(frames, source={"path": f"{cfg.env}#{name}", "kind": "collect"}, sidecar=truth)
            else:
                if fmt == "mp4":
                    _write_mp4(tmp / "frames" / f"{name}.mp4", frames, cfg.fps, cfg.video_scale)
                else:
                    _write_pngs(tmp / "frames" / name, frames)
                np.savez(tmp / "ground_truth" / f"{name}.npz", **truth)
            bar.update(1)
            bar.set_postfix(frames=n_frames)

        try:
            if workers <= 1:
                for e in range(cfg.episodes):
                    consume(e, *collect_episode(cfg, e))
            else:
                ctx = mp.get_context("forkserver")
                with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                    # results are consumed in episode order, so the output does not depend on workers
                    for e, result in enumerate(pool.map(collect_episode, [cfg] * cfg.episodes, range(cfg.episodes))):
                        consume(e, *result)
        finally:
            bar.close()
        summary = {
            "env": cfg.env, "format": fmt, "episodes": cfg.episodes, "frames": n_frames,
            "seconds": round(time.perf_counter() - t0, 3), "config": asdict(cfg),
            "writer": {"tool": "data-tools collect", "version": __version__},
        }
        if writer is not None:
            writer.commit()
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            atomic_write_json(tmp / COLLECTION_MARKER, summary)
            replace_dir(tmp, out)
    except BaseException:
        if writer is not None:
            writer.abort()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary


_COLLECTION_FILE = re.compile(r"^(frames/episode_\d+\.mp4|frames/episode_\d+/frame_\d+\.png|"
                              r"ground_truth/episode_\d+\.npz)$")
_COLLECTION_DIR = re.compile(r"^(frames|ground_truth|frames/episode_\d+)$")


def check_replaceable_output(out: Path) -> None:
    """Raise a :class:`UserError` unless ``out`` is a dataset or a collection of ours, holding nothing else.

    ``--overwrite`` deletes ``out``; anything in it that collect or a dataset writer did not write
    would be lost, so it is refused before anything is touched.
    """
    if out.is_symlink() or not out.is_dir() or not (out / COLLECTION_MARKER).is_file():
        check_replaceable_dataset(out)
        return
    info = _read_json_object(out / COLLECTION_MARKER)
    if (info.get("writer") or {}).get("tool") != "data-tools collect":
        raise UserError(f"{out / COLLECTION_MARKER}: not written by data-tools collect; --overwrite replaces only a "
                        "collection or a dataset: move the folder away or choose another --out (nothing was touched)")
    for dirpath, dirnames, filenames in os.walk(out):
        rel_dir = Path(dirpath).relative_to(out)
        for name in sorted(dirnames) + sorted(filenames):
            rel = (rel_dir / name).as_posix()
            pattern = _COLLECTION_DIR if name in dirnames and not (Path(dirpath) / name).is_symlink() else _COLLECTION_FILE
            if rel != COLLECTION_MARKER and not pattern.match(rel):
                raise UserError(f"{out / rel}: is not part of the collection {out}, and --overwrite would delete it; "
                                "move it out of the folder first (nothing was touched)")


def _read_json_object(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def read_collection_truth(recording: Path) -> Path | None:
    """The ground-truth .npz of a recording inside a collection folder, if there is one."""
    frames_dir = recording.parent
    root = frames_dir.parent
    if frames_dir.name != "frames" or not (root / COLLECTION_MARKER).exists():
        return None
    truth = root / "ground_truth" / f"{recording.stem if recording.is_file() else recording.name}.npz"
    return truth if truth.exists() else None


def load_collection_info(root: Path) -> dict:
    return json.loads((root / COLLECTION_MARKER).read_text())
