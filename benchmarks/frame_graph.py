"""Is the frame graph right on a maze dataset? Its states and distances against the maze's ground truth.

Builds ``data.frame_graph`` (vision_mscp/data/frame_graph.py) on a collected or ingested maze dataset at
one or more tolerances and checks it against the ground-truth sidecars (``level_id``, ``agent_cell``;
never used in training):

* ``states`` against the true number of (level, cell) states the data visits, ``impure_states`` (graph
  states that hold frames of two true states: a wrong merge) and ``components`` against the levels;
* ``same_state_max_diff`` / ``other_state_min_diff``: the largest 4x4-pooled pixel difference between two
  frames of one true state (the codec's noise) and the smallest between two states of one level (the
  signal), over up to ``--pairs`` random pairs: a tolerance between them merges exactly the true states;
* ``bound_equals_truth`` and ``bound_above_truth``: of random same-level pairs, the share whose graph
  distance is the true distance, and the count where it is shorter (an unsound bound; must be 0).

    .venv/bin/python benchmarks/frame_graph.py --data demo_out/dataset --tolerance 0 8
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from value_probe import TrueDistance  # this folder's ground-truth distances

from vision_mscp.data import open_dataset
from vision_mscp.data.frame_graph import FrameGraph, pooled_frames
from vision_mscp.training.eval_pretrain import collected_distribution


def true_states(truth: TrueDistance) -> np.ndarray:
    """(N,) one id per (level, agent cell) of each frame, from the ground truth's sidecars."""
    return (truth.level_id.astype(np.int64) * 1000 + truth.cell[:, 0]) * 1000 + truth.cell[:, 1]


def partners(keys: np.ndarray, a: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """For each frame in ``a``, a uniformly random frame with the same key (possibly itself)."""
    order = np.argsort(keys, kind="stable")
    lo, hi = np.searchsorted(keys[order], keys[a]), np.searchsorted(keys[order], keys[a], side="right")
    return order[lo + (rng.random(len(a)) * (hi - lo)).astype(np.int64)]


def noise_and_signal(ds, truth: TrueDistance, pairs: int = 2000, seed: int = 0) -> dict:
    """The largest pooled difference within a true state and the smallest between two states of a level."""
    rng = np.random.default_rng(seed)
    state = true_states(truth)
    a = rng.integers(0, ds.num_frames, pairs)
    same = partners(state, a, rng)  # another frame of a's state
    other = partners(truth.level_id, a, rng)  # a frame of a's level
    other_ok = state[other] != state[a]
    same_ok = same != a

    def max_diff(i, j):
        return np.abs(pooled_frames(ds.frames, i) - pooled_frames(ds.frames, j)).max(axis=1)

    return {
        "same_state_max_diff": round(float(max_diff(a[same_ok], same[same_ok]).max(initial=0.0)), 2),
        "other_state_min_diff": round(float(max_diff(a[other_ok], other[other_ok]).min(initial=255.0)), 2),
    }


def check_graph(ds, graph: FrameGraph, truth: TrueDistance, pairs: int = 20_000, seed: int = 0) -> dict:
    """The graph's states, components and distances against the ground truth."""
    true_state = true_states(truth)
    per_state = {}
    for s, t in zip(graph.state_of.tolist(), true_state.tolist(), strict=True):
        per_state.setdefault(s, set()).add(t)
    rng = np.random.default_rng(seed)
    i = rng.integers(0, ds.num_frames, pairs)
    j = partners(truth.level_id, i, rng)  # a frame of the same level
    d_true, d_graph = truth(i, j), graph.distance(i, j)
    known = d_graph >= 0
    return {
        **graph.summary(), "true_states": int(len(np.unique(true_state))),
        "levels": int(len(np.unique(truth.level_id))),
        "impure_states": int(sum(len(v) > 1 for v in per_state.values())),
        "same_level_pairs_known": round(float(known.mean()), 4),
        "bound_equals_truth": round(float((d_graph == d_true).mean()), 4),
        "bound_above_truth": int((known & (d_graph < d_true)).sum()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a Procgen-maze dataset with agent_cell and level_id sidecars")
    ap.add_argument("--tolerance", type=float, nargs="+", default=[0.0, 8.0], help="data.frame_graph_tolerance values")
    ap.add_argument("--pairs", type=int, default=20_000, help="random same-level pairs for the distance check")
    ap.add_argument("--distribution", default=None, help="maze distribution (default: the dataset's collect record)")
    args = ap.parse_args()

    ds = open_dataset(args.data)
    truth = TrueDistance(ds, args.distribution or collected_distribution(ds) or "easy")
    print(json.dumps({"data": args.data, "frames": ds.num_frames, **noise_and_signal(ds, truth, min(args.pairs, 2000))}))
    for tol in args.tolerance:
        graph = FrameGraph.build(ds.frames, ds.episodes, tolerance=tol)
        print(json.dumps({"tolerance": tol, **check_graph(ds, graph, truth, args.pairs)}))


if __name__ == "__main__":
    main()
