"""How good is pretraining? Ground truth that training never saw, on training and held-out levels.

``vision-mscp eval-pretrain --run RUN --env vision_mscp/ProcgenMaze-v0 --json`` renders every free
cell of maze levels and reports:

* ``value_spearman_{train,test}``: Spearman rank correlation between V(s, g) and minus the true
  shortest-path distance, over random (s, g) pairs; beside it ``manhattan_spearman_*``, the
  wall-blind baseline (minus the Manhattan distance of the true cells), which scores about 0.8
  on small mazes with no knowledge of walls at all;
* ``subgoal_progress_test``: the slow SCP's latent subgoal is decoded to the candidate state x of
  the level (all free cells) whose phi([x ; s]) is nearest; the mean reduction of the true
  distance to the goal, relative to min(h, distance), and ``subgoal_any_progress_test``, the
  fraction of decoded subgoals that are closer to the goal than s; ``slow_subgoal_length_test``, the
  length of the slow SCP's mean before it is re-normalised, over sqrt(d): near 1 where the planner
  commits to one latent, well under 1 where its mean averages futures whose latents point apart;
* ``fast_scp_next_state_acc_test``: the same decoding for the fast SCP: the fraction that lands
  on a neighbour of s that is closer to g.

The same SCP metrics of an untrained agent of the same architecture are reported beside them
(``untrained_*``), measured in the same run.

Ceilings (``vision_mscp/training/ceilings.py``): what the pretrained parts allow before any policy
is learned, as success rates of one-step-lookahead agents that know the maze's true dynamics, under
the evaluation protocol (``--episodes`` far dead-end goals a split, ``--max-steps``, ``--random-prob``):
``value_greedy_success_*``, ``slow_greedy_success_*``, ``fast_greedy_success_*``. Beside them the
local scores greedy descent needs: ``value_step_accuracy_*`` (the share of (s, g) pairs whose best
neighbour by V lies on a shortest path) and ``value_by_distance_*`` (V's mean and spread per bin of
true distance, beside the exact discounted value). ``--run`` may also be an online run: the same
figures then score its fine-tuned value and SCPs.

On the MuJoCo mazes (``--env vision_mscp/PointMaze-Medium-v0`` ...; :func:`evaluate_state_maze`)
the pairs are dataset states with their recorded positions: ``value_spearman_geodesic`` against
minus the cell-BFS geodesic distance, beside ``euclidean_spearman_geodesic``, and
``value_wall_spearman``, the same within bins of equal Euclidean distance (0 wall-blind, 1 the cell
geodesic), and ``value_wall_separation``, whether V ranks pairs with a clear straight line above pairs
a wall makes longer, within the same bins (0 wall-blind, 1 the exact any-angle geodesic). With
``--episodes`` > 0 the command adds the cell-by-cell walkers of ``vision_mscp/training/maze_ceilings.py``
and ``slow_subgoal_usable``: the share of positions from which the slow SCP's decoded subgoal lies in a
clear straight line and nearer the goal, what a policy that heads straight for its subgoal needs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vision_mscp.agents.mscp import MSCPAgent
from vision_mscp.config import RunConfig
from vision_mscp.envs.maze_core import MazeLevel, generate_level, get_renderer, level_seeds
from vision_mscp.errors import UserError
from vision_mscp.nets.heads import length_normalize
from vision_mscp.training.ceilings import (
    CEILING_AGENTS,
    ceiling_success,
    value_table_metrics,
)


def rankdata(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n with ties given their average rank (as scipy.stats.rankdata)."""
    x = np.asarray(x, dtype=np.float64)
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x), dtype=np.float64)
    ranks[order] = np.arange(1, len(x) + 1)
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    return (sums / counts)[inverse]


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation (Pearson correlation of the ranks)."""
    ra, rb = rankdata(a), rankdata(b)
    ra -= ra.mean()
    rb -= rb.mean()
    denom = np.sqrt((ra**2).sum() * (rb**2).sum())
    return float((ra * rb).sum() / denom) if denom > 0 else 0.0


@dataclass
class LevelStates:
    """Every free cell of a level, rendered, with all-pairs true distances."""

    level: MazeLevel
    cells: np.ndarray  # (K, 2)
    frames: np.ndarray  # (K, S, S, 3)
    dist: np.ndarray  # (K, K) shortest-path distances

    @classmethod
    def build(cls, seed: int, distribution: str, frame_size: int) -> LevelStates:
        level = generate_level(int(seed), distribution)
        cells = level.free_cells()
        frames = get_renderer(frame_size, level.world_dim).render_cells(level, cells)
        return cls(level, cells, frames, level.all_pairs_distances())


def _batched(fn, *arrays: np.ndarray, batch: int = 256) -> np.ndarray:
    out = []
    for i in range(0, len(arrays[0]), batch):
        out.append(fn(*(a[i : i + batch] for a in arrays)).cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0,))


def value_metrics(agent: MSCPAgent, levels: list[LevelStates], pairs: int, rng: np.random.Generator) -> dict[str, float]:
    """Spearman of V(s, g) and of minus the Manhattan distance against minus the true distance."""
    s_frames, g_frames, true_d, manhattan = [], [], [], []
    which = rng.integers(len(levels), size=pairs)
    for li, lv in enumerate(levels):
        n = int((which == li).sum())
        if n == 0:
            continue
        i, j = rng.integers(len(lv.cells), size=n), rng.integers(len(lv.cells), size=n)
        s_frames.append(lv.frames[i])
        g_frames.append(lv.frames[j])
        true_d.append(lv.dist[i, j])
        manhattan.append(np.abs(lv.cells[i] - lv.cells[j]).sum(axis=1))
    s, g = np.concatenate(s_frames), np.concatenate(g_frames)
    d, m = np.concatenate(true_d), np.concatenate(manhattan)
    v = _batched(agent.value, s, g)
    return {"value_spearman": spearman(v, -d), "manhattan_spearman": spearman(-m, -d), "pairs": len(d),
            "value_manhattan_spearman": spearman(v, -m), "value_wall_spearman": wall_spearman(v, d, m)}


def wall_spearman(v: np.ndarray, true_d: np.ndarray, wall_blind: np.ndarray, min_group: int = 20) -> float:
    """How much V sees the walls: Spearman of V and -true distance among pairs of equal wall-blind distance.

    ``wall_blind`` groups the pairs: the Manhattan distance of the true cells on the Procgen maze,
    the Euclidean distance's bin on the MuJoCo mazes (:func:`evaluate_state_maze`). Within one
    Manhattan distance only detours around walls change the true distance, so a wall-blind value
    (any function of the Manhattan distance) scores 0 and V = -distance scores 1. The mean over the
    groups of at least ``min_group`` pairs whose true distances differ, weighted by group size.
    """
    scores, weights = [], []
    for m in np.unique(wall_blind):
        sel = wall_blind == m
        if sel.sum() >= min_group and np.ptp(true_d[sel]) > 0:
            scores.append(spearman(v[sel], -true_d[sel]))
            weights.append(sel.sum())
    return float(np.average(scores, weights=weights)) if scores else float("nan")


def wall_separation(v: np.ndarray, clear: np.ndarray, walled: np.ndarray, wall_blind: np.ndarray,
                    min_each: int = 5) -> float:
    """How well V tells a clear straight line from a wall in the way, at equal wall-blind distance.

    Within each group of ``wall_blind`` (the Euclidean distance's bin), ``2 P(V(clear) > V(walled)) - 1``
    over the ``clear`` pairs (the straight segment between the states is free) against the ``walled``
    ones (a wall makes the shortest path longer than the straight line by more than the bin is wide);
    ties count one half (a rank-biserial correlation, as the Mann-Whitney U). A wall-blind value scores
    about 0 and the exact geodesic 1. The mean over the groups with at least ``min_each`` pairs of each
    kind, weighted by their number.
    """
    scores, weights = [], []
    for m in np.unique(wall_blind):
        sel = (wall_blind == m) & (clear | walled)
        c = clear[sel]
        n_clear, n_walled = int(c.sum()), int((~c).sum())
        if n_clear >= min_each and n_walled >= min_each:
            rank_sum = rankdata(v[sel])[c].sum()
            auc = (rank_sum - n_clear * (n_clear + 1) / 2) / (n_clear * n_walled)
            scores.append(2 * auc - 1)
            weights.append(n_clear + n_walled)
    return float(np.average(scores, weights=weights)) if scores else float("nan")


def scp_metrics(agent: MSCPAgent, levels: list[LevelStates], pairs: int, rng: np.random.Generator,
                horizon: int) -> dict[str, float]:
    """Decode both SCPs' predictions to the nearest candidate state and score them with the truth."""
    progress, any_progress, fast_ok, slow_length = [], [], [], []
    which = rng.integers(len(levels), size=pairs)
    for li, lv in enumerate(levels):
        n = int((which == li).sum())
        if n == 0:
            continue
        k = len(lv.cells)
        i = rng.integers(k, size=n)
        j = rng.integers(k, size=n)
        keep = lv.dist[i, j] > 0
        i, j = i[keep], j[keep]
        if len(i) == 0:
            continue
        s, g = lv.frames[i], lv.frames[j]
        raw_slow = _batched(lambda a, b: agent.plan(a, b, "slow", normalize=False), s, g)  # one pass for both
        slow_length.append(np.linalg.norm(raw_slow, axis=1) / np.sqrt(raw_slow.shape[1]))
        w_slow = length_normalize(torch.from_numpy(raw_slow)).numpy()  # what plan() returns by default
        w_fast = _batched(lambda a, b: agent.plan(a, b, "fast"), s, g)
        for p in range(len(i)):
            # phi([x ; s]) for every candidate x of the level, with s fixed
            z = _batched(agent.goal_rep, lv.frames, np.repeat(s[p : p + 1], k, axis=0))
            d_sg = lv.dist[i[p], j[p]]
            x_slow = int(np.argmin(((z - w_slow[p]) ** 2).sum(1)))
            gain = d_sg - lv.dist[x_slow, j[p]]
            progress.append(gain / min(horizon, d_sg))
            any_progress.append(gain > 0)
            x_fast = int(np.argmin(((z - w_fast[p]) ** 2).sum(1)))
            fast_ok.append(lv.dist[i[p], x_fast] == 1 and lv.dist[x_fast, j[p]] < d_sg)
    return {
        "subgoal_progress": float(np.mean(progress)),
        "subgoal_any_progress": float(np.mean(any_progress)),
        "fast_scp_next_state_acc": float(np.mean(fast_ok)),
        # the slow SCP's mean before re-normalisation, over sqrt(d): 1 where it commits to one latent, about
        # 1/sqrt(n) where it averages n futures whose latents point apart (its subgoal then decodes to none of them)
        "slow_subgoal_length": float(np.mean(np.concatenate(slow_length))),
        "scp_pairs": len(progress),
    }


def collected_distribution(ds: Any) -> str | None:
    """The maze distribution that an opened dataset's ``data-tools collect`` record names, if it has one."""
    return ((ds.info.get("extra") or {}).get("collect") or {}).get("distribution")


def training_levels(cfg_data_path: str) -> tuple[np.ndarray | None, str | None]:
    """Level seeds and maze distribution the dataset was collected on, when it says."""
    from vision_mscp.data import open_dataset

    try:
        ds = open_dataset(cfg_data_path)
    except UserError:
        return None, None
    seeds = np.unique(np.asarray(ds.sidecar("level_id"))) if "level_id" in ds.sidecar_names else None
    return seeds, collected_distribution(ds)


def evaluate_pretraining(
    agent: MSCPAgent,
    horizon: int,
    train_seeds: np.ndarray,
    distribution: str = "easy",
    test_levels: int = 20,
    max_levels: int = 20,
    value_pairs: int = 2000,
    scp_pairs: int = 200,
    seed: int = 0,
    baseline_agent: MSCPAgent | None = None,
    protocol: RunConfig | None = None,
    ceiling_episodes: int = 0,
    table_goals: int = 8,
    discount: float = 0.99,
) -> dict[str, Any]:
    """All metrics on training levels (at most ``max_levels`` of them) and held-out test levels.

    ``protocol``: a config whose ``online`` section is the evaluation protocol
    (:func:`~vision_mscp.training.ceilings.protocol_config`); with ``ceiling_episodes`` > 0 the
    lookahead agents' success rates are measured on that many episodes a split. ``table_goals``: goals
    a level for ``value_step_accuracy`` and ``value_by_distance`` (0: skip them); ``discount`` gives
    the exact discounted value shown beside V's means.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    frame_size = agent.obs_shape[0]
    train_seeds = np.asarray(train_seeds)
    if len(train_seeds) > max_levels:
        train_seeds = rng.choice(train_seeds, max_levels, replace=False)
    splits = {
        "train": [LevelStates.build(s, distribution, frame_size) for s in train_seeds],
        "test": [LevelStates.build(s, distribution, frame_size) for s in level_seeds("test", test_levels)],
    }
    out: dict[str, Any] = {"distribution": distribution, "train_levels": len(splits["train"]),
                           "test_levels": len(splits["test"]), "horizon": horizon}
    for split, levels in splits.items():
        vm = value_metrics(agent, levels, value_pairs, np.random.default_rng([seed, 1, split == "test"]))
        out[f"value_spearman_{split}"] = vm["value_spearman"]
        out[f"manhattan_spearman_{split}"] = vm["manhattan_spearman"]
        out[f"value_manhattan_spearman_{split}"] = vm["value_manhattan_spearman"]  # near 1: V is wall-blind
        out[f"value_wall_spearman_{split}"] = vm["value_wall_spearman"]  # 0 wall-blind, 1 exact
        out[f"value_pairs_{split}"] = vm["pairs"]
        if table_goals > 0:
            tm = value_table_metrics(agent, [lv.level for lv in levels], table_goals,
                                     np.random.default_rng([seed, 3, split == "test"]), discount)
            out[f"value_step_accuracy_{split}"] = tm["value_step_accuracy"]
            out[f"manhattan_step_accuracy_{split}"] = tm["manhattan_step_accuracy"]
            out[f"value_by_distance_{split}"] = tm["value_by_distance"]
    if protocol is not None and ceiling_episodes > 0:
        for name, res in ceiling_success(agent, protocol, ceiling_episodes).items():
            for split, r in res.items():
                out[f"{name}_success_{split}"] = r["success_rate"]
        out["ceiling_protocol"] = {"episodes": ceiling_episodes, "max_steps": protocol.online.max_episode_steps,
                                   "random_action_prob": protocol.online.eval_random_action_prob}
    sm = scp_metrics(agent, splits["test"], scp_pairs, np.random.default_rng([seed, 2]), horizon)
    out.update({f"{k}_test": v for k, v in sm.items()})
    if baseline_agent is not None:
        bm = scp_metrics(baseline_agent, splits["test"], scp_pairs, np.random.default_rng([seed, 2]), horizon)
        out.update({f"untrained_{k}_test": v for k, v in bm.items() if k != "scp_pairs"})
        bv = value_metrics(baseline_agent, splits["test"], value_pairs, np.random.default_rng([seed, 1, True]))
        out["untrained_value_spearman_test"] = bv["value_spearman"]
    out["seconds"] = round(time.perf_counter() - t0, 2)
    return out


#: width (world units) of the Euclidean-distance bins within which the MuJoCo mazes' wall score ranks pairs
WALL_BIN_WIDTH = 0.5
#: the detour (a share of a cell) past which a wall counts as in the way for :func:`wall_separation`; a
#: quarter cell (1 unit in our mazes) is wider than a bin, so the exact geodesic ranks every such pair lower
WALL_DETOUR = 0.25


def evaluate_state_maze(agent: MSCPAgent, dataset, observations: np.ndarray, layout: str, pairs: int = 2000,
                        seed: int = 0) -> dict[str, Any]:
    """MuJoCo mazes (state or pixel observations): Spearman of V(s, g) against minus the geodesic
    (cell-BFS) distance over random pairs of dataset states, beside the wall-blind Euclidean baseline.

    ``value_wall_spearman`` asks whether V sees the walls, as the Procgen maze's score of that name
    (:func:`wall_spearman`): the same Spearman within bins of equal Euclidean distance
    (``WALL_BIN_WIDTH`` wide, bins of fewer than 20 pairs skipped), averaged weighted by bin size. A
    function of the Euclidean distance alone scores about 0 there (``euclidean_wall_spearman``, not
    exactly 0: within a bin the Euclidean distance still varies a little, and so does the cell
    geodesic), minus the cell geodesic 1.

    The cell geodesic counts cells, so within a bin much of its spread says which cells the two states
    are in, not whether a wall lies between them: the exact geodesic of the continuous maze
    (:meth:`~vision_mscp.envs.maze_layouts.MazeLayout.any_angle_distances`) scores far below 1 on it
    (``exact_wall_spearman``). ``value_wall_separation`` (:func:`wall_separation`) asks the wall question
    alone: within the same bins, does V rank the pairs with a clear straight line above those where a wall
    makes the way longer by ``WALL_DETOUR`` of a cell or more? About 0 for a wall-blind value, 1 for the
    exact geodesic (``exact_wall_separation``).
    """
    from vision_mscp.envs.maze_layouts import maze_layout

    t0 = time.perf_counter()
    maze = maze_layout(layout)
    xy = np.asarray(dataset.sidecar("agent_xy"))
    outside = sum(not maze.is_free(maze.xy_to_cell(p)) for p in xy[:: max(1, len(xy) // 2000)])
    if outside > 0.05 * min(len(xy), 2000):
        raise UserError(f"{dataset.root}: its agent_xy positions fall outside the free cells of the {layout} maze; "
                        "pass the --env of the layout the dataset was recorded in")
    rng = np.random.default_rng(seed)
    i, j = rng.integers(len(xy), size=pairs), rng.integers(len(xy), size=pairs)
    cells = {}
    geo = np.empty(pairs)
    for p in range(pairs):
        goal_cell = maze.xy_to_cell(xy[j[p]])
        if goal_cell not in cells:
            cells[goal_cell] = maze.bfs_distances(goal_cell)
        geo[p] = cells[goal_cell][maze.xy_to_cell(xy[i[p]])] * maze.unit
    ok = geo >= 0
    v = _batched(agent.value, np.asarray(observations[i]), np.asarray(observations[j]))
    a, b = xy[i][ok].astype(np.float64), xy[j][ok].astype(np.float64)
    v, geo = v[ok], geo[ok]
    euclid = np.linalg.norm(a - b, axis=1)
    exact = maze.any_angle_distances(a, b)
    clear = maze.line_of_sight(a, b)
    walled = exact - euclid > WALL_DETOUR * maze.unit
    bins = np.floor(euclid / WALL_BIN_WIDTH)
    return {
        "layout": layout, "pairs": int(ok.sum()),
        "value_spearman_geodesic": spearman(v, -geo),
        "euclidean_spearman_geodesic": spearman(-euclid, -geo),
        "value_wall_spearman": wall_spearman(v, geo, bins),  # 0 wall-blind, 1 the cell geodesic
        "euclidean_wall_spearman": wall_spearman(-euclid, geo, bins),  # the wall-blind baseline: about 0
        # the exact (any-angle) geodesic on the cell-geodesic score: what a value that knew the maze perfectly gets
        "exact_wall_spearman": wall_spearman(-exact, geo, bins),
        "value_spearman_exact_geodesic": spearman(v, -exact),
        "euclidean_spearman_exact_geodesic": spearman(-euclid, -exact),
        "value_wall_separation": wall_separation(v, clear, walled, bins),  # 0 wall-blind, 1 exact
        "euclidean_wall_separation": wall_separation(-euclid, clear, walled, bins),
        "exact_wall_separation": wall_separation(-exact, clear, walled, bins),
        "clear_share": float(clear.mean()), "walled_share": float(walled.mean()),
        "wall_bin_width": WALL_BIN_WIDTH,
        "seconds": round(time.perf_counter() - t0, 2),
    }


def format_report(r: dict[str, Any]) -> str:
    if "value_spearman_geodesic" in r:
        lines = [f"value Spearman vs -geodesic distance ({r['layout']}, {r['pairs']} dataset pairs): "
                 f"{r['value_spearman_geodesic']:.3f}   (wall-blind Euclidean baseline: "
                 f"{r['euclidean_spearman_geodesic']:.3f}; {r['seconds']:.1f} s)"]
        if "value_wall_spearman" in r:  # absent from reports written before the wall score existed
            lines.append(f"does V see walls? Spearman vs -geodesic distance among pairs of equal Euclidean distance "
                         f"({r['wall_bin_width']:g}-unit bins): {r['value_wall_spearman']:.3f} (0 wall-blind, "
                         "1 the cell geodesic; "
                         f"the Euclidean baseline: {r['euclidean_wall_spearman']:.3f})")
        if "value_wall_separation" in r:
            lines.append(f"  on that score the exact (any-angle) geodesic gets {r['exact_wall_spearman']:.3f}: much of a bin's "
                         f"cell-geodesic spread is which cell each state is in; the wall question alone, V ranking pairs "
                         f"with a clear straight line ({100 * r['clear_share']:.0f}% of pairs) above those a wall makes longer by a "
                         f"quarter cell or more ({100 * r['walled_share']:.0f}%): "
                         f"{r['value_wall_separation']:.3f} (Euclidean {r['euclidean_wall_separation']:.3f}, exact geodesic "
                         f"{r['exact_wall_separation']:.3f}); V vs the exact geodesic: Spearman "
                         f"{r['value_spearman_exact_geodesic']:.3f} (Euclidean {r['euclidean_spearman_exact_geodesic']:.3f})")
        for part, what in (("value", "V's best neighbouring cell"),
                           ("slow", "the best neighbouring cell by V toward the slow SCP's decoded subgoal")):
            if f"{part}_step_accuracy" in r:
                wrong = "; ".join(f"task {k}: " + " ".join(f"({c[0]}, {c[1]})" for c in cells)
                                  for k, cells in enumerate(r[f"{part}_wrong_cells"], start=1) if cells)
                lines.append(f"{what} lies on a shortest path from {100 * r[f'{part}_step_accuracy']:.1f}% of "
                             f"(cell, task goal) pairs" + (f"; off it from {wrong}" if wrong else ""))
        if "value_greedy_success" in r:
            tasks = lambda key: " ".join("-" if x is None else f"{100 * x:.0f}" for x in r[key])  # noqa: E731
            lines.append(f"ceiling, walking cell by cell to the neighbour of highest V ({r['ceiling_protocol']['episodes']} "
                         f"episodes on tasks 1-5): {100 * r['value_greedy_success']:.0f}% (per task: "
                         f"{tasks('value_greedy_task_success')}); by the exact distance: "
                         f"{100 * r['exact_greedy_success']:.0f}%")
            if "slow_greedy_success" in r:
                lines.append(f"ceiling, walking toward the slow SCP's subgoals: {100 * r['slow_greedy_success']:.0f}% "
                             f"(per task: {tasks('slow_greedy_task_success')})")
            if "slow_subgoal_usable" in r:
                lines.append(f"slow SCP subgoals a straight walk reaches, nearer the goal, from anywhere: "
                             f"{100 * r['slow_subgoal_usable']:.0f}% (per task: {tasks('slow_subgoal_task_usable')}; "
                             f"in the task's start cell: {tasks('slow_subgoal_start_usable')})")
        return "\n".join(lines)
    lines = [
        f"value Spearman vs -true distance: train {r['value_spearman_train']:.3f}  test {r['value_spearman_test']:.3f}"
        f"   (wall-blind Manhattan baseline: train {r['manhattan_spearman_train']:.3f}  test {r['manhattan_spearman_test']:.3f})",
        f"does V see walls? Spearman vs -true distance among pairs of equal Manhattan distance: test "
        f"{r['value_wall_spearman_test']:.3f} (0 wall-blind, 1 exact); V vs -Manhattan: test "
        f"{r['value_manhattan_spearman_test']:.3f}",
        f"slow SCP subgoal progress (test): {r['subgoal_progress_test']:.3f} of min(h, d); "
        f"{100 * r['subgoal_any_progress_test']:.1f}% make progress; its mean's length "
        f"{r['slow_subgoal_length_test']:.2f} of sqrt(d) (under 1: it averages futures)",
        f"fast SCP next-state accuracy (test): {100 * r['fast_scp_next_state_acc_test']:.1f}%",
    ]
    if "value_step_accuracy_test" in r:
        lines.append(f"value step accuracy (best neighbour by V on a shortest path): train "
                     f"{100 * r['value_step_accuracy_train']:.1f}%  test {100 * r['value_step_accuracy_test']:.1f}%"
                     f"   (wall-blind Manhattan: train {100 * r['manhattan_step_accuracy_train']:.1f}%  "
                     f"test {100 * r['manhattan_step_accuracy_test']:.1f}%)")
        bins = r["value_by_distance_train"]
        lines.append("mean V by true distance (train): " + "  ".join(
            f"{b['distance'][0]}-{b['distance'][1]}: {b['mean_value']:.1f}±{b['std_value']:.1f} ({b['exact_value']:.1f})"
            for b in bins) + "   (exact value in brackets)")
    if "ceiling_protocol" in r:
        p = r["ceiling_protocol"]
        lines.append(
            f"ceilings, success with the true one-step dynamics ({p['episodes']} far dead-end goals a split, "
            f"{p['max_steps']} steps, {100 * p['random_action_prob']:g}% random moves): " + "; ".join(
                f"{name} train {100 * r[f'{name}_success_train']:.0f}% test {100 * r[f'{name}_success_test']:.0f}%"
                for name in CEILING_AGENTS))
    if "untrained_subgoal_progress_test" in r:
        lines.append(
            f"untrained network, same metrics: value Spearman test {r['untrained_value_spearman_test']:.3f}, "
            f"subgoal progress {r['untrained_subgoal_progress_test']:.3f} "
            f"({100 * r['untrained_subgoal_any_progress_test']:.1f}%), "
            f"fast acc {100 * r['untrained_fast_scp_next_state_acc_test']:.1f}%"
        )
    lines.append(f"({r['train_levels']} training and {r['test_levels']} test levels, {r['seconds']:.1f} s)")
    return "\n".join(lines)


def load_scored_agent(run: str | Path, step: int | None = None) -> tuple[MSCPAgent, Any]:
    """The value and SCPs to score: a pretraining run's, or an online run's fine-tuned ones.

    ``step``: a checkpoint of the run (``checkpoints/step_N.pt``) instead of its final model.
    """
    from vision_mscp.config import config_from_dict
    from vision_mscp.training.checkpoint import checkpoint_path, load_checkpoint, load_weights
    from vision_mscp.training.online import RUN_INFO_FILE, load_online
    from vision_mscp.training.pretrain import load_pretrained

    run = Path(run)
    online_run = (run / RUN_INFO_FILE).exists()
    if step is None:
        if online_run:
            agent, cfg = load_online(run)
            return agent.base, cfg
        return load_pretrained(run)
    path = checkpoint_path(run, step)
    blob = load_checkpoint(path)
    cfg = config_from_dict(blob["config"], source=str(path))
    if online_run:
        from vision_mscp.agents.online import ActionSpec, OnlineMSCP
        from vision_mscp.agents.presets import method_spec

        base = MSCPAgent(blob["obs_shape"], cfg.network, cfg.agent)
        full = OnlineMSCP(base, ActionSpec.from_dict(blob["action_spec"]), method_spec(cfg.online.method), cfg.online)
        load_weights(full, blob["agent"], path)
        base.eval()
        return base, cfg
    from vision_mscp.data import open_dataset
    from vision_mscp.training.pretrain import training_observations

    obs_shape = blob.get("obs_shape") or training_observations(
        open_dataset(cfg.data.path), cfg.data.observations).shape[1:]
    agent = MSCPAgent(obs_shape, cfg.network, cfg.agent)
    load_weights(agent, blob["agent"], path)
    agent.eval()
    return agent, cfg
