"""Sampler speed: goal-relabelled batches/s from a memory-mapped dataset vs a plain NumPy gather.

    .venv/bin/python benchmarks/bench_sampler.py [--gb 2.1] [--batch 256] [--ks 1 3] [--dir DIR]

Builds (once, cached in --dir) a dataset of random 64x64x3 frames of at least --gb gigabytes,
then measures in the same run:
  * GoalSampler.sample(batch, ks): indices + gathers of s_t, s_{t+1}, two goals and the k targets;
  * the baseline: a plain NumPy fancy-index gather of the same number of random frames from the
    same memory-mapped array (the same bytes, no sampling logic);
  * the same gather from an in-memory copy, for reference.
Target: the sampler at >= 0.5x the plain gather.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from vision_mscp.data import DatasetWriter, GoalSampler, open_dataset


def build(path: Path, gb: float, episode_len: int = 500) -> None:
    frame_bytes = 64 * 64 * 3
    n = int(np.ceil(gb * 1e9 / frame_bytes / episode_len)) * episode_len
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    with DatasetWriter(path, 64, 64, overwrite=True) as w:
        for _ in range(n // episode_len):
            w.add_episode(rng.integers(0, 256, (episode_len, 64, 64, 3), dtype=np.uint8))
    print(f"built {path}: {n:,} frames in {time.perf_counter() - t0:.1f} s")


def rate(fn, seconds: float) -> float:
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gb", type=float, default=2.1)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--ks", type=int, nargs="+", default=[1, 3])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--dir", default="bench_out/sampler_ds")
    args = ap.parse_args()
    path = Path(args.dir)
    try:
        ds = open_dataset(path)
        if ds.frames.nbytes < args.gb * 1e9 * 0.99:
            raise ValueError
    except Exception:
        build(path, args.gb)
        ds = open_dataset(path)
    print(f"machine: {os.cpu_count()} cores; dataset {ds.num_frames:,} frames, {ds.frames.nbytes / 1e9:.2f} GB, memory-mapped")
    sampler = GoalSampler.from_dataset(ds, seed=0)
    per_batch = args.batch * (4 + len(args.ks))
    rng = np.random.default_rng(1)
    frames = ds.frames
    # touch every page once so both measurements read from the page cache
    for i in range(0, ds.num_frames, 65536):
        frames[i : i + 65536].sum(dtype=np.uint64)
    gather = rate(lambda: frames[rng.integers(0, ds.num_frames, per_batch)], args.seconds)
    sample = rate(lambda: sampler.sample(args.batch, ks=args.ks), args.seconds)
    in_ram = np.asarray(frames)
    in_ram = np.array(in_ram)  # a real copy in memory
    ram = rate(lambda: in_ram[rng.integers(0, ds.num_frames, per_batch)], args.seconds)
    mb = per_batch * 64 * 64 * 3 / 1e6
    print(f"batch {args.batch} with ks={args.ks}: {per_batch} frames = {mb:.1f} MB per batch")
    print(f"{'plain gather, memmap (baseline)':36s} {gather:8.1f} batches/s  {gather * mb / 1e3:6.2f} GB/s  1.00x")
    print(f"{'GoalSampler.sample, memmap':36s} {sample:8.1f} batches/s  {sample * mb / 1e3:6.2f} GB/s  {sample / gather:.2f}x")
    print(f"{'plain gather, in-memory copy':36s} {ram:8.1f} batches/s  {ram * mb / 1e3:6.2f} GB/s  {ram / gather:.2f}x")


if __name__ == "__main__":
    main()
