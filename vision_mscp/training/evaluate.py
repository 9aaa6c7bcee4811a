"""Goal-reaching evaluation with the references' protocol; ``vision-mscp evaluate --run RUN --json``.

Procgen maze (docs/algorithm.md, "Evaluation protocol"):

* ``train``: ``online.eval_episodes`` (50) episodes on training levels (drawn from the run's
  ``num_levels`` levels from ``start_level``), ``test``: as many on held-out levels (seeds from
  1,000,000, never seen in the dataset or online);
* the goal is a dead end far from the start (``goal_mode="dead_end_far"``, whatever the training
  goals were), the agent starts at the level's start cell;
* greedy actions (the slow SCP's mean subgoal and the policy's mode; with
  ``online.greedy_revisit_temperature`` > 0 a sampled action at a frame the episode already stood on,
  :class:`RevisitGreedy`) with a uniformly random action instead w.p. ``online.eval_random_action_prob`` (5%);
* success = reaching the goal cell within the time limit (``online.max_episode_steps``).

MuJoCo mazes: the fixed tasks 1..5 round-robin (split ``tasks``) or random start/goal cells (split
``random``); success = within the env's success radius before its time limit.

Reported per split: ``success_rate``, ``num_successes``, ``num_episodes`` and
``mean_success_length`` (mean episode length of the successful episodes; None without one).
The tasks depend only on ``online.eval_seed``, so every evaluation, method and seed faces the same ones.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from gymnasium.vector import AutoresetMode

from vision_mscp.config import RunConfig
from vision_mscp.data.frame_graph import frame_key
from vision_mscp.envs.maze_core import TEST_LEVEL_START, level_seeds, moving_actions
from vision_mscp.errors import UserError
from vision_mscp.training.rollout import (
    is_procgen_maze,
    make_mujoco_env,
    maze_kwargs,
    mujoco_kwargs,
    random_actions,
)

#: act(obs (B, ...), goal (B, ...), env) -> actions (B,) or (B, A); ``env`` is the maze vector env or
#: the list of MuJoCo envs, for ground-truth policies (the oracle of the tests, the lookahead agents of
#: ``training/ceilings.py``). The maze env carries ``evaluation_active``, a (B,) bool array of the episodes
#: still running: an ended one has been reset to another level and its action is ignored.
ActFn = Callable[[np.ndarray, np.ndarray, Any], np.ndarray]
# An ActFn with a ``start_episodes(n)`` method is told when n new episodes begin (one a worker).

_SPLIT_SALT = {"train": 1, "test": 2, "tasks": 3, "random": 4}


def eval_splits(cfg: RunConfig) -> tuple[str, ...]:
    """The splits :func:`evaluate_policy` reports for the run's env."""
    if is_procgen_maze(cfg.online.env_id):
        return ("train", "test")
    return (cfg.online.eval_goals,)


def maze_eval_levels(cfg: RunConfig, split: str, episodes: int) -> np.ndarray:
    """Level seeds of the evaluation episodes of a maze split (deterministic in ``online.eval_seed``)."""
    o = cfg.online
    if split == "test":
        return level_seeds("test", episodes)
    if split != "train":
        raise ValueError(f"maze splits are train and test, got {split!r}")
    rng = np.random.default_rng([o.eval_seed, _SPLIT_SALT[split]])
    if o.num_levels == 0:
        return rng.integers(o.start_level, TEST_LEVEL_START, size=episodes)
    pool = level_seeds("train", o.num_levels, o.start_level)
    return rng.choice(pool, size=episodes, replace=episodes > len(pool))


def _summary(success: np.ndarray, lengths: np.ndarray) -> dict[str, Any]:
    n, k = len(success), int(success.sum())
    return {
        "success_rate": k / n if n else 0.0,
        "num_successes": k,
        "num_episodes": n,
        "mean_success_length": float(lengths[success].mean()) if k else None,
    }


def random_moves(cfg: RunConfig, space: Any, rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` random actions: in the maze with ``online.random_actions: moving`` one of the four directions each,
    else uniform over ``space`` (the warm-up's actions and evaluation's random moves)."""
    if is_procgen_maze(cfg.online.env_id) and cfg.online.random_actions == "moving":
        return rng.choice(moving_actions(cfg.online.action_space_kind), size=n)
    return random_actions(space, rng, n)


def _mix_random(actions: np.ndarray, space: Any, rng: np.random.Generator, prob: float,
                draw: Callable[[int], np.ndarray] | None = None) -> np.ndarray:
    """Replace each action w.p. ``prob`` by a random one (the references' 5% random moves): ``draw(n)``'s, or
    uniform over ``space``."""
    actions = np.array(actions, copy=True)
    n = len(actions)
    swap = rng.random(n) < prob
    if swap.any():
        actions[swap] = (draw(n) if draw is not None else random_actions(space, rng, n))[swap]
    return actions


def _start_episodes(act: ActFn, n: int) -> None:
    start = getattr(act, "start_episodes", None)
    if start is not None:
        start(n)


class RevisitGreedy:
    """The greedy act function of an online agent that samples pi_l where an episode returns to a state.

    At a state the episode has not stood on, the action is the protocol's greedy one (the slow SCP's mean
    subgoal, pi_l's mode). At one it has, pi_l's action is drawn at ``temperature``, the subgoal still the
    SCP's mean: under deterministic dynamics a deterministic policy that returns to a state would repeat the
    same loop until a random move broke it (``online.greedy_revisit_temperature``).

    Frames (integer arrays) are compared by a hash of their bytes. Continuous states (float vectors, the
    MuJoCo mazes') never repeat exactly; there an episode counts as standing where it stood when no entry of
    its observation has moved by more than ``STALL_TOLERANCE`` over the last ``STALL_STEPS`` steps: a robot
    pressed against a wall by a policy that points through it.
    """

    #: continuous states: a window of this many steps ...
    STALL_STEPS = 10
    #: ... in which no entry of the observation moves by more than this (world units on the point maze, where the
    #: point walks about 2 in 10 steps) counts as standing still
    STALL_TOLERANCE = 0.5

    def __init__(self, agent: Any, temperature: float):
        self.agent, self.temperature = agent, float(temperature)
        self.seen: list[set[bytes]] = []
        self.recent: list[deque[np.ndarray]] = []

    def start_episodes(self, n: int) -> None:
        """Forget every state: ``n`` new episodes begin, one a worker."""
        self.seen = [set() for _ in range(n)]
        self.recent = [deque(maxlen=self.STALL_STEPS + 1) for _ in range(n)]

    def _stalled(self, obs: np.ndarray) -> np.ndarray:
        out = np.zeros(len(obs), bool)
        for i, (o, recent) in enumerate(zip(obs, self.recent, strict=True)):
            recent.append(np.array(o, np.float64))
            out[i] = len(recent) == recent.maxlen and float(np.abs(recent[-1] - recent[0]).max()) <= self.STALL_TOLERANCE
        return out

    def __call__(self, obs: np.ndarray, goal: np.ndarray, env: Any) -> np.ndarray:
        if len(self.seen) != len(obs):
            self.start_episodes(len(obs))
        if np.issubdtype(np.asarray(obs).dtype, np.floating):
            revisit = self._stalled(np.asarray(obs))
        else:
            keys = [frame_key(o) for o in obs]
            revisit = np.array([k in seen for k, seen in zip(keys, self.seen, strict=True)])
            for k, seen in zip(keys, self.seen, strict=True):
                seen.add(k)
        return self.agent.act(obs, goal, 0.0, sample_rows=revisit, row_temperature=self.temperature)


def _run_maze_chunk(act: ActFn, cfg: RunConfig, obs_shape: tuple[int, ...], seeds: np.ndarray,
                    reset_seed: int, rng: np.random.Generator, prob: float) -> tuple[np.ndarray, np.ndarray]:
    from vision_mscp.envs.procgen_vector import ProcgenMazeVectorEnv

    kw = maze_kwargs(cfg, obs_shape)
    kw.update(goal_mode="dead_end_far", num_levels=0, start_level=0)
    env = ProcgenMazeVectorEnv(len(seeds), autoreset_mode=AutoresetMode.NEXT_STEP, **kw)
    obs, _ = env.reset(seed=reset_seed, options={"level_seeds": [int(s) for s in seeds]})
    n, limit = len(seeds), env.max_episode_steps
    active, success, lengths = np.ones(n, bool), np.zeros(n, bool), np.zeros(n, np.int64)
    space = env.single_action_space

    def draw(k: int) -> np.ndarray:
        return random_moves(cfg, space, rng, k)

    _start_episodes(act, n)
    for t in range(limit):
        env.evaluation_active = active
        a = _mix_random(act(obs["image"], obs["goal"], env), space, rng, prob, draw)
        obs, _, term, trunc, _ = env.step(a)
        ended = (term | trunc) & active
        success |= term & active
        lengths[ended] = t + 1
        active &= ~ended
        if not active.any():
            break
    env.close()
    return success, lengths


def _run_mujoco_chunk(act: ActFn, cfg: RunConfig, obs_shape: tuple[int, ...], task_ids: Sequence[int | None],
                      reset_seed: int, rng: np.random.Generator, prob: float) -> tuple[np.ndarray, np.ndarray]:
    envs = [make_mujoco_env(cfg.online.env_id, mujoco_kwargs(cfg, obs_shape, task_id=tid)) for tid in task_ids]
    key = "state" if len(obs_shape) == 1 else "image"
    try:
        first = [e.reset(seed=reset_seed + i)[0] for i, e in enumerate(envs)]
        obs = np.stack([o[key] for o in first])
        goal = np.stack([o["goal"] for o in first])
        n = len(envs)
        active, success, lengths = np.ones(n, bool), np.zeros(n, bool), np.zeros(n, np.int64)
        _start_episodes(act, n)
        t = 0
        while active.any():
            a = _mix_random(act(obs, goal, envs), envs[0].action_space, rng, prob)
            t += 1
            for i in np.flatnonzero(active).tolist():
                o, _, term, trunc, _ = envs[i].step(a[i])
                obs[i] = o[key]
                if term or trunc:
                    success[i], lengths[i], active[i] = bool(term), t, False
    finally:
        for e in envs:
            e.close()
    return success, lengths


def evaluate_policy(
    act: ActFn,
    cfg: RunConfig,
    obs_shape: Sequence[int],
    episodes: int | None = None,
    splits: Sequence[str] | None = None,
) -> dict[str, dict[str, Any]]:
    """Run the protocol with ``act`` and return ``{split: summary}`` (see the module docstring)."""
    o = cfg.online
    obs_shape = tuple(int(d) for d in obs_shape)
    episodes = o.eval_episodes if episodes is None else int(episodes)
    splits = eval_splits(cfg) if splits is None else tuple(splits)
    maze = is_procgen_maze(o.env_id)
    results: dict[str, dict[str, Any]] = {}
    for split in splits:
        salt = _SPLIT_SALT.get(split)
        if salt is None or maze != (split in ("train", "test")):
            raise UserError(f"evaluation split {split!r} does not apply to {o.env_id}; use {eval_splits(cfg)}")
        rng = np.random.default_rng([o.eval_seed, salt, 7])  # the random moves
        successes, lengths = [], []
        if maze:
            seeds = maze_eval_levels(cfg, split, episodes)
            for c in range(0, episodes, o.eval_num_envs):
                chunk = seeds[c : c + o.eval_num_envs]
                s, n = _run_maze_chunk(act, cfg, obs_shape, chunk, o.eval_seed * 100_003 + salt * 10_007 + c, rng,
                                       o.eval_random_action_prob)
                successes.append(s)
                lengths.append(n)
        else:
            tasks = [i % 5 + 1 for i in range(episodes)] if split == "tasks" else [None] * episodes
            for c in range(0, episodes, o.eval_num_envs):
                s, n = _run_mujoco_chunk(act, cfg, obs_shape, tasks[c : c + o.eval_num_envs],
                                         o.eval_seed * 100_003 + salt * 10_007 + c, rng, o.eval_random_action_prob)
                successes.append(s)
                lengths.append(n)
        results[split] = _summary(np.concatenate(successes), np.concatenate(lengths))
        if split == "tasks":  # which of the fixed tasks the policy reaches
            won, ids = np.concatenate(successes), np.asarray(tasks)
            results[split]["task_success_rates"] = [float(won[ids == k].mean()) if (ids == k).any() else None
                                                    for k in range(1, 6)]
    return results


def agent_act_fn(agent: Any, temperature: float = 0.0, revisit_temperature: float = 0.0) -> ActFn:
    """The action function of an online agent: greedy at temperature 0 (SCP mean, policy mode; with
    ``revisit_temperature`` > 0 a :class:`RevisitGreedy`), else sampled."""
    if temperature <= 0 and revisit_temperature > 0:
        return RevisitGreedy(agent, revisit_temperature)
    return lambda obs, goal, env: agent.act(obs, goal, temperature=temperature)


def evaluate_agent(agent: Any, cfg: RunConfig, episodes: int | None = None,
                   temperature: float = 0.0) -> dict[str, dict[str, Any]]:
    """:func:`evaluate_policy` of an :class:`~vision_mscp.agents.online.OnlineMSCP`, leaving every RNG as it was.

    ``temperature`` 0 is the protocol's greedy policy (``online.greedy_revisit_temperature`` says what it does
    at a frame it comes back to); > 0 samples the SCP and the policy as when exploring.
    """
    revisit = cfg.online.greedy_revisit_temperature
    with torch.random.fork_rng(devices=[]):
        if temperature > 0 or revisit > 0:
            torch.manual_seed(cfg.online.eval_seed)
        return evaluate_policy(agent_act_fn(agent, temperature, revisit), cfg, agent.base.obs_shape, episodes)


def format_results(results: dict[str, dict[str, Any]]) -> str:
    """``train: 62.0% (31/50), mean success length 23.4; test: ...``"""
    parts = []
    for split, r in results.items():
        length = "n/a" if r["mean_success_length"] is None else f"{r['mean_success_length']:.1f}"
        per_task = ""
        if r.get("task_success_rates"):
            per_task = " (per task: " + " ".join("-" if x is None else f"{100 * x:.0f}" for x in r["task_success_rates"]) + ")"
        parts.append(f"{split}: {100 * r['success_rate']:.1f}% ({r['num_successes']}/{r['num_episodes']}){per_task}, "
                     f"mean success length {length}")
    return "; ".join(parts)
