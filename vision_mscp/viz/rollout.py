"""A rollout that records what both SCPs predict at every step, made visible through retrieval.

At each visited state s (goal frame g) a :class:`StepRecord` holds:

* phi([g ; s]) and V(s, g);
* for the slow SCP (w, a prediction of phi([s_{t+h} ; s_t])) and the fast SCP (s~_{t+1}, a
  prediction of phi([s_{t+1} ; s_t])): the latent and its ``k`` nearest candidate states x by
  || phi([x ; s]) - latent || (candidates: every rendered state of the level, or dataset frames),
  with their true positions and true distances to the goal;
* V(s, w): V takes a goal *frame*, so w is represented by the frame of its nearest neighbour;
* r_f = -|| phi([s_{t+1} ; s_t]) - s~_{t+1} || (Eq. 11's reward, docs/algorithm.md), once s_{t+1} is known
  (NaN on the last step).

How the next state is chosen is a :class:`Transition`:

* :class:`SCPChainTransition`, for pretrained-only runs (no policy yet): the next state is the
  level's candidate state whose phi([x ; s]) is nearest to the slow SCP's w, i.e. the agent is
  *teleported* to the planner's subgoal. This visualises the planner alone. It is not a policy and
  not an evaluation: a chain can jump through walls, and its number of steps is counted in
  subgoals (about h env steps each), not in moves.
* :class:`EnvTransition`: steps the real env with any ``act(frame, goal_frame, record) -> action``
  (the low-level policy of the online phase plugs in here, conditioned on ``record.slow.latent``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from vision_mscp.data.frame_graph import frame_key
from vision_mscp.viz.retrieval import (
    LatentModel,
    latents_of_targets,
    nearest_neighbours,
    pair_latents,
    to_numpy,
)
from vision_mscp.viz.worlds import CandidateSet, DatasetTruth, VizWorld


@dataclass
class Neighbours:
    """The ``k`` candidates nearest to a latent, nearest first."""

    indices: np.ndarray  # (k,) into the candidate set
    latent_distances: np.ndarray  # (k,) || phi([x ; s]) - latent ||
    frames: np.ndarray  # (k, H, W, 3)
    positions: np.ndarray  # (k, 2), NaN where unknown
    true_distances: np.ndarray  # (k,) to the goal, NaN where unknown


@dataclass
class PlannerStep:
    """One SCP's prediction at one state: the latent and its nearest candidates."""

    which: str  # "slow" or "fast"
    latent: np.ndarray  # (d,), length sqrt(d)
    neighbours: Neighbours

    @property
    def position(self) -> np.ndarray:
        """True position of the nearest neighbour (the subgoal as a place)."""
        return self.neighbours.positions[0]


@dataclass
class StepRecord:
    """Everything logged at one visited state (see the module docstring)."""

    step: int
    frame: np.ndarray
    position: np.ndarray
    true_distance: float
    goal_latent: np.ndarray  # phi([g ; s])
    value_goal: float  # V(s, g)
    slow: PlannerStep
    fast: PlannerStep
    value_subgoal: float  # V(s, w) with w's nearest-neighbour frame as the goal
    chain_index: int  # the level candidate nearest to w (the SCP chain's next state)
    r_fast: float = float("nan")  # r_f = -||phi([s_{t+1} ; s_t]) - s~_{t+1}||, NaN on the last step


@dataclass
class Rollout:
    """The records of one rollout and how it ended."""

    world: VizWorld
    records: list[StepRecord]
    mode: str  # the transition's name
    stop_reason: str
    neighbour_source: str  # "level" or "dataset"
    k: int
    horizon: int | None = None
    notes: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.records)

    def series(self, name: str) -> np.ndarray:
        """A per-step float series: value_goal, value_subgoal, r_fast or true_distance."""
        return np.array([float(getattr(r, name)) for r in self.records])

    @property
    def positions(self) -> np.ndarray:
        """True positions of the visited states ``(T, 2)``."""
        return np.stack([r.position for r in self.records])

    def subgoal_positions(self, which: str = "slow") -> np.ndarray:
        """True positions of each step's nearest neighbour of the ``which`` SCP's latent ``(T, 2)``."""
        return np.stack([getattr(r, which).position for r in self.records])


@dataclass
class TransitionResult:
    frame: np.ndarray
    position: np.ndarray
    done: bool = False


class Transition(Protocol):
    """Chooses the next state from a step's record."""

    name: str
    deterministic: bool  # the same record always gives the same next state (enables loop detection)

    def reset(self) -> tuple[np.ndarray, np.ndarray]: ...

    def step(self, record: StepRecord) -> TransitionResult: ...


class SCPChainTransition:
    """Teleport to the level state nearest to the slow SCP's subgoal: a picture of the planner, not a policy."""

    name = "scp-chain"

    def __init__(self, world: VizWorld, deterministic: bool = True) -> None:
        self.world = world
        self.deterministic = deterministic

    def reset(self) -> tuple[np.ndarray, np.ndarray]:
        return self.world.start_frame, self.world.start_position

    def step(self, record: StepRecord) -> TransitionResult:
        c = self.world.candidates
        i = int(record.chain_index)
        return TransitionResult(c.frames[i], c.positions[i])


ActFn = Callable[[np.ndarray, np.ndarray, StepRecord], Any]


class EnvTransition:
    """Step the world's env with ``act(frame, goal_frame, record)`` (e.g. a low-level policy given ``record.slow.latent``)."""

    name = "policy"
    deterministic = False

    def __init__(self, world: VizWorld, act: ActFn, env: Any | None = None, seed: int = 0) -> None:
        self.world = world
        self.act = act
        self.env = env if env is not None else world.make_env()
        self.seed = seed

    def reset(self) -> tuple[np.ndarray, np.ndarray]:
        obs, info = self.env.reset(seed=self.seed, options=self.world.env_reset_options())
        return np.asarray(obs["image"]), self.world.position_from_info(info)

    def step(self, record: StepRecord) -> TransitionResult:
        action = self.act(record.frame, self.world.goal_frame, record)
        obs, _, terminated, truncated, info = self.env.step(action)
        return TransitionResult(
            np.asarray(obs["image"]), self.world.position_from_info(info), bool(terminated or truncated)
        )


def _neighbours(latent: np.ndarray, keys: np.ndarray, cands: CandidateSet, k: int) -> Neighbours:
    idx, dist = nearest_neighbours(latent, keys, k)
    idx, dist = idx[0], dist[0]
    return Neighbours(idx, dist, cands.frames[idx], cands.positions[idx], cands.distances[idx])


def analyse_state(
    model: LatentModel,
    world: VizWorld,
    frame: np.ndarray,
    position: np.ndarray,
    step: int,
    source: CandidateSet | None = None,
    k: int = 3,
    temperature: float = 0.0,
    batch_size: int = 256,
) -> StepRecord:
    """The record of one state: latents, both SCPs' neighbours, V(s, g), V(s, w) (r_f comes later)."""
    source = world.candidates if source is None else source
    s = np.asarray(frame)[None]
    g = np.asarray(world.goal_frame)[None]
    goal_latent = to_numpy(model.goal_rep(g, s))[0]
    value_goal = float(to_numpy(model.value(s, g)).reshape(-1)[0])
    w_slow = to_numpy(model.plan(s, g, which="slow", temperature=temperature))[0]
    w_fast = to_numpy(model.plan(s, g, which="fast", temperature=temperature))[0]
    keys = latents_of_targets(model, source.frames, frame, batch_size)
    level_keys = keys if source is world.candidates else latents_of_targets(
        model, world.candidates.frames, frame, batch_size
    )
    slow = PlannerStep("slow", w_slow, _neighbours(w_slow, keys, source, k))
    fast = PlannerStep("fast", w_fast, _neighbours(w_fast, keys, source, k))
    chain_index = int(nearest_neighbours(w_slow, level_keys, 1)[0][0, 0])
    # V(s, w): the value takes a goal frame, so w enters as the frame of its nearest neighbour
    value_subgoal = float(to_numpy(model.value(s, slow.neighbours.frames[:1])).reshape(-1)[0])
    pos = np.asarray(position, dtype=np.float64).reshape(2)
    return StepRecord(
        step=step, frame=np.asarray(frame), position=pos,
        true_distance=float(world.true_distance(pos[None])[0]), goal_latent=goal_latent,
        value_goal=value_goal, slow=slow, fast=fast, value_subgoal=value_subgoal, chain_index=chain_index,
    )


def fast_reward(model: LatentModel, frame: np.ndarray, next_frame: np.ndarray, fast_latent: np.ndarray) -> float:
    """r_f = -|| phi([s_{t+1} ; s_t]) - s~_{t+1} ||_2 (Eq. 11's reward, docs/algorithm.md)."""
    z = to_numpy(model.goal_rep(np.asarray(next_frame)[None], np.asarray(frame)[None]))[0]
    return -float(np.linalg.norm(z - np.asarray(fast_latent, dtype=np.float64)))


def rollout(
    model: LatentModel,
    world: VizWorld,
    transition: Transition | None = None,
    *,
    source: CandidateSet | None = None,
    k: int = 3,
    max_steps: int = 30,
    temperature: float = 0.0,
    horizon: int | None = None,
    batch_size: int = 256,
) -> Rollout:
    """Roll out from the world's start until the goal, ``max_steps`` transitions, the end of the
    episode, or (deterministic transitions) a revisited state, recording every state visited.

    ``transition`` defaults to the SCP chain (deterministic when ``temperature`` is 0).
    """
    if transition is None:
        transition = SCPChainTransition(world, deterministic=temperature == 0.0)
    source = world.candidates if source is None else source
    frame, position = transition.reset()
    records: list[StepRecord] = []
    seen: dict[bytes, int] = {}
    stop_reason = "max_steps"
    for t in range(max_steps + 1):
        rec = analyse_state(model, world, frame, position, t, source, k, temperature, batch_size)
        records.append(rec)
        seen.setdefault(frame_key(frame), t)
        if world.reached(rec.position) or (
            not np.isfinite(rec.position).all() and np.array_equal(frame, world.goal_frame)
        ):
            stop_reason = "goal"
            break
        if t == max_steps:
            break
        res = transition.step(rec)
        rec.r_fast = fast_reward(model, frame, res.frame, rec.fast.latent)
        frame, position = res.frame, res.position
        key = frame_key(frame)
        if transition.deterministic and key in seen:
            records.append(analyse_state(model, world, frame, position, t + 1, source, k, temperature, batch_size))
            stop_reason = f"loop (step {t + 1} revisits the state of step {seen[key]}; the chain would repeat)"
            if world.reached(records[-1].position):
                stop_reason = "goal"
            break
        if res.done:
            records.append(analyse_state(model, world, frame, position, t + 1, source, k, temperature, batch_size))
            stop_reason = "goal" if world.reached(records[-1].position) else "episode_end"
            break
    return Rollout(world, records, transition.name, stop_reason, source.name, k, horizon)


@dataclass
class LatentCloud:
    """Reference latents phi([g ; s]) for the PCA view, with a colour value per point.

    Attributes:
        latents: ``(N, d)``; colour: ``(N,)`` (NaN where unknown); colour_label: what the colour means;
        source: ``"dataset"`` (pairs from the run's dataset) or ``"level"`` (pairs of level states).
    """

    latents: np.ndarray
    colour: np.ndarray
    colour_label: str
    source: str


def sample_future_pairs(starts: np.ndarray, stops: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` (state, goal) frame index pairs: a uniform state, its goal uniform over the rest of its episode.

    This is the planners' goal distribution (docs/algorithm.md, "Goal relabelling": uniform over the future of the episode).
    """
    starts = np.asarray(starts, dtype=np.int64)
    stops = np.asarray(stops, dtype=np.int64)
    total = int(stops[-1]) if len(stops) else 0
    if total == 0:
        raise ValueError("sample_future_pairs: no frames")
    s = rng.integers(0, total, size=n)
    episode = np.searchsorted(stops, s, side="right")
    stop = stops[episode]
    g = s + np.floor(rng.random(n) * (stop - s)).astype(np.int64)
    return s, np.minimum(g, stop - 1)


def reference_cloud(
    model: LatentModel,
    world: VizWorld,
    dataset: Any | None = None,
    n_pairs: int = 1000,
    seed: int = 0,
    batch_size: int = 256,
) -> LatentCloud:
    """The PCA's reference points: phi([g ; s]) for ``n_pairs`` dataset pairs (s, a future g of its episode),
    coloured by the true distance between s and g; without a usable dataset, pairs of the level's states."""
    rng = np.random.default_rng(seed)
    if dataset is not None and tuple(dataset.frame_shape) == tuple(world.frame_shape):
        s_idx, g_idx = sample_future_pairs(dataset.episodes.starts, dataset.episodes.stops, n_pairs, rng)
        order = np.argsort(s_idx, kind="stable")  # a sorted gather reads the memmap in order
        s_idx, g_idx = s_idx[order], g_idx[order]
        latents = pair_latents(model, dataset.frames[g_idx], dataset.frames[s_idx], batch_size)
        d = DatasetTruth(dataset, world).pair_distance(s_idx, g_idx)
        if np.isfinite(d).any():
            return LatentCloud(latents, d, "true distance between s and g", "dataset")
        return LatentCloud(latents, (g_idx - s_idx).astype(np.float64), "steps apart in the episode (no ground truth)", "dataset")
    c = world.candidates
    i = rng.integers(0, len(c), size=n_pairs)
    j = rng.integers(0, len(c), size=n_pairs)
    latents = pair_latents(model, c.frames[j], c.frames[i], batch_size)
    return LatentCloud(latents, world.pair_distance(c.positions[i], c.positions[j]), "true distance between s and g", "level")
