"""MSCP's online learner (paper Algorithm 2; Eqs. 5, 6, 11, 12): one code path for every method preset.

On top of a pretrained (or fresh) :class:`~vision_mscp.agents.mscp.MSCPAgent` (V, its Polyak
target, the slow and the fast SCP) it adds

* the low-level policy pi_l(a | s, w): a state encoder enc_pi(s) (its own, as the references, or with
  ``online.policy_encoder: value`` the value's enc_v(s) with its gradient stopped), then a categorical
  head (discrete actions) or a tanh-Gaussian head (continuous ones) over [enc_pi(s) ; w], where w is a
  latent goal in the space of phi (docs/algorithm.md, "Networks");
* V_f(s, w): a single LayerNorm-MLP head over the stop-gradient features [enc_v(s) ; w] (the value's
  state encoder), freshly initialised, regressing the one-step fast-SCP reward (Eq. 11).

One gradient step, :meth:`OnlineMSCP.online_update`, computes every loss from the same parameters,
then steps every optimiser:

1. V fine-tuning (Alg. 2 line 10, Eq. 5): expectile ``agent.online_expectile`` (0.5) on the online
   batch and ``agent.expectile`` (0.7) on the offline batch, the mean of the two;
2. V_f (line 11, Eq. 11): expectile-0.5 regression of r_f = -||phi([s_{t+1} ; s_t]) - s~_{t+1}||;
3. pi_l (line 12, Eq. 12) on the ONLINE batch only (the offline data has no actions):
   weight = min(exp(beta * (A_l + C_f * A_f)), 100), A_l = V(s_{t+1}, w) - V(s_t, w), A_f = r_f - V_f(s_t, w);
4. optional SCP fine-tuning (lines 14-16, Eq. 6 with k = 1 and k = h) on online + offline batches;
5. Polyak update of V's target (line 13).

Training subgoal w (``online.policy_subgoal``): "hindsight" takes phi([s_{min(t+h, g)} ; s_t]) of the
replayed trajectory, as Eq. 12 writes pi_l(a_t | s_t, s_{t+h}) and as HIQL trains its low-level
actor; "planner" takes the slow SCP's latent for (s_t, g). When acting, w is always the slow SCP's
latent, re-queried every step. The method presets (``vision_mscp.agents.presets``) only flip
switches of this code: C_f = 0 (hiql), no A_l, the final goal instead of w (no_slow), frozen SCPs,
offline true actions (oracle_hiql), no pretraining (online_only).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from vision_mscp.agents.guard import (  # noqa: F401 (NonFiniteLossError re-exported)
    SCP_GROUPS,
    GuardedOptimizers,
    NonFiniteLossError,
    make_adam,
)
from vision_mscp.agents.losses import (
    fast_scp_reward,
    fast_value_loss,
    policy_awr_loss,
    polyak_update,
    value_loss,
)
from vision_mscp.agents.mscp import MSCPAgent, TorchBatch, gradient_norm
from vision_mscp.agents.presets import MethodSpec, update_mode
from vision_mscp.config import OnlineConfig
from vision_mscp.errors import UserError
from vision_mscp.nets.encoders import MotionCNN
from vision_mscp.nets.heads import CategoricalPolicy, TanhGaussianPolicy, ValueEnsemble, length_normalize


@dataclass(frozen=True)
class ActionSpec:
    """The env's action space, as the policy head needs it: ``n`` discrete actions or ``n`` continuous dims."""

    kind: Literal["discrete", "continuous"]
    n: int

    @classmethod
    def from_space(cls, space: Any) -> ActionSpec:
        """From a gymnasium ``Discrete`` or ``Box`` (continuous actions must lie in [-1, 1])."""
        if hasattr(space, "n"):
            return cls("discrete", int(space.n))
        shape = getattr(space, "shape", None)
        if shape is None or len(shape) != 1:
            raise UserError(f"action space {space}: only Discrete and 1-d Box action spaces are supported")
        low, high = np.asarray(space.low), np.asarray(space.high)
        if not (np.allclose(low, -1.0) and np.allclose(high, 1.0)):
            raise UserError(f"action space {space}: the tanh-Gaussian policy needs a Box in [-1, 1]")
        return cls("continuous", int(shape[0]))

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "n": self.n}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ActionSpec:
        return cls(d["kind"], int(d["n"]))


def _cat(a: TorchBatch | None, b: TorchBatch | None) -> TorchBatch:
    """The rows of ``a`` then those of ``b`` (either may be None, not both)."""
    parts = [x for x in (a, b) if x is not None]
    if len(parts) == 1:
        return parts[0]
    x, y = parts
    return TorchBatch(
        observations=torch.cat([x.observations, y.observations]),
        next_observations=torch.cat([x.next_observations, y.next_observations]),
        value_goals=torch.cat([x.value_goals, y.value_goals]),
        rewards=torch.cat([x.rewards, y.rewards]),
        masks=torch.cat([x.masks, y.masks]),
        planner_goals=torch.cat([x.planner_goals, y.planner_goals]),
        targets={k: torch.cat([x.targets[k], y.targets[k]]) for k in x.targets},
        value_next_observations=torch.cat([x.value_next_observations, y.value_next_observations]),
        value_discounts=torch.cat([x.value_discounts, y.value_discounts]),
        value_bounds=(torch.cat([x.value_bounds, y.value_bounds])
                      if x.value_bounds is not None and y.value_bounds is not None else None),
        graph_known=(torch.cat([x.graph_known, y.graph_known])
                     if x.graph_known is not None and y.graph_known is not None else None),
    )


class OnlineMSCP(GuardedOptimizers, nn.Module):
    """The online learner: ``base`` (V, target V, slow and fast SCP) plus pi_l and V_f.

    Args:
        base: the pretrained (or fresh) agent; its networks are fine-tuned in place.
        actions: the env's action space (:class:`ActionSpec`).
        spec: the method's switches (:func:`vision_mscp.agents.presets.method_spec`).
        online: the ``online`` config section (tune flags, subgoal source).
        seed: seed of pi_l's and V_f's initialisation (global RNG untouched).

    Attributes:
        policy_encoder, policy_head: pi_l; fast_value: V_f; optimizers: every Adam by name
        (the base's "value", "slow_scp", "fast_scp" plus "policy" and "fast_value").
        fast_coef: the effective C_f (0 when the method has no fast guidance).
    """

    def __init__(
        self,
        base: MSCPAgent,
        actions: ActionSpec,
        spec: MethodSpec | None = None,
        online: OnlineConfig | None = None,
        seed: int | None = None,
    ):
        super().__init__()
        self.base = base
        self.action_spec = actions
        self.spec = spec if spec is not None else MethodSpec()
        self.online_cfg = online if online is not None else OnlineConfig()
        self.cfg = base.cfg
        net = base.net_cfg
        self.tune_value = self.online_cfg.tune_value if self.spec.tune_value is None else self.spec.tune_value
        self.tune_scps = self.online_cfg.tune_scps if self.spec.tune_scps is None else self.spec.tune_scps
        self.update_mode = update_mode(self.spec, self.online_cfg.update)
        if self.update_mode == "latent":  # the frozen-trunk mode fine-tunes neither
            self.tune_value = self.tune_scps = False
        self.fast_coef = float(self.cfg.fast_coef) if self.spec.fast_guidance else 0.0
        self.nonfinite_streak = 0
        self.num_updates = 0

        state_dim = base.value_net.state_encoder.out_dim
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed)
            # online.policy_encoder: a fresh encoder of pi_l's own, or none (the value's, stop-gradient)
            self.policy_encoder: nn.Module | None = (
                base.role_encoder(1, net.encoder_proj_dim, net.mlp_encoder_dims, full_state=True)
                if self.online_cfg.policy_encoder == "own" else None
            )
            in_dim = (self.policy_encoder.out_dim if self.policy_encoder is not None else state_dim) + net.latent_dim
            if actions.kind == "discrete":
                self.policy_head: nn.Module = CategoricalPolicy(in_dim, actions.n, net.policy_hidden_dims)
            else:
                self.policy_head = TanhGaussianPolicy(
                    in_dim, actions.n, net.policy_hidden_dims, net.log_std_min, net.log_std_max
                )
            self.fast_value = ValueEnsemble(state_dim + net.latent_dim, net.value_hidden_dims, num_heads=1)
            # online.passive_actions=inverse_dynamics: q(a | s_t, s_{t+1}) under pi_l's head form, on a fresh encoder of
            # the change s_{t+1} - s_t (frames: a position-pooled CNN; states: the network's MLP over [s_{t+1} - s_t ; s_t])
            self.inverse_dynamics: nn.Module | None = None
            if self.online_cfg.passive_actions == "inverse_dynamics":
                q_enc = (MotionCNN(base.obs_shape[-1]) if base.pixels else
                         base.role_encoder(2, net.encoder_proj_dim, net.mlp_encoder_dims, full_state=True))
                q_head = (
                    CategoricalPolicy(q_enc.out_dim, actions.n, net.policy_hidden_dims) if actions.kind == "discrete"
                    else TanhGaussianPolicy(q_enc.out_dim, actions.n, net.policy_hidden_dims, net.log_std_min,
                                            net.log_std_max))
                self.inverse_dynamics = nn.ModuleDict({"encoder": q_enc, "head": q_head})
        if self.update_mode == "latent" and self.policy_encoder is not None:
            self._check_latent_policy_input()  # before any env step: a pixel run would fail at its first episode
        for m in (self.policy_encoder, self.policy_head, self.fast_value, self.inverse_dynamics):
            if m is not None:
                m.to(base.device)
        if base.channels_last and self.policy_encoder is not None:
            self.policy_encoder.to(memory_format=torch.channels_last)
        if base.channels_last and self.inverse_dynamics is not None:
            self.inverse_dynamics.to(memory_format=torch.channels_last)

        policy_encoder_params = list(self.policy_encoder.parameters()) if self.policy_encoder is not None else []
        self._own_groups: dict[str, list[nn.Parameter]] = {
            "policy": [*policy_encoder_params, *self.policy_head.parameters()],
            "fast_value": list(self.fast_value.parameters()),
        }
        if self.inverse_dynamics is not None:
            self._own_groups["inverse_dynamics"] = list(self.inverse_dynamics.parameters())
        self.optimizers: dict[str, torch.optim.Optimizer] = {
            **base.optimizers,
            **{k: make_adam(p, self.cfg.lr) for k, p in self._own_groups.items()},
        }
        self.active = ["policy", "fast_value"]
        if self.tune_value or self.online_cfg.policy_goal_rep_grad:
            self.active.append("value")
        if self.tune_scps:
            self.active += list(SCP_GROUPS)

    @property
    def value_goes_stale(self) -> bool:
        """The policy's gradient moves phi (``online.policy_goal_rep_grad``), which V reads, while V is not
        fine-tuned to follow it. On the CPU maze's full update this took V's test Spearman from 0.96 to 0.14 and
        the agent from 79% to 26% of training goals (docs/benchmarks.md)."""
        return self.update_mode == "full" and self.online_cfg.policy_goal_rep_grad and not self.tune_value

    @property
    def device(self) -> torch.device:
        return self.base.device

    def _groups(self) -> dict[str, list[nn.Parameter]]:
        return {**self.base.param_groups, **self._own_groups}

    # ------------------------------------------------------------------ acting

    def _policy_features(self, s: torch.Tensor, w: torch.Tensor, enc_v: torch.Tensor | None = None) -> torch.Tensor:
        """[enc_pi(s) ; w], the input of pi_l (float32); enc_pi is the value's encoder, stop-gradient, when
        ``online.policy_encoder`` is "value" (``enc_v``: those features when already computed)."""
        if self.policy_encoder is not None:
            enc = self.policy_encoder(self.base.obs_input(s)).float()
        elif enc_v is not None:
            enc = enc_v.detach().float()
        else:
            with torch.no_grad():
                enc = self.base.value_net.state_encoder(self.base.obs_input(s)).float()
        return torch.cat([enc, w.float()], dim=-1)

    @torch.no_grad()
    def acting_goal(self, s: torch.Tensor, g: torch.Tensor, temperature: float = 0.0) -> torch.Tensor:
        """The latent goal pi_l acts on: the slow SCP's subgoal for (s, g), or phi([g ; s]) (no_slow)."""
        if self.spec.policy_goal == "goal":
            with self.base.autocast():
                return self.base.value_net.goal_rep(self.base.pair_input(g, s)).float()
        return self.base.plan(s, g, "slow", temperature)

    @torch.no_grad()
    def act(self, obs: Any, goal: Any, temperature: float = 0.0, sample_rows: np.ndarray | None = None,
            row_temperature: float = 1.0) -> np.ndarray:
        """Actions for a batch of envs: (B,) int64 or (B, A) float32 in [-1, 1].

        The slow SCP is re-queried at every call; ``temperature`` 0 takes the SCP's mean and the
        policy's mode (greedy evaluation), otherwise both are sampled with scaled std / logits.
        ``sample_rows``, a (B,) bool mask: those rows' actions are drawn from pi_l at ``row_temperature``
        instead (their subgoal as ``temperature`` says); :class:`~vision_mscp.training.evaluate.RevisitGreedy`.
        """
        self.eval()
        s, g = self.base.as_tensor(obs, "obs"), self.base.as_tensor(goal, "goal")
        w = self.acting_goal(s, g, temperature)
        with self.base.autocast():
            features = self._policy_features(s, w)
            a = self.policy_head.act(features, temperature)
            if sample_rows is not None and np.any(sample_rows):
                rows = torch.as_tensor(np.asarray(sample_rows, bool), device=a.device)
                drawn = self.policy_head.act(features, row_temperature)
                a = torch.where(rows.reshape(-1, *[1] * (a.ndim - 1)), drawn, a)
        a = a.cpu().numpy()
        return a.astype(np.int64) if self.action_spec.kind == "discrete" else a.astype(np.float32)

    # ------------------------------------------------------------------ the losses, one per equation

    def _mean_value(self, enc_s: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """mean_i V_i from the value's state features and a goal latent: (B,)."""
        return self.base.value_net.ensemble(torch.cat([enc_s, z], dim=-1)).float().mean(dim=0)

    def value_finetune_loss(
        self, parts: Sequence[tuple[str, TorchBatch, float]]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor]:
        """Online fine-tuning of V (Eq. 5; Alg. 2 line 10): the mean over ``parts`` of the expectile losses.

        ``parts``: (name, batch, expectile), e.g. ("online", B_R, 0.5) and ("offline", B_D, 0.7). One
        pass of the online and of the target network over all rows. Returns (loss, diagnostics, enc_v(s_t)
        of those rows in ``parts``' order, with gradient, for the other losses to reuse).
        """
        base = self.base
        vn = base.value_net
        tb = _cat(*(p[1] for p in parts)) if len(parts) == 2 else parts[0][1]
        next_vt, vt = base.value_targets(tb)  # Eq. 5's targets, as in pretraining
        # under the caller's autocast, as every online loss
        features = vn.state_encoder(base.obs_input(tb.observations))
        v = vn.heads(features, vn.goal_rep(base.pair_input(tb.value_goals, tb.observations))).float()
        bounds, graph = base.value_lower_bounds(tb), base.value_graph_targets(tb)
        losses, info, start = [], {}, 0
        for name, part, expectile in parts:
            rows = slice(start, start + len(part))
            start += len(part)
            loss, part_info = value_loss(
                v[:, rows], next_vt[:, rows], vt[:, rows], tb.rewards[rows], tb.masks[rows],
                tb.value_discounts[rows], expectile, None if bounds is None else bounds[rows],
                None if graph is None else graph[rows],
            )
            losses.append(loss)
            info[f"value_loss_{name}"] = loss.detach()
            info[f"v_mean_{name}"] = part_info["v_mean"]
        return torch.stack(losses).mean(), info, features

    def scp_finetune_losses(
        self, tb: TorchBatch, state_features: torch.Tensor | None = None
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """AWR losses of the slow and the fast SCP (Eq. 6, k = h and k = 1; Alg. 2 lines 14-16).

        ``tb`` holds the online and the offline rows together, so the loss is the mean of the two
        batches' losses. Returns (losses, diagnostics, shared) where ``shared`` keeps the
        stop-gradient latents phi([s_{t+1} ; s_t]) ("z_fast"), phi([s_{t+h} ; s_t]) ("z_slow") and the
        fast SCP's mean ("fast_mean") for reuse by the policy's guidance. ``state_features``: enc_v(s_t) of
        ``tb``'s rows where the caller has them (the value loss's), instead of a pass of their own.
        """
        base, cfg = self.base, self.cfg
        t = base.scp_targets(tb, state_features)  # Eq. 6's advantages and latent targets, as in pretraining
        adv = {"fast": t["adv_fast"], "slow": t["adv_slow"]}
        targets = {"fast": t["z_fast"], "slow": t["z_slow"]}
        gp_s = base.pair_input(tb.planner_goals, tb.observations)
        losses, info = {}, {}
        shared = {"z_fast": targets["fast"], "z_slow": targets["slow"]}
        for name, planner in (("slow", base.slow_scp), ("fast", base.fast_scp)):
            loss, weights, mean, _, _ = planner.awr_loss(gp_s, targets[name], adv[name], cfg.scp_beta(name),
                                                     cfg.awr_max_weight)
            losses[f"{name}_scp_loss"] = loss
            info[f"{name}_scp_weight_mean"] = weights.mean().detach()
            if name == "fast":
                shared["fast_mean"] = mean.detach()
        return losses, info, shared

    def policy_goal_latents(
        self, tb: TorchBatch, shared: dict[str, torch.Tensor] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(w, z_next), stop-gradient: the latent goal pi_l and V_f see at s_t, and the goal latent
        for V at s_{t+1} in A_l.

        hindsight: w = phi([s_{t+h} ; s_t]), z_next = phi([s_{t+h} ; s_{t+1}]) (Eq. 12's s_{t+h});
        planner: w = the slow SCP's re-normalised mean for (s_t, g), z_next = w;
        final goal (mscp_no_slow): w = phi([g ; s_t]), z_next = phi([g ; s_{t+1}]).
        """
        base = self.base
        s, s1 = tb.observations, tb.next_observations
        with torch.no_grad():
            if self.spec.policy_goal == "subgoal" and self.online_cfg.policy_subgoal == "planner":
                mean, _ = base.slow_scp(base.pair_input(tb.planner_goals, s))
                w = length_normalize(mean.float())
                return w, w
            x = self._policy_goal_frames(tb)
            if x is tb.targets[self.cfg.slow_horizon] and shared is not None and "z_slow" in shared:
                return shared["z_slow"], base.value_net.goal_rep(base.pair_input(x, s1)).float()
            z = base.value_net.goal_rep(base.pair_input(torch.cat([x, x]), torch.cat([s, s1]))).float()
            return z[: len(tb)], z[len(tb) :]

    def _policy_goal_frames(self, tb: TorchBatch) -> torch.Tensor:
        """The observation w encodes: s_{min(t+h, g)} (hindsight subgoal) or the final goal g (no_slow)."""
        return tb.planner_goals if self.spec.policy_goal == "goal" else tb.targets[self.cfg.slow_horizon]

    def policy_input_goal(self, tb: TorchBatch, w: torch.Tensor) -> torch.Tensor:
        """The w that enters pi_l: ``w`` itself, or phi([x ; s_t]) recomputed WITH gradient when
        ``online.policy_goal_rep_grad`` lets pi_l train the goal representation (not for planner subgoals)."""
        planner = self.spec.policy_goal == "subgoal" and self.online_cfg.policy_subgoal == "planner"
        if not self.online_cfg.policy_goal_rep_grad or planner:
            return w.detach()
        base = self.base
        return base.value_net.goal_rep(base.pair_input(self._policy_goal_frames(tb), tb.observations)).float()

    def slow_advantage(self, enc_s: torch.Tensor, enc_s1: torch.Tensor, w: torch.Tensor,
                       z_next: torch.Tensor) -> torch.Tensor:
        """A_l = V(s_{t+1}, w) - V(s_t, w) (Eq. 12's slow guidance; r and gamma absorbed in beta), no grad."""
        with torch.no_grad():
            return self._mean_value(enc_s1, z_next) - self._mean_value(enc_s, w)

    def fast_guidance(
        self, tb: TorchBatch, enc_s: torch.Tensor, w: torch.Tensor, shared: dict[str, torch.Tensor] | None = None,
        policy_rows: int | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(V_f loss (Eq. 11), A_f = r_f - V_f(s_t, w) (no grad), r_f) for the policy batch.

        r_f = -||phi([s_{t+1} ; s_t]) - s~_{t+1}||_2 with s~_{t+1} the fast SCP's re-normalised mean for
        (s_t, g). V_f sees stop-gradient features [enc_v(s_t) ; w].
        """
        base = self.base
        s, s1, gp = tb.observations, tb.next_observations, tb.planner_goals
        with torch.no_grad():
            if shared is not None and "fast_mean" in shared:
                fast_mean, z1 = shared["fast_mean"], shared["z_fast"]
            else:
                fast_mean = base.fast_scp(base.pair_input(gp, s))[0].float()
                z1 = base.value_net.goal_rep(base.pair_input(s1, s)).float()
            r_f = fast_scp_reward(z1, fast_mean)
        loss, adv_fast = self.fast_value_loss_and_advantage(enc_s, w, r_f, policy_rows)
        return loss, adv_fast, r_f

    def fast_value_loss_and_advantage(self, enc_s: torch.Tensor, w: torch.Tensor, r_f: torch.Tensor,
                                      policy_rows: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(V_f's regression loss on r_f (Eq. 11), A_f = r_f - V_f(s_t, w) without gradient).

        V_f sees stop-gradient features [enc_v(s_t) ; w]. Before the first update, with
        ``online.fast_value_warm_start``, V_f's output bias is set to the mean r_f of the first ``policy_rows``
        rows (all by default): the policy's own batch, so the offline rows never reach the first policy step."""
        if self.num_updates == 0 and self.online_cfg.fast_value_warm_start:
            start = float(r_f[:policy_rows].float().mean())
            if math.isfinite(start):  # a NaN batch is skipped whole and must leave V_f as it was
                with torch.no_grad():
                    self.fast_value.heads[0].net[-1].bias.fill_(start)
        v_f = self.fast_value(torch.cat([enc_s.detach(), w.detach()], dim=-1)).float()[0]
        return fast_value_loss(v_f, r_f, expectile=0.5), (r_f - v_f).detach()

    def policy_loss(
        self, tb: TorchBatch, actions: torch.Tensor, w: torch.Tensor, adv_low: torch.Tensor, adv_fast: torch.Tensor,
        enc_v: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """pi_l's multiscale AWR loss (Eq. 12): -mean[min(exp(beta (A_l + C_f A_f)), 100) log pi_l(a_t | s_t, w)].

        ``w`` is used as given (see :meth:`policy_input_goal`); the advantages are detached. ``enc_v``: the
        value's state features of the batch (reused when pi_l has no encoder of its own).
        """
        return self.policy_loss_on_features(self._policy_features(tb.observations, w, enc_v), actions, adv_low, adv_fast)

    def policy_loss_on_features(self, features: torch.Tensor, actions: torch.Tensor, adv_low: torch.Tensor,
                                adv_fast: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Eq. 12 on pi_l's input [enc_pi(s_t) ; w] already built (the advantages are detached)."""
        cfg = self.cfg
        log_prob = self.policy_head.log_prob(features, actions)
        loss, weights = policy_awr_loss(log_prob, adv_low, adv_fast, cfg.beta, self.fast_coef, cfg.awr_max_weight)
        info = {
            "policy_weight_mean": weights.mean().detach(),
            "policy_weight_clipped": (weights >= cfg.awr_max_weight).float().mean(),
            "policy_log_prob": log_prob.mean().detach(),
        }
        return loss, info

    def online_losses(
        self,
        online: TorchBatch | None,
        offline: TorchBatch | None,
        online_actions: torch.Tensor | None = None,
        offline_actions: torch.Tensor | None = None,
        share_passes: bool = True,
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Every loss of one online gradient step, from the same parameters (no step taken).

        ``online`` is a replay batch with the actions taken (``online_actions``); ``offline`` a
        passive-dataset batch. Only the oracle preset (``policy_data="offline"``) passes
        ``offline_actions``, and only then does an offline batch reach the policy loss.

        ``share_passes``: with V fine-tuned, the value loss's enc_v(s_t) of the online and offline rows also
        serves Eq. 6's targets and pi_l's and V_f's inputs (detached), instead of two more passes of the
        encoder over the same frames; the same losses and gradients. False encodes them again (the
        reference of tests and ``benchmarks/bench_shared_passes.py --online``).
        """
        spec, cfg = self.spec, self.cfg
        if spec.policy_data == "online":
            if offline_actions is not None:
                raise UserError("offline actions given to a passive method: only oracle_hiql may read actions")
            policy_tb, policy_actions = online, online_actions
        else:
            policy_tb, policy_actions = offline, offline_actions
        if policy_tb is None or policy_actions is None:
            raise ValueError(f"the policy batch ({spec.policy_data}) and its actions are required")
        parts = [(n, tb, e) for n, tb, e in (("online", online, cfg.online_expectile),
                                             ("offline", offline, cfg.expectile)) if tb is not None]
        # rows of the policy batch inside the online+offline concatenation
        start = 0 if spec.policy_data == "online" or online is None else len(online)
        policy_rows = slice(start, start + len(policy_tb))

        losses: dict[str, torch.Tensor] = {}
        metrics: dict[str, torch.Tensor] = {}
        shared = shared_all = None
        enc_rows = None  # enc_v(s_t) of the [online ; offline] rows, from the value loss (share_passes)
        with self.base.autocast():
            if self.tune_value:  # Alg. 2 line 10 (Eq. 5, expectile 0.5 online / 0.7 offline)
                losses["value_loss"], info, value_features = self.value_finetune_loss(parts)
                metrics.update(info)
                if share_passes:
                    enc_rows = value_features.detach()
            if self.tune_scps:  # Alg. 2 lines 14-16 (Eq. 6, k = h and k = 1)
                scp_losses, info, shared_all = self.scp_finetune_losses(_cat(online, offline), enc_rows)
                losses.update(scp_losses)
                metrics.update(info)
                shared = {k: v[policy_rows] for k, v in shared_all.items()}

            # V_f's rows: the policy batch, then (online.fast_value_offline) the offline batch as well
            vf_tb, vf_shared = policy_tb, shared
            if self.online_cfg.fast_value_offline and spec.policy_data == "online" and offline is not None:
                vf_tb, vf_shared = _cat(online, offline), (shared_all if shared is not None else None)
            n_pol = len(policy_tb)
            w_all, z_next_all = self.policy_goal_latents(vf_tb, vf_shared)
            with torch.no_grad():
                if enc_rows is None:
                    enc_all = self.base.value_net.state_encoder(self.base.obs_input(vf_tb.observations)).float()
                elif vf_tb is policy_tb:
                    enc_all = enc_rows[policy_rows].float()
                else:  # V_f's rows are [online ; offline], the value loss's own
                    enc_all = enc_rows.float()
                enc_s1 = self.base.value_net.state_encoder(self.base.obs_input(policy_tb.next_observations)).float()
            w, z_next, enc_s = w_all[:n_pol], z_next_all[:n_pol], enc_all[:n_pol]
            # Alg. 2 line 11 (Eq. 11) on V_f's rows, and A_f of the policy's
            losses["fast_value_loss"], adv_fast_all, r_f_all = self.fast_guidance(vf_tb, enc_all, w_all, vf_shared,
                                                                                   n_pol)
            adv_fast, r_f = adv_fast_all[:n_pol], r_f_all[:n_pol]
            adv_low = (self.slow_advantage(enc_s, enc_s1, w, z_next) if spec.slow_guidance
                       else torch.zeros_like(adv_fast))
            # Alg. 2 line 12 (Eq. 12)
            w_in = self.policy_input_goal(policy_tb, w)
            losses["policy_loss"], info = self.policy_loss(policy_tb, policy_actions, w_in, adv_low, adv_fast, enc_s)
            metrics.update(info)
            metrics.update({"adv_low_mean": adv_low.mean(), "adv_fast_mean": adv_fast.mean(),
                            "fast_reward_mean": r_f.mean()})
        return losses, metrics

    # ------------------------------------------------------------------ frozen-trunk updates (online.update: latent)

    @torch.no_grad()
    def episode_latents(self, frames: np.ndarray, goal_index: np.ndarray | None = None,
                        chunk: int = 256) -> dict[str, np.ndarray]:
        """What Eqs. 11 and 12 need of each transition of one recorded episode, from the frozen V, phi and fast SCP.

        ``frames``: the episode's T + 1 observations. ``goal_index``: the goal frame j of each row, (T,) or (K, T)
        with t < j <= T for transition t (K rows a transition, k-major: row k * T + t); None is j = T, the
        episode's last frame, one row a transition. For the row of transition t and goal s_j, with the subgoal
        frame x = s_{min(t+h, j)} (s_j itself for the final-goal presets):

        * ``features``: enc_v(s_t), V_f's state input and pi_l's with ``online.policy_encoder: value``, (K T, D);
        * ``observations``: s_t itself, pi_l's input with its own encoder (``online.policy_encoder: own``, state
          vectors only: a frame per row would not fit a replay of latents), (K T, obs_dim);
        * ``goal_latent``: w = phi([x ; s_t]), (K T, d);
        * ``slow_advantage``: A_l = V(s_{t+1}, phi([x ; s_{t+1}])) - V(s_t, w) (Eq. 12), (K T,);
        * ``fast_reward``: r_f = -|| phi([s_{t+1} ; s_t]) - s~_{t+1} || with s~_{t+1} the fast SCP's mean for
          (s_t, s_j) (Eq. 11), (K T,).

        These are the full update's quantities for a batch whose planner goal is s_j.
        """
        base = self.base
        obs = base.as_tensor(frames, "frames")
        n = len(obs) - 1
        if n < 1:
            raise ValueError("an episode needs two or more frames to hold a transition")
        if goal_index is None:
            goal_index = np.full((1, n), n)
        j = np.asarray(goal_index, np.int64)
        j = j.reshape(-1, n) if j.size and j.size % n == 0 else None
        if j is None or np.any(j <= np.arange(n)) or np.any(j > n):
            raise ValueError(f"goal_index {np.shape(goal_index)} must hold, for each transition t of the {n}, the same "
                             f"number of goals j with t < j <= {n}")
        t = torch.arange(n, device=obs.device).repeat(len(j))
        j_t = torch.as_tensor(j.reshape(-1), device=obs.device)
        sub_idx = j_t if self.spec.policy_goal == "goal" else torch.minimum(t + self.cfg.slow_horizon, j_t)
        rows = len(t)
        out: dict[str, list[torch.Tensor]] = {"features": [], "goal_latent": [], "slow_advantage": [],
                                              "fast_reward": []}
        if self.policy_encoder is not None:
            self._check_latent_policy_input()
            out["observations"] = [obs[t].float()]
        with base.autocast():
            enc_all = torch.cat([base.value_net.state_encoder(base.obs_input(obs[a : a + chunk])).float()
                                 for a in range(0, n + 1, chunk)])
            for a in range(0, rows, chunk):
                tt = t[a : a + chunk]
                s, s1, x, g = obs[tt], obs[tt + 1], obs[sub_idx[a : a + chunk]], obs[j_t[a : a + chunk]]
                m = len(s)
                z = base.value_net.goal_rep(base.pair_input(torch.cat([x, x, s1]), torch.cat([s, s1, s]))).float()
                w, z_next, z1 = z[:m], z[m : 2 * m], z[2 * m :]
                fast_mean = base.fast_scp(base.pair_input(g, s))[0].float()
                out["features"].append(enc_all[tt])
                out["goal_latent"].append(w)
                out["slow_advantage"].append(self.slow_advantage(enc_all[tt], enc_all[tt + 1], w, z_next))
                out["fast_reward"].append(fast_scp_reward(z1, fast_mean))
        return {k: torch.cat(v).cpu().numpy() for k, v in out.items()}

    def _check_latent_policy_input(self) -> None:
        """online.update=latent with pi_l's own encoder caches s_t per row: state vectors only, not frames."""
        if self.base.pixels:
            raise UserError("online.update=latent caches one latent row per transition, not frames: with pixel "
                            "observations set online.policy_encoder=value (pi_l over the value's frozen features)")

    def _inverse_dynamics_features(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """q's encoder on the change: the frame difference (pixels; the static scene cancels, so a move is seen alike
        wherever it happens) or [s_{t+1} - s_t ; s_t] (state vectors)."""
        base, enc = self.base, self.inverse_dynamics["encoder"]
        if base.pixels:
            return enc(base.obs_input(next_obs) - base.obs_input(obs)).float()
        s, s1 = obs.float(), next_obs.float()
        return enc(torch.cat([s1 - s, s], dim=-1)).float()

    def inverse_dynamics_update(self, obs: np.ndarray, next_obs: np.ndarray, actions: np.ndarray) -> dict[str, float]:
        """One Adam step of q(a | s_t, s_{t+1}) by maximum likelihood on online transitions
        (``online.passive_actions``; not in the paper). Returns its loss, -mean log q(a_t | s_t, s_{t+1})."""
        base, q = self.base, self.inverse_dynamics
        s, s1 = base.as_tensor(obs, "obs"), base.as_tensor(next_obs, "obs")
        a = self._actions_to_torch(actions)
        q.train()
        opt = self.optimizers["inverse_dynamics"]
        opt.zero_grad(set_to_none=True)
        with base.autocast():
            loss = -q["head"].log_prob(self._inverse_dynamics_features(s, s1), a).float().mean()
        if not torch.isfinite(loss):  # a non-finite batch is skipped; the next one steps
            return {"inverse_dynamics_loss": float("nan")}
        loss.backward()
        opt.step()
        return {"inverse_dynamics_loss": float(loss.detach())}

    @torch.no_grad()
    def label_actions(self, obs: np.ndarray, next_obs: np.ndarray, chunk: int = 512) -> np.ndarray:
        """q's mode for transitions (s_t, s_{t+1}): the actions the passive rows are trained with."""
        base, q = self.base, self.inverse_dynamics
        q.eval()
        out = []
        for a in range(0, len(obs), chunk):
            s, s1 = base.as_tensor(obs[a : a + chunk], "obs"), base.as_tensor(next_obs[a : a + chunk], "obs")
            with base.autocast():
                out.append(q["head"].act(self._inverse_dynamics_features(s, s1), 0.0).float().cpu().numpy())
        acts = np.concatenate(out) if out else np.zeros((0,), np.float32)
        return acts.astype(np.int64) if self.action_spec.kind == "discrete" else acts.astype(np.float32)

    def latent_losses(
        self, batch: dict[str, torch.Tensor], passive: dict[str, torch.Tensor] | None = None,
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """V_f's loss (Eq. 11) and pi_l's (Eq. 12) on cached transitions (:meth:`episode_latents` rows + actions).

        ``passive``: rows of the passive dataset with the inverse-dynamics model's actions
        (``online.passive_actions: inverse_dynamics``); V_f's and pi_l's losses are then means over both sets of rows.
        """
        losses: dict[str, torch.Tensor] = {}
        rows = batch if passive is None else {k: torch.cat([v, passive[k].to(v.dtype)]) for k, v in batch.items()}
        actions = rows["actions"]
        enc, w = rows["features"], rows["goal_latent"]
        r_f = rows["fast_reward"]
        # V_f's warm start reads the online rows only (the first ones)
        losses["fast_value_loss"], adv_fast = self.fast_value_loss_and_advantage(enc, w, r_f, len(batch["actions"]))
        adv_low = rows["slow_advantage"] if self.spec.slow_guidance else torch.zeros_like(adv_fast)
        if self.policy_encoder is None:
            state = enc
        elif "observations" in rows:  # pi_l's own encoder over the cached s_t
            state = self.policy_encoder(self.base.obs_input(rows["observations"])).float()
        else:
            raise ValueError("pi_l has an encoder of its own: the latent rows need s_t (\"observations\")")
        features = torch.cat([state, w], dim=-1)
        losses["policy_loss"], metrics = self.policy_loss_on_features(features, actions, adv_low, adv_fast)
        metrics.update({"adv_low_mean": adv_low.mean(), "adv_fast_mean": adv_fast.mean(),
                        "fast_reward_mean": r_f.mean()})
        return losses, metrics

    def latent_update(self, batch: dict[str, np.ndarray], passive: dict[str, np.ndarray] | None = None
                      ) -> dict[str, float]:
        """One gradient step of pi_l and V_f on cached transitions (and ``passive`` rows with inferred actions, see
        :meth:`latent_losses`); V, phi and the SCPs stay frozen.

        Not the paper's Algorithm 2, which fine-tunes V and the SCPs at every step: a CPU mode whose
        gradient steps cost two small MLPs instead of ~1,000 CNN passes (``online.update: latent``).
        """
        if self.policy_encoder is not None:
            self._check_latent_policy_input()
        dev = self.device
        tb = {k: torch.as_tensor(np.asarray(v)).to(dev) for k, v in batch.items()}
        tb["actions"] = tb["actions"].to(torch.int64 if self.action_spec.kind == "discrete" else torch.float32)
        pb = None if passive is None else {k: torch.as_tensor(np.asarray(passive[k])).to(dev) for k in batch}
        names = ["policy", "fast_value"]
        # only the heads step (walking the frozen CNNs' modules costs more than the MLPs)
        for m in (self.policy_head, self.fast_value, self.policy_encoder):
            if m is not None:
                m.train()
        for k in names:
            self.optimizers[k].zero_grad(set_to_none=True)
        losses, metrics = self.latent_losses(tb, pb)
        torch.stack(list(losses.values())).sum().backward()
        groups = {k: self._own_groups[k] for k in names}
        grad_norms = {f"grad_norm_{k}": gradient_norm(p).to(dev) for k, p in groups.items()}
        out = self._figures({**losses, **metrics, **grad_norms})
        if self._skip_nonfinite(out, [*losses, *grad_norms], "online (latent)", "lower agent.lr"):
            return out
        self._clip_gradients(groups, out)
        for k in names:
            self.optimizers[k].step()
        self.nonfinite_streak = 0
        self.num_updates += 1
        return out

    # ------------------------------------------------------------------ one gradient step

    def _actions_to_torch(self, actions: np.ndarray | None) -> torch.Tensor | None:
        if actions is None:
            return None
        dtype = torch.int64 if self.action_spec.kind == "discrete" else torch.float32
        return torch.as_tensor(np.asarray(actions)).to(self.device, dtype)

    def online_update(
        self,
        online_batch: Any | None,
        offline_batch: Any | None,
        online_actions: np.ndarray | None = None,
        offline_actions: np.ndarray | None = None,
    ) -> dict[str, float]:
        """One gradient step of Algorithm 2 (lines 10-16) on sampler batches, then Polyak (line 13).

        Returns the losses, diagnostics, gradient norms and ``skipped`` (1.0 when a NaN/Inf loss
        or gradient dropped the step). Raises NonFiniteLossError after
        ``agent.max_consecutive_nonfinite`` dropped steps in a row.
        """
        base = self.base
        on = base.batch_to_torch(online_batch) if online_batch is not None else None
        off = base.batch_to_torch(offline_batch) if offline_batch is not None else None
        self.train()
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        losses, metrics = self.online_losses(
            on, off, self._actions_to_torch(online_actions), self._actions_to_torch(offline_actions)
        )
        torch.stack([v.float() for v in losses.values()]).sum().backward()
        groups = self._groups()
        active_params = [p for k in self.active for p in groups[k]]
        if base.grad_sync is not None:
            base.grad_sync(active_params)
        grad_norms = {f"grad_norm_{k}": gradient_norm(groups[k]).to(self.device) for k in self.active}
        out = self._figures({**losses, **metrics, **grad_norms})  # one device sync for all the figures
        if self._skip_nonfinite(out, [*losses, *grad_norms], "online",
                                "lower agent.lr or check the data for NaN/Inf values"):
            return out

        self._clip_gradients({k: groups[k] for k in self.active}, out)
        for k in self.active:
            self.optimizers[k].step()
        if self.tune_value:  # Alg. 2 line 13
            polyak_update(base.target_value_net, base.value_net, self.cfg.target_update_rate)
        self.nonfinite_streak = 0
        self.num_updates += 1
        return out


