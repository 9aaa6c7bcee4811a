"""Where a planner's features stop depending on (g, s): each layer of both SCPs' encoders on one batch.

    .venv/bin/python benchmarks/planner_layers.py --run RUN [--step N] [--batch 256]

For the slow and the fast SCP of a pretraining run (its ``model.pt``, or with ``--step`` its checkpoint of that
step) it encodes a batch of the run's own sampler and prints, for the CNN's output (frames only), each dense
layer's pre-activations and the encoder's output: the mean over the batch and features, the spread over the
batch (per feature, then averaged) and the spread across features (per row, then averaged). The output's
spread over the batch is metrics.csv's ``*_feature_std``. A collapsed planner shows a spread across features
far above the spread over the batch before its LayerNorm, and a tiny spread over the batch after it
(docs/benchmarks.md, "Why a planner's encoder goes constant, and batch statistics"). One thread, fp32.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torch import nn

from vision_mscp.data import open_dataset
from vision_mscp.data.sampler import passive_goal_sampler
from vision_mscp.nets.encoders import ImpalaCNN
from vision_mscp.training.eval_pretrain import load_scored_agent
from vision_mscp.training.pretrain import training_observations

PLANNERS = ("slow", "fast")


def spreads(y: torch.Tensor) -> dict[str, float]:
    """Mean; spread over the batch (per feature, averaged); spread across features (per row, averaged: where a
    pattern common to every row dominates it, a LayerNorm downstream divides what varies between rows by it)."""
    y = y.flatten(1)
    return {"mean": float(y.mean()), "spread": float(y.std(dim=0).mean()), "across": float(y.std(dim=1).mean())}


def layer_figures(run: Path, step: int | None = None, batch: int = 256, seed: int = 0) -> dict[str, list[dict]]:
    """{planner: [{"layer", "mean", "spread", "across"}, ...]} in the encoder's order, the last row its output
    (:func:`spreads`)."""
    agent, cfg = load_scored_agent(run, step)
    ds = open_dataset(cfg.data.path)
    sampler = passive_goal_sampler(training_observations(ds, cfg.data.observations), ds.episodes, cfg, seed=seed)
    tb = agent.batch_to_torch(sampler.sample(batch, ks=agent.target_offsets))
    goal_and_state = agent.pair_input(tb.planner_goals, tb.observations)
    out: dict[str, list[dict]] = {}
    for name in PLANNERS:
        encoder = getattr(agent, f"{name}_scp").encoder
        seen: list[tuple[str, torch.Tensor]] = []
        hooks = [m.register_forward_hook(lambda _m, _i, y, label=label, seen=seen: seen.append((label, y.detach().float())))
                 for label, m in encoder.named_modules()
                 if isinstance(m, (nn.Linear, ImpalaCNN))]
        try:
            with torch.no_grad():
                features = encoder(goal_and_state).float()
        finally:
            for h in hooks:
                h.remove()
        rows = [{"layer": ("CNN output" if label == "trunk" else f"{label} (pre-activation)"),
                 **spreads(y)} for label, y in seen]
        rows.append({"layer": "output", **spreads(features)})
        out[name] = rows
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, type=Path, help="a pretraining run")
    ap.add_argument("--step", type=int, default=None, help="its checkpoint of this step (default: the final model)")
    ap.add_argument("--batch", type=int, default=256, help="sampler rows to encode (default 256)")
    ap.add_argument("--seed", type=int, default=0, help="the sampler's seed (default 0)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    for name, rows in layer_figures(args.run, args.step, args.batch, args.seed).items():
        print(f"{name} SCP encoder")
        for r in rows:
            print(f"  {r['layer']:<26} mean {r['mean']:9.4f}   spread over the batch {r['spread']:.5f}   "
                  f"across features {r['across']:.4f}")


if __name__ == "__main__":
    main()
