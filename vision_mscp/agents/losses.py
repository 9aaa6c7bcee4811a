"""MSCP's losses, one small pure function per equation of the paper.

Conventions: tensors are float32; B is the batch, H the number of value heads, d the latent
width. Every quantity that the paper treats as a fixed target (bootstrapped values, advantages,
latent targets, intrinsic rewards) is detached inside the function that uses it, so a caller
cannot leak a gradient into it by mistake.
"""

from __future__ import annotations

import torch
from torch import nn

from vision_mscp.nets.heads import diag_gaussian_log_prob, length_normalize, mixture_log_prob


def expectile_loss(diff: torch.Tensor, expectile: float, sign_of: torch.Tensor | None = None) -> torch.Tensor:
    """Elementwise L2^tau(x) = |tau - 1(x < 0)| x^2 (Eq. 5).

    Args:
        diff: the regression error x = target - prediction.
        expectile: tau; 0.5 gives half the squared error.
        sign_of: where given, the weight's sign test uses this tensor instead of ``diff``.
            HIQL (and the MSCP reference) pass the ensemble advantage
            r + gamma * mask * min_i V_target_i(s') - mean_i V_target_i(s), so both heads share
            one weighting while each regresses to its own target.
    """
    x = diff if sign_of is None else sign_of
    weight = torch.where(x >= 0, expectile, 1.0 - expectile)
    return weight * diff.pow(2)


def value_loss(
    v: torch.Tensor,
    next_v_target: torch.Tensor,
    v_target: torch.Tensor,
    rewards: torch.Tensor,
    masks: torch.Tensor,
    discount: float | torch.Tensor = 0.99,
    expectile: float = 0.7,
    lower_bounds: torch.Tensor | None = None,
    bound_is_target: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """GCAF-IQL value loss (Eq. 5) for an ensemble, in the form of the HIQL reference.

    Args:
        v: V_i(s, g) of the online heads, (H, B), with gradient.
        next_v_target: target-network heads at s', (H, B).
        v_target: target-network heads at s, (H, B) (only for the expectile's sign).
        rewards: r(s, g), 0 at the goal else -1, (B,).
        masks: 0 at the goal else 1, (B,).
        discount: gamma, or a (B,) tensor of per-sample discounts gamma^m for n-step targets (where
            ``rewards`` then holds the m steps' discounted sum).
        lower_bounds: optional (B,) lower bounds of V(s, g) from the recorded path (not in the paper;
            ``agent.trajectory_value_bound``): every target q becomes max(q, bound).
        bound_is_target: optional (B,) bool (not in the paper; ``agent.graph_value_target``): where True
            the target is the bound itself, the frame graph's shortest recorded path, instead of max(q, bound).

    Head i regresses to its own target q_i = r + gamma * mask * V_target_i(s'); the expectile
    weight's sign comes from adv = r + gamma * mask * min_i V_target_i(s') - mean_i V_target_i(s).
    The loss is the sum over heads of the batch means. Returns (loss, diagnostics).
    """
    next_v_target, v_target = next_v_target.detach(), v_target.detach()
    rewards, masks = rewards.detach(), masks.detach()
    q_heads = rewards + discount * masks * next_v_target
    q = rewards + discount * masks * next_v_target.min(dim=0).values
    if lower_bounds is not None:  # the recorded path's bound, a deviation from Eq. 5
        bounds = lower_bounds.detach()
        q_heads, q = torch.maximum(q_heads, bounds), torch.maximum(q, bounds)
        if bound_is_target is not None:  # the graph's distance as the target: what Eq. 5 tends to as tau -> 1
            known = bound_is_target.detach().bool()
            q_heads, q = torch.where(known, bounds, q_heads), torch.where(known, bounds, q)
    adv = q - v_target.mean(dim=0)
    loss = expectile_loss(q_heads - v, expectile, sign_of=adv.expand_as(v)).mean(dim=1).sum()
    v_mean = v.detach().mean(dim=0)
    info = {
        "v_mean": v_mean.mean(),
        "v_min": v_mean.min(),
        "v_max": v_mean.max(),
        "value_adv_mean": adv.mean(),
    }
    return loss, info


def awr_weight(advantage: torch.Tensor, beta: float = 1.0, max_weight: float = 100.0) -> torch.Tensor:
    """min(exp(beta * A), max_weight), detached (the AWR weight of Eqs. 6 and 12)."""
    return torch.exp(beta * advantage.detach()).clamp(max=max_weight)


def scp_awr_loss(
    mean: torch.Tensor,
    log_std: torch.Tensor,
    target: torch.Tensor,
    advantage: torch.Tensor,
    beta: float = 1.0,
    max_weight: float = 100.0,
    logits: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """AWR extraction of a k-SCP (Eq. 6), as a loss to minimise.

    -mean_B[ min(exp(beta * A^(k)), max_weight) * log N(target; mean, exp(log_std)) ] with
    A^(k) = V(s_{t+k}, g) - V(s_t, g) (r and gamma absorbed into beta, as in HIQL) and
    target = phi([s_{t+k} ; s_t]). Target and advantage are stop-gradient. Returns (loss, weights).
    With ``logits`` (B, K), ``mean`` is the (B, K, d) means of a mixture SCP
    (:class:`~vision_mscp.nets.heads.MixtureSCP`) and the likelihood is the mixture's.
    """
    weights = awr_weight(advantage, beta, max_weight)
    if logits is None:
        log_prob = diag_gaussian_log_prob(mean, log_std, target.detach())
    else:
        log_prob = mixture_log_prob(mean, log_std, logits, target.detach())
    return -(weights * log_prob).mean(), weights


def fast_scp_reward(next_latent: torch.Tensor, predicted_next: torch.Tensor) -> torch.Tensor:
    """Fast-SCP intrinsic reward r_f = -|| phi([s_{t+1} ; s_t]) - s~_{t+1} ||_2 (Sec. 4.2), detached.

    ``predicted_next`` is the fast SCP's mean, re-normalised here to length sqrt(d) like every
    latent goal; ``next_latent`` is phi([s_{t+1} ; s_t]) (already of that length). Shape (B,).
    """
    predicted = length_normalize(predicted_next.detach())
    return -torch.linalg.vector_norm(next_latent.detach() - predicted, dim=-1)


def fast_value_loss(v_fast: torch.Tensor, fast_reward: torch.Tensor, expectile: float = 0.5) -> torch.Tensor:
    """Regression of V_f(s, w) on the one-step fast-SCP reward r_f (Eq. 11): no bootstrap.

    The paper writes an L2 error; the reference uses an expectile loss with tau = 0.5, which is
    half the squared error. ``fast_reward`` is detached.
    """
    return expectile_loss(fast_reward.detach() - v_fast, expectile).mean()


def policy_awr_loss(
    log_prob: torch.Tensor,
    adv_low: torch.Tensor,
    adv_fast: torch.Tensor,
    beta: float = 1.0,
    fast_coef: float = 3.0,
    max_weight: float = 100.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The low-level policy's multiscale AWR objective (Eq. 12), as a loss to minimise.

    -mean_B[ min(exp(beta * (A_l + C_f * A_f)), max_weight) * log pi_l(a_t | s_t, w) ] with
    A_l = V(s_{t+1}, w) - V(s_t, w) (slow-SCP guidance) and A_f = r_f - V_f(s_t, w) (fast-SCP
    guidance). C_f = 0 is HIQL; passing zeros for ``adv_low`` is the "w/o A_l" ablation.
    Returns (loss, weights).
    """
    weights = awr_weight(adv_low.detach() + fast_coef * adv_fast.detach(), beta, max_weight)
    return -(weights * log_prob).mean(), weights


def next_frame_contrast_loss(
    query: torch.Tensor,
    next_keys: torch.Tensor,
    current_keys: torch.Tensor,
    previous_keys: torch.Tensor,
    current_is_next: torch.Tensor,
    previous_is_next: torch.Tensor,
    temperature: float = 0.1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """InfoNCE that picks s_{t+1} out of the batch's next frames and the two frames around it (not in the paper).

    Row i's query (from [enc(s_t) ; phi([x ; s_t])], x a frame ahead on the path) must score its own next
    frame's key above every other row's next frame (easy negatives: other places and levels) and above
    s_t's and s_{t-1}'s keys (hard negatives: where the agent was, one move away). A hard negative that
    shows the same frame as s_{t+1} (a blocked move, a step back) is left out. Cosine scores over
    ``temperature``; the keys carry gradient, so the state encoder cannot collapse to a constant.
    All tensors (B, D) but the masks (B,). Returns (loss, accuracy of the argmax).
    """
    q = torch.nn.functional.normalize(query, dim=-1)
    k1, k0, km = (torch.nn.functional.normalize(k, dim=-1) for k in (next_keys, current_keys, previous_keys))
    hard = torch.stack([(q * k0).sum(-1).masked_fill(current_is_next, float("-inf")),
                        (q * km).sum(-1).masked_fill(previous_is_next, float("-inf"))], dim=1)
    logits = torch.cat([q @ k1.T, hard], dim=1) / temperature
    target = torch.arange(len(q), device=q.device)
    loss = torch.nn.functional.cross_entropy(logits, target)
    return loss, (logits.argmax(dim=1) == target).float().mean().detach()


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, rate: float = 0.005) -> None:
    """target <- rate * source + (1 - rate) * target, for every parameter (Algorithm 3, line 8).

    Buffers (none in these networks) are copied.
    """
    t_params = list(target.parameters())
    s_params = list(source.parameters())
    if len(t_params) != len(s_params):
        raise ValueError("target and source have different parameter lists")
    if hasattr(torch, "_foreach_lerp_"):
        torch._foreach_lerp_(t_params, s_params, rate)
    else:  # pragma: no cover - older torch
        for t, s in zip(t_params, s_params, strict=True):
            t.lerp_(s, rate)
    for tb, sb in zip(target.buffers(), source.buffers(), strict=True):
        tb.copy_(sb)
