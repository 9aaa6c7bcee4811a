"""Does an online run's policy know the way to a near subgoal, and does its inverse-dynamics model name the moves?

    .venv/bin/python benchmarks/policy_moves.py --run ONLINE_RUN [--distances 1 3 6] [--dataset DIR]

Procgen maze runs only (the truth comes from the maze). For every free cell s of the run's training levels and
every cell x at true distance k from it, pi_l's greedy action for the subgoal w = phi([x ; s]) (pi_l's training
subgoal, Eq. 12) is scored: "closer" if it moves s one step nearer x, "wall" if it runs into a wall (a greedy
policy then stays), "away" otherwise. A policy that reaches goals needs "closer" near 1 at the slow horizon; the
value-greedy ceiling of ``eval-pretrain`` assumes it.

With ``online.passive_actions: inverse_dynamics`` the run's q is also scored on the passive dataset's moves (the
run's ``data.path``, or ``--dataset``): the share of recorded transitions that change the agent's cell where q's
label makes that same move (the recordings' sidecar, which no training reads, has the cells). One thread.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from vision_mscp.data import open_dataset
from vision_mscp.envs.maze_core import action_deltas, generate_level, get_renderer, level_seeds
from vision_mscp.training.online import load_online


def subgoal_moves(agent, cfg, distance: int) -> dict[str, float]:
    """Shares of (cell, subgoal at ``distance``) pairs of the training levels by what pi_l's greedy move does."""
    base = agent.base
    deltas = action_deltas(cfg.online.action_space_kind)
    counts = {"closer": 0, "wall": 0, "away": 0}
    for seed in level_seeds("train", cfg.online.num_levels, cfg.online.start_level):
        level = generate_level(int(seed), cfg.online.distribution_mode)
        cells = level.free_cells()
        frames = get_renderer(int(base.obs_shape[0]), level.world_dim).render_cells(level, cells)
        for si, s in enumerate(cells):
            ds = level.bfs_distances(tuple(s))
            xs = [xi for xi, x in enumerate(cells) if ds[tuple(x)] == distance]
            if not xs:
                continue
            obs = base.as_tensor(np.repeat(frames[si : si + 1], len(xs), 0), "obs")
            with torch.no_grad(), base.autocast():
                w = base.value_net.goal_rep(base.pair_input(base.as_tensor(frames[xs], "obs"), obs)).float()
                actions = agent.policy_head.act(agent._policy_features(obs, w), 0.0).cpu().numpy()
            for xi, a in zip(xs, actions, strict=True):
                nxt = (int(s[0] + deltas[a][0]), int(s[1] + deltas[a][1]))
                if nxt == (int(s[0]), int(s[1])) or not level.is_free(nxt):
                    counts["wall"] += 1
                elif level.bfs_distances(tuple(cells[xi]))[nxt] < distance:
                    counts["closer"] += 1
                else:
                    counts["away"] += 1
    total = max(sum(counts.values()), 1)
    return {k: v / total for k, v in counts.items()} | {"pairs": total}


def labelled_moves(agent, cfg, dataset_dir: str) -> dict[str, float]:
    """Share of the dataset's cell-changing transitions whose q label makes the recorded move."""
    ds = open_dataset(dataset_dir)
    cells = np.asarray(ds.sidecar("agent_cell"))
    frames = ds.frames
    t = np.concatenate([np.arange(a, b - 1) for a, b in zip(ds.episodes.starts, ds.episodes.stops, strict=True)])
    move = cells[t + 1] - cells[t]
    moved = np.abs(move).sum(axis=1) > 0
    labels = agent.label_actions(np.asarray(frames[t[moved]]), np.asarray(frames[t[moved] + 1]))
    right = np.all(action_deltas(cfg.online.action_space_kind)[labels] == move[moved], axis=1)
    return {"moves": int(moved.sum()), "named": float(right.mean())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, type=Path, help="an online run of the Procgen maze")
    p.add_argument("--distances", type=int, nargs="+", default=[1, 3, 6], help="true distances of the subgoals")
    p.add_argument("--dataset", default=None, help="passive dataset for q's score (default: the run's data.path)")
    args = p.parse_args()
    torch.set_num_threads(1)
    agent, cfg = load_online(args.run)
    agent.eval()
    for k in args.distances:
        r = subgoal_moves(agent, cfg, k)
        print(f"subgoal {k} steps away: {r['pairs']} pairs; pi_l's move closer {r['closer']:.3f}, into a wall "
              f"{r['wall']:.3f}, away {r['away']:.3f}")
    if agent.inverse_dynamics is not None:
        r = labelled_moves(agent, cfg, args.dataset or cfg.data.path)
        print(f"q names {r['named']:.3f} of the passive dataset's {r['moves']} moves")


if __name__ == "__main__":
    main()
