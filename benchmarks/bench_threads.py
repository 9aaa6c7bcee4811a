"""The CPU recipe's pretraining at each count of torch threads (``train.threads``): the whole command, and the bare update.

``configs/procgen_maze_cpu.yaml`` runs small convolutions (batch 64, 30x30 frames cropped to 18x18,
impala_small). Two measurements, each at every thread count:

* **the command**: ``vision-mscp pretrain`` on the demo's data (10 levels, 100 noisy-oracle episodes, collected
  into a temporary folder unless ``--dataset`` names one), with the demo's frame graph and SCPs from half-way,
  for ``--steps`` steps; steps/s from its summary, and the CPU time it used over its wall time (the cores it
  kept busy). The counts run in the order 1, 2, 2, 1 (for ``--repeats 2``), so a drifting load hits all of them.
* **the bare update**: one agent's ``pretrain_update`` on one random batch, value-only and with both SCPs, in a
  tight loop, the counts alternating round by round.

Run it on an otherwise idle machine. It prints both tables and the ratios to the first count.

    .venv/bin/python benchmarks/bench_threads.py                  # 1 and 2 threads, 600 steps a run
    .venv/bin/python benchmarks/bench_threads.py --threads 1 2 4 --steps 300 --repeats 1
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from bench_shared_passes import contrast_batch  # this folder is on sys.path when run as a script

from vision_mscp.agents import MSCPAgent
from vision_mscp.config import load_config
from vision_mscp.runtime import machine_summary

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "vision_mscp" / "configs" / "procgen_maze_cpu.yaml"
BIN = Path(sys.executable).parent


def demo_dataset(folder: Path) -> Path:
    """The demo's recordings, written straight to a dataset (5 s)."""
    out = folder / "data"
    subprocess.run([str(BIN / "data-tools"), "collect", "--env", "vision_mscp/ProcgenMaze-v0", "--distribution",
                    "small", "--levels", "10", "--episodes", "100", "--max-steps", "100", "--policy", "noisy-oracle",
                    "--format", "dataset", "--size", "30", "--out", str(out)], check=True, capture_output=True)
    return out


def run_command(dataset: Path, out: Path, threads: int, steps: int) -> tuple[float, float]:
    """(steps/s, CPU seconds per wall second) of one ``vision-mscp pretrain`` run."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([str(BIN / "vision-mscp"), "pretrain", "--config", str(CONFIG), "--dataset", str(dataset),
                    "--out", str(out), "--set", f"train.steps={steps}", "--set", f"train.threads={threads}",
                    "--set", "train.checkpoint_every=100000", "--set", "data.frame_graph=true",
                    "--set", "data.random_goals=component", "--set", f"agent.scp_start_step={steps // 2}",
                    "--set", "agent.scp_update_every=1"], check=True, capture_output=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    seconds = json.loads((out / "summary.json").read_text())["seconds"]
    return steps / seconds, cpu / wall


def bare_updates(counts: list[int], rounds: int) -> dict[tuple[int, bool], float]:
    """{(threads, with SCPs): steps/s} of the bare update."""
    cfg = load_config(CONFIG)
    cfg.agent.scp_update_every = 1
    agent = MSCPAgent((30, 30, 3), cfg.network, cfg.agent, device="cpu", seed=0, cpu_bf16=cfg.train.cpu_bf16)
    batch = contrast_batch(cfg.train.batch_size, 30, agent.target_offsets, np.random.default_rng(0))
    spent = {(n, scps): 0.0 for n in counts for scps in (False, True)}
    agent.pretrain_update(batch)  # warm-up; the SCPs are updated from step 0 unless held back below
    for r in range(rounds):
        for n in counts if r % 2 == 0 else list(reversed(counts)):
            torch.set_num_threads(n)
            for scps in (False, True):
                agent.cfg.scp_start_step = 0 if scps else 1 << 30  # held back beyond the step count: value only
                t0 = time.perf_counter()
                for _ in range(5):
                    agent.pretrain_update(batch)
                spent[n, scps] += time.perf_counter() - t0
    return {k: 5 * rounds / v for k, v in spent.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts to compare")
    ap.add_argument("--steps", type=int, default=600, help="pretraining steps a command run (the SCPs from half-way)")
    ap.add_argument("--repeats", type=int, default=2, help="command runs a thread count")
    ap.add_argument("--rounds", type=int, default=20, help="bare-update rounds; a round is 5 steps of each kind a count")
    ap.add_argument("--dataset", type=Path, default=None, help="a dataset to pretrain on (default: collect the demo's)")
    args = ap.parse_args()
    print(machine_summary())
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        dataset = args.dataset or demo_dataset(tmp)
        rates: dict[int, list[float]] = {n: [] for n in args.threads}
        busy: dict[int, list[float]] = {n: [] for n in args.threads}
        for r in range(args.repeats):
            for n in args.threads if r % 2 == 0 else list(reversed(args.threads)):
                rate, cores = run_command(dataset, tmp / f"run_{n}_{r}", n, args.steps)
                rates[n].append(rate)
                busy[n].append(cores)
    first = args.threads[0]
    base = float(np.mean(rates[first]))
    print(f"\nvision-mscp pretrain, {args.steps} steps (SCPs from step {args.steps // 2}), {args.repeats} runs a count")
    print(f"{'threads':>7} {'steps/s':>8} {'ratio':>6} {'cores busy':>11}")
    for n in args.threads:
        print(f"{n:>7} {np.mean(rates[n]):>8.2f} {np.mean(rates[n]) / base:>5.2f}x {np.mean(busy[n]):>11.2f}")
    bare = bare_updates(args.threads, args.rounds)
    print(f"\nbare pretrain_update, batch 64 of 30x30 frames, {5 * args.rounds} steps of each kind a count (steps/s)")
    print(f"{'threads':>7} {'value only':>11} {'with SCPs':>10}")
    for n in args.threads:
        print(f"{n:>7} {bare[n, False]:>11.2f} {bare[n, True]:>10.2f}  ({bare[n, False] / bare[first, False]:.2f}x, "
              f"{bare[n, True] / bare[first, True]:.2f}x)")


if __name__ == "__main__":
    main()
