"""Typed experiment configuration: dataclasses, strict YAML loading, ``--set key=value`` overrides.

A config is a :class:`RunConfig` with five sections (``data``, ``network``, ``agent``,
``train``, and ``online`` for the online phase). YAML files give any subset of the keys; the rest keep their defaults (paper scale,
Procgen maze, Table 6). An unknown key, a value of the wrong type or an invalid setting is a
:class:`~vision_mscp.errors.UserError` that names the file and the dotted key.

    cfg = load_config("configs/tiny_cpu.yaml", ["train.steps=200", "agent.lr=1e-3"])
    cfg = load_config("tiny_cpu")  # the same file, found by name among the packaged configs
    save_config(cfg, run_dir / "config.yaml")

The configs ship in the package (``vision_mscp/configs/``; the clone's ``configs/`` links there):
:func:`resolve_config_path` turns a name such as ``procgen_maze_cpu`` into its file.
"""

from __future__ import annotations

import dataclasses
import math
import os
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import yaml

from vision_mscp.atomic import atomic_write_text
from vision_mscp.config_files import read_yaml, resolve_config_path
from vision_mscp.errors import UserError
from vision_mscp.runtime import is_device_name


@dataclass
class DataConfig:
    """The passive dataset and the goal-relabelling sampler (docs/algorithm.md, "Goal relabelling")."""

    path: str = ""
    """Dataset directory. Empty means "not set": give it with ``--set data.path=DIR``."""
    p_current: float = 0.2
    """Value goals: probability that the goal is the current state (reward 0, mask 0)."""
    p_future: float = 0.5
    """Value goals: probability of a future state of the same episode (geometric offset, p = 1 - discount)."""
    p_random: float = 0.3
    """Value goals: probability of a uniformly random dataset state."""
    future_offset: Literal["clipped_geometric", "truncated_geometric"] = "clipped_geometric"
    """Value goals: how a future goal's offset is drawn. "clipped_geometric" (the references'): Geometric(1 - gamma),
    clipped to the episode's last frame; "truncated_geometric" (not the references'): the same law conditioned on
    landing inside the episode. With gamma 0.99 on 101-frame episodes the clipped law puts 63% of future goals on
    the last frame."""
    frame_graph: bool = False
    """Not in the paper: join the episodes at identical frames into one state graph (vision_mscp/data/frame_graph.py).
    The value's recorded-path bound (``agent.trajectory_value_bound``) then uses the shortest recorded path across
    episodes, and a goal whose frame equals the state's counts as reached. Sound where a state always renders the same
    frame (deterministic rendered worlds); a no-op where no frame repeats. Built once at start (~3 s for 50,000 frames)."""
    frame_graph_tolerance: float = 8.0
    """With ``data.frame_graph``: frames whose 4x4-average-pooled pixels differ by at most this much (0-255) each are
    one state, so lossy video (which decodes a state to slightly different bytes each time) still joins; 0: identical
    bytes only. On the maze's H.264 recordings one state's frames differ by at most 3.25, two states' by at least 31
    (benchmarks/frame_graph.py)."""
    random_goals: Literal["dataset", "component"] = "dataset"
    """Value goals: where the random ones come from. "dataset" (the references'): any frame; "component" (not the
    references', needs ``data.frame_graph``): a frame joined to the state's by recorded paths, so far pairs of one scene
    are trained as often as the scene holds them."""
    component_goal_share: float = 1.0
    """With ``random_goals: component``: the share of the random value goals drawn from the state's component; the
    rest are any frame, as "dataset" draws them. Frames of other scenes are the easiest goals to tell apart, and
    without them phi can start collapsed (every (g, s) one latent) and stay so (docs/benchmarks.md)."""
    augment: Literal["none", "d4"] = "none"
    """Pretraining only, not in the paper: "d4" turns every sample's frames (s_t, its successor and predecessor,
    both goals, the SCP targets) by one of the square's 8 symmetries (quarter turns, mirror), the same one for all
    of a sample's frames, drawn afresh each batch. Sound where distances do not change when the whole scene is
    turned, as in top-down mazes; it multiplies the layouts the networks see (docs/algorithm.md). Frames must be
    square. "none": the frames as recorded (the references')."""
    observations: str = "frames"
    """What the agent sees: "frames" (the passive pixels), or the name of a per-frame sidecar array
    such as "state" (position and velocity, recorded by data-tools collect in the MuJoCo mazes) for
    fast state-based checks of the algorithm. Only frames come from real recordings."""

    def validate(self) -> None:
        for name in ("p_current", "p_future", "p_random"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"data.{name} must be in [0, 1], got {getattr(self, name)}")
        total = self.p_current + self.p_future + self.p_random
        if not np.isclose(total, 1.0):
            raise ValueError(f"data.p_current + data.p_future + data.p_random must be 1, got {total:g}")
        if not 0.0 <= self.frame_graph_tolerance <= 255.0:
            raise ValueError(f"data.frame_graph_tolerance must be in [0, 255], got {self.frame_graph_tolerance}")
        if self.augment != "none" and self.observations != "frames":
            raise ValueError(f"data.augment={self.augment} turns frames: it needs data.observations=frames, "
                             f"got {self.observations!r}")
        if not 0.0 <= self.component_goal_share <= 1.0:
            raise ValueError(f"data.component_goal_share must be in [0, 1], got {self.component_goal_share}")
        if self.random_goals == "component" and not self.frame_graph:
            raise ValueError("data.random_goals=component draws goals from the frame graph: set data.frame_graph=true")


@dataclass
class NetworkConfig:
    """Network sizes (docs/algorithm.md, "Networks"). Frames use the IMPALA CNN, state vectors MLPs."""

    pixel_encoder: Literal["impala", "impala_small"] = "impala"
    """CNN for frames: "impala" (16, 32, 32 channels, 2 residual blocks a stack) or "impala_small" (1 block)."""
    encoder_proj_dim: int = 512
    """Width of the dense layer after the CNN flatten in the state/planner encoders (0 = raw flatten)."""
    frame_crop: int = 0
    """Frames only: keep the central c x c pixels before every CNN (0: the whole frame). For scenes whose
    border never changes: the small mazes (5..9 tiles) fill only the central 40x40 px of a 64x64 world
    view. 0 is the references' network; c > 0 is a CPU-run option."""
    frame_pool: int = 1
    """Frames only: average k x k pixel blocks before every CNN (2: 64x64 frames seen at 32x32, ~2.2x
    faster value steps here, but the maze's one-pixel walls blur). 1 is the references' network."""
    channels_last: bool = True
    """Run the CNNs in torch.channels_last memory layout (same numbers, ~1.9x faster on CPU)."""
    mlp_encoder_dims: tuple[int, ...] = ()
    """State vectors only: hidden sizes of the value-state and planner encoders (empty = raw input)."""
    value_state_dims: int = 0
    """State vectors only, not in the paper: the value, phi and the SCPs see the first N entries of each state
    (its positions: 2 on the point maze, 15 on the ant's), the policy the whole state. 0: all of it. The
    recordings' velocities tell where the recorded path goes next, and an expectile value (tau < 1) reads
    that as distance: on the point maze, V ranked pairs by geodesic distance at 0.64 with velocities and
    0.96 without them (docs/benchmarks.md). With ``online.policy_encoder=value`` the policy sees only these too."""
    goal_rep_mlp_dims: tuple[int, ...] = (512, 512, 512)
    """State vectors only: hidden sizes of the goal representation's MLP before Linear(latent_dim)."""
    latent_dim: int = 10
    """Width of the goal representation phi and of the SCPs' latent subgoals."""
    value_hidden_dims: tuple[int, ...] = (512, 512, 512)
    """Hidden sizes of each LayerNorm-MLP value head."""
    value_num_heads: int = 2
    """Number of value heads in the ensemble (the bootstrap takes the min of the target heads)."""
    scp_hidden_dims: tuple[int, ...] = (512, 512, 512)
    """Hidden sizes of the SCPs' Gaussian-mean MLPs."""
    scp_components: int = 1
    """Gaussians in each SCP's head. 1 is the paper's single Gaussian; more (not in the paper) make a mixture
    fitted by Eq. 6's weighted likelihood, which keeps apart two routes the recordings take equally often where
    one Gaussian's mean falls between them; acting takes the most probable component (docs/algorithm.md)."""
    scp_batch_norm: bool = False
    """Not in the paper: the SCPs' encoders standardise each pre-activation of their dense layers over the batch
    (Linear -> BatchNorm -> GELU -> LayerNorm; running statistics when acting). Without it a planner's CNN can grow one
    input-independent pattern that outweighs what varies with (g, s): the LayerNorm after it then divides that
    variation, and its gradient, by the pattern's size, and the planner predicts one latent everywhere
    (``slow_feature_std`` near 0; docs/benchmarks.md, "Why a planner's encoder goes constant, and batch statistics").
    The batch statistics subtract any such pattern; ``*_feature_std`` then stays near 1 by construction. With several
    processes each keeps its own running statistics, and rank 0's are saved. False is the references' network; on the demo's data, fresh
    planners with it led a walker to fewer goals than without it, so no config sets it."""
    policy_hidden_dims: tuple[int, ...] = (512, 512, 512)
    """Hidden sizes of the low-level policy MLP (online phase)."""
    log_std_min: float = -5.0
    """Lower clip of the SCPs' (and policy's) learned log-std."""
    log_std_max: float = 2.0
    """Upper clip of the SCPs' (and policy's) learned log-std."""

    def validate(self) -> None:
        if self.encoder_proj_dim < 0:
            raise ValueError(f"network.encoder_proj_dim must be >= 0, got {self.encoder_proj_dim}")
        if self.latent_dim < 1:
            raise ValueError(f"network.latent_dim must be >= 1, got {self.latent_dim}")
        if self.frame_crop < 0:
            raise ValueError(f"network.frame_crop must be >= 0, got {self.frame_crop}")
        if self.frame_pool < 1:
            raise ValueError(f"network.frame_pool must be >= 1, got {self.frame_pool}")
        if self.value_state_dims < 0:
            raise ValueError(f"network.value_state_dims must be >= 0, got {self.value_state_dims}")
        if self.value_num_heads < 1:
            raise ValueError(f"network.value_num_heads must be >= 1, got {self.value_num_heads}")
        for name in ("mlp_encoder_dims", "goal_rep_mlp_dims", "value_hidden_dims", "scp_hidden_dims",
                     "policy_hidden_dims"):
            if any(d < 1 for d in getattr(self, name)):
                raise ValueError(f"network.{name} must hold positive sizes, got {list(getattr(self, name))}")
        if self.scp_components < 1:
            raise ValueError(f"network.scp_components must be >= 1, got {self.scp_components}")
        if self.log_std_min > self.log_std_max:
            raise ValueError(f"network.log_std_min ({self.log_std_min}) must be <= network.log_std_max ({self.log_std_max})")


@dataclass
class AgentConfig:
    """Loss and optimiser settings of MSCP (paper Eqs. 5, 6, 11, 12; Table 6)."""

    discount: float = 0.99
    """gamma of the goal-reaching value (Eq. 5)."""
    expectile: float = 0.7
    """tau of the offline value's expectile loss (Eq. 5)."""
    beta: float = 1.0
    """AWR inverse temperature for the SCPs (Eq. 6) and the low-level policy (Eq. 12)."""
    fast_scp_beta: float = 0.0
    """Not in the paper (one beta for all): the fast SCP's own Eq. 6 inverse temperature, pretraining and online;
    0: ``beta``. Its advantage V(s_{t+1}, g) - V(s_t, g) is about +-1 a step, so at beta = 1 the weights of the
    right and the wrong neighbour differ by a factor of ~7 only, and the Gaussian mean can settle between them."""
    awr_max_weight: float = 100.0
    """Clip of the exponentiated advantage in every AWR weight."""
    slow_horizon: int = 3
    """h: the slow SCP predicts the latent of s_{min(t+h, g)} (the fast SCP uses k = 1)."""
    target_update_rate: float = 0.005
    """Polyak rate of the value's target network (Algorithm 3, line 8)."""
    lr: float = 3e-4
    """Adam learning rate of every network (the SCPs' too, unless ``scp_lr`` is set)."""
    scp_lr: float = 0.0
    """Adam learning rate of the slow and fast SCPs (Eq. 6), pretraining and online; 0: ``lr``, as the paper (one
    rate for every network). The SCPs regress onto phi, which moves as the value learns."""
    fast_scp_lr: float = 0.0
    """Adam learning rate of the fast SCP alone, pretraining and online; 0: the slow SCP's (``scp_lr``, else ``lr``).
    Not in the paper: on the CPU recipe the fast SCP's encoder went constant at 1e-3 while the slow SCP did best
    there (docs/benchmarks.md, "Planners held back")."""
    lr_warmup_steps: int = 0
    """Pretraining, not in the paper: every network's Adam rate rises linearly from 0 to its value over its first N
    gradient steps, the SCPs' counted from ``scp_start_step`` (0: the full rate from the first step, as the paper)."""
    scp_update_every: int = 1
    """Pretraining: the SCP losses (Eq. 6) on every k-th gradient step only, the value's (Eq. 5) on every step.
    1 is Algorithm 3; CPU configs use k > 1, as the two SCPs cost most of a step and need fewer updates."""
    scp_start_step: int = 0
    """Pretraining, not in the paper: the SCPs (Eq. 6) learn from this gradient step on, the value from the first (0:
    from the first, as Algorithm 3). Early in a run phi is nearly one vector, and so are the SCPs' targets
    phi([s_{t+k} ; s_t]); when phi spreads they jump apart, and there a planner's encoder can stop depending on (g, s)
    and not recover (``slow_feature_std`` near 0 in metrics.csv; docs/benchmarks.md, "Planners whose encoder went
    constant"). Starting the SCPs after phi has spread avoids that jump."""
    max_grad_norm: float = 0.0
    """Clip each network's gradient to this L2 norm before its optimiser step (0: no clipping, as the
    paper). The logged ``grad_norm_*`` figures are the norms before clipping."""
    scp_max_grad_norm: float = -1.0
    """The same clip for the slow and fast SCPs only (0: no clipping; negative: ``max_grad_norm``).
    The SCPs' gradients (norms of 20-150 on the CPU maze config) are larger than the value's; leaving
    them unclipped there changed the SCPs' metrics little (docs/benchmarks.md, "Pretraining quality on the CPU")."""
    graph_value_target: bool = False
    """Not in the paper (needs ``data.frame_graph`` and ``agent.trajectory_value_bound``): where the frame graph knows
    the shortest recorded path d(s, g), V(s, g) regresses onto -(1 - gamma^d) / (1 - gamma) instead of Eq. 5's
    bootstrapped target. On deterministic data that is the in-sample value Eq. 5's expectile tends to as tau -> 1,
    reached without waiting for the Polyak-delayed bootstrap to carry it across the maze."""
    graph_value_target_start_step: int = 0
    """Not in the paper: with ``graph_value_target``, Eq. 5's target (with the bound) until this gradient step, the
    graph's value from it on (0: from the first step). On 200 levels the graph's target from the first step left phi
    one vector for good (``goal_rep_std`` near 0), where Eq. 5 first spreads it."""
    trajectory_value_bound: bool = False
    """Not in the paper: Eq. 5's target becomes max(r + gamma * mask * V'(s', g), -(1 - gamma^k) / (1 - gamma)) where
    the goal lies k >= 0 frames ahead in the same episode. The recorded path reached g in k steps, so under
    deterministic dynamics V(s, g) can be no lower (optimality tightening, He et al. 2017); the bound carries
    distances along an episode at once instead of one Polyak-delayed bootstrap at a time."""
    value_init: float = 0.0
    """Not in the paper: the output bias of every value head at initialisation, so V(s, g) starts near this
    value. 0 is the references' (every goal looks one step away, and Eq. 5's bootstrap must lower far pairs one
    Polyak-delayed step at a time); -1 / (1 - gamma) starts every goal unreachable, so that the recorded path's
    bound (``trajectory_value_bound``) and the bootstrap raise V where the data shows a way."""
    next_frame_coef: float = 0.0
    """Not in the paper: weight of a self-supervised loss, added to the value's, in which a head over
    [enc_v(s_t) ; phi([s_{t+h} ; s_t])] must pick s_{t+1} (through enc_v) out of the batch's next frames and
    the frames s_t and s_{t-1} around it (``losses.next_frame_contrast_loss``). Trained by Eq. 5 alone, the
    CPU recipe's state encoder collapsed to one vector for every frame, and the first move toward a subgoal
    1-3 steps away could be read off [enc_v(s) ; phi] for 46% of pairs (chance 27%; benchmarks/direction_probe.py):
    a policy on those features cannot know where it is or which way to go. With the contrast at 1.0: 96%. On pixels HIQL lets the policy's gradient train phi for the
    same reason; passive data has no actions, but its next frames show the move. 0: off (the paper)."""
    value_n_step: int = 1
    """Value targets (Eq. 5) bootstrap from V(s_{t+n}, g) after n dataset steps of reward -1, stopping
    early at the goal's index or the episode's end. 1 is Eq. 5; n > 1 is not the paper's. On the CPU
    maze config 4-step targets learned more slowly than 1-step ones (docs/benchmarks.md, "Value-only probes")."""
    max_consecutive_nonfinite: int = 5
    """Stop with an error after this many gradient steps in a row with a NaN/Inf loss or gradient."""
    fast_coef: float = 3.0
    """C_f: weight of the fast-SCP advantage in the policy's AWR weight (Eq. 12; online phase)."""
    online_expectile: float = 0.5
    """Expectile of the value loss on online batches during fine-tuning (the offline half keeps ``expectile``)."""
    exploration_temperature: float = 1.0
    """Std scale of the slow SCP's and the policy's samples when acting online."""

    def scp_beta(self, planner: str) -> float:
        """Eq. 6's inverse temperature of the "slow" or the "fast" SCP."""
        return self.fast_scp_beta if planner == "fast" and self.fast_scp_beta > 0 else self.beta

    def validate(self) -> None:
        if not 0.0 <= self.discount < 1.0:
            raise ValueError(f"agent.discount must be in [0, 1), got {self.discount}")
        for name in ("expectile", "online_expectile"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ValueError(f"agent.{name} must be in (0, 1), got {getattr(self, name)}")
        if self.slow_horizon < 1:
            raise ValueError(f"agent.slow_horizon must be >= 1, got {self.slow_horizon}")
        if not 0.0 < self.target_update_rate <= 1.0:
            raise ValueError(f"agent.target_update_rate must be in (0, 1], got {self.target_update_rate}")
        if self.lr <= 0.0:
            raise ValueError(f"agent.lr must be > 0, got {self.lr}")
        if self.lr_warmup_steps < 0:
            raise ValueError(f"agent.lr_warmup_steps must be >= 0 (0: no warm-up), got {self.lr_warmup_steps}")
        if self.fast_scp_beta < 0.0:
            raise ValueError(f"agent.fast_scp_beta must be >= 0 (0: agent.beta), got {self.fast_scp_beta}")
        if self.scp_lr < 0.0:
            raise ValueError(f"agent.scp_lr must be >= 0 (0: agent.lr), got {self.scp_lr}")
        if self.fast_scp_lr < 0.0:
            raise ValueError(f"agent.fast_scp_lr must be >= 0 (0: the slow SCP's rate), got {self.fast_scp_lr}")
        if self.awr_max_weight <= 0.0:
            raise ValueError(f"agent.awr_max_weight must be > 0, got {self.awr_max_weight}")
        if self.scp_update_every < 1:
            raise ValueError(f"agent.scp_update_every must be >= 1, got {self.scp_update_every}")
        if self.scp_start_step < 0:
            raise ValueError(f"agent.scp_start_step must be >= 0 (0: from the first step), got {self.scp_start_step}")
        if self.graph_value_target_start_step < 0:
            raise ValueError("agent.graph_value_target_start_step must be >= 0 (0: from the first step), "
                             f"got {self.graph_value_target_start_step}")
        if self.max_grad_norm < 0:
            raise ValueError(f"agent.max_grad_norm must be >= 0, got {self.max_grad_norm}")
        if self.value_n_step < 1:
            raise ValueError(f"agent.value_n_step must be >= 1, got {self.value_n_step}")
        if self.max_consecutive_nonfinite < 1:
            raise ValueError(f"agent.max_consecutive_nonfinite must be >= 1, got {self.max_consecutive_nonfinite}")
        if self.exploration_temperature < 0.0:
            raise ValueError(f"agent.exploration_temperature must be >= 0, got {self.exploration_temperature}")


@dataclass
class TrainConfig:
    """The pretraining loop's schedule and runtime."""

    steps: int = 500_000
    """Number of pretraining gradient steps (Appendix C.1: 500K on Procgen maze)."""
    batch_size: int = 256
    """Batch size (the reference code uses 256 on Procgen)."""
    seed: int = 0
    """Seed of the network initialisation, the sampler and torch/numpy/random."""
    device: str = "auto"
    """"auto" (cuda if available, else cpu), "cpu", "cuda", "cuda:N" or "mps" (an Apple GPU; never chosen by auto)."""
    amp: bool = True
    """bf16 autocast of the forward passes on GPU (ignored on CPU)."""
    cpu_bf16: bool = False
    """bf16 autocast on CPU as well, where the CPU has native bf16 (AVX512-BF16/AMX): about 1.6x faster
    IMPALA forward+backward on the Zen 4 machines of this project; ignored on CPUs without it."""
    compile: bool = False
    """torch.compile the networks (first steps are slow while it compiles)."""
    threads: int = 0
    """torch's CPU threads (0: torch's default, one a core or ``OMP_NUM_THREADS``). Small networks at small batches
    can run faster on one thread than on two: the CPU recipes set 1 (benchmarks/bench_threads.py)."""
    log_every: int = 1000
    """Write training metrics every this many steps."""
    checkpoint_every: int = 50_000
    """Save a checkpoint every this many steps (and at the end)."""

    def validate(self) -> None:
        for name in ("steps", "batch_size", "log_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name} must be >= 1, got {getattr(self, name)}")
        if self.seed < 0:
            raise ValueError(f"train.seed must be >= 0, got {self.seed}")
        if self.threads < 0:
            raise ValueError(f"train.threads must be >= 0 (0: torch's default), got {self.threads}")
        if not is_device_name(self.device):
            raise ValueError(f"train.device must be auto, cpu, cuda, cuda:N or mps, got {self.device!r}")


@dataclass
class OnlineConfig:
    """The online phase (paper Algorithm 2; Table 6): environment, replay, update schedule, evaluation.

    Env steps count transitions summed over the workers; one *round* is one step of every worker
    (``num_envs`` env steps). Schedules (``eval_every``, ``checkpoint_every``, ``log_every``) are in env steps.
    """

    method: str = "mscp"
    """Method preset, a key of ``vision_mscp.agents.presets.PRESETS`` (validate checks it): mscp (full), hiql
    (C_f = 0), mscp_no_Al (no A_l), mscp_no_slow (final-goal policy, fast guidance only), gcivl (final-goal
    policy, value guidance only; not in the paper), mscp_no_scp_tuning, oracle_hiql (offline, true actions),
    online_only (no pretraining, no offline data)."""
    env_id: str = "vision_mscp/ProcgenMaze-v0"
    """Gymnasium id of the environment (the Procgen maze or a vision_mscp MuJoCo maze)."""
    num_levels: int = 500
    """Maze only: number of training levels (seeds start_level .. start_level + N - 1; 0 = unlimited)."""
    start_level: int = 0
    """Maze only: first training level seed (held-out test levels start at 1,000,000)."""
    distribution_mode: Literal["easy", "hard", "small"] = "easy"
    """Maze only: level distribution; must match the dataset's ("small" for the CPU configs)."""
    action_space_kind: Literal["procgen15", "compact5"] = "procgen15"
    """Maze only: action set (data-tools collect records procgen15 actions, which oracle_hiql reads)."""
    goal_mode: Literal["dead_end_far", "random"] = "dead_end_far"
    """Maze only: goals of the training rollouts (evaluation always uses dead_end_far, the references' protocol)."""
    frame_size: int = 0
    """Side of the env's frames; 0 = the pretrained model's (or the dataset's) observation size, else 64."""
    max_episode_steps: int = 500
    """Time limit of an episode, training and evaluation (500 as Procgen); 0 = the env id's default (MuJoCo)."""
    num_envs: int = 8
    """Rollout workers (Table 6: 8); the maze uses one batched NumPy vector env."""
    vector_env: Literal["auto", "sync", "async"] = "auto"
    """MuJoCo only: gymnasium SyncVectorEnv or AsyncVectorEnv (auto: sync for state, async for pixels)."""
    env_steps: int = 3_000_000
    """Total online env steps over all workers (Table 6: 3M)."""
    replay_capacity: int = 300_000
    """Replay buffer size in frames (Table 6: 300K); whole oldest episodes are evicted first."""
    update_ratio: float = 2.0
    """Gradient steps per round of num_envs env steps (Table 6: 2); fractions accumulate (0.5 = every other round)."""
    warmup_steps: int = 500
    """Uniform random actions for this many steps per worker before the policy acts (no updates before)."""
    batch_size: int = 256
    """Size of each of the two batches of a gradient step: online (replay) and offline (dataset)."""
    update: Literal["full", "latent"] = "full"
    """What a gradient step trains. "full": Algorithm 2, V, both SCPs, V_f and pi_l on online + offline batches of
    frames (~1,000 CNN passes a step). "latent" (not the paper's; a CPU mode): V, phi and the SCPs stay frozen at
    their pretrained values, each finished episode's inputs of Eqs. 11-12 are computed once (the value's state
    features, the hindsight subgoal phi([s_{min(t+h, j)} ; s_t]), A_l, and r_f toward a goal s_j of the transition's
    future or the episode's last frame: latent_goals), and every step trains only pi_l and V_f, two small MLPs, on
    batches of those cached rows. Needs policy_goal_rep_grad=false, and policy_encoder=value on pixels
    (policy_encoder=own caches each state vector, so pi_l keeps the whole state); online_only and oracle_hiql need
    "full"."""
    latent_goals: int = 0
    """online.update=latent: goals a transition is cached with. 0: one row, toward the episode's last frame. K >= 1: K
    rows, each toward a frame drawn uniformly from the transition's future in its episode (the paper's goal for a
    replayed transition, drawn once here instead of at every step), with the subgoal s_{min(t+h, j)} of that goal j
    (the goal itself for the final-goal presets). The latent replay then holds replay_capacity transitions of K rows
    each. The full update ignores it: it draws its goals at every step."""
    passive_actions: Literal["none", "inverse_dynamics"] = "none"
    """online.update=latent: what pi_l learns from the passive dataset. "none": nothing (the paper: pi_l trains on
    online transitions only, since the recordings have no actions). "inverse_dynamics" (not in the paper): an
    inverse-dynamics model q(a | s_t, s_{t+1}), pi_l's head form on a fresh encoder of the change s_{t+1} - s_t (frames:
    a CNN pooled over positions; states: the MLP encoder over [s_{t+1} - s_t ; s_t]), fits the online transitions'
    actions by maximum likelihood (one step a round on the moving ones of inverse_dynamics_batch transitions). The
    passive dataset's transitions that change the observation (a pixel by more than data.frame_graph_tolerance) are cached
    once as latent rows (passive_goals goals each) and labelled with q's mode every passive_relabel_every env steps,
    the first time once q has trained that many env steps' rounds; from then on every gradient step adds batch_size
    of those rows to V_f's and pi_l's losses (Eqs. 11-12). A transition that changes nothing shows no action."""
    passive_goals: int = 2
    """passive_actions=inverse_dynamics: goals each passive transition is cached with, drawn uniformly from its future
    in its episode (as latent_goals for the online rows; 0: one row toward the episode's last frame)."""
    passive_relabel_every: int = 1000
    """passive_actions=inverse_dynamics: env steps between two labellings of the passive transitions by q."""
    inverse_dynamics_batch: int = 128
    """passive_actions=inverse_dynamics: online transitions in each of q's gradient steps (one a round)."""
    inverse_dynamics_capacity: int = 20_000
    """passive_actions=inverse_dynamics: the latest online transitions kept as frame pairs for q to train on (saved
    with the replays); 20,000 pairs of 30x30 frames take 108 MB."""
    max_seconds: float = 0.0
    """Stop collecting and updating after this much wall-clock time (then evaluate and save as at the end); 0: no
    limit. Gives methods the same time budget rather than the same step count."""
    fast_value_warm_start: bool = True
    """Start V_f's output at the first batch's mean r_f instead of 0 (our choice; the paper only says V_f is
    freshly initialised): a cold V_f makes every first Eq. 12 weight about exp(C_f * r_f), e^-6 here."""
    fast_value_offline: bool = True
    """online.update=full: V_f (Eq. 11) regresses r_f on the offline batch as well as the online one, as the references
    do (r_f needs no actions); false: the online batch only."""
    tune_value: bool = True
    """Fine-tune V online (Algorithm 2, line 10): expectile online_expectile on replay, expectile offline. Off with
    policy_goal_rep_grad on, phi moves under a frozen V (a warning says so; on the CPU maze V's test Spearman fell
    from 0.96 to 0.14)."""
    tune_scps: bool = True
    """Fine-tune both SCPs online (Algorithm 2, lines 14-16; Table 6: true on Procgen, needed on pixels)."""
    policy_subgoal: Literal["hindsight", "planner"] = "hindsight"
    """Training subgoal w of pi_l and A_l: "hindsight" = phi([s_{t+h} ; s_t]) of the replayed trajectory (Eq. 12,
    as HIQL), "planner" = the slow SCP's latent for (s_t, g). Acting always uses the slow SCP."""
    policy_encoder: Literal["own", "value"] = "own"
    """pi_l's state features: "own" = a fresh encoder trained by Eq. 12 alone (the references: one encoder per
    role), "value" = the value's (pretrained) state encoder enc_v(s), gradient stopped, so pi_l is an MLP over
    [enc_v(s) ; w]. "value" is our CPU-scale choice: a fresh pixel encoder needs far more steps than a CPU run has."""
    policy_goal_rep_grad: bool = False
    """Let pi_l's gradient flow into the goal representation phi of its input w = phi([s_{t+h} ; s_t]) (HIQL's
    policy_train_rep, used on pixels; the MSCP paper trains phi by the value loss alone). Steps phi even when
    tune_value is false."""
    eval_every: int = 100_000
    """Evaluate every this many env steps (a learning-curve point; 0 = only at the end)."""
    eval_episodes: int = 50
    """Evaluation episodes per split (the references: 50 on training levels and 50 on held-out ones)."""
    eval_random_action_prob: float = 0.05
    """Evaluation: probability of a random action instead of the greedy one (references: 5%)."""
    random_actions: Literal["moving", "all"] = "moving"
    """Maze only: what the warm-up's random actions and evaluation's random moves are drawn from. "moving": the four
    directions, each w.p. 1/4 (the references' evaluation); "all": uniform over the action space, where 7 of
    Procgen's 15 actions do nothing and left and right have 3 each."""
    greedy_revisit_temperature: float = 0.0
    """Greedy acting (evaluation): where the episode comes back to a frame it already stood on, pi_l's action is
    sampled at this temperature instead of taken as its mode (the slow SCP keeps its mean). 0: always the mode, as the
    paper. Under deterministic dynamics a deterministic policy that returns to a state repeats that loop until a
    random move breaks it. Frames are compared byte for byte; continuous states (the MuJoCo mazes') count as revisited
    while the robot stands still, pressed against a wall (vision_mscp/training/evaluate.py: RevisitGreedy)."""
    eval_num_envs: int = 50
    """Evaluation episodes run side by side (a batch of the policy's forward pass)."""
    eval_goals: Literal["tasks", "random"] = "tasks"
    """MuJoCo only: evaluate on the fixed tasks 1..5 (round-robin) or on random start/goal cells."""
    eval_seed: int = 0
    """Seed of the evaluation tasks and random moves (the same tasks at every evaluation and for every method)."""
    log_every: int = 10_000
    """Write training metrics every this many env steps."""
    checkpoint_every: int = 100_000
    """Checkpoint (networks, optimisers, RNGs, env state, replay) every this many env steps."""
    save_replay: bool = True
    """Save the replay buffer with each checkpoint for an exact resume (False: resume refills it)."""

    def validate(self) -> None:
        for name in ("num_envs", "env_steps", "replay_capacity", "batch_size", "eval_episodes", "eval_num_envs",
                     "log_every", "checkpoint_every", "passive_relabel_every", "inverse_dynamics_batch",
                     "inverse_dynamics_capacity"):
            if getattr(self, name) < 1:
                raise ValueError(f"online.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("num_levels", "start_level", "frame_size", "max_episode_steps", "warmup_steps", "eval_every",
                     "eval_seed", "latent_goals", "passive_goals"):
            if getattr(self, name) < 0:
                raise ValueError(f"online.{name} must be >= 0, got {getattr(self, name)}")
        if self.update_ratio < 0.0:
            raise ValueError(f"online.update_ratio must be >= 0, got {self.update_ratio}")
        if self.max_seconds < 0.0:
            raise ValueError(f"online.max_seconds must be >= 0, got {self.max_seconds}")
        from vision_mscp.agents.presets import method_spec, update_mode  # agents import this module

        latent = update_mode(method_spec(self.method), self.update) == "latent"  # a preset may force the full update
        if self.passive_actions != "none" and not latent:
            raise ValueError(f"online.passive_actions={self.passive_actions} labels cached passive rows: it needs "
                             "online.update=latent (and a method that runs it)")
        if latent and self.policy_goal_rep_grad:
            raise ValueError("online.update=latent keeps phi frozen: set online.policy_goal_rep_grad=false")
        if self.greedy_revisit_temperature < 0.0:
            raise ValueError(f"online.greedy_revisit_temperature must be >= 0, got {self.greedy_revisit_temperature}")
        if not 0.0 <= self.eval_random_action_prob <= 1.0:
            raise ValueError(f"online.eval_random_action_prob must be in [0, 1], got {self.eval_random_action_prob}")
        if self.passive_actions != "none" and self.inverse_dynamics_capacity < self.max_episode_steps:
            raise ValueError(f"online.inverse_dynamics_capacity ({self.inverse_dynamics_capacity}) must hold one whole "
                             f"episode (online.max_episode_steps = {self.max_episode_steps} transitions)")
        if self.max_episode_steps and self.replay_capacity < self.max_episode_steps + 1:
            raise ValueError(
                f"online.replay_capacity ({self.replay_capacity}) must hold one whole episode "
                f"(online.max_episode_steps + 1 = {self.max_episode_steps + 1} frames)"
            )


@dataclass
class RunConfig:
    """The whole configuration of an MSCP run: pretraining (data, network, agent, train) and the online phase (online)."""

    data: DataConfig = field(default_factory=DataConfig)
    """The passive dataset and its goal sampling."""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """Network architecture."""
    agent: AgentConfig = field(default_factory=AgentConfig)
    """Losses and optimiser."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """Loop schedule and runtime."""
    online: OnlineConfig = field(default_factory=OnlineConfig)
    """The online phase (vision-mscp online); pretraining ignores it."""

    def validate(self) -> None:
        """Raise ValueError naming the dotted key of the first invalid setting."""
        for f in dataclasses.fields(self):
            getattr(self, f.name).validate()
        if self.agent.graph_value_target and not (self.data.frame_graph and self.agent.trajectory_value_bound):
            raise ValueError("agent.graph_value_target regresses V onto the frame graph's distances: "
                             "set data.frame_graph=true and agent.trajectory_value_bound=true")

    def goal_sampler_kwargs(self) -> dict[str, Any]:
        """The goal-relabelling settings of ``GoalSampler`` and ``ReplayBuffer`` (all but the seed)."""
        d, a = self.data, self.agent
        return dict(gamma=a.discount, p_current=d.p_current, p_future=d.p_future, p_random=d.p_random,
                    value_n_step=a.value_n_step, future_offset=d.future_offset)


# ----------------------------------------------------------------------------- parsing



def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _describe(tp: Any) -> str:
    if typing.get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(c) for c in typing.get_args(tp))
    if typing.get_origin(tp) is tuple:
        return f"a list of {_describe(typing.get_args(tp)[0])}"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(tp, str(tp))


def _coerce(value: Any, tp: Any, key: str, source: str) -> Any:
    """Convert a YAML (or --set) value to the field type ``tp``, or raise UserError naming ``key``."""

    def bad() -> UserError:
        return UserError(f"{source}: {key} must be {_describe(tp)}, got {value!r}; fix the value")

    origin = typing.get_origin(tp)
    if origin is Literal:
        if isinstance(value, str) and value in typing.get_args(tp):
            return value
        raise bad()
    if origin is tuple:
        elem_tp = typing.get_args(tp)[0]
        if isinstance(value, str):  # "--set x=512,512" or "" for the empty list
            value = [v.strip() for v in value.split(",")] if value.strip() else []
            value = [yaml.safe_load(v) for v in value]
        if not isinstance(value, (list, tuple)):
            raise bad()
        return tuple(_coerce(v, elem_tp, f"{key}[{i}]", source) for i, v in enumerate(value))
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise bad()
    if tp is int:
        if isinstance(value, bool):
            raise bad()
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                f = float(value.replace("_", ""))
            except ValueError:
                raise bad() from None
            if f.is_integer():
                return int(f)
        raise bad()
    if tp is float:
        if isinstance(value, bool):
            raise bad()
        if isinstance(value, (int, float)):
            number = float(value)
        elif isinstance(value, str):  # PyYAML reads "3e-4" (no dot) as a string
            try:
                number = float(value)
            except ValueError:
                raise bad() from None
        else:
            raise bad()
        if not math.isfinite(number):  # no key takes NaN or an infinity; torch would fail later, mid-run
            raise UserError(f"{source}: {key} must be a finite number, got {value!r}; fix the value")
        return number
    if tp is str:
        if isinstance(value, str):
            return value
        raise bad()
    raise TypeError(f"unsupported config field type {tp!r} for {key}")  # a bug in this module


def _build(cls: type, data: Any, prefix: str, source: str) -> Any:
    """Instantiate dataclass ``cls`` from a mapping, rejecting unknown keys by their dotted name."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        where = prefix.rstrip(".") or "the top level"
        raise UserError(f"{source}: {where} must be a mapping of keys to values, got {data!r}; fix the file")
    types = _field_types(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if key not in types:
            raise UserError(
                f"{source}: unknown key {dotted!r} (known keys{' in ' + prefix.rstrip('.') if prefix else ''}: "
                f"{', '.join(names)}); remove or rename it"
            )
        tp = types[key]
        if dataclasses.is_dataclass(tp):
            kwargs[key] = _build(tp, value, f"{dotted}.", source)
        else:
            kwargs[key] = _coerce(value, tp, dotted, source)
    return cls(**kwargs)


def _lookup_type(dotted: str, source: str) -> Any:
    """The field type at ``dotted`` (e.g. "agent.lr"), or UserError naming the unknown part."""
    cls: Any = RunConfig
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        types = _field_types(cls) if dataclasses.is_dataclass(cls) else {}
        so_far = ".".join(parts[: i + 1])
        if part not in types:
            known = ", ".join(f.name for f in dataclasses.fields(cls)) if dataclasses.is_dataclass(cls) else ""
            raise UserError(f"{source}: unknown key {so_far!r}" + (f" (known here: {known})" if known else "")
                            + "; check the spelling")
        cls = types[part]
    if dataclasses.is_dataclass(cls):
        keys = ", ".join(f.name for f in dataclasses.fields(cls))
        raise UserError(f"{source}: {dotted!r} is a section, not a key; set one of its keys ({keys})")
    return cls


def parse_override(item: str) -> tuple[str, Any]:
    """Parse one ``key=value`` override into (dotted key, typed value)."""
    source = f"--set {item}"
    if "=" not in item:
        raise UserError(f"{source}: expected key=value (e.g. --set agent.lr=1e-4)")
    key, raw = item.split("=", 1)
    key = key.strip()
    tp = _lookup_type(key, source)
    if tp is str or typing.get_origin(tp) is Literal:
        value: Any = raw  # keep strings verbatim (no YAML guessing of "123" or "null")
    elif typing.get_origin(tp) is tuple and not raw.strip().startswith("["):
        value = raw
    else:
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError:
            value = raw
    return key, _coerce(value, tp, key, source)


def config_from_dict(data: Any, overrides: list[str] | tuple[str, ...] = (), source: str = "config") -> RunConfig:
    """Build and validate a :class:`RunConfig` from a nested mapping plus ``key=value`` overrides."""
    cfg = _build(RunConfig, data, "", source)
    for item in overrides:
        key, value = parse_override(item)
        section, _, name = key.rpartition(".")
        obj: Any = cfg
        for part in section.split(".") if section else []:
            obj = getattr(obj, part)
        setattr(obj, name, value)
    try:
        cfg.validate()
    except ValueError as e:
        raise UserError(f"{source}: {e}; fix the value") from None
    return cfg


def deep_merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``top`` on top, section by section (nested dicts merge, anything else is replaced)."""
    out = dict(base)
    for k, v in top.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(path: str | os.PathLike | None, overrides: list[str] | tuple[str, ...] = ()) -> RunConfig:
    """Load a YAML config (None = all defaults), apply ``--set key=value`` overrides, validate.

    Raises UserError for a missing or malformed file, an unknown key (named with its dotted
    path, e.g. ``network.encodr``), a value of the wrong type, or an invalid setting.
    """
    if path is None:
        return config_from_dict({}, overrides, source="defaults")
    path = resolve_config_path(path)
    return config_from_dict(read_yaml(path), overrides, source=str(path))


def config_to_dict(cfg: RunConfig) -> dict[str, Any]:
    """A plain nested dict (tuples as lists), ready for YAML or JSON."""

    def plain(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v

    return plain(dataclasses.asdict(cfg))


def save_config(cfg: RunConfig, path: str | os.PathLike) -> None:
    """Write ``cfg`` as YAML to ``path`` atomically (every key, so the run dir records all settings)."""
    text = "# vision-mscp config (every key, as used by the run)\n" + yaml.safe_dump(
        config_to_dict(cfg), sort_keys=False, default_flow_style=None
    )
    atomic_write_text(path, text)
