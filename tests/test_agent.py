"""MSCPAgent: the pretraining step learns a chain, gradients go where Algorithm 3 says, NaN guard."""

from __future__ import annotations

import io
import math
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from scipy.stats import spearmanr

from vision_mscp.agents import MSCPAgent, NonFiniteLossError
from vision_mscp.agents.mscp import Planner
from vision_mscp.config import AgentConfig, NetworkConfig, load_config
from vision_mscp.errors import UserError

N = 8  # states on the chain 0 -> 1 -> ... -> N-1
H = 3  # slow horizon
SIZE = 16  # frame size of the pixel chain
pytestmark = pytest.mark.usefixtures("one_torch_thread")  # shared cores: see conftest.py


def one_hot(i: np.ndarray) -> np.ndarray:
    return np.eye(N, dtype=np.float32)[i]


def render(i: np.ndarray) -> np.ndarray:
    """Frames of the chain: state k is a bright 2-pixel column at x = 2k."""
    img = np.zeros((len(i), SIZE, SIZE, 3), np.uint8)
    for j, k in enumerate(i):
        img[j, :, 2 * k : 2 * k + 2, :] = 255
    return img


def chain_batch(obs_fn, h: int = H):
    """Every (t, g) pair with g >= t on a forward chain, as the sampler would label it."""
    t = np.repeat(np.arange(N), N)
    g = np.tile(np.arange(N), N)
    keep = g >= t
    t, g = t[keep], g[keep]
    obs = obs_fn(np.arange(N))
    nxt = np.minimum(t + 1, N - 1)
    at_goal = (g == t).astype(np.float32)
    planner_goal = np.minimum(np.maximum(g, t + 1), N - 1)
    batch = SimpleNamespace(
        observations=obs[t],
        next_observations=obs[nxt],
        value_goals=obs[g],
        rewards=at_goal - 1.0,
        masks=1.0 - at_goal,
        planner_goals=obs[planner_goal],
        targets={k: obs[np.minimum(t + k, planner_goal)] for k in (1, h)},
    )
    return batch, t, g


def state_agent(seed: int = 0, scp_components: int = 1, **agent_kw) -> MSCPAgent:
    net = NetworkConfig(goal_rep_mlp_dims=(64,), value_hidden_dims=(64, 64), scp_hidden_dims=(32,), latent_dim=4,
                        scp_components=scp_components)
    kw = {"lr": 3e-3, "target_update_rate": 0.05, "slow_horizon": H} | agent_kw
    return MSCPAgent((N,), net, AgentConfig(**kw), seed=seed)


def pixel_agent(seed: int = 0, channels_last: bool = True) -> MSCPAgent:
    net = NetworkConfig(
        pixel_encoder="impala_small", encoder_proj_dim=32, value_hidden_dims=(64, 64), scp_hidden_dims=(32,),
        latent_dim=10, channels_last=channels_last,
    )
    return MSCPAgent((SIZE, SIZE, 3), net, AgentConfig(lr=1e-3, target_update_rate=0.05, slow_horizon=H), seed=seed)


def clone_params(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def test_pretrain_update_fits_the_chain_value_with_distance_ordering():
    batch, t, g = chain_batch(one_hot)
    agent = state_agent()
    losses = [agent.pretrain_update(batch)["value_loss"] for _ in range(120)]
    assert np.mean(losses[-10:]) < 0.1 * losses[0]
    v = agent.value(batch.observations, batch.value_goals).numpy()
    assert spearmanr(v, -(g - t)).statistic > 0.95
    # toward the last state, V increases along the chain and is about 0 at the goal itself
    obs = one_hot(np.arange(N))
    v_end = agent.value(obs, np.repeat(obs[-1:], N, axis=0)).numpy()
    assert np.all(np.diff(v_end) > 0)
    assert abs(v_end[-1]) < 0.5
    optimum = -(1 - 0.99 ** (N - 1)) / (1 - 0.99)  # -sum of gamma^i over the 7 steps to the goal
    assert v_end[0] == pytest.approx(optimum, abs=1.5)


def test_value_loss_bootstraps_from_the_batch_n_step_state_and_discount():
    """The value loss reads value_next_observations and value_discounts where a batch has them
    (agent.value_n_step > 1); without them it is the one-step target of next_observations."""
    batch, t, g = chain_batch(one_hot)
    agent = state_agent()
    one_step = agent.pretrain_losses(agent.batch_to_torch(batch), with_scps=False)[0]["value_loss"]
    explicit = SimpleNamespace(**vars(batch), value_next_observations=batch.next_observations.copy(),
                               value_discounts=np.full(len(t), 0.99, np.float32))
    same = agent.pretrain_losses(agent.batch_to_torch(explicit), with_scps=False)[0]["value_loss"]
    torch.testing.assert_close(same, one_step)
    m = np.minimum(np.minimum(t + 3, g), N - 1) - t  # a 3-step batch: other bootstrap states and discounts
    three = SimpleNamespace(**vars(batch), value_next_observations=one_hot(t + m),
                            value_discounts=(0.99 ** m).astype(np.float32))
    other = agent.pretrain_losses(agent.batch_to_torch(three), with_scps=False)[0]["value_loss"]
    assert abs(other.item() - one_step.item()) > 1e-4


def test_pixel_agent_learns_value_ordering_on_rendered_chain():
    batch, t, g = chain_batch(render)
    agent = pixel_agent()
    for _ in range(50):
        metrics = agent.pretrain_update(batch)
    assert metrics["skipped"] == 0.0 and all(math.isfinite(x) for x in metrics.values())
    v = agent.value(batch.observations, batch.value_goals).numpy()
    assert spearmanr(v, -(g - t)).statistic > 0.85


@pytest.mark.parametrize("scp_components", [1, 3])
def test_slow_and_fast_scps_fit_their_latent_targets(scp_components):
    """Each SCP's mean approaches phi([s_{min(t+k, g)} ; s_t]) for its own k (h for the slow, 1 for the fast),
    computed here from the chain's indices and the value's goal representation, not from the batch's targets
    or the agent's own metrics; and it ends nearer its own target than the other SCP's where the two differ.
    With 3 components (``network.scp_components``) the acting mean is the most probable component's."""
    batch, t, g = chain_batch(one_hot)
    pg = np.minimum(np.maximum(g, t + 1), N - 1)  # the chain's planner goals, by hand
    s = one_hot(t)
    ahead = pg > t + 1  # here the 1-step and the h-step targets are different states
    agent = state_agent(scp_components=scp_components)
    assert getattr(agent.slow_scp.head, "num_components", 1) == scp_components

    def errors() -> dict[str, dict[int, float]]:
        out = {}
        for name in ("slow", "fast"):
            pred = agent.plan(s, one_hot(pg), name)
            out[name] = {k: (pred - agent.goal_rep(one_hot(np.minimum(t + k, pg)), s)).pow(2).sum(-1)[ahead].mean().item()
                         for k in (1, H)}
        return out

    first = errors()
    for _ in range(150):
        agent.pretrain_update(batch)
    last = errors()
    for name, k, other in (("slow", H, 1), ("fast", 1, H)):
        assert last[name][k] < 0.5 * first[name][k], name
        assert last[name][k] < 0.5 * last[name][other], f"{name} SCP fits the other SCP's target"
    last_metrics = agent.pretrain_update(batch)
    assert last_metrics["slow_log_std_mean"] < 0.0 and last_metrics["fast_log_std_mean"] < 0.0  # more confident than 1


def test_mixture_scps_plan_on_the_sphere_and_round_trip():
    """network.scp_components > 1: plan() keeps returning latents of length sqrt(d), a drawn component with
    temperature, and the weights reload; 0 fails validation naming the key."""
    batch, t, g = chain_batch(one_hot)
    agent = state_agent(scp_components=3)
    for _ in range(5):
        agent.pretrain_update(batch)
    s, pg = one_hot(t[:6]), one_hot(np.minimum(np.maximum(g[:6], t[:6] + 1), N - 1))
    for temperature in (0.0, 1.0):
        z = agent.plan(s, pg, "slow", temperature)
        torch.testing.assert_close(torch.linalg.vector_norm(z, dim=-1), torch.full((6,), 2.0))
    twin = state_agent(seed=1, scp_components=3)
    assert not torch.allclose(twin.plan(s, pg, "slow"), agent.plan(s, pg, "slow"))
    twin.load_state_dict(agent.state_dict())
    torch.testing.assert_close(twin.plan(s, pg, "slow"), agent.plan(s, pg, "slow"))
    with pytest.raises(ValueError, match="network.scp_components"):
        NetworkConfig(scp_components=0).validate()


def test_update_steps_every_network_and_moves_target_by_the_polyak_rate():
    batch, _, _ = chain_batch(render)
    agent = pixel_agent()
    before = {name: clone_params(getattr(agent, name)) for name in ("value_net", "slow_scp", "fast_scp")}
    target_before = clone_params(agent.target_value_net)
    agent.pretrain_update(batch)
    for name, params in before.items():
        assert any(not torch.equal(a, b) for a, b in zip(params, getattr(agent, name).parameters(), strict=True)), name
    rate = agent.cfg.target_update_rate
    for tb, t_new, online in zip(target_before, agent.target_value_net.parameters(), agent.value_net.parameters(),
                                 strict=True):
        torch.testing.assert_close(t_new, tb + rate * (online.detach() - tb))
    assert agent.num_updates == 1


@pytest.mark.parametrize(("limit", "scp_limit"), [(0.0, -1.0), (1e-2, -1.0), (1e6, -1.0), (1e-2, 0.0), (0.0, 1e-2)])
def test_max_grad_norm_clips_what_each_optimizer_steps_and_logs_the_raw_norm(limit, scp_limit):
    batch, _, _ = chain_batch(one_hot)
    agent = state_agent(max_grad_norm=limit, scp_max_grad_norm=scp_limit)
    seen = {}
    for name, opt in agent.optimizers.items():
        def spy(*args, _name=name, _opt=opt, _step=opt.step, **kwargs):
            grads = [p.grad for group in _opt.param_groups for p in group["params"] if p.grad is not None]
            seen[_name] = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads])).item()
            return _step(*args, **kwargs)
        opt.step = spy
    out = agent.pretrain_update(batch)
    assert set(seen) == set(agent.optimizers)
    for name, norm in seen.items():
        raw = out[f"grad_norm_{name}"]
        assert raw > 1e-2  # the small limit does clip every network
        own = scp_limit if name.endswith("_scp") and scp_limit >= 0 else limit  # negative: as the value's
        expected = raw if own == 0 or raw <= own else own
        assert norm == pytest.approx(expected, rel=1e-3), name


def test_scp_update_every_k_steps_the_planners_only_every_kth_update():
    batch, _, _ = chain_batch(one_hot)
    agent = state_agent(scp_update_every=3)
    changed = {"value_net": [], "slow_scp": [], "fast_scp": []}
    for _ in range(6):
        before = {name: clone_params(getattr(agent, name)) for name in changed}
        out = agent.pretrain_update(batch)
        for name, params in before.items():
            changed[name].append(any(not torch.equal(a, b) for a, b in
                                     zip(params, getattr(agent, name).parameters(), strict=True)))
        assert ("slow_scp_loss" in out) == changed["slow_scp"][-1]  # figures only when the SCPs trained
    assert changed["value_net"] == [True] * 6
    assert changed["slow_scp"] == changed["fast_scp"] == [True, False, False, True, False, False]
    assert agent.optimizers["slow_scp"].state_dict()["state"][0]["step"] == 2  # Adam stepped twice
    with pytest.raises(ValueError, match="scp_update_every"):
        AgentConfig(scp_update_every=0).validate()


def test_scp_start_step_holds_the_planners_back_until_that_step():
    batch, _, _ = chain_batch(one_hot)
    agent = state_agent(scp_start_step=3, scp_update_every=2)
    changed = []
    for _ in range(7):
        before = clone_params(agent.slow_scp)
        out = agent.pretrain_update(batch)
        changed.append(any(not torch.equal(a, b) for a, b in zip(before, agent.slow_scp.parameters(), strict=True)))
        assert ("slow_scp_loss" in out) == changed[-1] == ("slow_feature_std" in out)
    assert changed == [False, False, False, False, True, False, True]  # steps 4 and 6: from 3 on, every 2nd
    with pytest.raises(ValueError, match=r"^agent.scp_start_step must be >= 0"):
        AgentConfig(scp_start_step=-1).validate()


def test_the_planners_feature_spread_is_the_encoders_std_over_the_batch():
    """slow_feature_std: 0 where the encoder gives every (g, s) the same features (a collapsed planner)."""
    batch, _, _ = chain_batch(one_hot)
    agent = state_agent()
    assert isinstance(agent.slow_scp, Planner) and isinstance(agent.fast_scp, Planner)  # the class, not a wrapper
    out = agent.pretrain_update(batch)
    tb = agent.batch_to_torch(batch)
    with torch.no_grad():
        features = agent.slow_scp.encoder(agent.pair_input(tb.planner_goals, tb.observations))
    assert out["slow_feature_std"] > 0.01

    class SameFeatures(torch.nn.Module):  # an encoder whose output no longer depends on its input
        def __init__(self, dim: int):
            super().__init__()
            self.value = torch.nn.Parameter(torch.ones(dim))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.value.expand(len(x), -1)

    agent.slow_scp.encoder = SameFeatures(features.shape[1])
    collapsed = agent.pretrain_update(batch)
    assert collapsed["slow_feature_std"] == pytest.approx(0.0, abs=1e-6) and collapsed["fast_feature_std"] > 0.01
    assert features.std(dim=0).mean().item() == pytest.approx(out["slow_feature_std"], rel=1e-4)


@pytest.mark.parametrize("pixels", [False, True])
def test_scp_batch_norm_is_in_both_planners_only_and_its_statistics_travel_with_the_weights(pixels):
    """network.scp_batch_norm: the planners' encoders learn batch statistics; acting uses the running ones."""
    if pixels:
        batch, _, _ = chain_batch(render)
        net = NetworkConfig(pixel_encoder="impala_small", encoder_proj_dim=32, value_hidden_dims=(64, 64),
                            scp_hidden_dims=(32,), latent_dim=10, scp_batch_norm=True)
        shape = (SIZE, SIZE, 3)
    else:
        batch, _, _ = chain_batch(one_hot)
        net = NetworkConfig(goal_rep_mlp_dims=(64,), value_hidden_dims=(64, 64), scp_hidden_dims=(32,), latent_dim=4,
                            mlp_encoder_dims=(16,), scp_batch_norm=True)
        shape = (N,)
    agent = MSCPAgent(shape, net, AgentConfig(lr=1e-3, slow_horizon=H), seed=0)

    def norms(module: torch.nn.Module) -> list[torch.nn.BatchNorm1d]:
        return [m for m in module.modules() if isinstance(m, torch.nn.BatchNorm1d)]

    assert len(norms(agent.slow_scp.encoder)) == len(norms(agent.fast_scp.encoder)) == 1
    assert not norms(agent.value_net) and not norms(agent.slow_scp.head)
    bn = norms(agent.slow_scp.encoder)[0]
    before = bn.running_mean.clone()
    out = agent.pretrain_update(batch)
    assert out["slow_feature_std"] > 0.5  # standardised pre-activations: the features vary with (g, s)
    assert not torch.equal(bn.running_mean, before) and int(bn.num_batches_tracked) == 1
    agent.eval()
    tb = agent.batch_to_torch(batch)
    one = agent.plan(tb.observations[:1], tb.planner_goals[:1])  # one state at a time, as when acting
    torch.testing.assert_close(agent.plan(tb.observations[:3], tb.planner_goals[:3])[:1], one)
    twin = MSCPAgent(shape, net, AgentConfig(lr=1e-3, slow_horizon=H), seed=1)
    buf = io.BytesIO()  # through torch.save, as a model file would
    torch.save(agent.state_dict(), buf)
    buf.seek(0)
    twin.load_state_dict(torch.load(buf, weights_only=True))
    twin.eval()
    torch.testing.assert_close(twin.plan(tb.observations[:1], tb.planner_goals[:1]), one)


@pytest.mark.parametrize("rates, expected", [
    ({"scp_lr": 1e-4}, (1e-3, 1e-4, 1e-4)),
    ({"fast_scp_lr": 1e-4}, (1e-3, 1e-3, 1e-4)),
    ({"scp_lr": 3e-4, "fast_scp_lr": 1e-4}, (1e-3, 3e-4, 1e-4)),
])
def test_scp_rates_set_each_planners_adam_rate_and_leave_the_value_at_lr(rates, expected):
    batch, _, _ = chain_batch(one_hot)
    same, other = state_agent(lr=1e-3), state_agent(lr=1e-3, **rates)
    groups = ("value", "slow_scp", "fast_scp")
    assert [other.optimizers[k].param_groups[0]["lr"] for k in groups] == list(expected)
    before = clone_params(same)
    for agent in (same, other):
        agent.pretrain_update(batch)
    names = [n for n, _ in same.named_parameters()]
    scaled = set()
    for name, p0, a, b in zip(names, before, same.parameters(), other.parameters(), strict=True):
        group = "value" if name.startswith("value_net.") else name.split(".")[0]
        if group not in groups:
            continue
        ratio = expected[groups.index(group)] / 1e-3
        step_same, step_other = (a - p0).abs().max().item(), (b - p0).abs().max().item()
        if ratio == 1:
            assert torch.equal(a, b), name  # a group at agent.lr steps as it does without the other rates
        elif step_same > 0:
            # Adam's first step moves a parameter by about its rate: a tenth of the rate, a tenth of the step
            assert step_other == pytest.approx(step_same * ratio, rel=0.05), name
            scaled.add(group)
    assert scaled == {g for g, r in zip(groups, expected, strict=True) if r != 1e-3}
    for key in rates:
        with pytest.raises(ValueError, match=key):
            AgentConfig(**{key: -1.0}).validate()


def test_planners_held_back_warm_up_from_their_own_first_step():
    batch, _, _ = chain_batch(one_hot)
    agent = state_agent(lr=1e-3, lr_warmup_steps=4, scp_start_step=6)
    rates = []
    for _ in range(10):
        agent.pretrain_update(batch)
        rates.append((agent.optimizers["value"].param_groups[0]["lr"],
                      agent.optimizers["slow_scp"].param_groups[0]["lr"]))
    assert [v for v, _ in rates] == pytest.approx([1e-3 * f for f in (0.25, 0.5, 0.75, 1, 1, 1, 1, 1, 1, 1)])
    # the SCPs first step at update 6, at a quarter of their rate, and reach it at update 9 (before 6: untouched)
    assert [s for _, s in rates[6:]] == pytest.approx([1e-3 * f for f in (0.25, 0.5, 0.75, 1.0)])
    assert agent.optimizers["slow_scp"].state_dict()["state"][0]["step"] == 4


def test_lr_warmup_raises_every_rate_linearly_then_holds_it_and_the_first_step_is_smaller():
    batch, _, _ = chain_batch(one_hot)
    warm, cold = state_agent(lr=1e-3, scp_lr=1e-4, lr_warmup_steps=4), state_agent(lr=1e-3, scp_lr=1e-4)
    before = clone_params(warm)
    rates = lambda: (warm.optimizers["value"].param_groups[0]["lr"], warm.optimizers["fast_scp"].param_groups[0]["lr"])  # noqa: E731
    warm.pretrain_update(batch)
    cold.pretrain_update(batch)
    # Adam's first step moves a parameter by about its rate: a quarter of the rate, a quarter of the step
    names = [n for n, _ in warm.named_parameters()]
    for name, p0, a, b in zip(names, before, warm.parameters(), cold.parameters(), strict=True):
        step_warm, step_cold = (a - p0).abs().max().item(), (b - p0).abs().max().item()
        if name.startswith("value_net.") and step_cold > 0:
            assert step_warm == pytest.approx(step_cold / 4, rel=0.05), name
    seen = [rates()]
    for _ in range(5):
        warm.pretrain_update(batch)
        seen.append(rates())
    want = [(1e-3 * f, 1e-4 * f) for f in (0.25, 0.5, 0.75, 1.0, 1.0, 1.0)]
    for (v, f), (wv, wf) in zip(seen, want, strict=True):
        assert v == pytest.approx(wv) and f == pytest.approx(wf)
    assert cold.optimizers["value"].param_groups[0]["lr"] == 1e-3  # no warm-up: the full rate from the first step
    with pytest.raises(ValueError, match="lr_warmup_steps"):
        AgentConfig(lr_warmup_steps=-1).validate()


def test_scp_losses_do_not_reach_the_value_network_and_value_loss_not_the_planners():
    batch, _, _ = chain_batch(render)
    agent = pixel_agent()
    tb = agent.batch_to_torch(batch)
    losses, _ = agent.pretrain_losses(tb)
    (losses["slow_scp_loss"] + losses["fast_scp_loss"]).backward(retain_graph=True)
    assert all(p.grad is None for p in agent.value_net.parameters())  # phi targets are stop-gradient
    assert all(p.grad is None for p in agent.target_value_net.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.slow_scp.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.fast_scp.parameters())
    for p in agent.parameters():
        p.grad = None
    losses["value_loss"].backward()
    assert all(p.grad is None for p in agent.slow_scp.parameters())
    assert all(p.grad is None for p in agent.fast_scp.parameters())
    assert agent.value_net.goal_rep.proj.weight.grad.abs().sum() > 0  # phi is trained by the value loss


def test_plan_returns_renormalised_latents():
    batch, _, _ = chain_batch(render)
    agent = pixel_agent()
    s, g = batch.observations[:5], batch.planner_goals[:5]
    for which in ("slow", "fast"):
        z = agent.plan(s, g, which)
        assert z.shape == (5, 10)
        torch.testing.assert_close(torch.linalg.vector_norm(z, dim=-1), torch.full((5,), math.sqrt(10)))
        torch.testing.assert_close(agent.plan(s, g, which), z)  # the mean: deterministic
        assert not torch.allclose(agent.plan(s, g, which, temperature=1.0), z)
    assert not torch.allclose(agent.plan(s, g, "slow"), agent.plan(s, g, "fast"))
    with pytest.raises(ValueError, match="slow' or 'fast"):
        agent.plan(s, g, "medium")
    phi = agent.goal_rep(g, s)
    torch.testing.assert_close(torch.linalg.vector_norm(phi, dim=-1), torch.full((5,), math.sqrt(10)))


def test_value_heads_give_every_head_with_gradients_into_the_value_network_only():
    batch, t, g = chain_batch(render)
    agent = pixel_agent()
    heads = agent.value_heads(batch.observations, batch.value_goals)
    assert heads.shape == (NetworkConfig().value_num_heads, len(t))
    assert heads.requires_grad and not torch.allclose(heads[0], heads[1])  # the heads are initialised apart
    torch.testing.assert_close(agent.value(batch.observations, batch.value_goals), heads.detach().mean(dim=0))
    # A supervised loss of one's own trains the value through them: V regressed onto minus the distance.
    target = torch.as_tensor(-(g - t), dtype=torch.float32)
    opt = agent.optimizers["value"]
    losses = []
    for _ in range(60):
        opt.zero_grad(set_to_none=True)
        loss = (agent.value_heads(batch.observations, batch.value_goals) - target).pow(2).mean()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.2 * losses[0]
    assert all(p.grad is None for p in agent.slow_scp.parameters())
    assert all(p.grad is None for p in agent.fast_scp.parameters())


def test_channels_last_agent_computes_the_same_as_default_layout():
    batch, _, _ = chain_batch(render)
    a_cl, a_default = pixel_agent(seed=1, channels_last=True), pixel_agent(seed=1, channels_last=False)
    conv = next(p for p in a_cl.value_net.parameters() if p.ndim == 4)
    assert conv.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(
        a_cl.value(batch.observations, batch.value_goals), a_default.value(batch.observations, batch.value_goals),
        rtol=1e-4, atol=1e-4,
    )
    m_cl, m_default = a_cl.pretrain_update(batch), a_default.pretrain_update(batch)
    for key in ("value_loss", "slow_scp_loss", "fast_scp_loss"):
        assert m_cl[key] == pytest.approx(m_default[key], rel=1e-3)


def test_nan_guard_skips_warns_then_raises_after_the_limit():
    batch, _, _ = chain_batch(one_hot)
    bad = SimpleNamespace(**vars(batch))
    bad.rewards = batch.rewards.copy()
    bad.rewards[0] = np.nan
    agent = state_agent(max_consecutive_nonfinite=3)
    agent.pretrain_update(batch)
    params = clone_params(agent)
    with pytest.warns(RuntimeWarning, match=r"non-finite value_loss=nan.*; step skipped"):
        out = agent.pretrain_update(bad)
    assert out["skipped"] == 1.0 and agent.nonfinite_streak == 1
    assert all(torch.equal(a, b) for a, b in zip(params, agent.parameters(), strict=True))  # nothing moved
    assert agent.pretrain_update(batch)["skipped"] == 0.0 and agent.nonfinite_streak == 0  # a good step resets
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        agent.pretrain_update(bad)
        agent.pretrain_update(bad)
    with pytest.raises(NonFiniteLossError, match="3 gradient steps in a row") as e:
        agent.pretrain_update(bad)
    assert isinstance(e.value, UserError)


def test_nan_guard_catches_a_non_finite_gradient_with_a_finite_loss():
    batch, _, _ = chain_batch(one_hot)
    agent = state_agent()
    params = clone_params(agent)
    handle = agent.fast_scp.head.log_std_param.register_hook(lambda grad: torch.full_like(grad, float("inf")))
    with pytest.warns(RuntimeWarning, match="grad_norm_fast_scp=inf"):
        out = agent.pretrain_update(batch)
    handle.remove()
    assert math.isfinite(out["fast_scp_loss"]) and out["skipped"] == 1.0
    assert all(torch.equal(a, b) for a, b in zip(params, agent.parameters(), strict=True))


def test_state_dict_and_optimizer_round_trip():
    batch, _, _ = chain_batch(one_hot)
    agent = state_agent(seed=0)
    for _ in range(3):
        agent.pretrain_update(batch)
    buf = io.BytesIO()  # through torch.save, as a checkpoint would
    torch.save({"agent": agent.state_dict(), "optim": agent.optimizer_state_dict()}, buf)
    buf.seek(0)
    ckpt = torch.load(buf)
    other = state_agent(seed=1)
    other.load_state_dict(ckpt["agent"])
    other.load_optimizer_state_dict(ckpt["optim"])
    m1, m2 = agent.pretrain_update(batch), other.pretrain_update(batch)
    assert m1["value_loss"] == pytest.approx(m2["value_loss"], rel=1e-6)
    for a, b in zip(agent.parameters(), other.parameters(), strict=True):
        torch.testing.assert_close(a, b)
    assert set(agent.optimizers) == {"value", "slow_scp", "fast_scp"}
    with pytest.raises(UserError, match="optimizer names"):
        other.load_optimizer_state_dict({"value": {}})


def test_adam_is_fused_on_the_cpu_steps_as_the_plain_one_and_keeps_its_kernel_across_a_checkpoint():
    batch, _, _ = chain_batch(one_hot)
    agent, plain = state_agent(seed=0), state_agent(seed=0)
    assert all(opt.param_groups[0]["fused"] for opt in agent.optimizers.values())
    for name, params in plain.param_groups.items():  # the same networks under torch's default Adam
        plain.optimizers[name] = torch.optim.Adam(params, lr=plain.learning_rate(name))
    for _ in range(3):
        agent.pretrain_update(batch)
        plain.pretrain_update(batch)
    for a, b in zip(agent.parameters(), plain.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    # a checkpoint written by the default Adam (fused=None) restores the state but not the kernel
    agent.load_optimizer_state_dict(plain.optimizer_state_dict())
    assert all(opt.param_groups[0]["fused"] for opt in agent.optimizers.values())
    m1, m2 = agent.pretrain_update(batch), plain.pretrain_update(batch)
    assert m1["value_loss"] == pytest.approx(m2["value_loss"], rel=1e-4)


def test_seed_controls_initialisation_without_touching_the_global_rng():
    torch.manual_seed(123)
    expected_next = torch.rand(1)
    torch.manual_seed(123)
    a, b, c = state_agent(seed=5), state_agent(seed=5), state_agent(seed=6)
    assert torch.equal(torch.rand(1), expected_next)
    assert all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters(), strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(a.parameters(), c.parameters(), strict=True))


def test_batch_shape_and_missing_targets_are_user_errors():
    batch, _, _ = chain_batch(one_hot)
    agent = state_agent()
    wrong = SimpleNamespace(**vars(batch))
    wrong.observations = batch.observations[:, :-1]
    with pytest.raises(UserError, match=r"batch\.observations: expected shape \(B, 8\)"):
        agent.pretrain_update(wrong)
    no_slow = SimpleNamespace(**vars(batch))
    no_slow.targets = {1: batch.targets[1]}
    with pytest.raises(UserError, match=r"sample with ks=\(1, 3\)"):
        agent.pretrain_update(no_slow)
    assert agent.target_offsets == (1, 3)


def test_from_config_uses_the_tiny_cpu_config():
    cfg = load_config(Path(__file__).resolve().parent.parent / "configs" / "tiny_cpu.yaml",
                      ["train.seed=4", "agent.slow_horizon=2"])
    agent = MSCPAgent.from_config(cfg, obs_shape=(SIZE, SIZE, 3))
    assert agent.device == torch.device("cpu") and not agent.use_amp
    assert agent.target_offsets == (1, 2)
    batch, _, _ = chain_batch(render, h=2)
    out = agent.pretrain_update(batch)
    assert out["skipped"] == 0.0
    again = MSCPAgent.from_config(cfg, obs_shape=(SIZE, SIZE, 3))
    fresh = MSCPAgent.from_config(cfg, obs_shape=(SIZE, SIZE, 3))
    assert all(torch.equal(x, y) for x, y in zip(again.parameters(), fresh.parameters(), strict=True))


def test_bf16_autocast_path_keeps_float32_losses_and_parameters(monkeypatch):
    # The GPU path runs the forward passes under bf16 autocast; CPU autocast exercises the same
    # dtype handling here (the agent itself enables autocast on CUDA only).
    batch, _, _ = chain_batch(render)
    agent = pixel_agent()
    monkeypatch.setattr(agent, "autocast", lambda: torch.autocast("cpu", dtype=torch.bfloat16))
    losses, _ = agent.pretrain_losses(agent.batch_to_torch(batch))
    assert all(loss.dtype == torch.float32 for loss in losses.values())
    for _ in range(3):
        out = agent.pretrain_update(batch)
    assert out["skipped"] == 0.0 and all(math.isfinite(x) for x in out.values())
    assert all(p.dtype == torch.float32 for p in agent.parameters())
    assert agent.plan(batch.observations[:2], batch.planner_goals[:2]).dtype == torch.float32
