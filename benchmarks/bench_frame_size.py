"""Pretraining steps/s of the CPU recipe by the maze's frame size, against 64x64 frames, in the same run.

Each setting is a frame size S (the maze drawn at S/15 px a tile) with the crop that keeps the small mazes'
9 central tiles: 64 px with crop 40 (the paper's frames), 60/36 (4 px a tile), 45/27 (3 px) and 30/18
(2 px). A small noisy-oracle dataset is collected at each size into a temporary folder; one step is
``MSCPAgent.pretrain_update`` on a batch of ``configs/procgen_maze_cpu.yaml`` (batch 64, the value every
step, the SCPs every 2nd), fp32, one thread by default. The settings' steps are timed in turn, so a load
that drifts hits them all alike; the figure to read is the ratio.

    .venv/bin/python benchmarks/bench_frame_size.py --steps 10
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from data_tools.collect import CollectConfig, collect
from vision_mscp.agents import MSCPAgent
from vision_mscp.config import load_config
from vision_mscp.data import open_dataset
from vision_mscp.data.sampler import passive_goal_sampler

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = [(64, 40), (60, 36), (45, 27), (30, 18)]  # (frame size, crop): the 9 central tiles of 15


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10, help="timed steps a setting (after one warm-up step)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--config", default=str(ROOT / "configs/procgen_maze_cpu.yaml"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    agents, samplers = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for size, crop in SETTINGS:
            out = Path(tmp) / f"data_{size}"
            collect(CollectConfig(env="vision_mscp/ProcgenMaze-v0", levels=10, episodes=40, max_steps=100,
                                  frame_size=size, distribution="small"), out, fmt="dataset", progress=False)
            cfg = load_config(args.config, [f"network.frame_crop={crop}", "train.cpu_bf16=false", "train.device=cpu"])
            ds = open_dataset(out)
            samplers[size] = passive_goal_sampler(ds.frames, ds.episodes, cfg, seed=0,
                                                  with_previous=cfg.agent.next_frame_coef > 0)
            agents[size] = MSCPAgent.from_config(cfg, obs_shape=ds.frame_shape)
            agents[size].pretrain_update(samplers[size].sample(cfg.train.batch_size, ks=agents[size].target_offsets))
        batch_size = cfg.train.batch_size
        spent = {size: 0.0 for size, _ in SETTINGS}
        for _ in range(args.steps):
            for size, _ in SETTINGS:
                batch = samplers[size].sample(batch_size, ks=agents[size].target_offsets)
                t0 = time.perf_counter()
                agents[size].pretrain_update(batch)
                spent[size] += time.perf_counter() - t0

    print(f"torch {torch.__version__}, {args.threads} thread(s), batch {batch_size}, {args.steps} timed steps a setting")
    print(f"{'frames':>7} {'crop':>5} {'px/tile':>8} {'steps/s':>8} {'vs 64':>6}")
    for size, crop in SETTINGS:
        print(f"{size:>7} {crop:>5} {size / 15:>8.2f} {args.steps / spent[size]:>8.2f} {spent[64] / spent[size]:>5.2f}x")


if __name__ == "__main__":
    main()
