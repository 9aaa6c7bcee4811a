"""Can a policy over the pretrained features tell which way to move? A ground-truth linear-readout probe.

The latent online update (``online.update: latent``) gives pi_l the value's frozen state features
enc_v(s) and a latent subgoal w = phi([x ; s]). This probe asks whether those features carry the
answer at all: for (s, x) pairs from the run's dataset, x 1-3 frames after s on the same episode and
in another cell, it labels the first move on a shortest path from s to x (maze ground truth from the
dataset's sidecars, never used in training) and trains a small MLP classifier to read that move off
[enc_v(s) ; phi([x ; s])], and off phi alone. It prints the share of held-out pairs classified right
and the chance level (the commonest move's share). A value whose state encoder gives every frame the
same features scores little above phi alone.

    .venv/bin/python benchmarks/direction_probe.py --run RUN [--episodes 150] [--steps 3000]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from vision_mscp.data import open_dataset
from vision_mscp.envs.maze_core import MOVE_DELTAS, generate_level
from vision_mscp.training.pretrain import load_pretrained


def labelled_pairs(ds, episodes: int, distribution: str, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, x, move): frame indices of s and of a subgoal 1-3 frames later, and a first move toward x."""
    cells = np.asarray(ds.sidecar("agent_cell")).astype(np.int64)
    level_ids = np.asarray(ds.sidecar("level_id"))
    starts, stops = ds.episodes.starts, ds.episodes.stops
    rng = np.random.default_rng(seed)
    levels: dict[int, object] = {}
    ts, xs, moves = [], [], []
    for e in rng.choice(len(starts), min(episodes, len(starts)), replace=False):
        a, b = int(starts[e]), int(stops[e])
        level = levels.setdefault(int(level_ids[a]), generate_level(int(level_ids[a]), distribution))
        for t in range(a, b - 3):
            x = t + int(rng.integers(1, 4))
            if (cells[t] == cells[x]).all():
                continue
            dist = level.bfs_distances(tuple(cells[x]))
            r, c = cells[t]
            best = [i for i, (dr, dc) in enumerate(MOVE_DELTAS)
                    if level.is_free((r + dr, c + dc)) and dist[r + dr, c + dc] == dist[r, c] - 1]
            ts.append(t)
            xs.append(x)
            moves.append(best[0])
    return np.array(ts), np.array(xs), np.array(moves)


@torch.no_grad()
def features(agent, frames, ts: np.ndarray, xs: np.ndarray, chunk: int = 256) -> torch.Tensor:
    """[enc_v(s) ; phi([x ; s])] for every pair, float32."""
    out = []
    for i in range(0, len(ts), chunk):
        s = agent.as_tensor(np.asarray(frames[ts[i : i + chunk]]), "s")
        x = agent.as_tensor(np.asarray(frames[xs[i : i + chunk]]), "x")
        with agent.autocast():
            enc = agent.value_net.state_encoder(agent.obs_input(s)).float()
            phi = agent.value_net.goal_rep(agent.pair_input(x, s)).float()
        out.append(torch.cat([enc, phi], dim=-1))
    return torch.cat(out)


def held_out_accuracy(x: torch.Tensor, y: torch.Tensor, steps: int, seed: int) -> float:
    """Train an MLP on 80% of the pairs, return its accuracy on the other 20%."""
    torch.manual_seed(seed)
    n_train = int(0.8 * len(y))
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.GELU(), torch.nn.Linear(256, 256),
                              torch.nn.GELU(), torch.nn.Linear(256, len(MOVE_DELTAS)))
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    for _ in range(steps):
        idx = torch.randint(0, n_train, (256,))
        loss = torch.nn.functional.cross_entropy(net(x[idx]), y[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return float((net(x[n_train:]).argmax(-1) == y[n_train:]).float().mean())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True, help="a pretraining run on a maze dataset with ground-truth sidecars")
    p.add_argument("--episodes", type=int, default=150, help="dataset episodes to draw pairs from")
    p.add_argument("--steps", type=int, default=3000, help="classifier training steps (batch 256)")
    p.add_argument("--distribution", default="small", help="maze distribution the dataset was collected with")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    agent, cfg = load_pretrained(a.run)
    agent.eval()
    ds = open_dataset(cfg.data.path)
    ts, xs, moves = labelled_pairs(ds, a.episodes, a.distribution, a.seed)
    feats = features(agent, ds.frames, ts, xs)
    perm = torch.randperm(len(moves), generator=torch.Generator().manual_seed(a.seed))
    feats, y = feats[perm], torch.as_tensor(moves)[perm]
    latent = agent.net_cfg.latent_dim
    print(json.dumps({
        "run": a.run, "pairs": len(y), "chance": round(float(np.bincount(moves).max() / len(moves)), 3),
        "enc_and_phi": round(held_out_accuracy(feats, y, a.steps, a.seed), 3),
        "phi_only": round(held_out_accuracy(feats[:, -latent:], y, a.steps, a.seed), 3),
    }))


if __name__ == "__main__":
    main()
