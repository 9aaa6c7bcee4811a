"""How fast the pretrained value learns the maze's walls: value-only training, scored as it goes.

Trains only the value of ``configs/procgen_maze_cpu.yaml`` (plus ``--set`` overrides) on a
collected maze dataset and prints, every ``--eval-every`` steps, the Spearman of V against minus
the true distance on training and held-out levels, the wall-blind Manhattan baseline and the
wall Spearman (``vision-mscp eval-pretrain``'s metrics, 1,000 pairs a split), and what greedy
descent needs: ``greedy_*``, the success of an agent that knows the maze's one-step dynamics and
walks up V under the evaluation protocol (``--greedy-episodes`` far dead-end goals a split, 100
steps, 5% random moves), and ``step_acc_*``, the share of (s, g) pairs whose best neighbour by V
lies on a shortest path (``training/ceilings.py``). One JSON line per evaluation; "min" is
training time without the evaluations.

Two modes:

* ``td`` (default): the GCAF-IQL expectile loss (Eq. 5), as ``vision-mscp pretrain`` trains it,
  with the SCP losses switched off (they take no part in the value's loss);
* ``supervised``: the same network regressed onto the exact discounted value
  -(1 - gamma^d) / (1 - gamma) of the true distance d, read from the dataset's ground-truth
  sidecar (pairs from different levels are dropped). Not a training method (the passive setting
  has no distances): it shows what the architecture can learn in the same number of steps, so
  a gap between the two modes is the cost of learning by bootstrapping.

    data-tools collect --env vision_mscp/ProcgenMaze-v0 --distribution small --levels 50 \\
        --episodes 500 --max-steps 100 --policy noisy-oracle --format dataset --out data
    .venv/bin/python benchmarks/value_probe.py --data data --steps 4000 --set agent.lr=1e-3
    .venv/bin/python benchmarks/value_probe.py --data data --steps 3000 --mode supervised
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from vision_mscp.agents import MSCPAgent
from vision_mscp.config import load_config
from vision_mscp.data import open_dataset
from vision_mscp.data.sampler import passive_goal_sampler
from vision_mscp.envs.maze_core import WORLD_DIM, generate_level, level_seeds
from vision_mscp.training.ceilings import ceiling_success, protocol_config, value_table_metrics
from vision_mscp.training.eval_pretrain import LevelStates, collected_distribution, value_metrics


class TrueDistance:
    """Shortest-path distance between the agent cells of two dataset frames of the same level."""

    def __init__(self, dataset, distribution: str):
        self.level_id = np.asarray(dataset.sidecar("level_id"))
        self.cell = np.asarray(dataset.sidecar("agent_cell")).astype(np.int64)
        world = WORLD_DIM[distribution]
        self.dist: dict[int, np.ndarray] = {}  # level seed -> (K, K) distances between its free cells
        self.cell_index: dict[int, np.ndarray] = {}  # level seed -> (world, world) cell -> row of dist
        for seed in np.unique(self.level_id):
            level = generate_level(int(seed), distribution)
            cells = level.free_cells()
            index = np.full((world, world), -1, dtype=np.int64)
            index[cells[:, 0], cells[:, 1]] = np.arange(len(cells))
            self.dist[int(seed)], self.cell_index[int(seed)] = level.all_pairs_distances(), index

    def __call__(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Distances (float); -1 where the two frames come from different levels."""
        out = np.full(len(i), -1.0)
        for k, (a, b) in enumerate(zip(i, j, strict=True)):
            seed = int(self.level_id[a])
            if seed == self.level_id[b]:
                index = self.cell_index[seed]
                out[k] = self.dist[seed][index[tuple(self.cell[a])], index[tuple(self.cell[b])]]
        return out


def supervised_update(agent: MSCPAgent, batch, true_distance: TrueDistance) -> float:
    """One Adam step of the value regressed onto the exact discounted value of the true distance."""
    d = true_distance(batch.idx, batch.value_goal_idx)
    keep = d >= 0
    gamma = agent.cfg.discount
    target = torch.as_tensor(-(1.0 - gamma ** d[keep]) / (1.0 - gamma), dtype=torch.float32, device=agent.device)
    tb = agent.batch_to_torch(batch)
    s, g = tb.observations[keep], tb.value_goals[keep]
    opt = agent.optimizers["value"]
    opt.zero_grad(set_to_none=True)
    loss = (agent.value_heads(s, g) - target).pow(2).mean()
    loss.backward()
    opt.step()
    return loss.item()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="a maze dataset from data-tools collect (with its sidecar)")
    ap.add_argument("--config", default="configs/procgen_maze_cpu.yaml")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    ap.add_argument("--mode", choices=("td", "supervised"), default="td")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--eval-every", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--greedy-episodes", type=int, default=50, help="ceiling episodes a split (0: skip)")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    # value only: the SCPs would take every 10^9-th step, i.e. the first one alone
    cfg = load_config(args.config, [*args.set, "agent.scp_update_every=1000000000"])
    ds = open_dataset(args.data)
    distribution = collected_distribution(ds) or "easy"
    sampler = passive_goal_sampler(ds.frames, ds.episodes, cfg, seed=cfg.train.seed,
                                   with_previous=cfg.agent.next_frame_coef > 0, augment=cfg.data.augment)
    agent = MSCPAgent.from_config(cfg, obs_shape=ds.frame_shape)
    train_seeds = np.unique(np.asarray(ds.sidecar("level_id")))[:10]
    splits = {
        "train": [LevelStates.build(int(s), distribution, ds.frame_shape[0]) for s in train_seeds],
        "test": [LevelStates.build(int(s), distribution, ds.frame_shape[0]) for s in level_seeds("test", 20)],
    }
    true_distance = TrueDistance(ds, distribution) if args.mode == "supervised" else None
    protocol = protocol_config(cfg, np.asarray(ds.sidecar("level_id")), distribution, 100, 0.05)
    print(json.dumps({"mode": args.mode, "batch_size": args.batch_size, "set": args.set, "threads": args.threads}))

    train_time, t0 = 0.0, time.perf_counter()
    for step in range(1, args.steps + 1):
        batch = sampler.sample(args.batch_size, ks=agent.target_offsets)
        if true_distance is None:
            loss = agent.pretrain_update(batch)["value_loss"]
        else:
            loss = supervised_update(agent, batch, true_distance)
        if step % args.eval_every == 0 or step == args.steps:
            train_time += time.perf_counter() - t0
            agent.eval()
            row = {"step": step, "min": round(train_time / 60, 2), "loss": round(loss, 3)}
            for split, levels in splits.items():
                m = value_metrics(agent, levels, 1000, np.random.default_rng(1))
                row[split] = round(m["value_spearman"], 3)
                row[f"{split}_manhattan"] = round(m["manhattan_spearman"], 3)
                row[f"{split}_wall"] = round(m["value_wall_spearman"], 3)
                table = value_table_metrics(agent, [lv.level for lv in levels], 8, np.random.default_rng(3),
                                            cfg.agent.discount)
                row[f"step_acc_{split}"] = round(table["value_step_accuracy"], 3)
            if args.greedy_episodes > 0:
                res = ceiling_success(agent, protocol, args.greedy_episodes, ["value_greedy"])["value_greedy"]
                row.update({f"greedy_{k}": r["success_rate"] for k, r in res.items()})
            print(json.dumps(row), flush=True)
            t0 = time.perf_counter()


if __name__ == "__main__":
    main()
