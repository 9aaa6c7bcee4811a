"""What the pretrained parts allow before any policy is learned: one-step-lookahead agents in the maze.

Each agent below knows the maze's true one-step dynamics (which cell each move leads to, known for
our own maze) and nothing else of the truth; it runs under the evaluation protocol of
:func:`vision_mscp.training.evaluate.evaluate_policy` (far dead-end goals, the time limit, the
random moves). Their success rates are *ceilings*: they say whether a weak online table comes from
the pretrained value and SCPs or from policy learning.

* ``value_greedy``: move to the neighbouring cell s' with the highest V(s', g);
* ``slow_greedy``: decode the slow SCP's latent subgoal w for (s, g) to the level state x whose
  phi([x ; s]) is nearest (as ``eval-pretrain`` and ``viz`` do), then move to the neighbour with the
  highest V(s', x);
* ``fast_greedy``: move to the neighbour s' whose phi([s' ; s]) is nearest the fast SCP's prediction
  for (s, g).

The local quality of V that greedy descent needs is also measured on whole value tables (every free
cell against a few goals per level): :func:`value_table_metrics` gives ``value_step_accuracy`` (the
share of (s, g) pairs whose best neighbour by V lies on a shortest path) and ``value_by_distance``
(the mean and spread of V per true-distance bin, beside the exact discounted value).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from vision_mscp.config import RunConfig
from vision_mscp.envs.maze_core import MOVE_DELTAS, MazeLevel, get_renderer, move_action
from vision_mscp.training.evaluate import ActFn, evaluate_policy

CEILING_AGENTS = ("value_greedy", "slow_greedy", "fast_greedy")


def _batched(fn: Callable[..., torch.Tensor], *arrays: np.ndarray, batch: int = 256) -> np.ndarray:
    out = [fn(*(a[i : i + batch] for a in arrays)).cpu().numpy() for i in range(0, len(arrays[0]), batch)]
    return np.concatenate(out)


class _LevelCache:
    """Frames of every free cell of the levels met, and value tables / goal latents computed once."""

    def __init__(self, agent: Any, frame_size: int):
        self.agent = agent
        self.frame_size = frame_size
        self._frames: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # seed -> (cell index grid, frames)
        self._values: dict[tuple[int, int], np.ndarray] = {}  # (seed, goal index) -> V(x, goal) per cell index
        self._latents: dict[tuple[int, int], np.ndarray] = {}  # (seed, state index) -> phi([x ; s]) per x

    def frames(self, level: MazeLevel) -> tuple[np.ndarray, np.ndarray]:
        """(grid of cell indices, -1 on walls; frames of every free cell in row-major order)."""
        got = self._frames.get(level.seed)
        if got is None:
            cells = level.free_cells()
            grid = np.full(level.walls.shape, -1, np.int64)
            grid[cells[:, 0], cells[:, 1]] = np.arange(len(cells))
            frames = get_renderer(self.frame_size, level.world_dim).render_cells(level, cells)
            got = self._frames[level.seed] = (grid, frames)
        return got

    def values_toward(self, level: MazeLevel, goal: int) -> np.ndarray:
        """V(x, goal) for every free cell x of ``level`` (cell indices)."""
        key = (level.seed, goal)
        got = self._values.get(key)
        if got is None:
            _, frames = self.frames(level)
            goals = np.repeat(frames[goal : goal + 1], len(frames), axis=0)
            got = self._values[key] = _batched(self.agent.value, frames, goals)
        return got

    def latents_from(self, level: MazeLevel, state: int) -> np.ndarray:
        """phi([x ; s]) for every free cell x of ``level``, with s the cell ``state``: (K, d)."""
        key = (level.seed, state)
        got = self._latents.get(key)
        if got is None:
            _, frames = self.frames(level)
            states = np.repeat(frames[state : state + 1], len(frames), axis=0)
            got = self._latents[key] = _batched(self.agent.goal_rep, frames, states)
        return got


def _running(env: Any, i: int) -> bool:
    """False for an evaluation episode that has ended (its env was reset to another level)."""
    active = getattr(env, "evaluation_active", None)
    return active is None or bool(active[i])


def _plan_running(agent: Any, obs: np.ndarray, goal: np.ndarray, env: Any, which: str) -> np.ndarray:
    """The SCP's latent for every running episode (rows of ended ones are zeros)."""
    running = np.array([_running(env, i) for i in range(len(obs))])
    out = np.zeros((len(obs), 0), np.float32)
    if running.any():
        z = agent.plan(obs[running], goal[running], which).cpu().numpy()
        out = np.zeros((len(obs), z.shape[1]), np.float32)
        out[running] = z
    return out


def _neighbour_cells(level: MazeLevel, cell: Sequence[int]) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """(move delta, free neighbour) for each of the four moves that is not blocked."""
    r, c = int(cell[0]), int(cell[1])
    return [((dr, dc), (r + dr, c + dc)) for dr, dc in MOVE_DELTAS if level.is_free((r + dr, c + dc))]


def _best_move(level: MazeLevel, cell: Sequence[int], score: Callable[[list[int]], np.ndarray],
               grid: np.ndarray, kind: str) -> int:
    """The action of the move whose next cell scores highest (first on ties; stay if boxed in)."""
    moves = _neighbour_cells(level, cell)
    if not moves:
        return move_action(kind, (0, 0))
    scores = score([int(grid[n]) for _, n in moves])
    return move_action(kind, moves[int(np.argmax(scores))][0])


def value_greedy_act(agent: Any, frame_size: int, kind: str = "procgen15") -> ActFn:
    """Move to the neighbouring cell with the highest V(s', g)."""
    cache = _LevelCache(agent, frame_size)

    def act(obs: np.ndarray, goal: np.ndarray, env: Any) -> np.ndarray:
        out = np.zeros(len(obs), np.int64)
        for i, (level, a, g) in enumerate(zip(env.levels, env.agent_cells, env.goal_cells, strict=True)):
            if not _running(env, i):
                continue
            grid, _ = cache.frames(level)
            v = cache.values_toward(level, int(grid[tuple(g)]))
            out[i] = _best_move(level, a, lambda idx, v=v: v[idx], grid, kind)
        return out

    return act


def slow_greedy_act(agent: Any, frame_size: int, kind: str = "procgen15") -> ActFn:
    """Decode the slow SCP's subgoal to the nearest level state x, then move up V(s', x)."""
    cache = _LevelCache(agent, frame_size)

    def act(obs: np.ndarray, goal: np.ndarray, env: Any) -> np.ndarray:
        out = np.zeros(len(obs), np.int64)
        w = _plan_running(agent, obs, goal, env, "slow")
        for i, (level, a) in enumerate(zip(env.levels, env.agent_cells, strict=True)):
            if not _running(env, i):
                continue
            grid, _ = cache.frames(level)
            z = cache.latents_from(level, int(grid[tuple(a)]))
            subgoal = int(np.argmin(((z - w[i]) ** 2).sum(axis=1)))
            v = cache.values_toward(level, subgoal)
            out[i] = _best_move(level, a, lambda idx, v=v: v[idx], grid, kind)
        return out

    return act


def fast_greedy_act(agent: Any, frame_size: int, kind: str = "procgen15") -> ActFn:
    """Move to the neighbour s' whose phi([s' ; s]) is nearest the fast SCP's predicted next latent."""
    cache = _LevelCache(agent, frame_size)

    def act(obs: np.ndarray, goal: np.ndarray, env: Any) -> np.ndarray:
        out = np.zeros(len(obs), np.int64)
        pred = _plan_running(agent, obs, goal, env, "fast")
        for i, (level, a) in enumerate(zip(env.levels, env.agent_cells, strict=True)):
            if not _running(env, i):
                continue
            grid, _ = cache.frames(level)
            z = cache.latents_from(level, int(grid[tuple(a)]))
            near = -((z - pred[i]) ** 2).sum(axis=1)
            out[i] = _best_move(level, a, lambda idx, near=near: near[idx], grid, kind)
        return out

    return act


_ACT_FNS = {"value_greedy": value_greedy_act, "slow_greedy": slow_greedy_act, "fast_greedy": fast_greedy_act}


def ceiling_success(
    agent: Any, cfg: RunConfig, episodes: int, agents: Sequence[str] = CEILING_AGENTS,
) -> dict[str, dict[str, dict[str, Any]]]:
    """``{agent name: {split: summary}}`` of the lookahead agents under the maze evaluation protocol.

    ``cfg.online`` gives the protocol (training levels, distribution, time limit, random moves,
    evaluation seed), as for :func:`~vision_mscp.training.evaluate.evaluate_policy`.
    """
    frame_size = int(agent.obs_shape[0])
    out = {}
    for name in agents:
        if name not in _ACT_FNS:
            raise ValueError(f"unknown ceiling agent {name!r}; choose from {CEILING_AGENTS}")
        act = _ACT_FNS[name](agent, frame_size, cfg.online.action_space_kind)
        with torch.random.fork_rng(devices=[]):
            out[name] = evaluate_policy(act, cfg, agent.obs_shape, episodes)
    return out


def exact_discounted_value(distance: np.ndarray, discount: float) -> np.ndarray:
    """-(1 - gamma^d) / (1 - gamma): the value of a goal d steps away under Eq. 5's reward."""
    return -(1.0 - discount ** np.asarray(distance, np.float64)) / (1.0 - discount)


def value_table_metrics(
    agent: Any, levels: Sequence[MazeLevel], goals_per_level: int, rng: np.random.Generator,
    discount: float = 0.99, bin_width: int = 4,
) -> dict[str, Any]:
    """``value_step_accuracy`` and ``value_by_distance`` on V of every free cell toward a few goals a level.

    value_step_accuracy: over (s, g) with s != g, the share where the neighbour of s with the
    highest V(s', g) is one step closer to g (in our tree mazes exactly one neighbour is);
    manhattan_step_accuracy: the same for the wall-blind -|s' - g|_1 (ties to the first move), the
    baseline a value must beat (dead ends, with one neighbour, are right for any value).
    value_by_distance: per bin of ``bin_width`` true steps, the count, mean and std of V and the
    exact discounted value at the bin's middle; a flat tail means greedy descent wanders when far.
    """
    frame_size = int(agent.obs_shape[0])
    cache = _LevelCache(agent, frame_size)
    correct, manhattan_correct, total = 0, 0, 0
    values, dists = [], []
    for level in levels:
        grid, _ = cache.frames(level)
        cells = level.free_cells()
        dist = level.all_pairs_distances()
        nbrs = [[int(grid[n]) for _, n in _neighbour_cells(level, c)] for c in cells.tolist()]
        for gi in rng.choice(len(cells), size=min(goals_per_level, len(cells)), replace=False).tolist():
            v = cache.values_toward(level, gi)
            values.append(v)
            dists.append(dist[:, gi])
            minus_manhattan = -np.abs(cells - cells[gi]).sum(axis=1)
            for si, ns in enumerate(nbrs):
                if si == gi or not ns:
                    continue
                best = ns[int(np.argmax(v[ns]))]
                correct += int(dist[best, gi] == dist[si, gi] - 1)
                blind = ns[int(np.argmax(minus_manhattan[ns]))]
                manhattan_correct += int(dist[blind, gi] == dist[si, gi] - 1)
                total += 1
    v_all, d_all = np.concatenate(values), np.concatenate(dists)
    bins = []
    for lo in range(0, int(d_all.max()) + 1, bin_width):
        sel = (d_all >= lo) & (d_all < lo + bin_width)
        if sel.any():
            bins.append({"distance": [lo, lo + bin_width - 1], "count": int(sel.sum()),
                         "mean_value": float(v_all[sel].mean()), "std_value": float(v_all[sel].std()),
                         "exact_value": float(exact_discounted_value(lo + (bin_width - 1) / 2, discount))})
    return {"value_step_accuracy": correct / total if total else float("nan"),
            "manhattan_step_accuracy": manhattan_correct / total if total else float("nan"),
            "step_pairs": total, "value_by_distance": bins}


def protocol_config(cfg: RunConfig, train_seeds: np.ndarray, distribution: str, max_steps: int,
                    random_action_prob: float, eval_seed: int = 0) -> RunConfig:
    """A copy of ``cfg`` whose ``online`` section describes the maze evaluation protocol of a dataset.

    ``train_seeds`` must be a contiguous range (as ``data-tools collect --levels N`` writes).
    """
    seeds = np.unique(np.asarray(train_seeds, np.int64))
    if len(seeds) == 0 or seeds[-1] - seeds[0] + 1 != len(seeds):
        raise ValueError(f"training levels must be a contiguous range of seeds, got {len(seeds)} seeds "
                         f"from {seeds.min() if len(seeds) else None}")
    out = copy.deepcopy(cfg)
    o = out.online
    o.env_id = "vision_mscp/ProcgenMaze-v0"
    o.num_levels, o.start_level = len(seeds), int(seeds[0])
    o.distribution_mode = distribution  # type: ignore[assignment]
    o.max_episode_steps = int(max_steps)
    o.eval_random_action_prob = float(random_action_prob)
    o.eval_seed = int(eval_seed)
    return out
