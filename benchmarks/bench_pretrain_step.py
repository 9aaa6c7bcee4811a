"""Pretraining gradient steps/s of MSCPAgent on 64x64 frames: IMPALA vs impala_small, channels_last vs default.

One step = value (Eq. 5) + slow and fast SCP (Eq. 6) losses, backward, three Adam steps and the
Polyak update, with paper-size heads (512 x 3, latent 10). Batches are random uint8 frames (the
content does not change the cost). The figure is the channels_last / default ratio measured in
the same run, the two layouts' steps timed alternately; on CUDA the forward passes run under bf16 autocast.

    .venv/bin/python benchmarks/bench_pretrain_step.py                       # CPU, all combinations
    .venv/bin/python benchmarks/bench_pretrain_step.py --batch-sizes 64 --steps 2
"""

from __future__ import annotations

import argparse
import time
from types import SimpleNamespace

import numpy as np
import torch

from vision_mscp.agents import MSCPAgent
from vision_mscp.config import AgentConfig, NetworkConfig


def random_batch(batch_size: int, size: int, ks: tuple[int, ...], rng: np.random.Generator) -> SimpleNamespace:
    frames = lambda: rng.integers(0, 256, (batch_size, size, size, 3), dtype=np.uint8)  # noqa: E731
    at_goal = (rng.random(batch_size) < 0.2).astype(np.float32)
    return SimpleNamespace(
        observations=frames(), next_observations=frames(), value_goals=frames(), planner_goals=frames(),
        rewards=at_goal - 1.0, masks=1.0 - at_goal, targets={k: frames() for k in ks},
    )


def make_agent(encoder: str, size: int, channels_last: bool, device: torch.device) -> MSCPAgent:
    net = NetworkConfig(pixel_encoder=encoder, channels_last=channels_last)
    return MSCPAgent((size, size, 3), net, AgentConfig(), device=device, amp=device.type == "cuda", seed=0)


def timed_step(agent: MSCPAgent, batch: SimpleNamespace) -> float:
    t0 = time.perf_counter()
    agent.pretrain_update(batch)  # returns floats, so the step ends with a device sync
    return time.perf_counter() - t0


def compare_layouts(encoder: str, batch_size: int, device: torch.device, steps: int, size: int) -> tuple[float, float]:
    """(default, channels_last) steps/s, timing the two layouts' steps alternately.

    Alternating keeps the ratio fair when other processes share the cores and the load drifts.
    """
    agents = {cl: make_agent(encoder, size, cl, device) for cl in (False, True)}
    batch = random_batch(batch_size, size, agents[False].target_offsets, np.random.default_rng(0))
    for agent in agents.values():
        agent.pretrain_update(batch)  # warm-up (allocator, cuDNN autotune)
    spent = {False: 0.0, True: 0.0}
    for i in range(steps):
        for cl in ((False, True) if i % 2 == 0 else (True, False)):
            spent[cl] += timed_step(agents[cl], batch)
    return steps / spent[False], steps / spent[True]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--encoders", nargs="+", default=["impala", "impala_small"])
    ap.add_argument("--steps", type=int, default=3, help="timed steps per setting (after one warm-up step)")
    ap.add_argument("--size", type=int, default=64, help="frame height and width")
    ap.add_argument("--devices", nargs="+", default=None, help="default: cpu, and cuda when available")
    args = ap.parse_args()
    devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])

    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads; {args.size}x{args.size} frames, "
          f"{args.steps} timed steps per setting")
    print(f"{'device':<6} {'encoder':<13} {'batch':>5} {'default':>9} {'ch_last':>9} {'ratio':>6}  (steps/s)")
    for dev_name in devices:
        device = torch.device(dev_name)
        for encoder in args.encoders:
            for bs in args.batch_sizes:
                base, cl = compare_layouts(encoder, bs, device, args.steps, args.size)
                print(f"{dev_name:<6} {encoder:<13} {bs:>5} {base:>9.3f} {cl:>9.3f} {cl / base:>5.2f}x", flush=True)


if __name__ == "__main__":
    main()
