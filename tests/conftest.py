"""Shared fixtures: every test makes its own small synthetic data; nothing is downloaded."""

from __future__ import annotations

import importlib.util
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
# the sha256 cache of dataset files (vision_mscp.data.dataset.verified_cache_path): not the user's
os.environ.setdefault("VISION_MSCP_CACHE_DIR", tempfile.mkdtemp(prefix="vision-mscp-test-cache-"))
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

import pytest  # noqa: E402
import torch  # noqa: E402

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(name: str):
    """The script ``benchmarks/NAME.py`` as a module (its folder on sys.path while it loads, for its sibling imports)."""
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(BENCHMARKS))
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(BENCHMARKS))
    return module


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op thread for a module: on a busy 2-core machine two OpenMP threads can be many times slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny_maze_pretraining(root: Path, frame_size: int = 16) -> Path:
    """A 4-step pretraining of tiny networks on 4 recorded episodes of 2 small maze levels (``root/ds``): its run folder.

    At 16 px some neighbouring cells render alike, so a move may leave the frame unchanged; 32 px shows every move."""
    from data_tools.collect import CollectConfig, collect
    from vision_mscp.config import load_config
    from vision_mscp.training.pretrain import pretrain

    collect(CollectConfig(env="vision_mscp/ProcgenMaze-v0", levels=2, episodes=4, max_steps=30, frame_size=frame_size,
                          distribution="small"), root / "ds", fmt="dataset", progress=False)
    tiny = ["network.pixel_encoder=impala_small", "network.encoder_proj_dim=16", "network.value_hidden_dims=[16]",
            "network.scp_hidden_dims=[16]", "network.goal_rep_mlp_dims=[16]", "network.policy_hidden_dims=[16]",
            "train.batch_size=8", "train.device=cpu", "train.log_every=2", "train.checkpoint_every=4"]
    root_dir = Path(__file__).resolve().parents[1]
    pretrain(load_config(root_dir / "configs/tiny_cpu.yaml", [*tiny, f"data.path={root / 'ds'}", "train.steps=4"]),
             root / "pre", progress=False)
    return root / "pre"


#: The tiny maze online phase of the latent-update tests: 2 workers, 6-step episodes, 40 env steps, a checkpoint at 16.
TINY_MAZE_ONLINE = [
    "online.num_envs=2", "online.num_levels=2", "online.distribution_mode=small", "online.max_episode_steps=6",
    "online.env_steps=40", "online.warmup_steps=2", "online.batch_size=6", "online.replay_capacity=100",
    "online.eval_every=0", "online.eval_episodes=2", "online.log_every=8", "online.checkpoint_every=16",
    "online.update=latent", "online.policy_goal_rep_grad=false", "online.update_ratio=4",
    "train.device=cpu", "train.cpu_bf16=false",
]
