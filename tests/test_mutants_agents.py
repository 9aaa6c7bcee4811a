"""Checks on vision_mscp/agents/ that the mutation run (scripts/mutation.sh agents) showed missing.

Hand-computed values on a few numbers, tiny state-vector agents (obs_shape (4,), 16-unit layers) and hand-made
batches; CPU only."""

from __future__ import annotations

import contextlib
import inspect
import math
import re
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import vision_mscp.agents.mscp as mscp_module
import vision_mscp.agents.online as online_module
import vision_mscp.agents.presets as presets
from vision_mscp.agents.guard import GuardedOptimizers, NonFiniteLossError
from vision_mscp.agents.losses import awr_weight, policy_awr_loss, scp_awr_loss, value_loss
from vision_mscp.agents.mscp import MSCPAgent, TorchBatch, gradient_norm
from vision_mscp.agents.presets import MethodSpec, method_spec, update_mode
from vision_mscp.config import AgentConfig, NetworkConfig, OnlineConfig, config_from_dict
from vision_mscp.errors import UserError
from vision_mscp.nets.encoders import make_encoder
from vision_mscp.nets.heads import CategoricalPolicy, TanhGaussianPolicy, ValueEnsemble

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # shared cores: see conftest.py


def trainable_parameters(agent: MSCPAgent) -> list[torch.nn.Parameter]:
    """Every parameter an optimizer steps (the target network excluded)."""
    return [p for params in agent.param_groups.values() for p in params]


# ----------------------------------------------------------------------------- guard.py


class _Guarded(GuardedOptimizers):
    """The mixin on one parameter, one optimiser."""

    def __init__(self, limit: int = 3, max_grad_norm: float = 0.0, scp_max_grad_norm: float = -1.0):
        self.param = torch.nn.Parameter(torch.zeros(2))
        self.optimizers = {"value": torch.optim.SGD([self.param], lr=0.1)}
        self.cfg = SimpleNamespace(max_consecutive_nonfinite=limit, max_grad_norm=max_grad_norm,
                                   scp_max_grad_norm=scp_max_grad_norm)
        self.nonfinite_streak, self.num_updates = 0, 0


def _skip(g: _Guarded, out: dict[str, float]) -> bool:
    """What an update method does: the warning must name the line that called it."""
    return g._skip_nonfinite(out, list(out), "pretraining", "lower agent.lr")


def test_the_skip_warning_names_the_update_the_figures_and_the_callers_line():
    g = _Guarded(limit=3)
    g.num_updates = 4
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        line = inspect.currentframe().f_lineno + 1
        skipped = _skip(g, {"value_loss": float("nan"), "grad_norm_value": float("inf"), "ok": 1.0})
    assert skipped and len(caught) == 1
    w = caught[0]
    assert str(w.message) == ("pretraining update 5: non-finite value_loss=nan, grad_norm_value=inf; step skipped "
                              "(1 of at most 2 in a row)")
    assert w.category is RuntimeWarning
    if "mutmut.mutation.trampoline" in sys.modules:  # under scripts/mutation.sh: mutmut's trampoline is the caller
        assert Path(w.filename).name == "trampoline.py", w.filename
    else:
        assert (w.filename, w.lineno) == (__file__, line)
    with pytest.raises(NonFiniteLossError, match=r"^pretraining: 3 gradient steps in a row had a non-finite loss "
                                                 r"or gradient \(last: value_loss=nan\); lower agent.lr$"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for _ in range(2):
                _skip(g, {"value_loss": float("nan")})


def test_a_gradient_exactly_at_the_limit_is_left_alone_and_one_above_is_scaled():
    g = _Guarded(max_grad_norm=1.0)
    g.param.grad = torch.tensor([0.0, 1.0])
    g._clip_gradients({"value": [g.param]}, {"grad_norm_value": 1.0})
    assert torch.equal(g.param.grad, torch.tensor([0.0, 1.0]))
    g.param.grad = torch.tensor([0.0, 2.0])
    g._clip_gradients({"value": [g.param]}, {"grad_norm_value": 2.0})
    assert torch.allclose(g.param.grad, torch.tensor([0.0, 1.0]), atol=1e-5)


# ----------------------------------------------------------------------------- losses.py: defaults and diagnostics


def test_value_loss_defaults_are_gamma_099_and_expectile_07():
    v = torch.tensor([[-2.0, -1.0]])
    next_vt = torch.tensor([[-1.0, -3.0]])
    rewards, masks = torch.tensor([-1.0, -1.0]), torch.ones(2)
    loss, _ = value_loss(v, next_vt, v, rewards, masks)
    q = rewards + 0.99 * next_vt[0]  # [-1.99, -3.97]; adv = q - v: [+0.01, -2.97]
    expected = (0.7 * (q[0] - v[0, 0]) ** 2 + 0.3 * (q[1] - v[0, 1]) ** 2) / 2
    assert loss.item() == pytest.approx(expected.item(), rel=1e-6)


def test_value_loss_diagnostics_are_over_the_head_mean_of_each_sample():
    v = torch.tensor([[1.0, 2.0, 9.0], [3.0, 4.0, 5.0]])  # head means per sample: 2, 3, 7
    zeros = torch.zeros(2, 3)
    _, info = value_loss(v, zeros, zeros, torch.zeros(3), torch.zeros(3))
    assert set(info) == {"v_mean", "v_min", "v_max", "value_adv_mean"}
    assert (info["v_mean"].item(), info["v_min"].item(), info["v_max"].item()) == (4.0, 2.0, 7.0)


def test_awr_weights_default_to_beta_one_and_a_cap_of_100():
    adv = torch.tensor([0.0, 1.0, 10.0])
    np.testing.assert_allclose(awr_weight(adv).numpy(), [1.0, math.e, 100.0], rtol=1e-6)
    mean, log_std, target = torch.zeros(3, 2), torch.zeros(2), torch.zeros(3, 2)
    _, w = scp_awr_loss(mean, log_std, target, adv)
    np.testing.assert_allclose(w.numpy(), [1.0, math.e, 100.0], rtol=1e-6)
    _, w = scp_awr_loss(mean, log_std, target, adv, max_weight=2.0)
    np.testing.assert_allclose(w.numpy(), [1.0, 2.0, 2.0], rtol=1e-6)
    log_prob = torch.zeros(3)
    # defaults beta 1 and C_f 3: exp(A_l + 3 A_f), capped at 100
    _, w = policy_awr_loss(log_prob, torch.tensor([0.0, 0.5, 0.0]), torch.tensor([0.0, 0.1, 2.0]))
    np.testing.assert_allclose(w.numpy(), [1.0, math.exp(0.8), 100.0], rtol=1e-6)
    _, w = policy_awr_loss(log_prob, torch.tensor([0.0, 0.5, 0.0]), torch.tensor([0.0, 0.1, 2.0]), max_weight=2.0)
    np.testing.assert_allclose(w.numpy(), [1.0, 2.0, 2.0], rtol=1e-6)


# ----------------------------------------------------------------------------- presets.py


def test_update_mode_follows_the_config_unless_the_preset_forces_one():
    assert update_mode(MethodSpec(), "latent") == "latent"
    assert update_mode(MethodSpec(), "full") == "full"
    assert update_mode(method_spec("online_only"), "latent") == "full"
    assert update_mode(method_spec("oracle_hiql"), "latent") == "full"


def test_an_unknown_method_lists_the_methods():
    names = ", ".join(presets.PRESETS)
    assert names.startswith("mscp, hiql, ") and "online_only" in names
    with pytest.raises(UserError, match=rf"^online.method 'sac': unknown method; choose one of {names}$"):
        method_spec("sac")


def test_a_preset_that_reads_offline_actions_and_collects_is_a_table_bug(monkeypatch):
    monkeypatch.setitem(presets.PRESETS, "broken", {"policy_data": "offline"})
    with pytest.raises(AssertionError, match=r"^preset broken: an offline-action policy must not also collect$"):
        method_spec("broken")


# ----------------------------------------------------------------------------- mscp.py: construction

D, H = 4, 3  # state width, slow horizon


def tiny_net(**kw) -> NetworkConfig:
    return NetworkConfig(**{"goal_rep_mlp_dims": (16,), "value_hidden_dims": (16,), "scp_hidden_dims": (16,),
                            "policy_hidden_dims": (16,), **kw})


def tiny_agent(seed: int = 0, net: dict | None = None, **agent_kw) -> MSCPAgent:
    return MSCPAgent((D,), tiny_net(**(net or {})), AgentConfig(**{"slow_horizon": H, **agent_kw}), seed=seed)


def pixel_net(**kw) -> NetworkConfig:
    return tiny_net(**{"pixel_encoder": "impala_small", "encoder_proj_dim": 8, **kw})


def shapes(module: torch.nn.Module) -> list[tuple[int, ...]]:
    return [tuple(p.shape) for p in module.parameters()]


def hand_batch(rng: np.random.Generator, n: int, shift: float = 0.0, bounds: bool = False) -> SimpleNamespace:
    """D-vectors: s_{t+1} = s_t + 1, a third of the rows at their goal, planner goals and targets ahead."""
    s = rng.normal(size=(n, D)).astype(np.float32) + shift
    at_goal = (np.arange(n) % 3 == 0).astype(np.float32)
    b = SimpleNamespace(
        observations=s, next_observations=s + 1.0,
        value_goals=np.where(at_goal[:, None] > 0, s, s + rng.normal(size=(n, D)).astype(np.float32) * 3),
        rewards=at_goal - 1.0, masks=1.0 - at_goal, planner_goals=s + 4.0, targets={1: s + 1.0, H: s + 3.0},
    )
    if bounds:
        b.value_bounds = -rng.uniform(0.0, 3.0, n).astype(np.float32)
    return b


def test_an_agent_with_no_configs_has_the_default_ones_and_nothing_compiled():
    agent = MSCPAgent((D,))
    assert agent.net_cfg == NetworkConfig() and agent.cfg == AgentConfig()
    assert agent.channels_last is False  # state vectors have no memory layout
    assert agent.value_net._compiled_call_impl is None and agent.slow_scp._compiled_call_impl is None
    with pytest.raises(UserError, match=r"^observations: shape \(2, 3\) is neither \(H, W, C\) frames nor \(D,\) "
                                        r"vectors$"):
        MSCPAgent((2, 3))


def test_amp_on_the_cpu_stays_off_and_cpu_bf16_needs_native_bf16(monkeypatch):
    assert MSCPAgent((D,), tiny_net(), amp=True).use_amp is False  # amp is CUDA's only
    monkeypatch.setattr(mscp_module, "cpu_has_native_bf16", lambda: True)
    assert MSCPAgent((D,), tiny_net()).use_cpu_bf16 is False  # off by default
    assert MSCPAgent((D,), tiny_net(), cpu_bf16=True).use_cpu_bf16 is True
    monkeypatch.setattr(mscp_module, "cpu_has_native_bf16", lambda: False)
    assert MSCPAgent((D,), tiny_net(), cpu_bf16=True).use_cpu_bf16 is False


def test_the_autocast_contexts_are_bf16_on_their_device():
    agent = tiny_agent()
    assert isinstance(agent.autocast(), contextlib.nullcontext)
    agent.use_cpu_bf16 = True
    ctx = agent.autocast()
    assert (ctx.device, ctx.fast_dtype) == ("cpu", torch.bfloat16)
    agent.use_amp = True  # what a CUDA agent with amp holds; the context is only built here, not entered
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "CUDA is not available" on a CPU machine
        ctx = agent.autocast()
    assert (ctx.device, ctx.fast_dtype) == ("cuda", torch.bfloat16)


def test_construction_state_the_target_net_and_the_optimizers():
    agent = tiny_agent(lr=3e-3, max_consecutive_nonfinite=2)
    assert (agent.nonfinite_streak, agent.num_updates) == (0, 0)
    assert not any(p.requires_grad for p in agent.target_value_net.parameters())
    assert {name: opt.param_groups[0]["lr"] for name, opt in agent.optimizers.items()} == {
        "value": 3e-3, "slow_scp": 3e-3, "fast_scp": 3e-3}


def test_the_networks_follow_the_network_config():
    agent = tiny_agent(net={"value_num_heads": 3, "log_std_max": 0.5})
    assert agent.value_heads(np.zeros((2, D), np.float32), np.zeros((2, D), np.float32)).shape == (3, 2)
    assert agent.slow_scp.head.log_std_max == 0.5 and agent.fast_scp.head.log_std_max == 0.5
    net = pixel_net(frame_pool=2, frame_crop=12)
    pix = MSCPAgent((16, 16, 3), net, AgentConfig(slow_horizon=H), seed=0)
    enc = pix.role_encoder(1, 8, ())
    ref = make_encoder((16, 16, 3), num_inputs=1, pixel_encoder="impala_small", proj_dim=8, mlp_dims=(),
                       input_pool=2, input_crop=12)
    x = pix.obs_input(torch.as_tensor(np.random.default_rng(0).integers(0, 256, (2, 16, 16, 3), dtype=np.uint8)))

    def same(a, b):  # the same computation: b with a's weights gives a's output
        if shapes(a) != shapes(b):
            return False
        b.load_state_dict(a.state_dict())
        with torch.no_grad():
            return torch.equal(a(x), b(x))

    assert same(enc, ref)
    for kw in ({"pixel_encoder": "impala"}, {"input_pool": 1}, {"input_crop": 0}):  # the check can tell
        other = make_encoder((16, 16, 3), num_inputs=1, **{"pixel_encoder": "impala_small", "proj_dim": 8,
                                                           "mlp_dims": (), "input_pool": 2, "input_crop": 12, **kw})
        assert not same(enc, other), kw


def test_from_config_passes_the_device_networks_precision_compile_and_seed(monkeypatch):
    monkeypatch.setattr(mscp_module, "cpu_has_native_bf16", lambda: True)
    cfg = config_from_dict({"network": {"goal_rep_mlp_dims": [16], "value_hidden_dims": [16],
                                        "scp_hidden_dims": [16], "policy_hidden_dims": [16]},
                            "agent": {"slow_horizon": H},
                            "train": {"device": "cpu", "seed": 7, "cpu_bf16": True, "compile": True}})
    agent = MSCPAgent.from_config(cfg, (D,))
    assert agent.net_cfg == cfg.network and agent.use_cpu_bf16 is True
    assert agent.value_net._compiled_call_impl is not None  # compile=True compiles lazily, at the first call
    same = MSCPAgent((D,), cfg.network, cfg.agent, seed=7)
    assert all(torch.equal(a, b) for a, b in zip(agent.value_net.parameters(), same.value_net.parameters(),
                                                 strict=True))
    meta = MSCPAgent.from_config(cfg, (D,), device="meta")  # an explicit device wins over train.device
    assert meta.device.type == "meta" and next(meta.value_net.parameters()).device.type == "meta"


# ----------------------------------------------------------------------------- mscp.py: inputs and batches


def test_torch_batch_bootstraps_from_the_next_state_unless_told():
    s = torch.zeros(2, D)
    common = dict(observations=s, next_observations=s + 1, value_goals=s, rewards=torch.zeros(2),
                  masks=torch.ones(2), planner_goals=s, targets={}, value_discounts=torch.ones(2))
    assert TorchBatch(**common).value_next_observations is common["next_observations"]
    other = s + 5
    assert TorchBatch(**common, value_next_observations=other).value_next_observations is other


def test_gradient_norm_of_parameters_without_gradients_is_a_zero_scalar():
    out = gradient_norm([torch.nn.Parameter(torch.ones(3))])
    assert out.shape == () and out.item() == 0.0


def test_as_tensor_passes_tensors_through_and_copies_reversed_arrays():
    agent = tiny_agent()
    t = torch.ones(2, D, requires_grad=True)
    assert agent.as_tensor(t, "s") is t
    x = np.arange(2 * D, dtype=np.float32).reshape(2, D)[::-1]  # negative strides: torch cannot share them
    np.testing.assert_array_equal(agent.as_tensor(x, "s").numpy(), x)
    with pytest.raises(UserError, match=r"^obs: expected shape \(B, 4\), got \(2, 3\); the agent was built for "
                                        r"another observation shape$"):
        agent.as_tensor(np.zeros((2, 3), np.float32), "obs")
    pix = MSCPAgent((16, 16, 3), pixel_net(), AgentConfig(slow_horizon=H), seed=0)
    with pytest.raises(UserError, match=r"^obs: expected shape \(B, 16, 16, 3\), got \(1, 16, 16\);"):
        pix.as_tensor(np.zeros((1, 16, 16), np.uint8), "obs")


@pytest.mark.parametrize("field", ["next_observations", "value_next_observations", "value_goals", "planner_goals",
                                   "targets[3]"])
def test_a_misshapen_batch_field_is_named(field):
    b = hand_batch(np.random.default_rng(0), 6)
    bad = np.zeros((6, D + 1), np.float32)
    if field == "targets[3]":
        b.targets = {1: b.targets[1], H: bad}
    else:
        setattr(b, field, bad)
    with pytest.raises(UserError, match="^" + re.escape(f"batch.{field}: expected shape")):
        tiny_agent().batch_to_torch(b)


@pytest.mark.parametrize("arg", ["s", "g"])
def test_value_heads_names_its_misshapen_argument(arg):
    ok, bad = np.zeros((2, D), np.float32), np.zeros((2, D + 1), np.float32)
    with pytest.raises(UserError, match=rf"^{arg}: expected shape"):
        tiny_agent().value_heads(bad if arg == "s" else ok, bad if arg == "g" else ok)


def test_batch_to_torch_keeps_the_n_step_state_the_discounts_and_casts_to_float32():
    agent = tiny_agent(discount=0.9)
    b = hand_batch(np.random.default_rng(1), 6)
    b.rewards, b.masks = b.rewards.astype(np.float64), b.masks.astype(np.float64)
    tb = agent.batch_to_torch(b)
    assert tb.rewards.dtype == torch.float32 and tb.masks.dtype == torch.float32
    torch.testing.assert_close(tb.value_discounts, torch.full((6,), 0.9))  # no value_discounts: agent.discount
    b.value_next_observations = b.observations + 7.0
    b.value_discounts = np.full(6, 0.5)
    tb = agent.batch_to_torch(b)
    np.testing.assert_array_equal(tb.value_next_observations.numpy(), b.value_next_observations)
    torch.testing.assert_close(tb.value_discounts, torch.full((6,), 0.5))
    b.value_next_observations = b.next_observations  # the one-step batch: no second copy
    tb = agent.batch_to_torch(b)
    assert tb.value_next_observations is tb.next_observations


def test_trajectory_bound_without_bounds_is_refused_with_its_message():
    agent = tiny_agent(trajectory_value_bound=True)
    tb = agent.batch_to_torch(hand_batch(np.random.default_rng(2), 6))
    with pytest.raises(UserError, match=r"^agent\.trajectory_value_bound needs batches with value_bounds "
                                        r"\(GoalSampler's\)$"):
        agent.pretrain_losses(tb)


# ----------------------------------------------------------------------------- mscp.py: pretraining's figures


def test_pretraining_figures_are_computed_from_the_networks(monkeypatch):
    agent = tiny_agent(beta=2.0, awr_max_weight=4.0)
    b = hand_batch(np.random.default_rng(3), 12)
    tb = agent.batch_to_torch(b)
    seen = []
    real = mscp_module.scp_awr_loss
    monkeypatch.setattr(mscp_module, "scp_awr_loss", lambda *a, **k: seen.append((a, k)) or real(*a, **k))
    _, metrics = agent.pretrain_losses(tb)
    assert [a[4:] for a, _ in seen] == [(2.0, 4.0), (2.0, 4.0)] and not any(k for _, k in seen)
    s, g, gp = (torch.as_tensor(x) for x in (b.observations, b.value_goals, b.planner_goals))
    with torch.no_grad():
        phi_g = agent.value_net.goal_rep(torch.cat([g, s], -1))
        assert metrics["goal_rep_std"].item() == pytest.approx(phi_g.std(dim=0).mean().item(), rel=1e-5)
        for name, planner, k in (("slow", agent.slow_scp, H), ("fast", agent.fast_scp, 1)):
            mean = planner(torch.cat([gp, s], -1))[0]
            z = agent.value_net.goal_rep(torch.cat([torch.as_tensor(b.targets[k]), s], -1))
            mean = mean / mean.norm(dim=-1, keepdim=True) * mean.shape[-1] ** 0.5
            expect = (mean - z).pow(2).sum(-1).mean().item()
            assert metrics[f"{name}_latent_mse"].item() == pytest.approx(expect, rel=1e-5), name


def test_pretrain_update_syncs_the_gradients_it_steps_and_names_its_phase(monkeypatch):
    agent = tiny_agent(max_consecutive_nonfinite=2)
    synced = []
    agent.grad_sync = lambda params: synced.append(params)
    b = hand_batch(np.random.default_rng(4), 9)
    agent.pretrain_update(b)
    assert len(synced) == 1 and [id(p) for p in synced[0]] == [id(p) for p in trainable_parameters(agent)]
    bad = SimpleNamespace(**vars(b))
    bad.rewards = b.rewards.copy()
    bad.rewards[0] = np.nan
    with pytest.warns(RuntimeWarning, match=r"^pretraining update 2: non-finite value_loss=nan"):
        agent.pretrain_update(bad)  # a fresh streak: the first bad step warns
    with pytest.raises(NonFiniteLossError, match=r"^pretraining: 2 gradient steps in a row .*; lower agent\.lr, "
                                                 r"check the dataset for NaN/Inf values, or try --set "
                                                 r"train\.amp=false$"):
        agent.pretrain_update(bad)


# ----------------------------------------------------------------------------- online.py


def online_agent(method: str = "mscp", net: dict | None = None, agent: dict | None = None,
                 actions=("continuous", 2), obs_shape=(D,), **online) -> online_module.OnlineMSCP:
    cfg = config_from_dict({"agent": {"slow_horizon": H, **(agent or {})}, "online": {"method": method, **online}})
    n = (pixel_net if len(obs_shape) == 3 else tiny_net)(**(net or {}))
    base = MSCPAgent(obs_shape, n, cfg.agent, seed=0)
    return online_module.OnlineMSCP(base, online_module.ActionSpec(*actions), method_spec(method), cfg.online, seed=1)


def actions_for(rng, n: int) -> np.ndarray:
    return rng.uniform(-0.9, 0.9, (n, 2)).astype(np.float32)


def test_action_spec_from_spaces_and_dicts():
    from gymnasium import spaces

    Spec = online_module.ActionSpec
    assert Spec.from_space(spaces.Discrete(5)) == Spec("discrete", 5)
    assert Spec.from_space(spaces.Box(-1.0, 1.0, (3,), np.float32)) == Spec("continuous", 3)
    with pytest.raises(UserError, match=r"^action space Box\(-1\.0, 1\.0, \(2, 2\), float32\): only Discrete and 1-d "
                                        r"Box action spaces are supported$"):
        Spec.from_space(spaces.Box(-1.0, 1.0, (2, 2), np.float32))
    with pytest.raises(UserError, match=r"^action space None: only Discrete and 1-d Box"):
        Spec.from_space(None)
    for low, high in ((-2.0, 1.0), (-1.0, 2.0)):
        with pytest.raises(UserError, match=r"^action space Box\(.*\): the tanh-Gaussian policy needs a Box in "
                                            r"\[-1, 1\]$"):
            Spec.from_space(spaces.Box(low, high, (2,), np.float32))
    assert Spec("continuous", 3).to_dict() == {"kind": "continuous", "n": 3}
    assert Spec.from_dict({"kind": "discrete", "n": "15"}) == Spec("discrete", 15)


def _tb(agent, rng, n, shift=0.0, bounds=False, value_next=None):
    b = hand_batch(rng, n, shift, bounds)
    if value_next is not None:
        b.value_next_observations = b.observations + value_next
    return agent.base.batch_to_torch(b)


def test_cat_keeps_the_n_step_states_and_the_bounds_only_when_both_halves_have_them():
    agent = online_agent()
    rng = np.random.default_rng(0)
    x, y = _tb(agent, rng, 3, bounds=True, value_next=7.0), _tb(agent, rng, 2, bounds=True, value_next=9.0)
    both = online_module._cat(x, y)
    torch.testing.assert_close(both.value_next_observations,
                               torch.cat([x.value_next_observations, y.value_next_observations]))
    torch.testing.assert_close(both.value_bounds, torch.cat([x.value_bounds, y.value_bounds]))
    z = _tb(agent, rng, 2)  # no bounds
    assert online_module._cat(x, z).value_bounds is None and online_module._cat(z, x).value_bounds is None
    assert online_module._cat(None, z) is z and online_module._cat(z, None) is z


def test_an_online_learner_with_no_spec_or_config_is_full_mscp():
    base = tiny_agent()
    agent = online_module.OnlineMSCP(base, online_module.ActionSpec("continuous", 2))
    assert agent.spec == MethodSpec() and agent.online_cfg == OnlineConfig()
    assert (agent.nonfinite_streak, agent.num_updates, agent.update_mode) == (0, 0, "full")


@pytest.mark.parametrize(("method", "online", "expect"), [
    ("mscp", {"tune_value": True, "tune_scps": True}, (True, True, "full")),
    ("mscp", {"tune_value": False, "tune_scps": False}, (False, False, "full")),
    ("online_only", {"tune_value": False, "tune_scps": False}, (True, True, "full")),  # the preset forces them
    ("mscp_no_scp_tuning", {"tune_scps": True}, (True, False, "full")),
    ("mscp", {"update": "latent", "policy_encoder": "value"}, (False, False, "latent")),  # a frozen trunk
])
def test_the_tuning_flags_and_the_update_mode(method, online, expect):
    agent = online_agent(method, **online)
    assert (agent.tune_value, agent.tune_scps, agent.update_mode) == expect
    assert agent.tune_value is expect[0] and agent.tune_scps is expect[1]
    assert ("value" in agent.active) == expect[0] and ("slow_scp" in agent.active) == expect[1]


def test_the_policy_and_fast_value_heads_follow_the_configs():
    net = {"policy_hidden_dims": (8, 8), "value_hidden_dims": (12,), "log_std_max": 0.5}
    agent = online_agent(actions=("discrete", 5), net=net)
    assert isinstance(agent.policy_head, CategoricalPolicy)
    in_dim = agent.policy_encoder.out_dim + agent.base.net_cfg.latent_dim
    assert shapes(agent.policy_head) == shapes(CategoricalPolicy(in_dim, 5, (8, 8)))
    state_dim = agent.base.value_net.state_encoder.out_dim
    assert shapes(agent.fast_value) == shapes(ValueEnsemble(state_dim + 10, (12,), num_heads=1))
    assert len(agent.fast_value.heads) == 1
    cont = online_agent(net=net)
    assert isinstance(cont.policy_head, TanhGaussianPolicy) and cont.policy_head.log_std_max == 0.5
    assert {k: o.param_groups[0]["lr"] for k, o in cont.optimizers.items()} == dict.fromkeys(cont.optimizers,
                                                                                         cont.cfg.lr)
    ids = {id(p) for p in cont.optimizers["policy"].param_groups[0]["params"]}
    assert {id(p) for p in cont.policy_encoder.parameters()} <= ids  # pi_l's own encoder is trained


def test_pixel_policy_encoders_are_the_roles_and_the_value_encoder_option_builds():
    own = online_agent(obs_shape=(16, 16, 3))
    ref = own.base.role_encoder(1, own.base.net_cfg.encoder_proj_dim, own.base.net_cfg.mlp_encoder_dims)
    assert shapes(own.policy_encoder) == shapes(ref)
    shared = online_agent(obs_shape=(16, 16, 3), policy_encoder="value")
    assert shared.policy_encoder is None and shared.base.channels_last
    frames = np.random.default_rng(0).integers(0, 256, (3, 16, 16, 3), dtype=np.uint8)
    assert shared.act(frames, frames, temperature=0.0).shape == (3, 2)


def test_policy_features_on_the_value_encoder_use_given_features_or_the_value_encoders():
    agent = online_agent(policy_encoder="value")
    s, w = torch.randn(4, D), torch.randn(4, 10)
    with torch.no_grad():
        enc = agent.base.value_net.state_encoder(s)
    torch.testing.assert_close(agent._policy_features(s, w), torch.cat([enc, w], -1))
    given = torch.full_like(enc, 3.0)
    torch.testing.assert_close(agent._policy_features(s, w, given), torch.cat([given, w], -1))


def test_online_value_finetuning_passes_each_halfs_bounds(monkeypatch):
    agent = online_agent(agent={"trajectory_value_bound": True})
    rng = np.random.default_rng(1)
    on, off = _tb(agent, rng, 4, bounds=True), _tb(agent, rng, 5, 5.0, bounds=True)
    calls = []
    real = online_module.value_loss
    monkeypatch.setattr(online_module, "value_loss", lambda *a, **k: calls.append(a) or real(*a, **k))
    _, info, _ = agent.value_finetune_loss([("online", on, 0.5), ("offline", off, 0.7)])
    assert [a[7].tolist() for a in calls] == [on.value_bounds.tolist(), off.value_bounds.tolist()]
    assert set(info) == {"value_loss_online", "v_mean_online", "value_loss_offline", "v_mean_offline"}


def test_online_scp_finetuning_weights_with_beta_and_the_cap(monkeypatch):
    agent = online_agent(agent={"beta": 2.0, "awr_max_weight": 4.0})
    seen = []
    real = mscp_module.scp_awr_loss  # called by Planner.awr_loss in both phases
    monkeypatch.setattr(mscp_module, "scp_awr_loss", lambda *a, **k: seen.append((a, k)) or real(*a, **k))
    agent.scp_finetune_losses(_tb(agent, np.random.default_rng(2), 6))
    assert [a[4:] for a, _ in seen] == [(2.0, 4.0), (2.0, 4.0)] and not any(k for _, k in seen)


def test_the_final_goal_preset_conditions_on_phi_of_the_goal_with_or_without_shared_latents():
    agent = online_agent("mscp_no_slow")
    tb = _tb(agent, np.random.default_rng(3), 6)
    _, _, shared = agent.scp_finetune_losses(tb)
    base = agent.base
    with torch.no_grad():
        expect_w = base.value_net.goal_rep(torch.cat([tb.planner_goals, tb.observations], -1))
        expect_next = base.value_net.goal_rep(torch.cat([tb.planner_goals, tb.next_observations], -1))
    for sh in (None, shared):
        w, z_next = agent.policy_goal_latents(tb, sh)
        torch.testing.assert_close(w, expect_w)
        torch.testing.assert_close(z_next, expect_next)


def test_planner_subgoals_enter_the_policy_detached_even_with_goal_rep_gradients():
    agent = online_agent(policy_subgoal="planner", policy_goal_rep_grad=True)
    tb = _tb(agent, np.random.default_rng(4), 6)
    w = torch.randn(6, 10, requires_grad=True)
    out = agent.policy_input_goal(tb, w)
    assert not out.requires_grad and torch.equal(out, w.detach())
    hind = online_agent(policy_goal_rep_grad=True)  # hindsight subgoals: phi recomputed with its gradient
    out = hind.policy_input_goal(tb, w)
    assert out.requires_grad and not torch.equal(out, w.detach())


@pytest.mark.parametrize("warm", [True, False])
def test_v_f_warm_start_sets_its_output_bias_once_and_only_when_asked(warm):
    agent = online_agent(fast_value_warm_start=warm)
    bias = agent.fast_value.heads[0].net[-1].bias
    before = [p.detach().clone() for p in agent.fast_value.parameters()]
    enc, w = torch.randn(5, agent.base.value_net.state_encoder.out_dim), torch.randn(5, 10)
    r_f = torch.tensor([-1.0, -2.0, -3.0, -4.0, -5.0])
    agent.fast_value_loss_and_advantage(enc, w, r_f, policy_rows=2)
    if warm:
        assert bias.item() == pytest.approx(-1.5)  # the mean of the first two rows' r_f
        changed = [not torch.equal(a, b) for a, b in zip(before, agent.fast_value.parameters(), strict=True)]
        assert sum(changed) == 1  # the output bias only
    else:
        assert all(torch.equal(a, b) for a, b in zip(before, agent.fast_value.parameters(), strict=True))
    agent.num_updates = 1
    with torch.no_grad():
        bias.fill_(7.0)
    agent.fast_value_loss_and_advantage(enc, w, r_f)
    assert bias.item() == 7.0  # after the first update: never again


def test_the_online_losses_report_their_figures_and_refuse_missing_or_stray_actions():
    agent = online_agent()
    rng = np.random.default_rng(5)
    on, off = _tb(agent, rng, 6), _tb(agent, rng, 6, 5.0)
    acts = torch.as_tensor(actions_for(rng, 6))
    _, metrics = agent.online_losses(on, off, acts)
    assert {"policy_weight_mean", "policy_weight_clipped", "policy_log_prob", "adv_low_mean", "adv_fast_mean",
            "fast_reward_mean", "value_loss_online", "value_loss_offline"} <= set(metrics)
    with pytest.raises(ValueError, match=r"^the policy batch \(online\) and its actions are required$"):
        agent.online_losses(on, off)
    with pytest.raises(UserError, match=r"^offline actions given to a passive method: only oracle_hiql may read "
                                        r"actions$"):
        agent.online_losses(on, off, acts, acts)


def test_without_offline_v_f_rows_v_f_and_the_policy_see_the_online_rows_only(monkeypatch):
    """online.fast_value_offline=false: V_f regresses on the policy batch only, and the shared SCP latents
    the policy uses are the online rows' (the first rows of the online + offline concatenation)."""
    agent = online_agent(fast_value_offline=False)
    rng = np.random.default_rng(6)
    on, off = _tb(agent, rng, 6), _tb(agent, rng, 9, 5.0)
    calls = []
    real = online_module.fast_value_loss
    monkeypatch.setattr(online_module, "fast_value_loss", lambda *a, **k: calls.append(a) or real(*a, **k))
    latents = []
    real_latents = agent.policy_goal_latents
    agent.policy_goal_latents = lambda tb, shared=None: latents.append((tb, shared)) or real_latents(tb, shared)
    agent.online_losses(on, off, torch.as_tensor(actions_for(rng, 6)))
    assert len(calls[0][0]) == 6  # V_f's rows: the online batch
    tb, shared = latents[0]
    assert len(tb) == 6 and shared is not None and len(shared["z_slow"]) == 6
    with torch.no_grad():
        z = agent.base.value_net.goal_rep(torch.cat([on.targets[H], on.observations], -1))
    torch.testing.assert_close(shared["z_slow"], z)


def test_the_oracle_learns_its_policy_from_the_offline_rows_of_both_batches(monkeypatch):
    agent = online_agent("oracle_hiql")
    rng = np.random.default_rng(7)
    on, off = _tb(agent, rng, 4), _tb(agent, rng, 6, 5.0)
    latents = []
    real_latents = agent.policy_goal_latents
    agent.policy_goal_latents = lambda tb, shared=None: latents.append((tb, shared)) or real_latents(tb, shared)
    agent.online_losses(on, off, offline_actions=torch.as_tensor(actions_for(rng, 6)))
    tb, shared = latents[0]
    assert tb is off and len(shared["z_slow"]) == 6
    with torch.no_grad():
        z = agent.base.value_net.goal_rep(torch.cat([off.targets[H], off.observations], -1))
    torch.testing.assert_close(shared["z_slow"], z)


def test_actions_reach_torch_in_the_policys_dtype():
    cont, disc = online_agent(), online_agent(actions=("discrete", 5))
    assert cont._actions_to_torch(np.zeros((3, 2), np.float64)).dtype == torch.float32
    assert disc._actions_to_torch(np.array([1, 2, 4], np.int32)).dtype == torch.int64
    assert cont._actions_to_torch(None) is None


def _params(module):
    return [p.detach().clone() for p in module.parameters()]


def test_online_update_uses_both_batches_syncs_steps_the_target_and_counts(monkeypatch):
    agent = online_agent(agent={"target_update_rate": 0.25}, tune_value=True, tune_scps=True)
    rng = np.random.default_rng(8)
    on, off = hand_batch(rng, 6), hand_batch(rng, 6, 5.0)
    synced = []
    agent.base.grad_sync = lambda params: synced.append(params)
    target_before = _params(agent.base.target_value_net)
    out = agent.online_update(on, off, actions_for(rng, 6))
    assert out["skipped"] == 0.0 and "value_loss_offline" in out and "value_loss_online" in out
    groups = agent._groups()
    assert [id(p) for p in synced[0]] == [id(p) for k in agent.active for p in groups[k]]
    for t0, t1, v in zip(target_before, agent.base.target_value_net.parameters(), agent.base.value_net.parameters(),
                         strict=True):
        torch.testing.assert_close(t1, 0.75 * t0 + 0.25 * v.detach())  # Polyak at agent.target_update_rate
    assert (agent.num_updates, agent.nonfinite_streak) == (1, 0)
    agent.online_update(on, off, actions_for(rng, 6))
    assert agent.num_updates == 2


def test_online_update_with_a_single_batch():
    oracle = online_agent("oracle_hiql")
    rng = np.random.default_rng(9)
    out = oracle.online_update(None, hand_batch(rng, 6), offline_actions=actions_for(rng, 6))
    assert out["skipped"] == 0.0 and "value_loss_online" not in out
    alone = online_agent("online_only")
    out = alone.online_update(hand_batch(rng, 6), None, actions_for(rng, 6))
    assert out["skipped"] == 0.0 and "value_loss_offline" not in out


def test_online_update_names_its_phase_and_a_good_step_resets_the_streak():
    agent = online_agent(agent={"max_consecutive_nonfinite": 2})
    rng = np.random.default_rng(10)
    good, acts = hand_batch(rng, 6), actions_for(rng, 6)
    bad = SimpleNamespace(**vars(good))
    bad.rewards = good.rewards.copy()
    bad.rewards[0] = np.nan
    with pytest.warns(RuntimeWarning, match=r"^online update 1: non-finite value_loss=nan"):
        agent.online_update(bad, None, acts)
    agent.online_update(good, None, acts)
    assert agent.nonfinite_streak == 0
    with pytest.warns(RuntimeWarning, match=r"^online update 2: non-finite"):
        agent.online_update(bad, None, acts)
    with pytest.raises(NonFiniteLossError, match=r"^online: 2 gradient steps in a row .*; lower agent\.lr or check "
                                                 r"the data for NaN/Inf values$"):
        agent.online_update(bad, None, acts)


def _latent_rows(agent, rng, n: int = 8, discrete: bool = False) -> dict[str, np.ndarray]:
    d = agent.base.value_net.state_encoder.out_dim
    return {"features": rng.normal(size=(n, d)).astype(np.float32),
            "goal_latent": rng.normal(size=(n, 10)).astype(np.float32),
            "slow_advantage": rng.normal(size=n).astype(np.float32),
            "fast_reward": -rng.uniform(0.5, 2.0, n).astype(np.float32),
            "actions": (rng.integers(0, 5, n) if discrete else actions_for(rng, n)).astype(np.float64)}


def test_latent_losses_follow_eq_12_on_the_cached_rows():
    agent = online_agent(update="latent", policy_encoder="value", fast_value_warm_start=False)
    rows = {k: torch.as_tensor(v) for k, v in _latent_rows(agent, np.random.default_rng(11)).items()}
    rows["actions"] = rows["actions"].float()
    losses, metrics = agent.latent_losses(rows)
    feats = torch.cat([rows["features"], rows["goal_latent"]], -1)
    with torch.no_grad():
        v_f = agent.fast_value(feats)[0]
        adv_fast = rows["fast_reward"] - v_f
        log_prob = agent.policy_head.log_prob(feats, rows["actions"])
    weights = torch.exp(rows["slow_advantage"] + agent.fast_coef * adv_fast).clamp(max=agent.cfg.awr_max_weight)
    torch.testing.assert_close(losses["policy_loss"], -(weights * log_prob).mean())
    torch.testing.assert_close(losses["fast_value_loss"], 0.5 * adv_fast.pow(2).mean())
    for key, value in (("adv_low_mean", rows["slow_advantage"].mean()), ("adv_fast_mean", adv_fast.mean()),
                       ("fast_reward_mean", rows["fast_reward"].mean())):
        torch.testing.assert_close(metrics[key], value, msg=key)
    no_al = online_agent("mscp_no_Al", update="latent", policy_encoder="value")
    _, metrics = no_al.latent_losses(rows)
    assert metrics["adv_low_mean"].item() == 0.0  # "w/o A_l": no slow guidance


@pytest.mark.parametrize("discrete", [False, True])
def test_latent_update_steps_the_heads_with_the_right_action_dtype_and_counts(discrete):
    agent = online_agent(update="latent", policy_encoder="value", actions=("discrete", 5) if discrete else
                         ("continuous", 2), fast_value_warm_start=False)
    rng = np.random.default_rng(12)
    clipped = []
    real_clip = agent._clip_gradients
    agent._clip_gradients = lambda groups, norms: clipped.append((list(groups), dict(norms))) or real_clip(groups,
                                                                                                          norms)
    before = _params(agent.policy_head) + _params(agent.fast_value)
    out = agent.latent_update(_latent_rows(agent, rng, discrete=discrete))
    assert out["skipped"] == 0.0 and (agent.num_updates, agent.nonfinite_streak) == (1, 0)
    assert {"policy_loss", "fast_value_loss", "grad_norm_policy", "grad_norm_fast_value"} <= set(out)
    assert clipped[0][0] == ["policy", "fast_value"] and clipped[0][1]["grad_norm_policy"] == out["grad_norm_policy"]
    after = [*agent.policy_head.parameters(), *agent.fast_value.parameters()]
    assert all(not torch.equal(a, b) for a, b in zip(before, after, strict=True))  # every head parameter stepped
    agent.latent_update(_latent_rows(agent, rng, discrete=discrete))
    assert agent.num_updates == 2


def test_latent_update_with_the_policys_own_encoder_trains_it_on_the_cached_states():
    """State vectors: pi_l's own encoder reads each row's cached s_t and steps with the head; rows without s_t are
    refused; pixel observations are refused by name (a frame a row would not fit a replay of latents)."""
    own = online_agent(update="latent", policy_encoder="own", fast_value_warm_start=False)
    rng = np.random.default_rng(13)
    rows = dict(_latent_rows(own, rng), observations=rng.normal(size=(8, D)).astype(np.float32))
    before = _params(own.policy_encoder)
    own.latent_update(rows)
    assert all(not torch.equal(a, b) for a, b in zip(before, own.policy_encoder.parameters(), strict=True))
    # the loss reads s_t through the own encoder: other states, another loss
    t = {k: torch.as_tensor(v).float() for k, v in rows.items()}
    moved = dict(t, observations=t["observations"] + 1.0)
    assert not torch.isclose(own.latent_losses(t)[0]["policy_loss"], own.latent_losses(moved)[0]["policy_loss"])
    with pytest.raises(ValueError, match=r"the latent rows need s_t"):
        own.latent_losses({k: v for k, v in t.items() if k != "observations"})
    with pytest.raises(UserError, match=r"^online\.update=latent caches one latent row per transition, not frames: "
                                        r"with pixel observations set online\.policy_encoder=value"):
        online_agent(update="latent", policy_encoder="own", obs_shape=(16, 16, 3))  # refused at the start
    pixels = online_agent(update="full", policy_encoder="own", obs_shape=(16, 16, 3))
    with pytest.raises(UserError, match=r"^online\.update=latent caches one latent row per transition, not frames"):
        pixels.latent_update(_latent_rows(pixels, np.random.default_rng(15)))


def test_latent_update_names_its_phase_on_a_non_finite_loss():
    agent = online_agent(update="latent", policy_encoder="value", agent={"max_consecutive_nonfinite": 2})
    rows = _latent_rows(agent, np.random.default_rng(14))
    bad = dict(rows, fast_reward=np.full_like(rows["fast_reward"], np.nan))
    before = _params(agent.policy_head)
    with pytest.warns(RuntimeWarning, match=r"^online \(latent\) update 1: non-finite"):
        assert agent.latent_update(bad)["skipped"] == 1.0
    assert all(torch.equal(a, b) for a, b in zip(before, agent.policy_head.parameters(), strict=True))
    agent.latent_update(rows)
    assert agent.nonfinite_streak == 0
    with pytest.warns(RuntimeWarning):
        agent.latent_update(bad)
    with pytest.raises(NonFiniteLossError, match=r"^online \(latent\): 2 gradient steps in a row .*; lower "
                                                 r"agent\.lr$"):
        agent.latent_update(bad)


# ----------------------------------------------------------------------------- the next-frame contrast


def test_next_frame_contrast_loss_by_hand():
    """Cosine scores over the default temperature 0.1; each row's own next frame against the batch's next
    frames and its own s_t and s_{t-1}, a hard negative showing s_{t+1} left out."""
    from vision_mscp.agents.losses import next_frame_contrast_loss

    q = torch.tensor([[3.0, 4.0], [0.0, 2.0], [1.0, -1.0]])
    k1 = torch.tensor([[6.0, 8.0], [1.0, 1.0], [-2.0, 0.0]])
    k0 = torch.tensor([[1.0, 0.0], [0.0, 5.0], [2.0, -2.0]])
    km = torch.tensor([[0.0, 3.0], [4.0, 0.0], [0.0, 1.0]])
    cur_is_next, prev_is_next = torch.tensor([False, True, False]), torch.tensor([True, False, False])
    loss, acc = next_frame_contrast_loss(q, k1, k0, km, cur_is_next, prev_is_next)

    def unit(a):
        return a / np.linalg.norm(a, axis=1, keepdims=True)

    qn, k1n, k0n, kmn = (unit(t.numpy().astype(np.float64)) for t in (q, k1, k0, km))
    expected_loss, right = 0.0, 0
    for i in range(3):
        scores = [qn[i] @ k1n[j] for j in range(3)]
        scores += [] if cur_is_next[i] else [qn[i] @ k0n[i]]
        scores += [] if prev_is_next[i] else [qn[i] @ kmn[i]]
        logits = np.array(scores) / 0.1
        expected_loss += (np.log(np.exp(logits).sum()) - logits[i]) / 3
        right += int(np.argmax(logits) == i)
    assert loss.item() == pytest.approx(expected_loss, rel=1e-5)
    assert acc.item() == pytest.approx(right / 3)


def test_next_frame_loss_feeds_the_contrast_its_keys_and_which_hard_negatives_show_the_next_frame(monkeypatch):
    agent = tiny_agent(next_frame_coef=1.0)
    s = torch.arange(4 * D, dtype=torch.float32).reshape(4, D)
    s1, sp = s + 1.0, s - 1.0
    s1[0] = s[0]    # row 0: a blocked move, s_{t+1} = s_t
    sp[1] = s1[1]   # row 1: a step back, s_{t-1} = s_{t+1}
    tb = TorchBatch(observations=s, next_observations=s1, value_goals=s, rewards=torch.zeros(4),
                    masks=torch.ones(4), planner_goals=s, targets={1: s1, H: s + 3.0},
                    value_discounts=torch.ones(4), previous_observations=sp)
    seen = {}

    def spy(query, next_keys, current_keys, previous_keys, current_is_next, previous_is_next):
        seen.update(query=query, keys=(next_keys, current_keys, previous_keys),
                    masks=(current_is_next.tolist(), previous_is_next.tolist()))
        return query.sum(), torch.tensor(0.0)

    monkeypatch.setattr(mscp_module, "next_frame_contrast_loss", spy)
    agent.next_frame_loss(tb)
    assert seen["masks"] == ([True, False, False, False], [False, True, False, False])
    with torch.no_grad():
        enc = agent.value_net.state_encoder
        for got, frames in zip(seen["keys"], (s1, s, sp), strict=True):
            torch.testing.assert_close(got, enc(agent.obs_input(frames)).float())
    assert seen["query"].shape[0] == 4


def test_next_frame_loss_without_previous_frames_names_the_sampler_option():
    agent = tiny_agent(next_frame_coef=1.0)
    s = torch.zeros(2, D)
    tb = TorchBatch(observations=s, next_observations=s, value_goals=s, rewards=torch.zeros(2), masks=torch.ones(2),
                    planner_goals=s, targets={1: s, H: s}, value_discounts=torch.ones(2))
    with pytest.raises(UserError, match=r"^agent\.next_frame_coef > 0 needs batches with previous_observations "
                                        r"\(GoalSampler\(\.\.\., with_previous=True\)\)$"):
        agent.next_frame_loss(tb)


def test_pretraining_adds_the_next_frame_contrast_times_its_coefficient():
    agent = tiny_agent(next_frame_coef=0.25)
    b = hand_batch(np.random.default_rng(0), 6)
    b.previous_observations = b.observations - 1.0
    tb = agent.batch_to_torch(b)
    losses, metrics = agent.pretrain_losses(tb)
    nf_loss, nf_acc = agent.next_frame_loss(tb)
    torch.testing.assert_close(losses["next_frame_loss"], 0.25 * nf_loss)
    torch.testing.assert_close(metrics["next_frame_acc"], nf_acc)
    assert "next_frame_loss" not in tiny_agent().pretrain_losses(tb)[0]  # coefficient 0: no contrast


def _pixel_contrast_batch(rng: np.random.Generator, n: int) -> SimpleNamespace:
    frames = lambda: rng.integers(0, 256, (n, 16, 16, 3), dtype=np.uint8)  # noqa: E731
    s = frames()
    at_goal = (np.arange(n) % 3 == 0).astype(np.float32)
    return SimpleNamespace(observations=s, next_observations=frames(), previous_observations=frames(),
                           value_goals=np.where(at_goal[:, None, None, None] > 0, s, frames()),
                           rewards=at_goal - 1.0, masks=1.0 - at_goal, planner_goals=frames(),
                           targets={1: frames(), H: frames()})


@pytest.mark.parametrize("contrast", [0.0, 0.5])
@pytest.mark.parametrize("pixels", [False, True])
def test_shared_encoder_passes_give_the_losses_and_gradients_of_separate_ones(pixels, contrast):
    """pretrain_losses encodes s_t and phi([s_{t+h} ; s_t]) once for Eq. 5, the contrast and Eq. 6's targets."""
    rng = np.random.default_rng(3)
    if pixels:
        agent = MSCPAgent((16, 16, 3), pixel_net(), AgentConfig(slow_horizon=H, next_frame_coef=contrast), seed=0)
        b = _pixel_contrast_batch(rng, 6)
    else:
        agent = tiny_agent(next_frame_coef=contrast)
        b = hand_batch(rng, 6)
        b.previous_observations = b.observations - 1.0
    tb = agent.batch_to_torch(b)
    grads = []
    for share in (True, False):
        agent.zero_grad(set_to_none=True)
        losses, metrics = agent.pretrain_losses(tb, share_passes=share)
        torch.stack(list(losses.values())).sum().backward()
        grads.append({k: p.grad.clone() for k, p in agent.named_parameters() if p.grad is not None})
        if share:
            shared = (losses, metrics)
    assert set(shared[0]) == set(losses) and ("next_frame_loss" in losses) == (contrast > 0)
    for k in losses:
        torch.testing.assert_close(shared[0][k], losses[k])
    for k in metrics:
        torch.testing.assert_close(shared[1][k], metrics[k])
    assert set(grads[0]) == set(grads[1]) and len(grads[0]) > 0
    for k in grads[0]:
        torch.testing.assert_close(grads[0][k], grads[1][k], rtol=1e-4, atol=1e-6)


def test_the_next_frame_head_trains_with_the_value():
    agent = tiny_agent(next_frame_coef=1.0)
    value_params = {id(p) for p in agent.param_groups["value"]}
    optimised = {id(p) for g in agent.optimizers["value"].param_groups for p in g["params"]}
    head = [id(p) for p in agent.next_frame_head.parameters()]
    assert head and all(i in value_params and i in optimised for i in head)


def test_a_policy_encoder_of_its_own_trains_with_the_policy():
    agent = online_agent(policy_encoder="own", net={"mlp_encoder_dims": (8,)})  # an MLP encoder with weights
    optimised = {id(p) for g in agent.optimizers["policy"].param_groups for p in g["params"]}
    own = [id(p) for p in agent.policy_encoder.parameters()]
    assert own and all(i in optimised for i in own)
    assert all(id(p) in optimised for p in agent.policy_head.parameters())


def test_a_batch_with_previous_frames_of_another_shape_is_refused_naming_them():
    agent = tiny_agent(next_frame_coef=1.0)
    b = hand_batch(np.random.default_rng(1), 4)
    b.previous_observations = np.zeros((4, D + 1), np.float32)
    with pytest.raises(UserError, match=rf"^batch\.previous_observations: expected shape \(B, {D}\), got \(4, {D + 1}\)"):
        agent.batch_to_torch(b)


@pytest.mark.parametrize("method, fast_value_offline", [("mscp", True), ("mscp", False), ("oracle_hiql", False),
                                                        ("mscp_no_slow", True)])
def test_the_online_losses_with_shared_encoder_passes_equal_those_with_separate_ones(method, fast_value_offline):
    """Algorithm 2's full step reuses the value loss's enc_v(s_t) of the online and offline rows for Eq. 6's
    targets and pi_l's and V_f's inputs; a wrong slice of those rows (the batches differ in size) changes a loss."""
    agent = online_agent(method, net={"mlp_encoder_dims": (8,)}, fast_value_offline=fast_value_offline)
    assert agent.tune_value and agent.tune_scps
    rng = np.random.default_rng(11)
    on, off = _tb(agent, rng, 6), _tb(agent, rng, 9, 5.0)
    acts = (torch.as_tensor(actions_for(rng, 6)), None) if method != "oracle_hiql" else \
        (None, torch.as_tensor(actions_for(rng, 9)))
    results = []
    for share in (True, False):
        agent.zero_grad(set_to_none=True)
        losses, metrics = agent.online_losses(on, off, *acts, share_passes=share)
        torch.stack(list(losses.values())).sum().backward()
        grads = {k: p.grad.clone() for k, p in agent.named_parameters() if p.grad is not None}
        results.append((losses, metrics, grads))
    (l1, m1, g1), (l0, m0, g0) = results
    assert set(l1) == set(l0) >= {"value_loss", "slow_scp_loss", "fast_scp_loss", "fast_value_loss", "policy_loss"}
    for k in l0:
        torch.testing.assert_close(l1[k], l0[k])
    for k in m0:
        torch.testing.assert_close(m1[k], m0[k])
    assert set(g1) == set(g0) and any(k.startswith("base.value_net.state_encoder") for k in g0)
    for k in g0:
        torch.testing.assert_close(g1[k], g0[k], rtol=1e-4, atol=1e-6)


def test_the_online_step_encodes_the_batch_frames_fewer_times_with_shared_passes():
    agent = online_agent(net={"mlp_encoder_dims": (8,)})
    rng = np.random.default_rng(12)
    on, off = _tb(agent, rng, 6), _tb(agent, rng, 9, 5.0)
    acts = torch.as_tensor(actions_for(rng, 6))
    rows = {}
    encoder = agent.base.value_net.state_encoder
    for share in (True, False):
        seen: list[int] = []
        handle = encoder.register_forward_hook(lambda m, i, o, seen=seen: seen.append(len(o)))
        agent.online_losses(on, off, acts, share_passes=share)
        handle.remove()
        rows[share] = sum(seen)
    assert rows[False] - rows[True] == 2 * 15  # the SCP targets' and V_f's passes over the 15 rows
