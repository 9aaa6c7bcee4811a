"""Adam's fused kernel against torch's default one, in the CPU recipe's pretraining step.

The agent's optimisers come from ``vision_mscp.agents.guard.make_adam``: fused where the device has the kernel
(CPU and CUDA). torch's default on the CPU is a loop of tensor operations per parameter. Two agents of
``configs/procgen_maze_cpu.yaml`` (30x30 frames, the value and both SCPs, 1.1M parameters), one with the
default Adam swapped in, run the same batch in fp32 (``train.cpu_bf16`` off), their steps alternating so that a drifting load hits both. It
prints, for each: the Adam steps alone (ms for all three optimisers) and the whole pretraining update with the
SCPs (steps/s), and the fused / default ratios.

    .venv/bin/python benchmarks/bench_adam.py
    .venv/bin/python benchmarks/bench_adam.py --steps 50 --threads 1
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from bench_shared_passes import contrast_batch  # this folder is on sys.path when run as a script

from vision_mscp.agents import MSCPAgent
from vision_mscp.config import load_config

CONFIG = Path(__file__).resolve().parents[1] / "vision_mscp" / "configs" / "procgen_maze_cpu.yaml"


def agents(size: int) -> dict[str, MSCPAgent]:
    """{"fused": the agent as built, "default": the same networks under torch's default Adam}."""
    cfg = load_config(CONFIG)
    cfg.agent.scp_update_every = 1  # every timed step updates the SCPs too
    out = {}
    for name in ("fused", "default"):
        agent = MSCPAgent((size, size, 3), cfg.network, cfg.agent, device="cpu", seed=0)
        if name == "default":
            for group, params in agent.param_groups.items():
                agent.optimizers[group] = torch.optim.Adam(params, lr=agent.learning_rate(group))
        out[name] = agent
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30, help="timed steps of each kind per variant")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    size = 30
    variants = agents(size)
    batch = contrast_batch(64, size, variants["fused"].target_offsets, np.random.default_rng(0))
    adam = {k: 0.0 for k in variants}
    update = {k: 0.0 for k in variants}
    for agent in variants.values():
        agent.pretrain_update(batch)  # warm-up; the Adam states now exist
    for i in range(args.steps):
        for name in (("fused", "default") if i % 2 == 0 else ("default", "fused")):
            opts = variants[name].optimizers.values()
            t0 = time.perf_counter()
            for opt in opts:
                opt.step()
            adam[name] += time.perf_counter() - t0
            t0 = time.perf_counter()
            variants[name].pretrain_update(batch)
            update[name] += time.perf_counter() - t0
    n = sum(p.numel() for p in variants["fused"].parameters() if p.requires_grad)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads; {n / 1e6:.2f}M parameters, batch 64 of "
          f"{size}x{size} frames, {args.steps} timed steps each")
    print(f"{'':<8} {'Adam (ms)':>10} {'update (steps/s)':>17}")
    for name in variants:
        print(f"{name:<8} {1000 * adam[name] / args.steps:>10.2f} {args.steps / update[name]:>17.2f}")
    print(f"fused / default: Adam {adam['default'] / adam['fused']:.2f}x faster, "
          f"update {update['default'] / update['fused']:.2f}x the steps/s")


if __name__ == "__main__":
    main()
