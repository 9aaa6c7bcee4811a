"""Two probes of a pretrained maze run: whether phi has collapsed, and whether the fast SCP hedges between moves.

* **phi**: on 256 random (goal, state) pairs of the run's dataset, the mean length of phi's output *before* its
  length normalisation against its spread over the pairs (the mean per-dimension std). A length far above the
  spread means one direction shared by every pair dominates, and the normalised phi is one vector for all of them.
* **fast SCP**: on random (state, goal) pairs of training levels, the distance of the fast SCP's prediction to
  phi([s' ; s]) of the neighbour s' on a shortest path, and to the mean of the neighbours' phi (renormalised);
  beside it, V's gap between that neighbour and the best other one. A prediction nearer the mean than the best
  neighbour hedges between the moves.

    .venv/bin/python benchmarks/phi_probe.py --run RUN [--step N]      # N: a checkpoint instead of the final model
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from vision_mscp.data import open_dataset
from vision_mscp.envs.maze_core import generate_level, get_renderer, level_seeds
from vision_mscp.training.eval_pretrain import collected_distribution, load_scored_agent


def phi_length_and_spread(agent, frames, rng: np.random.Generator, n: int = 256) -> tuple[float, float]:
    i, j = np.sort(rng.integers(0, len(frames), n)), np.sort(rng.integers(0, len(frames), n))
    rep = agent.value_net.goal_rep
    x = agent.pair_input(torch.as_tensor(np.asarray(frames[j])), torch.as_tensor(np.asarray(frames[i])))
    with torch.no_grad():
        z = rep.proj(rep.encoder(x))  # phi before length_normalize
    return float(z.norm(dim=1).mean()), float(z.std(dim=0).mean())


def fast_scp_hedging(agent, distribution: str, rng: np.random.Generator, levels: int = 6,
                     pairs: int = 30) -> tuple[float, float, float]:
    size = agent.obs_shape[0]
    to_best, to_mean, v_gap = [], [], []
    for seed in level_seeds("train", levels):
        level = generate_level(int(seed), distribution)
        cells = level.free_cells()
        frames = get_renderer(size, level.world_dim).render_cells(level, cells)
        index = {tuple(c): k for k, c in enumerate(cells.tolist())}
        for _ in range(pairs):
            i, j = rng.integers(0, len(cells), 2)
            near = [tuple(c) for c in level.neighbours(cells[i])]
            if i == j or len(near) < 2:
                continue
            dist = level.bfs_distances(cells[j])
            best = next(k for k, c in enumerate(near) if dist[c] < dist[tuple(cells[i])])
            s, g = torch.as_tensor(frames[i : i + 1]), torch.as_tensor(frames[j : j + 1])
            nb = torch.as_tensor(frames[[index[c] for c in near]])
            with torch.no_grad():
                pred = agent.plan(s, g, "fast").numpy()[0]
                z = agent.goal_rep(nb, s.repeat(len(near), 1, 1, 1)).numpy()
                v = agent.value(nb, g.repeat(len(near), 1, 1, 1)).numpy().reshape(len(near), -1).mean(1)
            mean = z.mean(0) * np.sqrt(z.shape[1]) / max(np.linalg.norm(z.mean(0)), 1e-9)
            to_best.append(np.linalg.norm(pred - z[best]))
            to_mean.append(np.linalg.norm(pred - mean))
            v_gap.append(v[best] - np.delete(v, best).max())
    return float(np.mean(to_best)), float(np.mean(to_mean)), float(np.mean(v_gap))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a pretraining run folder")
    ap.add_argument("--step", type=int, default=None, help="score checkpoint N instead of the final model")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    agent, cfg = load_scored_agent(args.run, args.step)
    agent.eval()
    ds = open_dataset(cfg.data.path)
    rng = np.random.default_rng(0)
    length, spread = phi_length_and_spread(agent, ds.frames, rng)
    print(f"phi before normalisation: mean length {length:.1f}, spread over pairs {spread:.1f} (ratio {length / spread:.0f})")
    best, mean, gap = fast_scp_hedging(agent, collected_distribution(ds) or "small", rng)
    print(f"fast SCP: prediction to the best neighbour's phi {best:.2f}, to the neighbours' mean {mean:.2f}; "
          f"V(best) - V(next best) {gap:.2f}")


if __name__ == "__main__":
    main()
