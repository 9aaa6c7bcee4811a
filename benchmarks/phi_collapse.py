"""How often phi collapses early in pretraining, under named variants of the config (default: warm-up or none).

A collapsed phi gives every (g, s) pair the same 10-d vector, so V cannot see the goal: the run's
``goal_rep_std`` (the per-dimension spread of phi over a batch, in ``metrics.csv``) falls to about 0.002
and the value loss stays flat, sometimes for thousands of steps. This script pretrains each seed a few
hundred steps under each variant, 2 runs at a time with one thread each, and prints goal_rep_std at every
logged step and the count of runs whose spread is below ``--threshold`` at the end.

    data-tools collect --env vision_mscp/ProcgenMaze-v0 --distribution small --levels 50 --episodes 500 \\
        --max-steps 100 --policy noisy-oracle --format dataset --size 30 --out data
    .venv/bin/python benchmarks/phi_collapse.py --data data --seeds 0 1 2 3 4 5 --steps 1000 --out runs/collapse
    .venv/bin/python benchmarks/phi_collapse.py ... --variant plain --variant slow agent.lr=3e-4   # other variants
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import time
from pathlib import Path

DEFAULT_VARIANTS = [["no_warmup", "agent.lr_warmup_steps=0"], ["warmup_1000", "agent.lr_warmup_steps=1000"]]


def spread_by_step(run_dir: Path) -> dict[int, float]:
    with open(run_dir / "metrics.csv") as f:
        return {int(row["step"]): float(row["goal_rep_std"]) for row in csv.DictReader(f)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a dataset folder (data-tools collect ... --format dataset)")
    ap.add_argument("--config", default="configs/procgen_maze_cpu.yaml")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    ap.add_argument("--steps", type=int, default=1000, help="pretraining steps a run")
    ap.add_argument("--jobs", type=int, default=2, help="runs side by side, one thread each")
    ap.add_argument("--threshold", type=float, default=0.05, help="goal_rep_std below this at the end: collapsed")
    ap.add_argument("--variant", action="append", nargs="+", metavar=("NAME", "KEY=VALUE"),
                    help="a variant: its name, then its overrides (repeat the flag; default: "
                         + ", ".join(f"{v[0]} = {' '.join(v[1:])}" for v in DEFAULT_VARIANTS) + ")")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more overrides for every run")
    ap.add_argument("--out", required=True, help="folder for the runs (finished ones are reused)")
    args = ap.parse_args()

    out = Path(args.out)
    variants = {v[0]: v[1:] for v in (args.variant or DEFAULT_VARIANTS)}
    runs = [(name, seed, out / f"{name}_seed_{seed}") for seed in args.seeds for name in variants]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    pending, running, t0 = [r for r in runs if not (r[2] / "summary.json").exists()], [], time.perf_counter()
    while pending or running:
        while pending and len(running) < args.jobs:
            name, seed, run_dir = pending.pop(0)
            cmd = [sys.executable, "-m", "vision_mscp", "pretrain", "--config", args.config, "--dataset", args.data,
                   "--out", str(run_dir), "--set", f"train.seed={seed}", "--set", f"train.steps={args.steps}",
                   "--set", "train.checkpoint_every=1000000"]
            for kv in [*variants[name], *args.set]:
                cmd += ["--set", kv]
            running.append(subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        time.sleep(2)
        for p in [p for p in running if p.poll() is not None]:
            running.remove(p)
            if p.returncode != 0:
                sys.exit(f"a run failed (exit {p.returncode}): {' '.join(p.args)}")
    print(f"{len(runs)} runs of {args.steps} steps in {time.perf_counter() - t0:.0f} s (runs already finished: reused)")

    collapsed = {name: 0 for name in variants}
    for name, seed, run_dir in runs:
        spread = spread_by_step(run_dir)
        last = spread[max(spread)]
        collapsed[name] += last < args.threshold
        trace = " ".join(f"{spread[s]:.3f}" for s in sorted(spread))
        print(f"{name:>12} seed {seed}: goal_rep_std by logged step {trace}{'  COLLAPSED' if last < args.threshold else ''}")
    for name, count in collapsed.items():
        print(f"{name}: {count} of {len(args.seeds)} seeds collapsed (goal_rep_std < {args.threshold} at step {args.steps})")


if __name__ == "__main__":
    main()
