"""Pretraining forward + backward of the CPU config with its encoder passes shared, against separate passes.

``MSCPAgent.pretrain_losses`` encodes s_t with enc_v once, and phi([s_{t+h} ; s_t]) once, for Eq. 5, the
next-frame contrast and Eq. 6's targets (``share_passes=True``, what pretraining runs); ``share_passes=False``
lets each loss encode its own inputs. Both compute the same losses and gradients
(tests/test_mutants_agents.py). One "step" here is the losses and their backward on one batch, no optimiser
step; the config alternates steps with and without the SCPs (``agent.scp_update_every: 2``), so each
timed round is one of each, and the two variants' rounds alternate so that a drifting load hits both.
Random uint8 frames (the content does not change the cost). Prints steps/s of each and the ratio.

    .venv/bin/python benchmarks/bench_shared_passes.py                       # configs/procgen_maze_cpu.yaml
    .venv/bin/python benchmarks/bench_shared_passes.py --rounds 20 --set train.batch_size=256

``--online`` times Algorithm 2's full online step instead (``OnlineMSCP.online_losses`` with V and both SCPs
fine-tuned, ``share_passes`` True against False): an online and an offline batch of ``online.batch_size``
rows each (``--set online.batch_size=32`` is online_only's CPU setting), 15 discrete actions.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from bench_pretrain_step import random_batch  # this folder is on sys.path when run as a script

from vision_mscp.agents import MSCPAgent
from vision_mscp.agents.online import ActionSpec, OnlineMSCP
from vision_mscp.agents.presets import method_spec
from vision_mscp.config import load_config

CONFIG = Path(__file__).resolve().parents[1] / "vision_mscp" / "configs" / "procgen_maze_cpu.yaml"


def contrast_batch(n: int, size: int, ks: tuple[int, ...], rng: np.random.Generator) -> SimpleNamespace:
    """bench_pretrain_step's random batch plus the fields the CPU config's contrast and path bound read."""
    batch = random_batch(n, size, ks, rng)
    batch.previous_observations = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    batch.value_bounds = -rng.uniform(0.0, 50.0, n).astype(np.float32)
    return batch


def timed_round(agent: MSCPAgent, tb, share: bool) -> float:
    """Seconds for one step with the SCPs and one without, each the losses and their backward."""
    t0 = time.perf_counter()
    for with_scps in (True, False):
        agent.zero_grad(set_to_none=True)
        losses, _ = agent.pretrain_losses(tb, with_scps, share_passes=share)
        torch.stack(list(losses.values())).sum().backward()
    return time.perf_counter() - t0


def timed_online_step(agent: OnlineMSCP, on, off, actions: torch.Tensor, share: bool) -> float:
    """Seconds for one full online step's losses and their backward."""
    t0 = time.perf_counter()
    agent.zero_grad(set_to_none=True)
    losses, _ = agent.online_losses(on, off, actions, share_passes=share)
    torch.stack([v.float() for v in losses.values()]).sum().backward()
    return time.perf_counter() - t0


def report_alternating(timed: Callable[[bool], float], rounds: int, steps_per_round: int) -> None:
    """Times ``timed(share)`` for shared and separate passes, alternating which goes first each round (so a
    drifting load hits both) after one warm-up each, and prints both steps/s and their ratio."""
    for share in (True, False):
        timed(share)  # warm-up
    spent = {True: 0.0, False: 0.0}
    for i in range(rounds):
        for share in ((True, False) if i % 2 == 0 else (False, True)):
            spent[share] += timed(share)
    separate, shared = steps_per_round * rounds / spent[False], steps_per_round * rounds / spent[True]
    print(f"separate passes {separate:.3f} steps/s, shared passes {shared:.3f} steps/s: {shared / separate:.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(CONFIG), help="pretraining YAML")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--rounds", type=int, default=10, help="timed rounds per variant (after one warm-up round)")
    ap.add_argument("--size", type=int, default=30, help="frame height and width (the CPU recipe's: 30)")
    ap.add_argument("--online", action="store_true", help="time Algorithm 2's full online step instead")
    args = ap.parse_args()
    cfg = load_config(args.config, args.overrides)
    if args.online:
        return bench_online(cfg, args)
    agent = MSCPAgent.from_config(cfg, (args.size, args.size, 3), device="cpu")
    agent.train()
    tb = agent.batch_to_torch(contrast_batch(cfg.train.batch_size, args.size, agent.target_offsets,
                                           np.random.default_rng(0)))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads; {Path(args.config).name}, batch "
          f"{cfg.train.batch_size}, {args.size}x{args.size} frames, next_frame_coef {cfg.agent.next_frame_coef}, "
          f"bf16 autocast {agent.use_amp or agent.use_cpu_bf16}; {args.rounds} rounds of (SCP step + value-only step) per variant")
    report_alternating(lambda share: timed_round(agent, tb, share), args.rounds, steps_per_round=2)


def bench_online(cfg, args) -> None:
    """Prints the full online step's steps/s with and without the value loss's encoder pass shared."""
    base = MSCPAgent.from_config(cfg, (args.size, args.size, 3), device="cpu")
    agent = OnlineMSCP(base, ActionSpec("discrete", 15), method_spec("mscp"), cfg.online, seed=0)
    assert agent.tune_value and agent.tune_scps, "the full update fine-tunes V and the SCPs"
    agent.train()
    n, rng = cfg.online.batch_size, np.random.default_rng(0)
    on, off = (base.batch_to_torch(contrast_batch(n, args.size, base.target_offsets, rng)) for _ in range(2))
    actions = torch.as_tensor(rng.integers(0, 15, n))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads; {Path(args.config).name}, full online "
          f"step (V and SCPs fine-tuned), {n} online + {n} offline rows, {args.size}x{args.size} frames; "
          f"{args.rounds} steps per variant")
    report_alternating(lambda share: timed_online_step(agent, on, off, actions, share), args.rounds,
                       steps_per_round=1)


if __name__ == "__main__":
    main()
