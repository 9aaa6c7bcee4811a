"""The MSCP agent's networks and its passive pretraining step (paper Algorithm 3; Eqs. 5 and 6).

A CleanRL-style loop drives it::

    agent = MSCPAgent.from_config(cfg, obs_shape=dataset.frame_shape)
    for step in range(cfg.train.steps):
        batch = sampler.sample(cfg.train.batch_size, ks=agent.target_offsets)
        metrics = agent.pretrain_update(batch)          # one gradient step of V and both SCPs
    torch.save({"agent": agent.state_dict(), "optim": agent.optimizer_state_dict()}, path)

Roles and their encoders (separate, as in the references; docs/algorithm.md, "Networks"):

* value: a state encoder enc_v(s) and the goal representation phi([g ; s]) (its own encoder of
  the 6-channel concatenation, then Linear(d), length sqrt(d)); two LayerNorm-MLP heads over
  [enc_v(s) ; phi([g ; s])]; a Polyak-averaged target copy of all of it;
* slow SCP (k = h) and fast SCP (k = 1): each its own encoder of [g ; s] and a diagonal-Gaussian
  head over the latent; the regression target is phi([s_{t+k} ; s_t]) with gradient stopped.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from vision_mscp.agents.guard import (  # noqa: F401 (NonFiniteLossError re-exported)
    SCP_GROUPS,
    GuardedOptimizers,
    NonFiniteLossError,
    make_adam,
)
from vision_mscp.agents.losses import next_frame_contrast_loss, polyak_update, scp_awr_loss, value_loss
from vision_mscp.config import AgentConfig, NetworkConfig, RunConfig
from vision_mscp.errors import UserError
from vision_mscp.nets.encoders import frames_to_input, make_encoder
from vision_mscp.nets.heads import (
    MLP,
    GaussianSCP,
    GoalConditionedValue,
    GoalRepresentation,
    MixtureSCP,
    ValueEnsemble,
    length_normalize,
    mixture_component,
)
from vision_mscp.runtime import cpu_has_native_bf16, resolve_device


class Planner(nn.Module):
    """A k-step state-centric planner pi^(k)(latent | s, g): encoder of [g ; s], then a Gaussian head
    (:class:`GaussianSCP`, the paper's) or a mixture of Gaussians (:class:`MixtureSCP`, ``network.scp_components``)."""

    def __init__(self, encoder: nn.Module, head: GaussianSCP | MixtureSCP):
        super().__init__()
        self.encoder = encoder
        self.head = head

    def forward(self, goal_and_state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean (B, d), clipped log_std (d,)) of the latent subgoal: a mixture's most probable component."""
        return self.head(self.encoder(goal_and_state))

    def sample(self, goal_and_state: torch.Tensor, temperature: float = 0.0) -> torch.Tensor:
        """A latent subgoal (B, d), float32, not re-normalised: :meth:`forward`'s mean at temperature 0, else a draw
        (the head's :meth:`~vision_mscp.nets.heads.GaussianSCP.sample`)."""
        return self.head.sample(self.encoder(goal_and_state), temperature)

    def awr_loss(self, goal_and_state: torch.Tensor, target: torch.Tensor, advantage: torch.Tensor, beta: float,
                 max_weight: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Eq. 6's loss on this planner, with its likelihood (the Gaussian's, or the mixture's):
        (loss, AWR weights (B,), the acting mean (B, d), log_std (d,), feature spread ()), float32.

        The feature spread is the encoder's per-dimension std over the batch, averaged (no gradient): near 0 when
        the encoder gives every (g, s) the same features, and the planner's mean then no longer depends on them."""
        features = self.encoder(goal_and_state)
        means, log_std, logits = self.head.components(features)
        means, log_std, logits = means.float(), log_std.float(), logits.float()
        if means.shape[1] == 1:  # the paper's Gaussian
            loss, weights = scp_awr_loss(means[:, 0], log_std, target, advantage, beta, max_weight)
        else:
            loss, weights = scp_awr_loss(means, log_std, target, advantage, beta, max_weight, logits=logits)
        spread = features.detach().float().std(dim=0).mean()
        return loss, weights, mixture_component(means, logits), log_std, spread


@dataclass
class TorchBatch:
    """A goal-relabelled batch on the agent's device (observations keep their raw dtype)."""

    observations: torch.Tensor
    next_observations: torch.Tensor
    value_goals: torch.Tensor
    rewards: torch.Tensor
    masks: torch.Tensor
    planner_goals: torch.Tensor
    targets: dict[int, torch.Tensor]
    value_discounts: torch.Tensor
    """(B,) discount of the value target's bootstrap: gamma, or gamma^m for n-step targets."""
    value_next_observations: torch.Tensor | None = None
    """The value target's bootstrap state (None: ``next_observations``, the one-step target's)."""
    value_bounds: torch.Tensor | None = None
    """(B,) the recorded path's lower bounds of V(s_t, g) (the sampler's ``value_bounds``), or None."""
    graph_known: torch.Tensor | None = None
    """(B,) bool: where ``value_bounds`` is the frame graph's shortest recorded path (the sampler's), or None."""
    previous_observations: torch.Tensor | None = None
    """s_{t-1} (s_t at an episode's start), for ``agent.next_frame_coef``; None when not sampled."""

    def __post_init__(self) -> None:
        if self.value_next_observations is None:
            self.value_next_observations = self.next_observations

    def __len__(self) -> int:
        return self.observations.shape[0]


def gradient_norm(params: Sequence[nn.Parameter]) -> torch.Tensor:
    """L2 norm of all gradients of ``params`` (0 when none has a gradient)."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(())
    return torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))


class MSCPAgent(GuardedOptimizers, nn.Module):
    """MSCP's value, goal representation and two SCPs, with the pretraining update.

    Args:
        obs_shape: one observation's shape: (H, W, C) uint8 frames or (D,) float state vectors.
        network, agent: the config sections (defaults: paper scale, Procgen maze).
        device: where the networks live.
        amp: bf16 autocast of the forward passes when ``device`` is CUDA (ignored on CPU).
        cpu_bf16: bf16 autocast on the CPU too, where it has native bf16 instructions
            (:func:`cpu_has_native_bf16`); ignored elsewhere.
        compile: ``torch.compile`` every network in place (state_dict keys are unchanged).
        seed: seed of the network initialisation (global RNG state is left untouched).

    Attributes:
        value_net, target_value_net, slow_scp, fast_scp: the networks.
        optimizers: {"value", "slow_scp", "fast_scp"} -> Adam, for checkpointing.
        target_offsets: the k's a batch's ``targets`` must hold: (1, h).
        grad_sync: optional callable run on the trainable parameters after backward and before
            the finiteness check and the step; a data-parallel trainer sets it to all-reduce the
            gradients (every rank then sees the same gradients and skips the same steps).
        nonfinite_streak: consecutive skipped steps so far; num_updates: applied steps.
    """

    def __init__(
        self,
        obs_shape: Sequence[int],
        network: NetworkConfig | None = None,
        agent: AgentConfig | None = None,
        *,
        device: str | torch.device = "cpu",
        amp: bool = False,
        cpu_bf16: bool = False,
        compile: bool = False,
        seed: int | None = None,
    ):
        super().__init__()
        self.net_cfg = network if network is not None else NetworkConfig()
        self.cfg = agent if agent is not None else AgentConfig()
        self.obs_shape = tuple(int(d) for d in obs_shape)
        if len(self.obs_shape) not in (1, 3):
            raise UserError(f"observations: shape {self.obs_shape} is neither (H, W, C) frames nor (D,) vectors")
        self.pixels = len(self.obs_shape) == 3
        keep = self.net_cfg.value_state_dims
        if keep and (self.pixels or keep > self.obs_shape[0]):
            what = "frames" if self.pixels else f"states of {self.obs_shape[0]} entries"
            raise UserError(f"network.value_state_dims {keep}: the observations are {what}; it keeps the first N "
                            "entries of a state vector, so give N at most the state's size, or 0")
        self.device = torch.device(device)
        self.use_amp = bool(amp) and self.device.type == "cuda"
        self.use_cpu_bf16 = bool(cpu_bf16) and self.device.type == "cpu" and cpu_has_native_bf16()
        self.channels_last = self.pixels and self.net_cfg.channels_last
        self.target_offsets: tuple[int, ...] = tuple(sorted({1, self.cfg.slow_horizon}))
        self.grad_sync: Callable[[list[nn.Parameter]], None] | None = None
        self.nonfinite_streak = 0
        self.num_updates = 0

        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed)
            self.value_net = self._build_value()
            self.slow_scp = self._build_planner()
            self.fast_scp = self._build_planner()
            # agent.next_frame_coef: the contrast's query head over [enc_v(s_t) ; phi([s_{t+h} ; s_t])]
            self.next_frame_head: nn.Module | None = None
            if self.cfg.next_frame_coef > 0:
                enc_dim = self.value_net.state_encoder.out_dim
                self.next_frame_head = MLP(enc_dim + self.net_cfg.latent_dim, (enc_dim,), enc_dim)
        self.target_value_net = copy.deepcopy(self.value_net).requires_grad_(False)
        self.to(self.device)
        if self.channels_last:
            self.to(memory_format=torch.channels_last)
        if compile:
            for m in (self.value_net, self.target_value_net, self.slow_scp, self.fast_scp):
                m.compile()

        self.param_groups: dict[str, list[nn.Parameter]] = {
            "value": [*self.value_net.parameters(),
                      *(self.next_frame_head.parameters() if self.next_frame_head is not None else ())],
            "slow_scp": list(self.slow_scp.parameters()),
            "fast_scp": list(self.fast_scp.parameters()),
        }
        self.optimizers: dict[str, torch.optim.Optimizer] = {
            name: make_adam(params, self.learning_rate(name)) for name, params in self.param_groups.items()
        }

    def learning_rate(self, group: str) -> float:
        """Adam's rate for a parameter group: ``agent.fast_scp_lr`` for the fast SCP and ``agent.scp_lr`` for
        both SCPs where they are set, else ``agent.lr``."""
        if group == "fast_scp" and self.cfg.fast_scp_lr > 0:
            return self.cfg.fast_scp_lr
        return self.cfg.scp_lr if group in SCP_GROUPS and self.cfg.scp_lr > 0 else self.cfg.lr

    def warmup_factor(self, group: str) -> float:
        """The share of its rate a parameter group steps at in pretraining update ``num_updates``: it rises
        linearly over ``agent.lr_warmup_steps`` steps counted from the group's first update, which for the
        SCPs is ``agent.scp_start_step``, so planners held back still start gently (1.0 without a warm-up)."""
        if not self.cfg.lr_warmup_steps:
            return 1.0
        first = self.cfg.scp_start_step if group in SCP_GROUPS else 0
        return min(1.0, max(self.num_updates - first + 1, 1) / self.cfg.lr_warmup_steps)

    @classmethod
    def from_config(
        cls, cfg: RunConfig, obs_shape: Sequence[int], device: str | torch.device | None = None
    ) -> MSCPAgent:
        """Build from a whole config: device (``train.device`` unless given), amp, compile, seed."""
        dev = resolve_device(cfg.train.device) if device is None else torch.device(device)
        return cls(
            obs_shape, cfg.network, cfg.agent, device=dev, amp=cfg.train.amp, cpu_bf16=cfg.train.cpu_bf16,
            compile=cfg.train.compile,
            seed=cfg.train.seed,
        )

    # ------------------------------------------------------------------ construction

    def role_encoder(self, num_inputs: int, proj_dim: int, mlp_dims: Sequence[int], full_state: bool = False,
                     batch_norm: bool = False) -> nn.Module:
        """A fresh encoder of ``num_inputs`` observations concatenated, as this agent's roles have (the network
        config's CNN or MLP, crop and pool). On state vectors the value's, phi's and the planners' encoders
        see the first ``network.value_state_dims`` entries of each state; ``full_state`` (the policy's) all of them."""
        n = self.net_cfg
        return make_encoder(
            self.obs_shape, num_inputs=num_inputs, pixel_encoder=n.pixel_encoder, proj_dim=proj_dim,
            mlp_dims=mlp_dims, input_pool=n.frame_pool, input_crop=n.frame_crop,
            state_keep_dims=0 if full_state else n.value_state_dims, batch_norm=batch_norm,
        )

    def _build_value(self) -> GoalConditionedValue:
        n = self.net_cfg
        state_enc = self.role_encoder(1, n.encoder_proj_dim, n.mlp_encoder_dims)
        # phi: the CNN flatten goes straight to Linear(d) (no 512 layer), as in the references
        goal_enc = self.role_encoder(2, 0, n.goal_rep_mlp_dims)
        goal_rep = GoalRepresentation(goal_enc, n.latent_dim)
        # agent.value_init, not in the paper: V starts at this value instead of about 0
        ensemble = ValueEnsemble(state_enc.out_dim + n.latent_dim, n.value_hidden_dims, n.value_num_heads,
                                 output_bias=self.cfg.value_init)
        return GoalConditionedValue(state_enc, goal_rep, ensemble)

    def _build_planner(self) -> Planner:
        n = self.net_cfg
        # One encoder of [g ; s] per planner (OGBench HIQL's high actor); the concatenation
        # already shows s, and a second CNN per planner would double its cost on CPU.
        # network.scp_batch_norm, not in the paper: batch statistics keep the features varying with (g, s)
        enc = self.role_encoder(2, n.encoder_proj_dim, n.mlp_encoder_dims, batch_norm=n.scp_batch_norm)
        if n.scp_components > 1:
            head = MixtureSCP(enc.out_dim, n.latent_dim, n.scp_hidden_dims, n.log_std_min, n.log_std_max,
                              n.scp_components)
        else:
            head = GaussianSCP(enc.out_dim, n.latent_dim, n.scp_hidden_dims, n.log_std_min, n.log_std_max)
        return Planner(enc, head)

    # ------------------------------------------------------------------ inputs

    def autocast(self) -> contextlib.AbstractContextManager:
        """The forward passes' precision context: bf16 autocast on CUDA (amp) or a native-bf16 CPU, else none."""
        if self.use_amp:
            return torch.autocast(device_type="cuda", dtype=torch.bfloat16)
        if self.use_cpu_bf16:
            return torch.autocast(device_type="cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def as_tensor(self, x: Any, name: str) -> torch.Tensor:
        """A batch of raw observations (numpy or torch) on the agent's device; UserError naming ``name`` when its
        shape is not (B, *obs_shape)."""
        t = torch.as_tensor(np.ascontiguousarray(x)) if isinstance(x, np.ndarray) else torch.as_tensor(x)
        if tuple(t.shape[1:]) != self.obs_shape:
            raise UserError(
                f"{name}: expected shape (B, {', '.join(map(str, self.obs_shape))}), got {tuple(t.shape)}; "
                "the agent was built for another observation shape"
            )
        return t.to(self.device, non_blocking=True)

    def obs_input(self, x: torch.Tensor) -> torch.Tensor:
        """Raw observations (uint8 NHWC frames / float vectors) -> encoder input."""
        if self.pixels:
            return frames_to_input(x, self.channels_last)
        return x.float()

    def pair_input(self, first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
        """Encoder input for the concatenation [first ; second] on the channel / feature axis."""
        return self.obs_input(torch.cat([first, second], dim=-1))

    def batch_to_torch(self, batch: Any) -> TorchBatch:
        """Move a sampler batch (attribute access; numpy or torch fields) to the device."""
        missing = [k for k in self.target_offsets if k not in batch.targets]
        if missing:
            raise UserError(
                f"batch.targets: no target for k={missing} (has {sorted(batch.targets)}); "
                f"sample with ks={self.target_offsets}"
            )
        vec = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float32)).to(self.device)  # noqa: E731
        next_obs = self.as_tensor(batch.next_observations, "batch.next_observations")
        value_next = getattr(batch, "value_next_observations", None)
        discounts = getattr(batch, "value_discounts", None)
        if discounts is None:  # a one-step batch built by hand (tests, benchmarks)
            discounts = np.full(len(batch.rewards), self.cfg.discount, np.float32)
        bounds = getattr(batch, "value_bounds", None)
        known = getattr(batch, "graph_known", None)
        previous = getattr(batch, "previous_observations", None)
        return TorchBatch(
            observations=self.as_tensor(batch.observations, "batch.observations"),
            next_observations=next_obs,
            value_next_observations=(next_obs if value_next is None or value_next is batch.next_observations
                                     else self.as_tensor(value_next, "batch.value_next_observations")),
            value_discounts=vec(discounts),
            value_bounds=vec(bounds) if bounds is not None else None,
            graph_known=torch.as_tensor(np.asarray(known, bool)).to(self.device) if known is not None else None,
            previous_observations=(self.as_tensor(previous, "batch.previous_observations")
                                   if previous is not None else None),
            value_goals=self.as_tensor(batch.value_goals, "batch.value_goals"),
            rewards=vec(batch.rewards),
            masks=vec(batch.masks),
            planner_goals=self.as_tensor(batch.planner_goals, "batch.planner_goals"),
            targets={k: self.as_tensor(batch.targets[k], f"batch.targets[{k}]") for k in self.target_offsets},
        )

    # ------------------------------------------------------------------ inference

    def value_heads(self, s: Any, g: Any) -> torch.Tensor:
        """V_k(s, g) of every value head: (heads, B) float32, with gradients (for losses of your own).

        ``s`` and ``g`` are raw observations (uint8 NHWC frames or float vectors), numpy or torch.
        """
        s, g = self.as_tensor(s, "s"), self.as_tensor(g, "g")
        with self.autocast():
            v = self.value_net(self.obs_input(s), self.pair_input(g, s))
        return v.float()

    @torch.no_grad()
    def value(self, s: Any, g: Any) -> torch.Tensor:
        """V(s, g), the mean of the value heads: (B,) float32. No gradient."""
        return self.value_heads(s, g).mean(dim=0)

    @torch.no_grad()
    def goal_rep(self, g: Any, s: Any) -> torch.Tensor:
        """phi([g ; s]): (B, d), each row of length sqrt(d). No gradient."""
        g, s = self.as_tensor(g, "g"), self.as_tensor(s, "s")
        with self.autocast():
            z = self.value_net.goal_rep(self.pair_input(g, s))
        return z.float()

    @torch.no_grad()
    def plan(self, s: Any, g: Any, which: str = "slow", temperature: float = 0.0, normalize: bool = True) -> torch.Tensor:
        """A latent subgoal from the slow (k = h) or fast (k = 1) SCP, re-normalised to length sqrt(d).

        ``temperature`` 0 takes the mean; otherwise a sample with the std scaled by it. ``normalize=False`` returns
        it as the head gives it: a mean much shorter than sqrt(d) averages latents that point apart.
        """
        planners = {"slow": self.slow_scp, "fast": self.fast_scp}
        if which not in planners:
            raise ValueError(f"which must be 'slow' or 'fast', got {which!r}")
        s, g = self.as_tensor(s, "s"), self.as_tensor(g, "g")
        with self.autocast():
            z = planners[which].sample(self.pair_input(g, s), temperature)
        return length_normalize(z) if normalize else z.float()

    # ------------------------------------------------------------------ the targets of Eqs. 5 and 6

    @torch.no_grad()
    def value_targets(self, tb: TorchBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Eq. 5's Polyak-target values (V_target(s', g), V_target(s, g)), each (heads, B) float32, in one pass.

        s' is the value target's bootstrap state (s_{t+1}, or s_{t+m} with ``agent.value_n_step``); V_target(s, g)
        only signs the expectile weight. No gradient.
        """
        s, s1, g = tb.observations, tb.value_next_observations, tb.value_goals
        b = len(tb)
        with self.autocast():
            both = torch.cat([s1, s])
            vt = self.target_value_net(self.obs_input(both), self.pair_input(torch.cat([g, g]), both)).float()
        return vt[:, :b], vt[:, b:]

    @torch.no_grad()
    def scp_targets(
        self, tb: TorchBatch, state_features: torch.Tensor | None = None, slow_latents: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """Eq. 6's advantages and latent targets for the fast (k = 1) and slow (k = h) SCP, in shared passes.

        ``adv_fast``/``adv_slow``: V(s_{t+k}, g) - V(s_t, g) (mean of the online heads); ``z_fast``/``z_slow``:
        phi([s_{t+k} ; s_t]); with g the planner goal and s_{t+k} = s_{min(t+k, g)}. All (B,) or (B, d), no gradient.
        ``state_features`` (enc_v(s_t)) and ``slow_latents`` (phi([s_{t+h} ; s_t])), where the caller has them
        from its own passes of the same value_net on the same batch, are used instead of encoding those again.
        """
        s, gp = tb.observations, tb.planner_goals
        x_fast, x_slow = tb.targets[1], tb.targets[self.cfg.slow_horizon]
        b = len(tb)
        vn = self.value_net
        with self.autocast():
            xs = torch.cat([x_fast, x_slow, s])
            if state_features is None:
                enc = vn.state_encoder(self.obs_input(xs))
            else:
                enc = torch.cat([vn.state_encoder(self.obs_input(xs[: 2 * b])), state_features.detach()])
            vp = vn.heads(enc, vn.goal_rep(self.pair_input(torch.cat([gp, gp, gp]), xs))).float().mean(dim=0)
            if slow_latents is None:
                z = vn.goal_rep(self.pair_input(torch.cat([x_fast, x_slow]), torch.cat([s, s]))).float()
                z_fast, z_slow = z[:b], z[b:]
            else:
                z_fast = vn.goal_rep(self.pair_input(x_fast, s)).float()
                z_slow = slow_latents.detach().float()
        return {"adv_fast": vp[:b] - vp[2 * b :], "adv_slow": vp[b : 2 * b] - vp[2 * b :], "z_fast": z_fast,
                "z_slow": z_slow}

    def contrast_frames(self, tb: TorchBatch) -> list[torch.Tensor]:
        """[s_t, s_{t+1}, s_{t-1}]: the frames whose enc_v the next-frame contrast compares."""
        if self.next_frame_head is None or tb.previous_observations is None:
            raise UserError("agent.next_frame_coef > 0 needs batches with previous_observations "
                            "(GoalSampler(..., with_previous=True))")
        return [tb.observations, tb.next_observations, tb.previous_observations]

    def next_frame_loss(
        self, tb: TorchBatch, features: torch.Tensor | None = None, slow_latents: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The contrast of ``agent.next_frame_coef`` (not in the paper): (loss, accuracy), with gradient into the
        value's state encoder, phi and the query head. The subgoal frame is s_{min(t+h, g)}.

        ``features`` (enc_v of ``contrast_frames``, stacked: (3B, F)) and ``slow_latents`` (phi([s_{t+h} ; s_t]),
        (B, d)), both with gradient, where the caller has computed them; else they are computed here.
        """
        frames = self.contrast_frames(tb)
        s, s1, sp, x = *frames, tb.targets[self.cfg.slow_horizon]
        b = len(tb)
        if features is None:
            features = self.value_net.state_encoder(self.obs_input(torch.cat(frames)))
        if slow_latents is None:
            slow_latents = self.value_net.goal_rep(self.pair_input(x, s))
        e, phi = features.float(), slow_latents.float()
        query = self.next_frame_head(torch.cat([e[:b], phi], dim=-1)).float()
        current_is_next = (s1 == s).flatten(1).all(dim=1)
        previous_is_next = (sp == s1).flatten(1).all(dim=1)
        return next_frame_contrast_loss(query, e[b : 2 * b], e[:b], e[2 * b :], current_is_next, previous_is_next)

    # ------------------------------------------------------------------ pretraining

    def value_lower_bounds(self, tb: TorchBatch) -> torch.Tensor | None:
        """The batch's recorded-path bounds of V when ``agent.trajectory_value_bound`` is on, else None."""
        if not self.cfg.trajectory_value_bound:
            return None
        if tb.value_bounds is None:
            raise UserError("agent.trajectory_value_bound needs batches with value_bounds (GoalSampler's)")
        return tb.value_bounds

    def value_graph_targets(self, tb: TorchBatch) -> torch.Tensor | None:
        """Where ``agent.graph_value_target`` replaces Eq. 5's target by the frame graph's value (a mask), else None
        (also before ``agent.graph_value_target_start_step``)."""
        if not self.cfg.graph_value_target or tb.graph_known is None:
            return None
        if self.num_updates < self.cfg.graph_value_target_start_step:
            return None
        return tb.graph_known

    def pretrain_losses(
        self, tb: TorchBatch, with_scps: bool = True, share_passes: bool = True
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """The three losses of Algorithm 3 on one batch, and detached diagnostics (0-d tensors).

        value_loss (Eq. 5) has gradient into value_net only; slow_scp_loss and fast_scp_loss
        (Eq. 6, k = h and k = 1) into their planner only: their advantages and latent targets
        come from value_net under no_grad. ``with_scps=False`` computes the value's loss alone.

        ``share_passes`` encodes s_t once with enc_v and phi([s_{t+h} ; s_t]) once, for Eq. 5, the next-frame
        contrast and Eq. 6's targets, in one batched pass of each encoder (the same losses, fewer CNN passes);
        False lets each loss encode its own inputs, the reference that tests and
        benchmarks/bench_shared_passes.py compare it with.
        """
        cfg = self.cfg
        s, g, gp = tb.observations, tb.value_goals, tb.planner_goals
        b = len(tb)
        contrast = cfg.next_frame_coef > 0
        vn = self.value_net
        with self.autocast():
            next_vt, vt = self.value_targets(tb)  # Eq. 5's targets from the Polyak copy
            features = slow_latents = state_features = None
            if share_passes:
                frames = self.contrast_frames(tb) if contrast else [s]
                features = vn.state_encoder(self.obs_input(torch.cat(frames)))
                goals = [g, tb.targets[cfg.slow_horizon]] if contrast else [g]
                phis = vn.goal_rep(self.pair_input(torch.cat(goals), torch.cat([s] * len(goals))))
                state_features, phi_g = features[:b], phis[:b]
                slow_latents = phis[b:] if contrast else None
                v = vn.heads(state_features, phi_g)
            else:
                v, phi_g = vn(self.obs_input(s), self.pair_input(g, s), return_goal_rep=True)
            v = v.float()
            v_loss, v_info = value_loss(
                v, next_vt, vt, tb.rewards, tb.masks, tb.value_discounts, cfg.expectile, self.value_lower_bounds(tb),
                self.value_graph_targets(tb),
            )
            losses = {"value_loss": v_loss}
            metrics = dict(v_info)
            if contrast:  # not in the paper: phi and enc_v must tell which frame comes next
                nf_loss, metrics["next_frame_acc"] = self.next_frame_loss(tb, features, slow_latents)
                losses["next_frame_loss"] = cfg.next_frame_coef * nf_loss
            # per-dimension spread of phi([g ; s]) over the value goals; a fall signals a collapsing
            # representation (it can fall for a while and recover; docs/algorithm.md, "Networks")
            metrics["goal_rep_std"] = phi_g.detach().float().std(dim=0).mean()
            if not with_scps:
                return losses, metrics

            t = self.scp_targets(tb, state_features, slow_latents)  # Eq. 6's advantages and latent targets, stop-gradient
            gp_s = self.pair_input(gp, s)
            for name, planner, z_k, adv in (
                ("slow", self.slow_scp, t["z_slow"], t["adv_slow"]),
                ("fast", self.fast_scp, t["z_fast"], t["adv_fast"]),
            ):
                loss, weights, mean, log_std, spread = planner.awr_loss(gp_s, z_k, adv, cfg.scp_beta(name),
                                                                        cfg.awr_max_weight)
                losses[f"{name}_scp_loss"] = loss
                with torch.no_grad():
                    metrics[f"{name}_adv_mean"] = adv.mean()
                    metrics[f"{name}_weight_mean"] = weights.mean()
                    metrics[f"{name}_log_std_mean"] = log_std.mean()
                    metrics[f"{name}_feature_std"] = spread  # near 0: the planner's encoder has collapsed
                    # squared distance of the re-normalised mean to the target latent
                    metrics[f"{name}_latent_mse"] = (length_normalize(mean) - z_k).pow(2).sum(-1).mean()
        return losses, metrics

    def pretrain_update(self, batch: Any) -> dict[str, float]:
        """One gradient step of the value and both SCPs (Algorithm 3, lines 4-8), then Polyak.

        ``batch`` has the sampler's fields (observations, next_observations, value_goals,
        rewards, masks, planner_goals, targets[k] for k in ``target_offsets``). Returns the
        losses, diagnostics, per-network gradient norms and ``skipped`` (1.0 when the step was
        dropped because a loss or gradient was NaN/Inf). Raises NonFiniteLossError after
        ``agent.max_consecutive_nonfinite`` dropped steps in a row. With ``agent.scp_update_every``
        k > 1 the SCPs are updated (and report their figures) on every k-th step only, and with
        ``agent.scp_start_step`` N from step N on.
        """
        tb = self.batch_to_torch(batch)
        self.train()
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        # the same on every DDP rank; agent.scp_start_step holds the SCPs back while phi spreads
        with_scps = self.num_updates >= self.cfg.scp_start_step and self.num_updates % self.cfg.scp_update_every == 0
        losses, metrics = self.pretrain_losses(tb, with_scps)
        # backward even on a non-finite loss: the gradients then carry the NaN, so a
        # data-parallel grad_sync makes every rank skip the same step
        torch.stack(list(losses.values())).sum().backward()
        groups = {k: p for k, p in self.param_groups.items() if with_scps or k == "value"}
        if self.grad_sync is not None:
            self.grad_sync([p for params in groups.values() for p in params])
        grad_norms = {f"grad_norm_{k}": gradient_norm(p).to(self.device) for k, p in groups.items()}
        out = self._figures({**losses, **metrics, **grad_norms})  # one device sync for all the figures
        if self._skip_nonfinite(out, [*losses, *grad_norms], "pretraining",
                                "lower agent.lr, check the dataset for NaN/Inf values, or try --set train.amp=false"):
            return out

        self._clip_gradients(groups, out)
        for k in groups:
            for group in self.optimizers[k].param_groups:
                group["lr"] = self.warmup_factor(k) * self.learning_rate(k)  # agent.lr_warmup_steps
            self.optimizers[k].step()
        polyak_update(self.target_value_net, self.value_net, self.cfg.target_update_rate)  # Alg. 3, line 8
        self.nonfinite_streak = 0
        self.num_updates += 1
        return out

    def extra_repr(self) -> str:
        return f"obs_shape={self.obs_shape}, pixels={self.pixels}, device={self.device}, amp={self.use_amp}"

