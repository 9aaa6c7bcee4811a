"""GPU smoke and benchmark of the paper-scale Procgen config, in under 10 minutes.

    .venv/bin/python benchmarks/gpu_smoke.py --out OUT_DIR            # on a GPU machine
    .venv/bin/python benchmarks/gpu_smoke.py --quick --out /tmp/smoke  # a CPU dry run of the script

In one run, on one device:

1. **Pretraining** (``configs/procgen_maze_500.yaml``: IMPALA, 512-wide heads, batch 256) through
   the real trainer on a freshly collected 500-level maze dataset, once with bf16 autocast and once
   in fp32: gradient steps/s and samples/s over the second half of the run (start-up and cuDNN
   autotuning excluded), peak GPU memory, and the projected wall time of 500K steps.
2. **Online** (the paper's defaults: 8 workers, update ratio 2, batch 256 + 256, replay 300K; episodes
   cut at 100 steps so that updates start early) on top of the bf16 pretraining run: env steps/s and
   gradient steps/s over the second half of the logged rows, and the projected wall time of 3M env
   steps.

Prints a table and writes ``OUT_DIR/gpu_smoke.json``. Timings are the device's; the numbers of a
run are comparable with each other only.
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from data_tools.collect import CollectConfig, collect  # noqa: E402
from vision_mscp.config import load_config  # noqa: E402
from vision_mscp.runtime import resolve_device  # noqa: E402
from vision_mscp.training.online import build_online_config, online  # noqa: E402
from vision_mscp.training.pretrain import pretrain  # noqa: E402

PRETRAIN_STEPS_FULL = 500_000  # Appendix C.1
ONLINE_ENV_STEPS_FULL = 3_000_000  # Table 6

TINY = ["network.pixel_encoder=impala_small", "network.encoder_proj_dim=32", "network.value_hidden_dims=[32]",
        "network.scp_hidden_dims=[32]", "network.policy_hidden_dims=[32]", "train.batch_size=8"]
TINY_ONLINE = ["online.batch_size=8", "online.replay_capacity=1000"]


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def second_half_mean(path: Path, key: str) -> float:
    """Mean of ``key`` over the second half of a metrics.csv (the first rows hold start-up)."""
    vals = [float(r[key]) for r in rows(path) if r.get(key) not in (None, "")]
    half = vals[len(vals) // 2:] or vals
    return sum(half) / len(half)


def peak_memory_gib(device: torch.device) -> float | None:
    if device.type != "cuda":
        return None
    return torch.cuda.max_memory_allocated(device) / 2**30


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def bench_pretrain(data: Path, out: Path, device: torch.device, amp: bool, steps: int, extra: list[str]) -> dict[str, Any]:
    cfg = load_config(ROOT / "configs/procgen_maze_500.yaml", [
        f"data.path={data}", f"train.steps={steps}", f"train.log_every={max(1, steps // 10)}",
        f"train.checkpoint_every={10**9}", f"train.amp={str(amp).lower()}", "train.cpu_bf16=false", *extra])
    run = out / ("pretrain_bf16" if amp else "pretrain_fp32")
    shutil.rmtree(run, ignore_errors=True)
    reset_peak(device)
    t0 = time.perf_counter()
    summary = pretrain(cfg, run, progress=False)
    wall = time.perf_counter() - t0
    sps = second_half_mean(run / "metrics.csv", "steps_per_s")
    return {"precision": "bf16" if amp else "fp32", "steps": summary["steps"], "wall_s": round(wall, 1),
            "steps_per_s": round(sps, 3), "samples_per_s": round(sps * cfg.train.batch_size, 1),
            "batch_size": cfg.train.batch_size, "peak_memory_gib": peak_memory_gib(device),
            "projected_500k_steps_h": round(PRETRAIN_STEPS_FULL / sps / 3600, 2), "run": str(run)}


def bench_online(pretrained: Path, out: Path, device: torch.device, env_steps: int, warmup: int, episode_limit: int,
                 extra: list[str]) -> dict[str, Any]:
    # episodes cut at episode_limit steps (paper: 500) so that the replay, which samples committed
    # episodes only, starts the updates early; the cost of a step and of an update is unchanged
    cfg = build_online_config(None, pretrained, [
        f"online.env_steps={env_steps}", f"online.warmup_steps={warmup}", f"online.max_episode_steps={episode_limit}", f"online.log_every={max(8, env_steps // 10)}",
        "online.eval_every=0", "online.eval_episodes=10", "online.eval_num_envs=10",
        f"online.checkpoint_every={10**9}", "online.save_replay=false", *extra])
    run = out / "online_mscp"
    shutil.rmtree(run, ignore_errors=True)
    reset_peak(device)
    t0 = time.perf_counter()
    summary = online(cfg, run, pretrained=pretrained, progress=False)
    wall = time.perf_counter() - t0
    env_sps = second_half_mean(run / "metrics.csv", "env_steps_per_s")
    grad_sps = second_half_mean(run / "metrics.csv", "grad_steps_per_s")
    o = cfg.online
    return {"env_steps": summary["env_steps"], "grad_steps": summary["grad_steps"], "wall_s": round(wall, 1),
            "num_envs": o.num_envs, "update_ratio": o.update_ratio, "batch_size": o.batch_size,
            "env_steps_per_s": round(env_sps, 2), "grad_steps_per_s": round(grad_sps, 3),
            "peak_memory_gib": peak_memory_gib(device),
            "projected_3m_env_steps_h": round(ONLINE_ENV_STEPS_FULL / env_sps / 3600, 2), "run": str(run)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="folder for the runs and gpu_smoke.json")
    ap.add_argument("--pretrain-steps", type=int, default=600, help="pretraining steps per precision (default 600)")
    ap.add_argument("--online-env-steps", type=int, default=8000,
                    help="online env steps (default 8000: 1,000 rounds of 8 workers, 50 of them random warm-up)")
    ap.add_argument("--quick", action="store_true", help="tiny networks and a few steps: a dry run on the CPU")
    args = ap.parse_args()

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    device = resolve_device("auto")
    extra = TINY if args.quick else []
    pre_steps, env_steps, warmup, limit = (20, 160, 2, 8) if args.quick else (args.pretrain_steps, args.online_env_steps, 50, 100)
    report: dict[str, Any] = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu",
        "torch": torch.__version__, "quick": args.quick, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    print(f"device: {report['device']} (torch {torch.__version__})", flush=True)

    tmp = Path(tempfile.mkdtemp(prefix="gpu-smoke-"))
    try:
        t0 = time.perf_counter()
        data = tmp / "maze500"
        collect(CollectConfig(env="vision_mscp/ProcgenMaze-v0", levels=500, episodes=500 if not args.quick else 20,
                              max_steps=100, distribution="easy"), data, fmt="dataset", progress=False)
        report["dataset_s"] = round(time.perf_counter() - t0, 1)
        print(f"dataset: {report['dataset_s']} s", flush=True)
        report["pretrain"] = []
        for amp in (True, False):
            r = bench_pretrain(data, out, device, amp, pre_steps, extra)
            report["pretrain"].append(r)
            print(f"pretrain {r['precision']}: {r['steps_per_s']} steps/s, {r['samples_per_s']} samples/s, "
                  f"peak {r['peak_memory_gib']} GiB, 500K steps ~ {r['projected_500k_steps_h']} h", flush=True)
        bf16, fp32 = report["pretrain"]
        report["bf16_speedup"] = round(bf16["steps_per_s"] / fp32["steps_per_s"], 2)
        r = bench_online(Path(bf16["run"]), out, device, env_steps, warmup, limit, TINY_ONLINE if args.quick else [])
        report["online"] = r
        print(f"online mscp: {r['env_steps_per_s']} env steps/s, {r['grad_steps_per_s']} gradient steps/s, "
              f"3M env steps ~ {r['projected_3m_env_steps_h']} h", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        report["total_s"] = round(time.perf_counter() - t0, 1)
        (out / "gpu_smoke.json").write_text(json.dumps(report, indent=2) + "\n")

    print("\n| phase | precision | steps/s | samples or env steps/s | peak GiB | projected full run |")
    print("|---|---|---|---|---|---|")
    for r in report["pretrain"]:
        print(f"| pretrain (batch {r['batch_size']}) | {r['precision']} | {r['steps_per_s']} | {r['samples_per_s']} | "
              f"{r['peak_memory_gib']} | 500K steps: {r['projected_500k_steps_h']} h |")
    o = report["online"]
    print(f"| online ({o['num_envs']} workers, ratio {o['update_ratio']}) | bf16 | {o['grad_steps_per_s']} | "
          f"{o['env_steps_per_s']} env | {o['peak_memory_gib']} | 3M env steps: {o['projected_3m_env_steps_h']} h |")
    print(f"bf16 / fp32 pretraining: {report['bf16_speedup']}x; total {report['total_s']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
