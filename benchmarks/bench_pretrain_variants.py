"""Pretraining steps/s of one config under a few ``--set`` variants, against the config itself, in the same run.

    .venv/bin/python benchmarks/bench_pretrain_variants.py                      # the pixel PointMaze recipe
    .venv/bin/python benchmarks/bench_pretrain_variants.py --config configs/procgen_maze_cpu.yaml \\
        --env vision_mscp/ProcgenMaze-v0 --policy noisy-oracle --size 30 --max-steps 100 --episodes 40

A small dataset of the env is collected into a temporary folder (or ``--data DIR`` names one). Each variant
is the config with its ``KEY=VALUE`` overrides (``--variant NAME=KEY=VALUE[,KEY=VALUE...]``, repeatable;
default: the next-frame contrast on, the SCPs on every 8th step, batch 48). One timed step samples a batch of
the variant's size and runs ``MSCPAgent.pretrain_update`` on it, fp32; a round times 8 steps of each variant
in turn (a multiple of every SCP schedule here), so a load that drifts hits them all alike. The figure
to read is the ratio to the config's steps/s.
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
DEFAULT_VARIANTS = ["contrast=agent.next_frame_coef=1", "scp_every_8=agent.scp_update_every=8",
                    "batch_48=train.batch_size=48"]
STEPS_A_ROUND = 8


def parse_variant(text: str) -> tuple[str, list[str]]:
    """``NAME=KEY=VALUE[,KEY=VALUE...]`` -> (NAME, [KEY=VALUE, ...])."""
    name, sep, sets = text.partition("=")
    if not sep or not name or "=" not in sets:
        raise SystemExit(f"--variant {text!r}: expected NAME=KEY=VALUE[,KEY=VALUE...]")
    return name, sets.split(",")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs/pointmaze_pixels_cpu.yaml"))
    ap.add_argument("--env", default="vision_mscp/PointMaze-Medium-v0")
    ap.add_argument("--policy", default="navigate", help="data-tools collect's policy for the temporary dataset")
    ap.add_argument("--size", type=int, default=32, help="frame size of the temporary dataset")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=300)
    ap.add_argument("--distribution", default="small", help="maze distribution (the Procgen maze only)")
    ap.add_argument("--data", help="an existing dataset instead of a temporary one")
    ap.add_argument("--variant", action="append", default=None, metavar="NAME=KEY=VALUE[,KEY=VALUE]")
    ap.add_argument("--rounds", type=int, default=5, help=f"timed rounds of {STEPS_A_ROUND} steps a variant")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    variants = dict([("config", [])] + [parse_variant(v) for v in (args.variant or DEFAULT_VARIANTS)])

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(args.data) if args.data else Path(tmp) / "data"
        if not args.data:
            collect(CollectConfig(env=args.env, episodes=args.episodes, max_steps=args.max_steps, policy=args.policy,
                                  frame_size=args.size, distribution=args.distribution), data, fmt="dataset", progress=False)
        ds = open_dataset(data)
        agents, samplers, batch_sizes = {}, {}, {}
        for name, sets in variants.items():
            cfg = load_config(args.config, [*sets, "train.cpu_bf16=false", "train.device=cpu"])
            samplers[name] = passive_goal_sampler(ds.frames, ds.episodes, cfg, seed=0,
                                                  with_previous=cfg.agent.next_frame_coef > 0)
            agents[name] = MSCPAgent.from_config(cfg, obs_shape=ds.frame_shape)
            batch_sizes[name] = cfg.train.batch_size
            for _ in range(STEPS_A_ROUND):  # warm-up: allocations, the first SCP step
                agents[name].pretrain_update(samplers[name].sample(batch_sizes[name], ks=agents[name].target_offsets))
        spent = dict.fromkeys(variants, 0.0)
        for _ in range(args.rounds):
            for name in variants:
                t0 = time.perf_counter()
                for _ in range(STEPS_A_ROUND):
                    batch = samplers[name].sample(batch_sizes[name], ks=agents[name].target_offsets)
                    agents[name].pretrain_update(batch)
                spent[name] += time.perf_counter() - t0

    steps = args.rounds * STEPS_A_ROUND
    print(f"torch {torch.__version__}, {args.threads} thread(s), {args.config}, frames {ds.frame_shape}, "
          f"{steps} timed steps a variant")
    print(f"{'variant':>14} {'steps/s':>8} {'vs config':>10}  overrides")
    for name, sets in variants.items():
        print(f"{name:>14} {steps / spent[name]:>8.2f} {spent['config'] / spent[name]:>9.2f}x  {' '.join(sets) or '-'}")


if __name__ == "__main__":
    main()
