"""Pretraining throughput: the real trainer against the raw compute of the same networks, and the peer.

    .venv/bin/python benchmarks/bench_pretrain.py [--encoders impala_small impala] [--batch-sizes 64 256]
                                                  [--steps 4] [--precisions fp32 bf16]

For each encoder, batch size and precision, in one run:

* **raw**: ``MSCPAgent.pretrain_update`` on one batch already in memory, i.e. the forward and
  backward passes of the value and both SCPs, the Adam steps and the Polyak update, nothing else;
* **trainer**: ``vision_mscp.training.pretrain.pretrain`` itself on a real 64x64 maze dataset
  (memory-mapped frames, goal relabelling, conversion, logging, progress), timed over its second
  logging interval so that start-up is excluded;
* the trainer's overhead over raw (target: at most 15%), and the ratio to OGBench's JAX HIQL
  (value plus two actors) measured on the same kind of 2-core machine (docs/benchmarks.md, "Pretraining throughput"):
  impala_small 0.24 / 1.16 and impala 0.21 / 0.97 gradient steps/s at batch 256 / 64 (target: 1.5x).

bf16 is autocast on CPUs with native bf16 (AVX512-BF16/AMX); fp32 otherwise. Torch uses 2 threads.
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import torch

from data_tools.collect import CollectConfig, collect
from vision_mscp.agents import MSCPAgent
from vision_mscp.config import load_config
from vision_mscp.data import GoalSampler, open_dataset
from vision_mscp.runtime import cpu_has_native_bf16
from vision_mscp.training.pretrain import pretrain

PEER = {("impala_small", 256): 0.24, ("impala_small", 64): 1.16, ("impala", 256): 0.21, ("impala", 64): 0.97}


def raw_steps_per_s(cfg, dataset, steps: int) -> float:
    agent = MSCPAgent.from_config(cfg, dataset.frame_shape, device="cpu")
    sampler = GoalSampler.from_dataset(dataset, seed=0)
    batch = sampler.sample(cfg.train.batch_size, ks=agent.target_offsets)
    batch = SimpleNamespace(**{k: getattr(batch, k) for k in ("observations", "next_observations", "value_goals",
                                                              "planner_goals", "rewards", "masks", "targets")})
    agent.pretrain_update(batch)  # warm-up
    t0 = time.perf_counter()
    for _ in range(steps):
        agent.pretrain_update(batch)
    return steps / (time.perf_counter() - t0)


def trainer_steps_per_s(cfg, run_dir: Path, steps: int) -> float:
    cfg.train.steps, cfg.train.log_every, cfg.train.checkpoint_every = 2 * steps, steps, 10**9
    pretrain(cfg, run_dir, progress=False)
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    return float(rows[-1]["steps_per_s"])  # the second interval: no start-up, no warm-up


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--encoders", nargs="+", default=["impala_small", "impala"])
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--precisions", nargs="+", default=["fp32", "bf16"])
    ap.add_argument("--steps", type=int, default=4, help="timed steps per measurement")
    args = ap.parse_args()
    torch.set_num_threads(2)
    root = Path(__file__).resolve().parents[1]
    tmp = Path(tempfile.mkdtemp(prefix="bench-pretrain-"))
    try:
        collect(CollectConfig(env="vision_mscp/ProcgenMaze-v0", levels=20, episodes=100, max_steps=100,
                              distribution="small"), tmp / "data", fmt="dataset", progress=False)
        dataset = open_dataset(tmp / "data")
        print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores, "
              f"native bf16: {cpu_has_native_bf16()}; 64x64 frames; paper-size heads (512 x 3), latent 10")
        print(f"{'encoder':<13}{'batch':>6}{'prec':>6}{'raw st/s':>10}{'trainer st/s':>14}{'overhead':>10}"
              f"{'samples/s':>11}{'JAX HIQL':>10}{'vs peer':>9}")
        for enc in args.encoders:
            for bs in args.batch_sizes:
                for prec in args.precisions:
                    if prec == "bf16" and not cpu_has_native_bf16():
                        continue
                    sets = [f"data.path={tmp / 'data'}", f"network.pixel_encoder={enc}", f"train.batch_size={bs}",
                            "train.device=cpu", f"train.cpu_bf16={prec == 'bf16'}"]
                    cfg = load_config(root / "configs/procgen_maze_500.yaml", sets)
                    raw = raw_steps_per_s(cfg, dataset, args.steps)
                    run = tmp / f"run-{enc}-{bs}-{prec}"
                    trainer = trainer_steps_per_s(load_config(root / "configs/procgen_maze_500.yaml", sets), run,
                                                  args.steps)
                    peer = PEER.get((enc, bs))
                    print(f"{enc:<13}{bs:>6}{prec:>6}{raw:>10.3f}{trainer:>14.3f}{100 * (raw / trainer - 1):>9.1f}%"
                          f"{trainer * bs:>11.1f}{peer or float('nan'):>10.2f}"
                          f"{(trainer / peer if peer else float('nan')):>8.2f}x", flush=True)
                    shutil.rmtree(run, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
