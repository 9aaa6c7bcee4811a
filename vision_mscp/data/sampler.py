"""Goal-relabelled batches from frame sequences: the one sampler for offline data and replay.

The scheme (docs/algorithm.md, "Goal relabelling"; paper Sec. 4 and Appendix C):

* ``t`` is uniform over frames that have a successor in their episode (so s_{t+1} exists);
* **value goals** (for V, Eq. 5): the current state w.p. 0.2, a future state of the same
  episode w.p. 0.5 with a geometric offset (p = 1 - gamma, clipped to the episode's last
  frame), a uniformly random dataset state w.p. 0.3. With ``future_offset="truncated_geometric"``
  (not the references', an option for short episodes) the same geometric law is conditioned to
  land inside the episode instead of being clipped: on 101-frame episodes with gamma 0.99 the
  clipped law puts 63% of future goals on the episode's last frame;
* reward is 0 iff the value-goal index equals ``t``, else -1; the mask is 0 at the goal;
* with ``value_n_step`` n > 1 (not the paper's Eq. 5, a CPU-run option) the value target
  bootstraps from ``t + m``, m = min(n, last - t, goal - t if the goal lies ahead in the episode),
  with the discounted reward -(1 - gamma^m) / (1 - gamma) and discount gamma^m; n = 1 gives m = 1;
* **planner goals** (for the SCPs, Eq. 6): uniform over the episode's future ``(t, last]``;
* the k-step target index is ``min(t + k, planner_goal_index)``, for every requested k;
* ``value_bounds``: where the value goal lies k >= 0 frames ahead in the same episode, the recorded
  path reached it in k steps, so V(s_t, g) >= -(1 - gamma^k) / (1 - gamma) under deterministic
  dynamics; elsewhere the trivial bound -1 / (1 - gamma). Used by ``agent.trajectory_value_bound``.
  With a :class:`~vision_mscp.data.frame_graph.FrameGraph` (``data.frame_graph``, not the paper's) k is
  the shortest recorded path across episodes through identical frames, a goal whose frame equals s_t's
  is reached (reward 0, mask 0), and ``random_goals="component"`` draws the random value goals from the
  frames joined to s_t's.

* ``augment="d4"`` (``data.augment``, pretraining only, not the paper's): each sample's frames are turned by
  one of the square's 8 symmetries, the same one for all of that sample's frames (:func:`dihedral_transform`).

Everything is vectorised over the batch (no Python loop per sample), reproducible from a seed,
and never crosses an episode boundary (except the random value goals, by design).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from vision_mscp.config import AgentConfig, DataConfig
from vision_mscp.data.dataset import EpisodeIndex, PassiveDataset
from vision_mscp.data.frame_graph import FrameGraph


@dataclass
class GoalBatch:
    """One goal-relabelled batch. Frame fields are uint8 (B, H, W, 3) (or (B, D) for states)."""

    idx: np.ndarray
    next_idx: np.ndarray
    value_goal_idx: np.ndarray
    planner_goal_idx: np.ndarray
    target_idx: dict[int, np.ndarray]
    rewards: np.ndarray
    masks: np.ndarray
    value_next_idx: np.ndarray | None = None
    """Where the value target bootstraps: ``next_idx`` unless ``value_n_step`` > 1."""
    value_discounts: np.ndarray | None = None
    """gamma^m for the value target's bootstrap (gamma when ``value_n_step`` is 1)."""
    previous_idx: np.ndarray | None = None
    """max(t - 1, the episode's first frame): filled by samplers made ``with_previous``."""
    value_bounds: np.ndarray | None = None
    """Lower bound of V(s_t, g) from the recorded path: -(1 - gamma^k) / (1 - gamma) for a goal k frames
    ahead in the same episode, else -1 / (1 - gamma)."""
    graph_known: np.ndarray | None = None
    """(B,) bool: where the frame graph gave the shortest recorded path to g (the bound is then its value);
    None without a frame graph."""
    observations: np.ndarray | None = None
    next_observations: np.ndarray | None = None
    value_next_observations: np.ndarray | None = None
    value_goals: np.ndarray | None = None
    planner_goals: np.ndarray | None = None
    targets: dict[int, np.ndarray] = field(default_factory=dict)
    previous_observations: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.idx)


FUTURE_OFFSETS = ("clipped_geometric", "truncated_geometric")
RANDOM_GOALS = ("dataset", "component")
AUGMENTATIONS = ("none", "d4")


def dihedral_transform(frames: np.ndarray, which: np.ndarray) -> np.ndarray:
    """Frame i of square (B, S, S, C) ``frames`` turned by ``which[i] % 4`` quarter turns, then mirrored left to
    right where ``which[i] >= 4``: the 8 symmetries of the square, one per frame. A new array."""
    if frames.ndim != 4 or frames.shape[1] != frames.shape[2]:
        raise ValueError(f"the square's symmetries need square frames (B, S, S, C), got {tuple(frames.shape)}")
    out = np.empty_like(frames)
    for k in range(8):
        rows = np.flatnonzero(which == k)
        if len(rows):
            turned = np.rot90(frames[rows], k % 4, axes=(1, 2))
            out[rows] = turned[:, :, ::-1] if k >= 4 else turned
    return out


def truncated_geometric(rng: np.random.Generator, p: float, limit: np.ndarray) -> np.ndarray:
    """Draws of Geometric(p) on {1, 2, ...} conditioned on being <= ``limit`` (each >= 1), by inverse CDF."""
    limit = np.asarray(limit, np.float64)
    if p >= 1.0:
        return np.ones(limit.shape, np.int64)
    log_q = np.log1p(-p)
    u = rng.random(limit.shape)
    # P(K <= k) = 1 - q^k: K = ceil(log(1 - u (1 - q^limit)) / log q), u in [0, 1)
    k = np.ceil(np.log1p(-u * -np.expm1(limit * log_q)) / log_q)
    return np.clip(k, 1, limit).astype(np.int64)


class GoalSampler:
    """Samples :class:`GoalBatch` es from ``frames`` split into episodes.

    Args:
        frames: array-like of N frames supporting fancy indexing (a memmap, an ndarray, or a
            replay buffer's storage).
        episodes: boundaries tiling [0, N).
        gamma: discount; the future-goal offset is Geometric(1 - gamma).
        p_current, p_future, p_random: value-goal mixture (must sum to 1).
        seed: seed of the sampler's own generator (reproducible batches).
        value_n_step: n of the value's n-step target (1: Eq. 5's one-step target).
        future_offset: "clipped_geometric" (the references': Geometric(1 - gamma), clipped to the
            episode's last frame) or "truncated_geometric" (the same law conditioned on landing
            inside the episode).
        with_previous: also gather s_{t-1} (s_t at an episode's first frame), for
            ``agent.next_frame_coef``'s contrast.
        frame_graph: the frames' state graph (``data.frame_graph``): value bounds from the shortest
            recorded path, and success where the goal's frame equals the state's.
        random_goals: "dataset" (the references': any frame) or "component" (a frame of s_t's component
            of ``frame_graph``).
        component_goal_share: with "component", the share of random goals from the component (the rest: any frame).
        augment: "none", or "d4": every sample's frames turned by one random symmetry of the square.
    """

    def __init__(
        self,
        frames,
        episodes: EpisodeIndex,
        gamma: float = AgentConfig.discount,
        p_current: float = DataConfig.p_current,
        p_future: float = DataConfig.p_future,
        p_random: float = DataConfig.p_random,
        seed: int | None = 0,
        value_n_step: int = AgentConfig.value_n_step,
        future_offset: str = DataConfig.future_offset,
        with_previous: bool = False,
        frame_graph: FrameGraph | None = None,
        random_goals: str = "dataset",
        augment: str = "none",
        component_goal_share: float = 1.0,
    ):
        if augment not in AUGMENTATIONS:
            raise ValueError(f"augment must be one of {AUGMENTATIONS}, got {augment!r}")
        if augment == "d4" and (len(frames.shape) != 4 or frames.shape[1] != frames.shape[2]):
            raise ValueError(f"augment='d4' turns square frames (N, S, S, C), got frames of shape {tuple(frames.shape)}")
        if random_goals not in RANDOM_GOALS:
            raise ValueError(f"random_goals must be one of {RANDOM_GOALS}, got {random_goals!r}")
        if random_goals == "component" and frame_graph is None:
            raise ValueError("random_goals='component' needs a frame_graph")
        if not 0.0 <= component_goal_share <= 1.0:
            raise ValueError(f"component_goal_share must be in [0, 1], got {component_goal_share}")
        if future_offset not in FUTURE_OFFSETS:
            raise ValueError(f"future_offset must be one of {FUTURE_OFFSETS}, got {future_offset!r}")
        if not np.isclose(p_current + p_future + p_random, 1.0):
            raise ValueError(f"value-goal probabilities must sum to 1, got {p_current} + {p_future} + {p_random}")
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {gamma}")
        if value_n_step < 1:
            raise ValueError(f"value_n_step must be >= 1, got {value_n_step}")
        self.frames = frames
        self.frame_graph, self.random_goals = frame_graph, random_goals
        self.component_goal_share = float(component_goal_share)
        self.value_n_step = int(value_n_step)
        self.future_offset = future_offset
        self.augment = augment
        self.with_previous = bool(with_previous)
        self.gamma = float(gamma)
        self.p_current, self.p_future, self.p_random = float(p_current), float(p_future), float(p_random)
        self.rng = np.random.default_rng(seed)
        self.set_episodes(episodes, num_frames=len(frames))

    @classmethod
    def from_dataset(cls, dataset: PassiveDataset, **kwargs) -> GoalSampler:
        """A sampler over an opened :class:`PassiveDataset`."""
        return cls(dataset.frames, dataset.episodes, **kwargs)

    def set_episodes(self, episodes: EpisodeIndex, num_frames: int) -> None:
        """(Re)index the episodes, e.g. after a replay buffer has grown."""
        if self.frame_graph is not None and num_frames != len(self.frame_graph.state_of):
            raise ValueError(f"the frame graph covers {len(self.frame_graph.state_of)} frames, the sampler has "
                             f"{num_frames}; build the graph on the sampler's frames")
        self.num_frames = int(num_frames)
        self.episodes = episodes
        episode_of, self.last_of = episodes.per_frame(self.num_frames)
        self.first_of = np.asarray(episodes.starts)[episode_of] if len(episode_of) else episode_of
        # frames with a successor in their episode: t < last frame of the episode
        self.valid_idx = np.flatnonzero(np.arange(self.num_frames) < self.last_of)
        if len(self.valid_idx) == 0:
            raise ValueError("no episode has two or more frames: nothing to sample transitions from")

    def sample_indices(self, batch_size: int, ks: Sequence[int] = (1,)) -> GoalBatch:
        """Indices, rewards and masks only (no frames gathered)."""
        rng = self.rng
        idx = self.valid_idx[rng.integers(0, len(self.valid_idx), size=batch_size)]
        last = self.last_of[idx]
        next_idx = idx + 1

        # Value goals: current w.p. p_current, geometric future w.p. p_future, random otherwise.
        u = rng.random(batch_size)
        if self.future_offset == "truncated_geometric":
            offset = truncated_geometric(rng, 1.0 - self.gamma, last - idx)
        elif self.gamma > 0:
            offset = rng.geometric(1.0 - self.gamma, size=batch_size)
        else:
            offset = np.ones(batch_size, np.int64)
        future_goal = np.minimum(idx + offset, last)
        if self.random_goals == "component":
            random_goal = self.frame_graph.same_component_frames(rng, idx)
            if self.component_goal_share < 1.0:  # the rest: any frame (at 1, the draws of component goals alone)
                anywhere = rng.random(batch_size) >= self.component_goal_share
                random_goal = np.where(anywhere, rng.integers(0, self.num_frames, size=batch_size), random_goal)
        else:
            random_goal = rng.integers(0, self.num_frames, size=batch_size)
        value_goal = np.where(
            u < self.p_current, idx, np.where(u < self.p_current + self.p_future, future_goal, random_goal)
        )
        graph_distance = None if self.frame_graph is None else self.frame_graph.distance(idx, value_goal)
        success = value_goal == idx  # index equality, not pixel equality
        if graph_distance is not None:
            success |= graph_distance == 0  # the goal's frame is s_t's: the same state
        masks = 1.0 - success.astype(np.float32)  # no bootstrap at the goal
        if self.value_n_step == 1:
            rewards = success.astype(np.float32) - 1.0  # 0 at the goal, else -1 (Eq. 5)
            value_next_idx = next_idx
            value_discounts = np.full(batch_size, self.gamma, np.float32)
        else:
            # m steps of reward -1 along the episode, stopping at its end or at the goal's index
            ahead = value_goal - idx
            m = np.minimum(self.value_n_step, last - idx)
            m = np.where((ahead >= 1) & (ahead < m), ahead, m)
            discounts = self.gamma ** m.astype(np.float64)
            rewards = np.where(success, 0.0, -(1.0 - discounts) / (1.0 - self.gamma)).astype(np.float32)
            value_next_idx = idx + m
            value_discounts = discounts.astype(np.float32)

        # The recorded path's lower bound on V(s_t, g): the goal k >= 0 frames ahead in the episode.
        ahead = value_goal - idx
        in_reach = (ahead >= 0) & (value_goal <= last)
        steps = np.where(in_reach, ahead, -1)
        if graph_distance is not None:  # a shorter recorded path through other episodes, or one between episodes
            steps = np.where((graph_distance >= 0) & ((steps < 0) | (graph_distance < steps)), graph_distance, steps)
        value_bounds = np.where(steps >= 0, -(1.0 - self.gamma ** np.maximum(steps, 0)) / (1.0 - self.gamma),
                                -1.0 / (1.0 - self.gamma)).astype(np.float32)

        # Planner goals: uniform over the future (t, last].
        w = rng.random(batch_size)
        planner_goal = np.round(next_idx * (1.0 - w) + last * w).astype(np.int64)
        target_idx = {int(k): np.minimum(idx + int(k), planner_goal) for k in ks}
        for k in target_idx:
            if k < 1:
                raise ValueError(f"target offsets must be >= 1, got {k}")
        return GoalBatch(
            idx=idx,
            next_idx=next_idx,
            value_goal_idx=value_goal,
            planner_goal_idx=planner_goal,
            target_idx=target_idx,
            rewards=rewards,
            masks=masks,
            value_next_idx=value_next_idx,
            value_discounts=value_discounts,
            value_bounds=value_bounds,
            graph_known=None if graph_distance is None else graph_distance >= 0,
        )

    def gather(self, idx: np.ndarray) -> np.ndarray:
        """Frames at ``idx``: one fancy-indexing gather (a memmap reads only those pages)."""
        return self.frames[idx]

    def sample(self, batch_size: int, ks: Sequence[int] = (1,)) -> GoalBatch:
        """A batch with s_t, s_{t+1}, g (value and planner), s_{min(t+k, g)} for each k, and the
        value target's bootstrap state (s_{t+1} unless ``value_n_step`` > 1)."""
        b = self.sample_indices(batch_size, ks)
        ks_sorted = sorted(b.target_idx)
        all_idx = np.concatenate(
            [b.idx, b.next_idx, b.value_goal_idx, b.planner_goal_idx] + [b.target_idx[k] for k in ks_sorted]
        )
        frames = self.gather(all_idx)
        parts = np.split(frames, 4 + len(ks_sorted))
        b.observations, b.next_observations, b.value_goals, b.planner_goals = parts[:4]
        b.targets = {k: parts[4 + i] for i, k in enumerate(ks_sorted)}
        # the value's bootstrap state: s_{t+1} itself, or one more gather for n-step targets
        b.value_next_observations = (
            b.next_observations if self.value_n_step == 1 else self.gather(b.value_next_idx)
        )
        if self.with_previous:
            b.previous_idx = np.maximum(b.idx - 1, self.first_of[b.idx])
            b.previous_observations = self.gather(b.previous_idx)
        if self.augment == "d4":
            self.turn_frames(b)
        return b

    def turn_frames(self, b: GoalBatch) -> None:
        """Turns every frame field of ``b`` in place by one symmetry of the square a sample, drawn here."""
        which = self.rng.integers(8, size=len(b))
        same_next = b.value_next_observations is b.next_observations  # one-step targets share s_{t+1}'s frames
        for name in ("observations", "next_observations", "value_goals", "planner_goals", "previous_observations"):
            frames = getattr(b, name)
            if frames is not None:
                setattr(b, name, dihedral_transform(frames, which))
        b.value_next_observations = (b.next_observations if same_next
                                     else dihedral_transform(b.value_next_observations, which))
        b.targets = {k: dihedral_transform(v, which) for k, v in b.targets.items()}


def passive_goal_sampler(frames, episodes: EpisodeIndex, cfg, seed: int | None,
                         with_previous: bool = False, augment: str = "none") -> GoalSampler:
    """The sampler of a run's passive data: ``cfg``'s (a RunConfig's) goal mixture, plus the frame graph and
    its random goals when ``data.frame_graph`` is on (built here, once). ``augment`` is pretraining's
    ``data.augment``; the online phase's passive batches keep the frames as recorded."""
    graph = FrameGraph.build(frames, episodes, cfg.data.frame_graph_tolerance) if cfg.data.frame_graph else None
    return GoalSampler(frames, episodes, **cfg.goal_sampler_kwargs(), seed=seed, with_previous=with_previous,
                       frame_graph=graph, random_goals=cfg.data.random_goals if graph is not None else "dataset",
                       component_goal_share=cfg.data.component_goal_share, augment=augment)
