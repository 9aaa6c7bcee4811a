"""Heads: the goal representation phi, the value ensemble, the SCPs and the low-level policies.

Shapes: B is the batch, d the latent width (10 on Procgen maze). Every head takes features that
an encoder (``vision_mscp.nets.encoders``) produced; the agent composes encoders and heads.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from vision_mscp.nets.encoders import init_weights, mlp_layers

_LOG_2PI = math.log(2.0 * math.pi)

#: Scale of the policies' output layer at initialisation (the references' actors scale it by 1e-2).
POLICY_OUTPUT_INIT_SCALE = 1e-2


def length_normalize(z: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Scale each row of ``z`` to L2 length sqrt(d), d = z.shape[-1] (HIQL's goal-rep bottleneck)."""
    norm = torch.linalg.vector_norm(z, dim=-1, keepdim=True).clamp_min(eps)
    return z * (math.sqrt(z.shape[-1]) / norm)


def diag_gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """log N(x; mean, diag(exp(log_std))^2), summed over the last axis: shape (B,)."""
    z = (x - mean) * torch.exp(-log_std)
    return -0.5 * (z.pow(2) + 2.0 * log_std + _LOG_2PI).sum(-1)


class MLP(nn.Module):
    """Linear -> GELU (-> LayerNorm) per hidden size, then a final Linear to ``out_dim``."""

    def __init__(self, in_dim: int, hidden_dims: Sequence[int], out_dim: int, layer_norm: bool = True):
        super().__init__()
        layers, d = mlp_layers(in_dim, hidden_dims, layer_norm)
        self.net = nn.Sequential(*layers, nn.Linear(d, out_dim))
        self.out_dim = out_dim
        init_weights(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class GoalRepresentation(nn.Module):
    """phi([g ; s]) in R^d: encoder of the concatenation, Linear(d), L2-normalised to length sqrt(d).

    ``encoder`` sees goal and current observation concatenated on the channel axis (6 channels
    for RGB frames) or the feature axis (state vectors). Trained only by the value loss (Eq. 5).
    """

    def __init__(self, encoder: nn.Module, latent_dim: int = 10):
        super().__init__()
        self.encoder = encoder
        self.proj = nn.Linear(encoder.out_dim, latent_dim)
        self.latent_dim = latent_dim
        init_weights(self.proj)

    def forward(self, goal_and_state: torch.Tensor) -> torch.Tensor:
        return length_normalize(self.proj(self.encoder(goal_and_state)))


class ValueEnsemble(nn.Module):
    """``num_heads`` independent LayerNorm MLPs (512, 512, 512, 1) over the same input: out (num_heads, B)."""

    def __init__(
        self,
        in_dim: int,
        hidden_dims: Sequence[int] = (512, 512, 512),
        num_heads: int = 2,
        layer_norm: bool = True,
        output_bias: float = 0.0,
    ):
        """``output_bias``: each head's last bias at the start, so V starts near it (``agent.value_init``)."""
        super().__init__()
        self.heads = nn.ModuleList([MLP(in_dim, hidden_dims, 1, layer_norm) for _ in range(num_heads)])
        if output_bias != 0.0:
            for head in self.heads:
                nn.init.constant_(head.net[-1].bias, output_bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([head(x).squeeze(-1) for head in self.heads])


class GoalConditionedValue(nn.Module):
    """V(s, g) = ValueEnsemble([enc(s) ; phi([g ; s])]) (Eq. 5's V; two heads by default).

    The encoders are shared by the heads (as in the references); the Polyak target is a copy of
    this whole module.
    """

    def __init__(self, state_encoder: nn.Module, goal_rep: GoalRepresentation, ensemble: ValueEnsemble):
        super().__init__()
        self.state_encoder = state_encoder
        self.goal_rep = goal_rep
        self.ensemble = ensemble

    def forward(
        self, state: torch.Tensor, goal_and_state: torch.Tensor, return_goal_rep: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """``state``: encoder input for s; ``goal_and_state``: encoder input for [g ; s].

        Returns the heads' values (heads, B), and phi([g ; s]) (B, d) too with ``return_goal_rep``.
        """
        phi = self.goal_rep(goal_and_state)
        values = self.heads(self.state_encoder(state), phi)
        return (values, phi) if return_goal_rep else values

    def heads(self, state_features: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
        """The heads' values (heads, B) from enc(s) (B, F) and phi([g ; s]) (B, d) computed elsewhere."""
        return self.ensemble(torch.cat([state_features, phi], dim=-1))


class GaussianSCP(nn.Module):
    """A state-centric planner head: a diagonal Gaussian over the d-dim latent.

    The mean comes from an MLP over the features; the log-std is a learned vector that does not
    depend on the state (HIQL's high-level actor), clipped to [log_std_min, log_std_max].
    """

    def __init__(
        self,
        in_dim: int,
        latent_dim: int = 10,
        hidden_dims: Sequence[int] = (512, 512, 512),
        log_std_min: float = -5.0,
        log_std_max: float = 2.0,
        layer_norm: bool = False,
        mean_outputs: int | None = None,
    ):
        """``mean_outputs``: the MLP's output width, ``latent_dim`` unless a subclass reads more from it."""
        super().__init__()
        self.mean_net = MLP(in_dim, hidden_dims, mean_outputs or latent_dim, layer_norm)
        self.log_std_param = nn.Parameter(torch.zeros(latent_dim))
        self.log_std_min, self.log_std_max = float(log_std_min), float(log_std_max)
        self.latent_dim = latent_dim

    def log_std(self) -> torch.Tensor:
        """The clipped log-std, shape (d,)."""
        return self.log_std_param.clamp(self.log_std_min, self.log_std_max)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean (B, d), log_std (d,))."""
        return self.mean_net(features), self.log_std()

    def log_prob(self, features: torch.Tensor, latent: torch.Tensor) -> torch.Tensor:
        """log pi(latent | features), shape (B,)."""
        mean, log_std = self(features)
        return diag_gaussian_log_prob(mean, log_std, latent)

    def components(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The head as a one-component mixture: (means (B, 1, d), log_std (d,), logits (B, 1))."""
        mean, log_std = self(features)
        return mean[:, None], log_std, mean.new_zeros(mean.shape[0], 1)

    def sample(self, features: torch.Tensor, temperature: float = 0.0) -> torch.Tensor:
        """The mean (temperature 0) or a draw with std scaled by ``temperature``, float32, not re-normalised. A
        mixture (:class:`MixtureSCP`) takes its most probable component's mean, or with ``temperature`` > 0 first
        draws a component from its mixing weights (logits over ``temperature``)."""
        means, log_std, logits = self.components(features)
        mean, log_std = mixture_component(means, logits, temperature).float(), log_std.float()
        if temperature <= 0.0:
            return mean
        return mean + torch.randn_like(mean) * torch.exp(log_std) * temperature


def mixture_log_prob(means: torch.Tensor, log_std: torch.Tensor, logits: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """log sum_k softmax(logits)_k N(x; means_k, diag(exp(log_std))^2): shape (B,).

    ``means`` (B, K, d), ``log_std`` (d,) shared by the components, ``logits`` (B, K), ``x`` (B, d). With K = 1
    it is :func:`diag_gaussian_log_prob`.
    """
    per_component = diag_gaussian_log_prob(means, log_std, x[:, None])  # (B, K)
    return torch.logsumexp(F.log_softmax(logits, dim=-1) + per_component, dim=-1)


def mixture_component(means: torch.Tensor, logits: torch.Tensor, temperature: float = 0.0) -> torch.Tensor:
    """One component's mean per row, (B, d): the most probable one (temperature 0), else one drawn from
    softmax(logits / temperature)."""
    if temperature <= 0.0:
        k = logits.argmax(dim=-1)
    else:
        k = torch.distributions.Categorical(logits=logits / temperature).sample()
    return means[torch.arange(means.shape[0], device=means.device), k]


class MixtureSCP(GaussianSCP):
    """A state-centric planner head with ``num_components`` Gaussians over the d-dim latent (not in the paper).

    Where the recordings leave a state by two routes equally good (two ways round a wall), the paper's single
    Gaussian, fitted by Eq. 6's weighted likelihood, puts its mean between them: a latent that decodes to no
    state on either route, often to the robot's own. A mixture keeps one component per route. One MLP gives
    the K means and K mixing logits; the log-std is a learned vector shared by the components (as
    :class:`GaussianSCP`'s). Acting takes the most probable component's mean.
    """

    def __init__(
        self,
        in_dim: int,
        latent_dim: int = 10,
        hidden_dims: Sequence[int] = (512, 512, 512),
        log_std_min: float = -5.0,
        log_std_max: float = 2.0,
        num_components: int = 4,
        layer_norm: bool = False,
    ):
        if num_components < 2:
            raise ValueError(f"MixtureSCP needs 2 or more components, got {num_components}; use GaussianSCP for 1")
        super().__init__(in_dim, latent_dim, hidden_dims, log_std_min, log_std_max, layer_norm,
                         mean_outputs=num_components * (latent_dim + 1))
        self.num_components = int(num_components)

    def components(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(means (B, K, d), log_std (d,), mixing logits (B, K))."""
        out = self.mean_net(features)
        k, d = self.num_components, self.latent_dim
        return out[:, : k * d].reshape(-1, k, d), self.log_std(), out[:, k * d :]

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(the most probable component's mean (B, d), log_std (d,)): what acting and decoding read."""
        means, log_std, logits = self.components(features)
        return mixture_component(means, logits), log_std

    def log_prob(self, features: torch.Tensor, latent: torch.Tensor) -> torch.Tensor:
        """log pi(latent | features) under the mixture, shape (B,)."""
        means, log_std, logits = self.components(features)
        return mixture_log_prob(means, log_std, logits, latent)


class CategoricalPolicy(nn.Module):
    """pi_l(a | features) over ``num_actions`` discrete actions (Procgen maze)."""

    def __init__(self, in_dim: int, num_actions: int, hidden_dims: Sequence[int] = (512, 512, 512)):
        super().__init__()
        self.logits_net = MLP(in_dim, hidden_dims, num_actions, layer_norm=False)
        self.logits_net.net[-1].weight.data.mul_(POLICY_OUTPUT_INIT_SCALE)  # the first policy is near uniform
        self.num_actions = num_actions

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Logits (B, num_actions)."""
        return self.logits_net(features)

    def log_prob(self, features: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log pi(a | features) for integer actions (B,)."""
        logp = F.log_softmax(self(features).float(), dim=-1)
        return logp.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)

    def act(self, features: torch.Tensor, temperature: float = 0.0) -> torch.Tensor:
        """Argmax (temperature 0) or a sample from softmax(logits / temperature): (B,) int64."""
        logits = self(features).float()
        if temperature <= 0.0:
            return logits.argmax(-1)
        return torch.distributions.Categorical(logits=logits / temperature).sample()


class TanhGaussianPolicy(nn.Module):
    """pi_l(a | features) on [-1, 1]^A: tanh of a diagonal Gaussian (continuous control).

    The log-std is a learned state-independent vector by default (as the references' low-level
    actor); ``state_dependent_std`` predicts it from the features instead.
    """

    def __init__(
        self,
        in_dim: int,
        action_dim: int,
        hidden_dims: Sequence[int] = (512, 512, 512),
        log_std_min: float = -5.0,
        log_std_max: float = 2.0,
        state_dependent_std: bool = False,
    ):
        super().__init__()
        self.state_dependent_std = state_dependent_std
        out = 2 * action_dim if state_dependent_std else action_dim
        self.net = MLP(in_dim, hidden_dims, out, layer_norm=False)
        self.net.net[-1].weight.data.mul_(POLICY_OUTPUT_INIT_SCALE)  # the first means are near 0
        if not state_dependent_std:
            self.log_std_param = nn.Parameter(torch.zeros(action_dim))
        self.log_std_min, self.log_std_max = float(log_std_min), float(log_std_max)
        self.action_dim = action_dim

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pre-tanh (mean (B, A), log_std (B, A) or (A,))."""
        out = self.net(features).float()
        if self.state_dependent_std:
            mean, log_std = out.chunk(2, dim=-1)
        else:
            mean, log_std = out, self.log_std_param
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def log_prob(self, features: torch.Tensor, actions: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
        """log pi(a | features) with the tanh change of variables; actions are clipped to (-1, 1)."""
        mean, log_std = self(features)
        a = actions.float().clamp(-1.0 + eps, 1.0 - eps)
        u = torch.atanh(a)
        # log |d tanh(u) / du| = log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable form
        log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        return diag_gaussian_log_prob(mean, log_std, u) - log_det.sum(-1)

    def act(self, features: torch.Tensor, temperature: float = 0.0) -> torch.Tensor:
        """tanh(mean) (temperature 0) or tanh of a draw with std scaled by ``temperature``."""
        mean, log_std = self(features)
        if temperature <= 0.0:
            return torch.tanh(mean)
        return torch.tanh(mean + torch.randn_like(mean) * torch.exp(log_std) * temperature)
