"""The loss functions against hand computations (Eqs. 5, 6, 11, 12 and the Polyak update)."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from vision_mscp.agents.losses import (
    awr_weight,
    expectile_loss,
    fast_scp_reward,
    fast_value_loss,
    policy_awr_loss,
    polyak_update,
    scp_awr_loss,
    value_loss,
)


def test_expectile_loss_weights_positive_errors_by_tau_and_negative_by_one_minus_tau():
    diff = torch.tensor([2.0, -1.0, 0.5, -3.0])
    out = expectile_loss(diff, 0.7)
    torch.testing.assert_close(out, torch.tensor([0.7 * 4.0, 0.3 * 1.0, 0.7 * 0.25, 0.3 * 9.0]))
    # tau = 0.5 is half the squared error
    torch.testing.assert_close(expectile_loss(diff, 0.5), 0.5 * diff**2)


def test_expectile_loss_takes_the_sign_from_sign_of_when_given():
    diff = torch.tensor([2.0, -1.0])
    out = expectile_loss(diff, 0.9, sign_of=torch.tensor([-5.0, 5.0]))
    torch.testing.assert_close(out, torch.tensor([0.1 * 4.0, 0.9 * 1.0]))


def test_value_loss_matches_hand_computation_with_min_over_target_heads_and_mask():
    gamma, tau = 0.9, 0.8
    v = torch.tensor([[-1.0, -2.0, 0.0], [-1.5, -2.5, 0.5]], requires_grad=True)
    next_vt = torch.tensor([[-2.0, -1.0, -4.0], [-3.0, -0.5, -6.0]])
    vt = torch.tensor([[-1.0, -10.0, 0.0], [-2.0, -10.0, 0.0]])
    rewards = torch.tensor([-1.0, -1.0, 0.0])
    masks = torch.tensor([1.0, 1.0, 0.0])
    loss, info = value_loss(v, next_vt, vt, rewards, masks, gamma, tau)

    expected = 0.0
    for i in range(3):
        q = rewards[i] + gamma * masks[i] * min(next_vt[0, i], next_vt[1, i])  # min over target heads
        adv = q - (vt[0, i] + vt[1, i]) / 2
        w = tau if adv >= 0 else 1 - tau
        for h in range(2):
            q_h = rewards[i] + gamma * masks[i] * next_vt[h, i]  # each head its own target
            expected += w * (q_h - v[h, i]) ** 2 / 3  # mean over batch, sum over heads
    torch.testing.assert_close(loss, expected.reshape(()))
    # sample 3 sits at its goal: mask 0, so its target is the reward (0) whatever V_target(s') says
    loss_other_next, _ = value_loss(v, next_vt.clone().index_fill_(1, torch.tensor([2]), 99.0), vt, rewards, masks, gamma, tau)
    torch.testing.assert_close(loss_other_next, loss)
    assert info["v_mean"].item() == pytest.approx(v.detach().mean().item())


def test_value_loss_sign_uses_min_not_max_of_target_heads():
    # heads disagree at s': the min makes adv negative (weight 1 - tau), the max would make it positive
    v = torch.zeros(2, 1)
    next_vt = torch.tensor([[-10.0], [10.0]])
    vt = torch.zeros(2, 1)
    rewards, masks = torch.tensor([0.0]), torch.tensor([1.0])
    loss, info = value_loss(v, next_vt, vt, rewards, masks, discount=1.0, expectile=0.9)
    assert info["value_adv_mean"].item() == pytest.approx(-10.0)
    torch.testing.assert_close(loss, torch.tensor(0.1 * 100.0 + 0.1 * 100.0))


def test_value_loss_gradient_reaches_only_the_online_values():
    v = torch.zeros(2, 4, requires_grad=True)
    next_vt = torch.randn(2, 4, requires_grad=True)
    vt = torch.randn(2, 4, requires_grad=True)
    loss, _ = value_loss(v, next_vt, vt, -torch.ones(4), torch.ones(4))
    loss.backward()
    assert v.grad is not None and v.grad.abs().sum() > 0
    assert next_vt.grad is None and vt.grad is None


def test_awr_weight_is_exp_of_scaled_advantage_clipped_at_100_and_detached():
    adv = torch.tensor([-1.0, 0.0, 2.0, 4.0, 1000.0], requires_grad=True)
    w = awr_weight(adv, beta=1.5, max_weight=100.0)
    torch.testing.assert_close(w, torch.tensor([math.exp(-1.5), 1.0, math.exp(3.0), 100.0, 100.0]))
    assert not w.requires_grad


def test_scp_awr_loss_matches_hand_computation():
    mean = torch.tensor([[0.0, 1.0], [2.0, -1.0]])
    log_std = torch.tensor([0.0, math.log(2.0)])
    target = torch.tensor([[1.0, 1.0], [2.0, 1.0]])
    adv = torch.tensor([0.5, 10.0])
    loss, weights = scp_awr_loss(mean, log_std, target, adv, beta=1.0, max_weight=100.0)
    normal = torch.distributions.Normal(mean, log_std.exp())
    logp = normal.log_prob(target).sum(-1)
    w = torch.tensor([math.exp(0.5), 100.0])
    torch.testing.assert_close(weights, w)
    torch.testing.assert_close(loss, -(w * logp).mean())


def test_scp_awr_loss_stops_gradient_at_target_and_advantage():
    mean = torch.zeros(3, 2, requires_grad=True)
    log_std = torch.zeros(2, requires_grad=True)
    target = torch.randn(3, 2, requires_grad=True)
    adv = torch.randn(3, requires_grad=True)
    loss, _ = scp_awr_loss(mean, log_std, target, adv)
    loss.backward()
    assert mean.grad is not None and log_std.grad is not None
    assert target.grad is None and adv.grad is None


def test_scp_awr_loss_pulls_the_mean_toward_the_higher_advantage_target():
    mean = torch.zeros(1, 2, requires_grad=True)
    log_std = torch.zeros(2)
    targets = torch.tensor([[1.0, 0.0], [-1.0, 0.0]])
    adv = torch.tensor([2.0, -2.0])  # the first target is better
    opt = torch.optim.SGD([mean], lr=0.1)
    for _ in range(200):
        opt.zero_grad()
        loss, _ = scp_awr_loss(mean.expand(2, 2), log_std, targets, adv)
        loss.backward()
        opt.step()
    # the AWR optimum is the weight-averaged target: (e^2 * 1 + e^-2 * -1) / (e^2 + e^-2) = tanh(2)
    torch.testing.assert_close(mean.detach(), torch.tensor([[math.tanh(2.0), 0.0]]), atol=1e-3, rtol=0)


def test_fast_scp_reward_is_negative_distance_to_renormalised_prediction():
    next_latent = torch.tensor([[2.0, 0.0, 0.0, 0.0], [0.0, 2.0, 0.0, 0.0]])  # length sqrt(4) = 2
    predicted = torch.tensor([[5.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    r = fast_scp_reward(next_latent, predicted)
    # row 0: same direction, so the re-normalised prediction equals the latent; row 1: orthogonal
    torch.testing.assert_close(r, torch.tensor([0.0, -math.sqrt(8.0)]))
    pred = predicted.clone().requires_grad_(True)
    assert not fast_scp_reward(next_latent, pred).requires_grad


def test_fast_value_loss_is_half_squared_error_to_the_detached_reward():
    v_f = torch.tensor([0.0, -1.0], requires_grad=True)
    r_f = torch.tensor([-1.0, -3.0], requires_grad=True)
    loss = fast_value_loss(v_f, r_f)
    torch.testing.assert_close(loss, torch.tensor((0.5 * 1.0 + 0.5 * 4.0) / 2))
    loss.backward()
    assert v_f.grad is not None and r_f.grad is None


def test_policy_awr_loss_combines_slow_and_fast_advantages():
    log_prob = torch.tensor([-1.0, -2.0, -0.5], requires_grad=True)
    adv_low = torch.tensor([0.5, -1.0, 3.0])
    adv_fast = torch.tensor([-0.1, 0.2, 1.0])
    loss, weights = policy_awr_loss(log_prob, adv_low, adv_fast, beta=2.0, fast_coef=3.0, max_weight=100.0)
    w = torch.tensor([math.exp(2 * (0.5 - 0.3)), math.exp(2 * (-1.0 + 0.6)), 100.0])
    torch.testing.assert_close(weights, w)
    torch.testing.assert_close(loss, -(w * log_prob.detach()).mean())
    loss.backward()
    torch.testing.assert_close(log_prob.grad, -w / 3)
    # C_f = 0 is HIQL's weight, exp(beta * A_l) clipped
    _, w_hiql = policy_awr_loss(log_prob, adv_low, adv_fast, beta=2.0, fast_coef=0.0)
    torch.testing.assert_close(w_hiql, awr_weight(adv_low, 2.0))


def test_polyak_update_moves_target_by_exactly_the_rate():
    torch.manual_seed(0)
    source, target = nn.Linear(3, 2), nn.Linear(3, 2)
    before = [p.detach().clone() for p in target.parameters()]
    polyak_update(target, source, rate=0.25)
    for t, b, s in zip(target.parameters(), before, source.parameters(), strict=True):
        torch.testing.assert_close(t, b + 0.25 * (s - b))
    polyak_update(target, source, rate=1.0)
    for t, s in zip(target.parameters(), source.parameters(), strict=True):
        torch.testing.assert_close(t, s)
