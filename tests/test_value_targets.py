"""The value-target options for short episodes: truncated future offsets and the recorded path's bound."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vision_mscp.agents.losses import value_loss
from vision_mscp.agents.mscp import MSCPAgent
from vision_mscp.config import AgentConfig, NetworkConfig
from vision_mscp.data.dataset import EpisodeIndex
from vision_mscp.data.sampler import GoalSampler, truncated_geometric
from vision_mscp.errors import UserError

GAMMA = 0.9


def test_truncated_geometric_follows_the_conditional_law():
    rng = np.random.default_rng(0)
    limit = np.full(200_000, 4)
    k = truncated_geometric(rng, 0.3, limit)
    assert k.min() == 1 and k.max() == 4
    pmf = 0.3 * 0.7 ** np.arange(4)
    np.testing.assert_allclose(np.bincount(k, minlength=5)[1:] / len(k), pmf / pmf.sum(), atol=0.005)
    assert (truncated_geometric(rng, 0.3, np.ones(10)) == 1).all()  # no room: the next frame


def _sampler(future_offset: str, p_future: float = 1.0) -> GoalSampler:
    # three episodes of 11, 6 and 21 frames
    starts, stops = np.array([0, 11, 17]), np.array([11, 17, 38])
    frames = np.arange(38)[:, None].astype(np.float32)
    return GoalSampler(frames, EpisodeIndex(starts, stops), gamma=GAMMA, p_current=1.0 - p_future,
                       p_future=p_future, p_random=0.0, seed=1, future_offset=future_offset)


def test_truncated_offsets_stay_in_the_episode_without_piling_on_its_last_frame():
    clipped = _sampler("clipped_geometric").sample_indices(50_000)
    truncated = _sampler("truncated_geometric").sample_indices(50_000)
    for b in (clipped, truncated):
        last = _sampler("clipped_geometric").last_of[b.idx]
        assert ((b.value_goal_idx > b.idx) & (b.value_goal_idx <= last)).all()
    s = _sampler("clipped_geometric")
    on_last = lambda b: np.mean(b.value_goal_idx == s.last_of[b.idx])  # noqa: E731
    # a state r frames before its episode's end: the clipped law lands on the end w.p. gamma^(r-1), the
    # truncated law w.p. (1-gamma) gamma^(r-1) / (1 - gamma^r); with r = 1 both must take the last frame
    r = s.last_of[clipped.idx] - clipped.idx
    assert on_last(clipped) == pytest.approx(np.mean(GAMMA ** (r - 1)), abs=0.01)
    r = s.last_of[truncated.idx] - truncated.idx
    expected = np.mean((1 - GAMMA) * GAMMA ** (r - 1) / (1 - GAMMA**r))
    assert on_last(truncated) == pytest.approx(expected, abs=0.01)
    assert on_last(truncated) < on_last(clipped) - 0.1


def test_value_bounds_are_the_discounted_offset_ahead_in_the_episode_and_trivial_elsewhere():
    s = GoalSampler(np.zeros((38, 1), np.float32), EpisodeIndex(np.array([0, 11, 17]), np.array([11, 17, 38])),
                    gamma=GAMMA, p_current=0.2, p_future=0.3, p_random=0.5, seed=3)
    b = s.sample_indices(20_000)
    ep = np.searchsorted(np.array([11, 17, 38]), np.arange(38), side="right")
    same_ahead = (ep[b.value_goal_idx] == ep[b.idx]) & (b.value_goal_idx >= b.idx)
    k = b.value_goal_idx - b.idx
    want = np.where(same_ahead, -(1 - GAMMA ** np.maximum(k, 0)) / (1 - GAMMA), -1 / (1 - GAMMA))
    np.testing.assert_allclose(b.value_bounds, want, rtol=1e-6)
    assert (b.value_bounds[b.value_goal_idx == b.idx] == 0).all()  # at the goal: V = 0
    assert (~same_ahead).any() and (same_ahead & (k > 0)).any()  # both kinds drawn


def test_value_loss_regresses_onto_the_larger_of_the_bootstrap_and_the_bound():
    v = torch.tensor([[-5.0, -5.0, -5.0]], requires_grad=True)
    next_vt = torch.tensor([[-10.0, -2.0, -10.0]])
    vt = torch.tensor([[-5.0, -5.0, -5.0]])
    rewards, masks = torch.full((3,), -1.0), torch.ones(3)
    bounds = torch.tensor([-3.0, -9.0, -100.0])
    loss, _ = value_loss(v, next_vt, vt, rewards, masks, GAMMA, 0.5, bounds)
    # targets: max(-1 + 0.9 * (-10), -3) = -3; max(-2.8, -9) = -2.8; max(-10, -100) = -10
    targets = torch.tensor([-3.0, -2.8, -10.0])
    assert loss.item() == pytest.approx((0.5 * (targets - v[0].detach()) ** 2).mean().item(), rel=1e-6)
    plain, _ = value_loss(v, next_vt, vt, rewards, masks, GAMMA, 0.5)
    targets = torch.tensor([-10.0, -2.8, -10.0])
    assert plain.item() == pytest.approx((0.5 * (targets - v[0].detach()) ** 2).mean().item(), rel=1e-6)


@pytest.mark.parametrize("on", [False, True])
def test_the_agent_passes_the_bounds_to_eq5_only_when_asked(on, monkeypatch):
    import vision_mscp.agents.mscp as mscp

    seen = []
    real = mscp.value_loss

    def spy(*args, **kwargs):
        seen.append(args[7] if len(args) > 7 else kwargs.get("lower_bounds"))
        return real(*args, **kwargs)

    monkeypatch.setattr(mscp, "value_loss", spy)
    net = NetworkConfig(value_hidden_dims=(16,), scp_hidden_dims=(16,), goal_rep_mlp_dims=(16,))
    agent = MSCPAgent((1,), net, AgentConfig(trajectory_value_bound=on, discount=GAMMA), seed=0)
    batch = _sampler("clipped_geometric", p_future=0.5).sample(8, ks=agent.target_offsets)
    agent.pretrain_update(batch)
    assert len(seen) == 1
    if on:
        np.testing.assert_allclose(seen[0].cpu().numpy(), batch.value_bounds)
    else:
        assert seen[0] is None


# ----------------------------------------------------------------------------- agent.next_frame_coef


def test_the_contrast_scores_the_next_frame_over_the_batch_and_the_frames_around_it():
    from vision_mscp.agents.losses import next_frame_contrast_loss

    keys = torch.eye(4)
    no = torch.zeros(4, dtype=torch.bool)
    # queries equal to their own next frame's key: every row right, a loss near 0 (logits 10 against 0)
    loss, acc = next_frame_contrast_loss(keys.clone(), keys, keys.roll(1, 0), keys.roll(2, 0), no, no, 0.1)
    assert acc.item() == 1.0
    assert loss.item() == pytest.approx(float(np.log(1 + 5 * np.exp(-10.0))), rel=2e-3)
    # a query that points at s_t's key: wrong, unless s_t shows the same frame as s_{t+1} (then left out)
    q = keys.roll(1, 0)
    _, acc = next_frame_contrast_loss(q, keys, keys.roll(1, 0), keys.roll(2, 0), no, no, 0.1)
    assert acc.item() == 0.0
    loss_masked, _ = next_frame_contrast_loss(keys.clone(), keys, keys, keys.roll(2, 0),
                                              torch.ones(4, dtype=torch.bool), no, 0.1)
    assert loss_masked.item() == pytest.approx(float(np.log(1 + 4 * np.exp(-10.0))), rel=2e-3)


def test_samplers_with_previous_gather_the_frame_before_within_the_episode():
    frames = np.arange(38, dtype=np.float32)[:, None]
    s = GoalSampler(frames, EpisodeIndex(np.array([0, 11, 17]), np.array([11, 17, 38])), seed=0, with_previous=True)
    b = s.sample(4000)
    starts = np.isin(b.idx, [0, 11, 17])
    assert (b.previous_idx[starts] == b.idx[starts]).all() and starts.any()
    assert (b.previous_idx[~starts] == b.idx[~starts] - 1).all()
    np.testing.assert_array_equal(b.previous_observations[:, 0], frames[b.previous_idx, 0])
    assert GoalSampler(frames, EpisodeIndex(np.array([0]), np.array([38])), seed=0).sample(4).previous_observations is None


def test_the_contrast_trains_the_state_encoder_and_phi_only_when_its_coefficient_is_positive():
    net = NetworkConfig(value_hidden_dims=(16,), scp_hidden_dims=(16,), goal_rep_mlp_dims=(16,), mlp_encoder_dims=(8,))
    off = MSCPAgent((1,), net, AgentConfig(discount=GAMMA), seed=0)
    on = MSCPAgent((1,), net, AgentConfig(discount=GAMMA, next_frame_coef=1.0), seed=0)
    assert off.next_frame_head is None and on.next_frame_head is not None
    assert set(off.state_dict()) < set(on.state_dict())  # runs without the option load as before
    frames = np.cumsum(np.random.default_rng(0).normal(size=(38, 1)), axis=0).astype(np.float32)
    s = GoalSampler(frames, EpisodeIndex(np.array([0, 11, 17]), np.array([11, 17, 38])), seed=0, with_previous=True)
    tb = on.batch_to_torch(s.sample(16, ks=on.target_offsets))
    loss, _ = on.next_frame_loss(tb)
    loss.backward()
    for module in (on.value_net.state_encoder, on.value_net.goal_rep, on.next_frame_head):
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters()), module
    out = on.pretrain_update(s.sample(16, ks=on.target_offsets))
    assert out["next_frame_loss"] > 0 and out["skipped"] == 0.0
    with pytest.raises(UserError, match="previous_observations"):
        plain = GoalSampler(frames, EpisodeIndex(np.array([0, 11, 17]), np.array([11, 17, 38])), seed=0)
        on.pretrain_update(plain.sample(16, ks=on.target_offsets))
