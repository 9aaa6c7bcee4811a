"""Golden losses: a tiny pretraining and three tiny online runs, their logged losses to the last digit.

A refactor that must not change behaviour records them before and compares after, on the same machine:

    python scripts/golden_losses.py --write /tmp/golden.json          # on the old code
    python scripts/golden_losses.py --compare /tmp/golden.json        # on the new code: exit 1 on any difference

It drives the public commands only (``data-tools collect``, ``vision-mscp pretrain`` and ``online``, as
subprocesses with one torch thread), so it keeps working when modules move. Every column of every
``metrics.csv`` and ``eval.csv`` is kept except the throughputs (``*_per_s``) and wall-clock times (``*seconds``).
Floating point depends on the CPU's kernels: compare only files written on the same machine.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TINY_PRETRAIN = [
    "network.pixel_encoder=impala_small", "network.encoder_proj_dim=16", "network.value_hidden_dims=[16]",
    "network.scp_hidden_dims=[16]", "network.goal_rep_mlp_dims=[16]", "network.policy_hidden_dims=[16]",
    "train.batch_size=8", "train.device=cpu", "train.steps=12", "train.log_every=2", "train.checkpoint_every=6",
]
TINY_ONLINE = [
    "online.num_envs=2", "online.num_levels=2", "online.distribution_mode=small", "online.max_episode_steps=6",
    "online.env_steps=48", "online.warmup_steps=2", "online.batch_size=6", "online.replay_capacity=100",
    "online.eval_every=24", "online.eval_episodes=2", "online.eval_num_envs=2", "online.log_every=8",
    "online.checkpoint_every=1000", "train.device=cpu", "train.cpu_bf16=false",
]
#: name -> extra overrides of the online runs: Algorithm 2's full update, the latent update, online-only RL
ONLINE_RUNS: dict[str, list[str]] = {
    "online_full_mscp": ["online.update=full", "online.policy_goal_rep_grad=true", "online.update_ratio=0.25"],
    "online_latent_mscp": ["online.update=latent", "online.update_ratio=1"],
    "online_latent_no_slow": ["online.update=latent", "online.update_ratio=1", "online.method=mscp_no_slow"],
}


def _run(args: list[str], env: dict[str, str]) -> None:
    proc = subprocess.run([sys.executable, "-m", *args], env=env, capture_output=True, text=True, cwd=ROOT)
    if proc.returncode != 0:
        sys.exit(f"golden_losses: {' '.join(args[:2])} failed (exit {proc.returncode}):\n{proc.stderr[-2000:]}")


def _table(path: Path) -> list[dict[str, str]]:
    """The rows of a CSV log without the columns that measure time."""
    with open(path, newline="") as f:
        return [{k: v for k, v in row.items() if not k.endswith(("_per_s", "seconds"))}
                for row in csv.DictReader(f)]


def record(work: Path) -> dict[str, list[dict[str, str]]]:
    """Run the tiny pipeline in ``work`` and return every log's rows, by run and file name."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    data, pre = work / "data", work / "pretrain"
    _run(["data_tools", "collect", "--env", "vision_mscp/ProcgenMaze-v0", "--distribution", "small", "--levels", "2",
          "--episodes", "4", "--max-steps", "30", "--size", "16", "--format", "dataset", "--out", str(data),
          "--quiet"], env)
    sets = [f"--set={s}" for s in [*TINY_PRETRAIN, f"data.path={data}"]]
    _run(["vision_mscp", "pretrain", "--config", str(ROOT / "configs/tiny_cpu.yaml"), "--out", str(pre), *sets], env)
    logs = {"pretrain/metrics.csv": _table(pre / "metrics.csv")}
    for name, extra in ONLINE_RUNS.items():
        sets = [f"--set={s}" for s in [*TINY_ONLINE, *extra]]
        _run(["vision_mscp", "online", "--config", str(ROOT / "configs/online_procgen_maze_cpu.yaml"),
              "--run", str(pre), "--out", str(work / name), "-q", *sets], env)
        for log in ("metrics.csv", "eval.csv"):
            logs[f"{name}/{log}"] = _table(work / name / log)
    return logs


def first_difference(old: dict, new: dict) -> str | None:
    """The first log, row and column where ``new`` differs from ``old`` (None when they are equal)."""
    if old.keys() != new.keys():
        return f"logs differ: {sorted(old.keys() ^ new.keys())}"
    for name in old:
        if len(old[name]) != len(new[name]):
            return f"{name}: {len(old[name])} rows before, {len(new[name])} now"
        for i, (a, b) in enumerate(zip(old[name], new[name], strict=True)):
            if a.keys() != b.keys():
                return f"{name} row {i}: columns {sorted(a.keys() ^ b.keys())} differ"
            for col in a:
                if a[col] != b[col]:
                    return f"{name} row {i} (step {a.get('step')}), {col}: {a[col]} before, {b[col]} now"
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                epilog="Run with --write on the old code, then --compare on the new, same machine.")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--write", type=Path, metavar="FILE", help="record the losses into FILE (JSON)")
    mode.add_argument("--compare", type=Path, metavar="FILE", help="compare the losses with FILE's; exit 1 if any differ")
    args = p.parse_args(argv)
    if args.compare is not None and not args.compare.is_file():
        sys.exit(f"golden_losses: {args.compare}: no such file; record one with --write on the old code first")
    with tempfile.TemporaryDirectory(prefix="golden_") as tmp:
        logs = record(Path(tmp))
    rows = sum(len(v) for v in logs.values())
    if args.write is not None:
        tmp_path = args.write.with_name(args.write.name + ".tmp")
        tmp_path.write_text(json.dumps(logs, indent=1))
        tmp_path.replace(args.write)
        print(f"recorded {rows} log rows of {len(logs)} logs into {args.write}")
        return 0
    diff = first_difference(json.loads(args.compare.read_text()), logs)
    if diff is not None:
        print(f"golden_losses: DIFFERENT: {diff}", file=sys.stderr)
        return 1
    print(f"identical: {rows} log rows of {len(logs)} logs, every loss to the last digit")
    return 0


if __name__ == "__main__":
    sys.exit(main())
