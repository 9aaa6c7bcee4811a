"""How far apart are the value's training pairs? The true distances of the sampler's value goals on a maze dataset.

Greedy descent on V must rank far pairs, so a value that rarely trains on them has little to rank them by.
This script draws value goals as pretraining does (``GoalSampler`` with the config's goal mixture and
offsets), looks up the true shortest-path distance of each same-level (s, g) pair in the dataset's
ground-truth sidecars (``agent_cell``, ``level_id``; never used in training), and prints the share of the
batch in each distance bin beside the share among uniformly random pairs of free cells of the same levels
(each level weighted alike, as ``eval-pretrain`` draws its pairs).

    .venv/bin/python benchmarks/goal_distances.py --data DATA [--config configs/procgen_maze_cpu.yaml] \
        [--set data.frame_graph=true --set data.random_goals=component]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from value_probe import TrueDistance  # this folder's ground-truth distances

from vision_mscp.config import load_config
from vision_mscp.data import open_dataset
from vision_mscp.data.sampler import passive_goal_sampler
from vision_mscp.training.eval_pretrain import collected_distribution

BINS = (0, 4, 8, 12, 16, 20, 24, 28, 10_000)


def bin_labels() -> list[str]:
    return [f"{lo}-{hi - 1}" if hi < BINS[-1] else f"{lo}+" for lo, hi in zip(BINS[:-1], BINS[1:], strict=True)]


def goal_distance_shares(ds, cfg, distribution: str, samples: int = 50_000, seed: int = 0) -> dict:
    """The shares of a batch of ``samples`` value goals per true-distance bin (same-level pairs only, so the
    shares sum to ``same_level_share``), and of uniform pairs of free cells, each level weighted alike."""
    truth = TrueDistance(ds, distribution)
    sampler = passive_goal_sampler(ds.frames, ds.episodes, cfg, seed=seed)  # the frame graph too, if set
    b = sampler.sample_indices(samples)
    d = truth(b.idx, b.value_goal_idx)
    uniform = np.mean([np.histogram(D.ravel(), bins=BINS)[0] / D.size for D in truth.dist.values()], axis=0)
    return {
        "same_level_share": round(float((d >= 0).mean()), 4), "bins": bin_labels(),
        "value_goals_share_of_batch": (np.histogram(d[d >= 0], bins=BINS)[0] / samples).round(4).tolist(),
        "uniform_pairs_share": uniform.round(4).tolist(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a Procgen-maze dataset with agent_cell and level_id sidecars")
    ap.add_argument("--config", default="configs/procgen_maze_cpu.yaml", help="pretraining YAML: the goal mixture")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override, e.g. data.frame_graph=true (repeatable)")
    ap.add_argument("--samples", type=int, default=50_000, help="value goals drawn")
    ap.add_argument("--distribution", default=None, help="maze distribution (default: the dataset's collect record)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    cfg = load_config(args.config, args.set)
    ds = open_dataset(args.data)
    distribution = args.distribution or collected_distribution(ds) or "easy"
    report = {"data": args.data, "episodes": ds.num_episodes, "frames": ds.num_frames,
              **goal_distance_shares(ds, cfg, distribution, args.samples, args.seed)}
    print(json.dumps(report))
    print(f"{args.data}: {ds.num_episodes} episodes; {100 * report['same_level_share']:.1f}% of value goals on the "
          "same level")
    print("true distance      " + "  ".join(f"{s:>6}" for s in report["bins"]))
    print("value goals (%)    " + "  ".join(f"{100 * s:6.2f}" for s in report["value_goals_share_of_batch"]))
    print("uniform pairs (%)  " + "  ".join(f"{100 * s:6.2f}" for s in report["uniform_pairs_share"]))


if __name__ == "__main__":
    main()
