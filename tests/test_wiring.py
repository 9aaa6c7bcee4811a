"""Wiring: what the agents feed the losses, what evaluation really runs with, how the writers fail.

The losses themselves are checked by hand in test_losses.py. These tests check the code around them:
each builds tiny state-vector agents (obs_shape (D,)) and hand-made batches, computes the arguments a
loss must receive straight from the networks (``net(x, cat([g ; x]))``, not through the agent's helpers),
and compares them with what the agent passes (a spy on the name in the module that calls the loss) and
with the loss it returns. Each test names the one-line bug it was checked against.
"""

from __future__ import annotations

import inspect
import json
import os
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import vision_mscp.agents.mscp as mscp_module
import vision_mscp.agents.online as online_module
from vision_mscp import atomic
from vision_mscp.agents.losses import value_loss
from vision_mscp.agents.mscp import MSCPAgent
from vision_mscp.agents.presets import method_spec
from vision_mscp.commands import evaluate as evaluate_command
from vision_mscp.config import AgentConfig, NetworkConfig, OnlineConfig, config_from_dict, load_config
from vision_mscp.data import EpisodeIndex, GoalSampler
from vision_mscp.data.replay import ReplayBuffer
from vision_mscp.training import evaluate as evaluate_module

ROOT = Path(__file__).resolve().parents[1]
D = 4  # state-vector width
H = 3  # slow horizon
pytestmark = pytest.mark.usefixtures("one_torch_thread")  # shared cores: see conftest.py


# ----------------------------------------------------------------------------- helpers


def tiny_net() -> NetworkConfig:
    return NetworkConfig(goal_rep_mlp_dims=(16,), value_hidden_dims=(16,), scp_hidden_dims=(16,),
                         policy_hidden_dims=(16,))


def online_agent(method: str = "mscp", **online_over) -> online_module.OnlineMSCP:
    """A small OnlineMSCP on D-vectors with 2-d continuous actions; the config's expectiles are the defaults."""
    cfg = config_from_dict({"agent": {"slow_horizon": H}, "online": {"method": method, **online_over}})
    base = MSCPAgent((D,), tiny_net(), cfg.agent, seed=0)
    return online_module.OnlineMSCP(base, online_module.ActionSpec("continuous", 2), method_spec(method),
                                    cfg.online, seed=1)


def hand_batch(rng: np.random.Generator, n: int, shift: float) -> SimpleNamespace:
    """A batch of D-vectors built by hand: s_{t+1} = s_t + 1 (far from s_t), goals and targets apart,
    a third of the rows at their goal (reward 0, mask 0). ``shift`` keeps the online and offline batches apart."""
    s = rng.normal(size=(n, D)).astype(np.float32) + shift
    at_goal = (np.arange(n) % 3 == 0).astype(np.float32)
    return SimpleNamespace(
        observations=s,
        next_observations=s + 1.0,
        value_goals=np.where(at_goal[:, None] > 0, s, s + rng.normal(size=(n, D)).astype(np.float32) * 3),
        rewards=at_goal - 1.0,
        masks=1.0 - at_goal,
        planner_goals=s + 4.0,
        targets={1: s + 1.0, H: s + 3.0},
    )


def value_net_heads(net: torch.nn.Module, s: np.ndarray, g: np.ndarray) -> torch.Tensor:
    """Every head of ``net`` at (s, g), from the network itself: enc_v(s) and phi([g ; s])."""
    s_t, g_t = torch.as_tensor(s), torch.as_tensor(g)
    with torch.no_grad():
        return net(s_t, torch.cat([g_t, s_t], dim=-1)).float()


def phi(agent: MSCPAgent, x: np.ndarray, s: np.ndarray) -> torch.Tensor:
    """phi([x ; s]) from the value network's goal representation."""
    s_t, x_t = torch.as_tensor(s), torch.as_tensor(x)
    with torch.no_grad():
        return agent.value_net.goal_rep(torch.cat([x_t, s_t], dim=-1)).float()


def planner_mean(planner: torch.nn.Module, s: np.ndarray, g: np.ndarray) -> torch.Tensor:
    s_t, g_t = torch.as_tensor(s), torch.as_tensor(g)
    with torch.no_grad():
        return planner(torch.cat([g_t, s_t], dim=-1))[0].float()


def close(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.shape == b.shape and torch.allclose(a, b, rtol=1e-4, atol=1e-5)


def spy_on(monkeypatch, module, name: str) -> list[dict]:
    """Replace ``module.name`` by a wrapper that records every call's arguments by parameter name
    (tensors detached), then calls the real function."""
    real = getattr(module, name)
    signature = inspect.signature(real)
    calls = []

    def spy(*args, **kwargs):
        bound = signature.bind(*args, **kwargs)
        bound.apply_defaults()
        calls.append({k: v.detach() if isinstance(v, torch.Tensor) else v for k, v in bound.arguments.items()})
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, spy)
    return calls


# ----------------------------------------------------------------------------- Eq. 5 online: targets and expectiles


def test_online_value_finetuning_bootstraps_from_s_next_with_the_online_and_offline_expectiles(monkeypatch):
    """Alg. 2 line 10: each half regresses onto r + gamma * mask * V_target(s_{t+1}, g), online with
    tau = 0.5 and offline with tau = 0.7, and the loss is the mean of the two.

    Catches: the target pass bootstrapping from s_t; the two expectiles swapped."""
    agent = online_agent("mscp")
    cfg = agent.cfg
    assert (cfg.online_expectile, cfg.expectile) == (0.5, 0.7)  # the paper's values, and they differ
    rng = np.random.default_rng(0)
    on, off = hand_batch(rng, 12, shift=0.0), hand_batch(rng, 12, shift=5.0)
    with torch.no_grad():  # a target network apart from the online one, so the two cannot be mixed up
        for p in agent.base.target_value_net.parameters():
            p.add_(0.3 * torch.randn_like(p))
    calls = spy_on(monkeypatch, online_module, "value_loss")
    actions = torch.as_tensor(rng.uniform(-0.9, 0.9, (12, 2)), dtype=torch.float32)
    losses, _ = agent.online_losses(agent.base.batch_to_torch(on), agent.base.batch_to_torch(off), actions)

    base = agent.base
    expected = []
    for part, tau in ((on, 0.5), (off, 0.7)):
        exp = dict(
            v=value_net_heads(base.value_net, part.observations, part.value_goals),
            next_v_target=value_net_heads(base.target_value_net, part.next_observations, part.value_goals),
            v_target=value_net_heads(base.target_value_net, part.observations, part.value_goals),
            rewards=torch.as_tensor(part.rewards), masks=torch.as_tensor(part.masks), expectile=tau,
        )
        assert not close(exp["next_v_target"], exp["v_target"])  # s_{t+1} and s_t give other targets
        expected.append(exp)
    assert len(calls) == 2
    for got, exp in zip(calls, expected, strict=True):
        assert got["expectile"] == exp["expectile"]
        assert got.get("lower_bounds") is None  # agent.trajectory_value_bound is off by default
        for key in ("v", "next_v_target", "v_target", "rewards", "masks"):
            assert close(got[key], exp[key]), key
        torch.testing.assert_close(torch.as_tensor(got["discount"]), torch.full((12,), 0.99))
    # the loss itself: the mean of the two halves' Eq. 5 losses, from the hand-built arguments
    halves = [value_loss(e["v"], e["next_v_target"], e["v_target"], e["rewards"], e["masks"], 0.99, e["expectile"])[0]
              for e in expected]
    torch.testing.assert_close(losses["value_loss"], (halves[0] + halves[1]) / 2, rtol=1e-4, atol=1e-5)
    swapped = [value_loss(e["v"], e["next_v_target"], e["v_target"], e["rewards"], e["masks"], 0.99, tau)[0]
               for e, tau in zip(expected, (0.7, 0.5), strict=True)]
    assert abs((swapped[0] + swapped[1]).item() / 2 - losses["value_loss"].item()) > 1e-3  # the check can tell


# ----------------------------------------------------------------------------- Eq. 11: V_f regresses onto r_f


def test_fast_value_regresses_onto_the_fast_scp_reward_not_its_negative(monkeypatch):
    """Eq. 11: V_f(s_t, w) regresses onto r_f = -||phi([s_{t+1} ; s_t]) - s~_{t+1}|| (<= 0), s~ the fast SCP's
    re-normalised mean for (s_t, g); w = phi([s_{t+h} ; s_t]) (hindsight). Catches: V_f regressing onto -r_f."""
    calls = spy_on(monkeypatch, online_module, "fast_value_loss")
    rng = np.random.default_rng(1)
    for method in ("mscp", "mscp_no_scp_tuning"):  # the fast SCP's mean shared by SCP tuning, or computed anew
        agent = online_agent(method)
        on, off = hand_batch(rng, 10, 0.0), hand_batch(rng, 10, 5.0)
        actions = torch.as_tensor(rng.uniform(-0.9, 0.9, (10, 2)), dtype=torch.float32)
        losses, metrics = agent.online_losses(agent.base.batch_to_torch(on), agent.base.batch_to_torch(off), actions)
        base = agent.base

        def r_f_and_v_f(b, base=base, agent=agent):  # by hand, for one batch
            s = b.observations
            pred = planner_mean(base.fast_scp, s, b.planner_goals)
            pred = pred / pred.norm(dim=-1, keepdim=True) * pred.shape[-1] ** 0.5
            r = -(phi(base, b.next_observations, s) - pred).norm(dim=-1)
            with torch.no_grad():
                enc = base.value_net.state_encoder(torch.as_tensor(s))
                v = agent.fast_value(torch.cat([enc, phi(base, b.targets[H], s)], dim=-1))[0]
            return r, v

        (r_on, v_on), (r_off, v_off) = r_f_and_v_f(on), r_f_and_v_f(off)
        assert (r_on < 0).all()
        # V_f regresses on the online rows, then the offline ones (online.fast_value_offline, as the references)
        r_f, v_f = torch.cat([r_on, r_off]), torch.cat([v_on, v_off])
        seen = calls[-1]
        assert close(seen["fast_reward"], r_f) and close(seen["v_fast"], v_f) and seen["expectile"] == 0.5
        torch.testing.assert_close(losses["fast_value_loss"], 0.5 * (r_f - v_f).pow(2).mean(), rtol=1e-4, atol=1e-6)
        assert metrics["fast_reward_mean"] == pytest.approx(r_on.mean().item(), rel=1e-4)  # the policy's rows


def test_fast_value_learns_the_negative_reward():
    """Behaviour, whatever the loss is called: on one batch with the fast SCP frozen (r_f fixed, < 0), V_f's
    mean moves toward r_f, never away from it, and ends nearer r_f than -r_f (with or without
    online.fast_value_warm_start, which starts V_f at the first batch's mean r_f)."""
    agent = online_agent("mscp", tune_value=False, tune_scps=False)
    rng = np.random.default_rng(2)
    on, off = hand_batch(rng, 16, 0.0), hand_batch(rng, 16, 5.0)
    actions = rng.uniform(-0.9, 0.9, (16, 2)).astype(np.float32)
    base = agent.base

    def v_f_mean() -> float:
        with torch.no_grad():
            enc = base.value_net.state_encoder(torch.as_tensor(on.observations))
            return agent.fast_value(torch.cat([enc, phi(base, on.targets[H], on.observations)], dim=-1))[0].mean().item()

    r_f = agent.online_update(on, off, actions)["fast_reward_mean"]
    first = v_f_mean()
    for _ in range(100):
        assert agent.online_update(on, off, actions)["fast_reward_mean"] == pytest.approx(r_f, rel=1e-5)
    last = v_f_mean()
    assert r_f < -2.0
    assert abs(last - r_f) <= abs(first - r_f) + 0.05
    assert abs(last - r_f) < abs(last + r_f)


# ----------------------------------------------------------------------------- Eq. 6: the SCPs' targets and advantages

N = 8  # a forward chain of one-hot states 0 -> 1 -> ... -> N-1


def chain(h: int = H):
    """Every (t, g) pair with g >= t on the chain, labelled by hand: planner goal max(g, t+1) capped at
    the end, k-step targets s_{min(t+k, planner goal)}. Returns (batch, t, planner goal index)."""
    eye = np.eye(N, dtype=np.float32)
    t, g = np.repeat(np.arange(N), N), np.tile(np.arange(N), N)
    keep = g >= t
    t, g = t[keep], g[keep]
    pg = np.minimum(np.maximum(g, t + 1), N - 1)
    at_goal = (g == t).astype(np.float32)
    batch = SimpleNamespace(observations=eye[t], next_observations=eye[np.minimum(t + 1, N - 1)], value_goals=eye[g],
                            rewards=at_goal - 1.0, masks=1.0 - at_goal, planner_goals=eye[pg],
                            targets={k: eye[np.minimum(t + k, pg)] for k in (1, h)})
    return batch, t, pg


def chain_agent(seed: int = 0, **agent_kw) -> MSCPAgent:
    net = NetworkConfig(goal_rep_mlp_dims=(64,), value_hidden_dims=(64, 64), scp_hidden_dims=(32,), latent_dim=4)
    kw = {"lr": 3e-3, "target_update_rate": 0.05, "slow_horizon": H} | agent_kw
    return MSCPAgent((N,), net, AgentConfig(**kw), seed=seed)


def scp_spy(monkeypatch, module):
    return spy_on(monkeypatch, module, "scp_awr_loss")


def check_scp_calls(calls, base: MSCPAgent, batch, t: np.ndarray, pg: np.ndarray) -> dict[str, torch.Tensor]:
    """Each planner's call gets target phi([s_{t+k} ; s_t]) and advantage V(s_{t+k}, g) - V(s_t, g) for its own k."""
    eye = np.eye(N, dtype=np.float32)
    s, gp = batch.observations, batch.planner_goals
    advantages = {}
    assert len(calls) == 2
    for name, planner, k in (("slow", base.slow_scp, H), ("fast", base.fast_scp, 1)):
        x = eye[np.minimum(t + k, pg)]  # from the indices, not from batch.targets
        mine = [c for c in calls if close(c["mean"], planner_mean(planner, s, gp))]
        assert len(mine) == 1, f"{name}: exactly one call of its own"
        v = lambda a, g: value_net_heads(base.value_net, a, g).mean(dim=0)  # noqa: E731 (the online heads' mean)
        adv = v(x, gp) - v(s, gp)
        assert close(mine[0]["target"], phi(base, x, s)), f"{name}: latent target"
        assert close(mine[0]["advantage"], adv), f"{name}: advantage"
        advantages[name] = adv
    return advantages


def test_pretraining_gives_each_scp_its_own_latent_target_and_the_forward_advantage(monkeypatch):
    """Eq. 6 in pretraining: the slow SCP regresses onto phi([s_{t+h} ; s_t]) weighted by
    exp(V(s_{t+h}, g) - V(s_t, g)), the fast SCP the same with k = 1.

    Catches: the fast and slow targets swapped; the advantages' sign flipped."""
    batch, t, pg = chain()
    agent = chain_agent()
    for _ in range(100):  # a value that has learnt the chain: moving toward the goal raises V
        agent.pretrain_update(batch)
    calls = scp_spy(monkeypatch, mscp_module)
    losses, metrics = agent.pretrain_losses(agent.batch_to_torch(batch))
    adv = check_scp_calls(calls, agent, batch, t, pg)
    ahead = pg > t + 1  # rows whose 1-step and h-step targets differ
    assert ahead.sum() > 10 and not close(phi(agent, batch.targets[1], batch.observations)[ahead],
                                          phi(agent, batch.targets[H], batch.observations)[ahead])
    for name in ("slow", "fast"):
        assert (adv[name] > 0).float().mean() > 0.9, f"{name}: stepping toward the goal is an advantage"
        assert metrics[f"{name}_adv_mean"] == pytest.approx(adv[name].mean().item(), rel=1e-4)
    assert adv["slow"].mean() > adv["fast"].mean()  # h steps forward gain more than one


def test_online_scp_finetuning_gives_each_scp_its_own_target_and_advantage(monkeypatch):
    """The same Eq. 6 wiring in the online phase (Alg. 2 lines 14-16), on the chain."""
    batch, t, pg = chain()
    base = chain_agent()
    for _ in range(100):
        base.pretrain_update(batch)
    cfg = config_from_dict({"agent": {"slow_horizon": H}})
    agent = online_module.OnlineMSCP(base, online_module.ActionSpec("discrete", 3), method_spec("mscp"), cfg.online)
    calls = scp_spy(monkeypatch, mscp_module)  # each planner's Eq. 6 loss: Planner.awr_loss, in both phases
    agent.scp_finetune_losses(base.batch_to_torch(batch))
    adv = check_scp_calls(calls, base, batch, t, pg)
    assert (adv["slow"] > 0).float().mean() > 0.9


@pytest.mark.parametrize("fast_scp_beta", [0.0, 4.0])
def test_the_fast_scp_gets_its_own_inverse_temperature_in_both_phases(monkeypatch, fast_scp_beta):
    """agent.fast_scp_beta sets Eq. 6's beta of the fast SCP alone, in pretraining and online; 0 leaves it beta.

    Catches: the fast temperature given to the slow SCP, or used in one phase only."""
    batch, _, _ = chain()
    base = chain_agent(beta=1.5, fast_scp_beta=fast_scp_beta)
    online = online_module.OnlineMSCP(base, online_module.ActionSpec("discrete", 3), method_spec("mscp"),
                                      OnlineConfig())
    want = {"slow": 1.5, "fast": fast_scp_beta or 1.5}
    calls = scp_spy(monkeypatch, mscp_module)
    for phase in ("pretraining", "online"):
        calls.clear()
        tb = base.batch_to_torch(batch)
        base.pretrain_losses(tb) if phase == "pretraining" else online.scp_finetune_losses(tb)
        for name, planner in (("slow", base.slow_scp), ("fast", base.fast_scp)):
            mine = [c for c in calls if close(c["mean"], planner_mean(planner, batch.observations, batch.planner_goals))]
            assert [c["beta"] for c in mine] == [want[name]], f"{phase}, {name}"
    with pytest.raises(ValueError, match="agent.fast_scp_beta"):
        AgentConfig(fast_scp_beta=-1.0).validate()


# ----------------------------------------------------------------------------- sampler: value goals stay in their episode


@pytest.mark.parametrize("offset", ["clipped_geometric", "truncated_geometric"])
@pytest.mark.parametrize("n_step", [1, 4])
def test_future_value_goals_never_cross_into_the_next_episode(n_step, offset):
    """Future value goals lie in (t, last of t's episode], over many draws: clipped at the episode's last
    frame (the references' offsets) or drawn inside it (data.future_offset=truncated_geometric). gamma = 0.99
    makes most geometric offsets longer than the short episodes. Catches: clipping at the dataset's end."""
    lengths = [3, 50, 2, 7, 1, 30, 4]
    stops = np.cumsum(lengths)
    episodes = EpisodeIndex(stops - lengths, stops)
    frames = np.arange(stops[-1], dtype=np.float32)[:, None]
    sampler = GoalSampler(frames, episodes, gamma=0.99, p_current=0.0, p_future=1.0, p_random=0.0, seed=0,
                          value_n_step=n_step, future_offset=offset)
    b = sampler.sample_indices(20_000)
    episode_of = np.searchsorted(stops, b.idx, side="right")
    last = stops[episode_of] - 1
    assert np.all(b.value_goal_idx > b.idx) and np.all(b.value_goal_idx <= last)
    assert np.all(np.searchsorted(stops, b.value_goal_idx, side="right") == episode_of)
    short = (last - b.idx) < 5
    at_last = (b.value_goal_idx[short] == last[short]).mean()
    if offset == "clipped_geometric":
        assert short.any() and at_last > 0.9  # clipped at the episode's end
    else:
        assert short.any() and at_last < 0.6  # spread over the few frames left, nearly uniformly at gamma 0.99
    assert np.all(b.value_next_idx <= last) and np.all(b.value_next_idx <= np.maximum(b.value_goal_idx, b.idx + 1))
    # the default mixture: the future half still never leaves the episode; only random goals may
    mixed = GoalSampler(frames, episodes, gamma=0.99, seed=1, future_offset=offset).sample_indices(20_000)
    ep = np.searchsorted(stops, mixed.idx, side="right")
    beyond = mixed.value_goal_idx > stops[ep] - 1
    assert beyond.mean() < 0.3 + 0.02  # at most the random 30 % (a future goal beyond its episode adds to these)


def test_replay_future_value_goals_stay_in_their_episode():
    """The replay buffer relabels through the same sampler: episodes of 5 frames 10e .. 10e+4, future goals inside."""
    rb = ReplayBuffer(200, (D,), 1, obs_dtype=np.float32, action_shape=(2,), action_dtype=np.float32, gamma=0.99,
                      seed=0, p_current=0.0, p_future=1.0, p_random=0.0)
    frame = lambda v: np.full((1, D), v, np.float32)  # noqa: E731
    rb.begin(frame(0))
    for e in range(12):
        for k in range(1, 5):
            done = k == 4
            rb.add(np.zeros((1, 2)), frame(10 * (e + 1) if done else 10 * e + k), np.array([done]), frame(10 * e + 4))
    assert rb.num_episodes == 12
    batch, _ = rb.sample(4000, ks=(1,))
    s, g = batch.observations[:, 0], batch.value_goals[:, 0]
    assert np.all(g > s) and np.all(g // 10 == s // 10)


# ----------------------------------------------------------------------------- evaluation: random moves and greedy acts


def _maze_cfg(*extra: str, yaml: bool = True):
    base = ["online.num_levels=4", "online.distribution_mode=small", "online.max_episode_steps=100",
            "online.eval_episodes=20", "online.eval_num_envs=20", *extra]
    if yaml:
        return load_config(ROOT / "configs/online_procgen_maze_cpu.yaml", base)
    overrides = {}
    for kv in base:
        key, value = kv.split("=")
        overrides.setdefault(key.split(".")[0], {})[key.split(".")[1]] = value if not value.isdigit() else int(value)
    return config_from_dict(overrides)


def measured_random_moves(cfg, monkeypatch, obs_shape=(16, 16, 3), action=4):
    """Run the maze evaluation with a policy that always picks ``action`` (4: Procgen's no-op) and count the
    actions the env really received that are not it. Returns (that fraction, the actions sent, the
    probabilities _mix_random was given)."""
    sent = []

    def constant(obs, goal, env):
        if not getattr(env, "_spied", False):
            real_step = env.step

            def step(a):
                sent.append(np.array(a, copy=True))
                return real_step(a)

            env.step, env._spied = step, True
        return np.full(len(obs), action, np.int64)

    calls = spy_on(monkeypatch, evaluate_module, "_mix_random")
    evaluate_module.evaluate_policy(constant, cfg, obs_shape, splits=("train",))
    sent = np.concatenate(sent)
    return (sent != action).mean(), len(sent), {c["prob"] for c in calls}


# a random move replaces the no-op by another action: always with "moving" (the four directions), else 14 times in 15
NOT_THE_NO_OP = {"moving": 1.0, "all": 14 / 15}


@pytest.mark.parametrize("moves", ["moving", "all"])
@pytest.mark.parametrize("prob", [0.3, 0.05])
def test_maze_evaluation_replaces_actions_with_the_configured_probability(prob, moves, monkeypatch):
    """Catches: the maze evaluation passing 0 instead of online.eval_random_action_prob."""
    changed, n, probs = measured_random_moves(
        _maze_cfg(f"online.eval_random_action_prob={prob}", f"online.random_actions={moves}"), monkeypatch)
    assert probs == {prob} and n > 1500
    assert changed == pytest.approx(prob * NOT_THE_NO_OP[moves], abs=0.02)


def test_default_random_move_probability_is_the_references_five_percent(monkeypatch):
    """online.eval_random_action_prob defaults to 0.05 (the references' 5 %), and a config that does not
    set it evaluates with 5 % random moves. Catches: another default."""
    assert OnlineConfig().eval_random_action_prob == 0.05
    cfg = _maze_cfg(yaml=False)
    assert cfg.online.eval_random_action_prob == 0.05
    changed, _, probs = measured_random_moves(cfg, monkeypatch)
    assert probs == {0.05}
    assert changed == pytest.approx(0.05 * NOT_THE_NO_OP[cfg.online.random_actions], abs=0.015)


def test_mujoco_evaluation_replaces_actions_with_the_configured_probability(monkeypatch):
    """The MuJoCo path: the probability reaches the random moves at every step, and about that share of
    the zero actions becomes uniform in [-1, 1]^2."""
    calls = spy_on(monkeypatch, evaluate_module, "_mix_random")
    sent = []
    cfg = load_config(ROOT / "configs/online_pointmaze_state.yaml",
                      ["online.env_id=vision_mscp/PointMaze-UMaze-v0", "online.max_episode_steps=100",
                       "online.eval_random_action_prob=0.3", "online.eval_num_envs=4"])

    def zeros(obs, goal, envs):
        for e in envs:
            if not getattr(e, "_spied", False):
                real_step = e.step
                e.step = lambda a, _real=real_step: sent.append(np.array(a)) or _real(a)
                e._spied = True
        return np.zeros((len(obs), 2), np.float32)

    evaluate_module.evaluate_policy(zeros, cfg, (4,), episodes=4)
    assert len(calls) >= 50 and {c["prob"] for c in calls} == {0.3}
    moved = (np.abs(np.stack(sent)) > 0).any(axis=1)
    assert len(sent) > 150 and moved.mean() == pytest.approx(0.3, abs=0.08)


class RecordingAgent:
    """Stands in for an OnlineMSCP: records the temperature of every act() and picks action 4."""

    def __init__(self):
        self.base = SimpleNamespace(obs_shape=(16, 16, 3))
        self.temperatures = []

    def act(self, obs, goal, temperature=0.0, sample_rows=None, row_temperature=1.0):
        self.temperatures.append(temperature)  # (the CPU config's greedy acting also names rows to sample)
        return np.full(len(obs), 4, np.int64)


def test_evaluation_acts_greedily():
    """evaluate_agent (what `vision-mscp evaluate` and the online loop's evaluations call) asks the agent
    for temperature-0 actions at every step unless told otherwise, and so does the command by default.
    Catches: sampling at temperature 1."""
    import argparse

    agent = RecordingAgent()
    evaluate_module.evaluate_agent(agent, _maze_cfg("online.max_episode_steps=5"), episodes=2)
    assert len(agent.temperatures) == 2 * 5 and set(agent.temperatures) == {0.0}
    parser = argparse.ArgumentParser()
    evaluate_command.register(parser.add_subparsers())
    assert getattr(parser.parse_args(["evaluate", "--run", "r"]), "temperature", 0.0) == 0.0
    # and temperature 0 is deterministic for a real agent (the SCP's mean, the policy's mode)
    real = online_agent("mscp")
    obs = np.random.default_rng(0).normal(size=(6, D)).astype(np.float32)
    acts = [evaluate_module.agent_act_fn(real)(obs, obs + 1, None) for _ in range(2)]
    np.testing.assert_array_equal(acts[0], acts[1])
    assert not np.array_equal(real.act(obs, obs + 1, temperature=1.0), acts[0])


# ----------------------------------------------------------------------------- atomic writers: a fault at the rename


def _raise_at(name: str, monkeypatch) -> list:
    calls = []

    def fail(*args, **kwargs):
        calls.append(args)
        raise OSError(28, "injected fault at the rename")

    monkeypatch.setattr(os, name, fail)
    return calls


@pytest.mark.parametrize("writer", ["bytes", "text", "json"])
def test_a_failed_rename_leaves_the_old_file_whole(tmp_path, monkeypatch, writer):
    """atomic_write_* write a temporary beside the file and rename it over the old one: when the rename
    fails, the old file is intact and no temporary is left. Catches: writing in place."""
    path = tmp_path / "out.json"
    path.write_text('{"old": 1}\n')
    write = {"bytes": lambda: atomic.atomic_write_bytes(path, b'{"new": 2}'),
             "text": lambda: atomic.atomic_write_text(path, '{"new": 2}'),
             "json": lambda: atomic.atomic_write_json(path, {"new": 2})}[writer]
    calls = _raise_at("replace", monkeypatch)
    with pytest.raises(OSError, match="injected fault at the rename"):
        write()
    assert path.read_text() == '{"old": 1}\n'
    assert len(calls) == 1 and Path(calls[0][1]) == path
    tmp = Path(calls[0][0])
    assert tmp.parent == path.parent and tmp.name.startswith(".tmp-out.json.")  # beside it, hidden
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]
    monkeypatch.undo()
    write()
    assert json.loads(path.read_text()) == {"new": 2}


def test_atomic_output_file_renames_only_after_the_writer_finished(tmp_path, monkeypatch):
    path = tmp_path / "model.pt"
    path.write_bytes(b"old")
    _raise_at("replace", monkeypatch)
    with pytest.raises(OSError, match="injected fault"), atomic.atomic_output_file(path) as tmp:
        assert tmp != path and tmp.parent == path.parent and tmp.suffix == ".pt"
        tmp.write_bytes(b"new")
    assert path.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["model.pt"]


def _folder(path: Path, tag: str) -> Path:
    path.mkdir()
    (path / "a.txt").write_text(tag)
    (path / "sub").mkdir()
    (path / "sub" / "b.txt").write_text(tag * 2)
    return path


def _contents(path: Path) -> dict[str, str]:
    return {str(p.relative_to(path)): p.read_text() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2", "rename-aside"])
def test_replace_dir_never_deletes_the_old_folder_before_the_new_one_is_in_place(tmp_path, monkeypatch, exchange):
    """replace_dir swaps the folders (renameat2 RENAME_EXCHANGE) or renames the old one aside first; a fault
    at os.rename then leaves the target whole: the old folder or the new one, never none.
    Catches: deleting the old folder, then renaming."""
    old = _contents(_folder(tmp_path / "target", "old"))
    new_dir = atomic.make_temp_dir_beside(tmp_path / "target")
    (new_dir / "a.txt").write_text("new")
    new = _contents(new_dir)
    if not exchange:
        monkeypatch.setattr(atomic, "_renameat2_exchange", lambda a, b: False)
    elif not atomic._renameat2_exchange(_folder(tmp_path / "x", "x"), _folder(tmp_path / "y", "y")):
        pytest.skip("this filesystem has no renameat2 RENAME_EXCHANGE")
    shutil.rmtree(tmp_path / "x", ignore_errors=True)
    shutil.rmtree(tmp_path / "y", ignore_errors=True)
    removed = []
    real_rmtree = shutil.rmtree
    monkeypatch.setattr(shutil, "rmtree", lambda p, *a, **k: removed.append(Path(p)) or real_rmtree(p, *a, **k))
    _raise_at("rename", monkeypatch)
    try:
        atomic.replace_dir(new_dir, tmp_path / "target")
    except OSError as e:
        assert "injected fault" in str(e)
    assert (tmp_path / "target").is_dir() and _contents(tmp_path / "target") in (old, new)
    assert Path(tmp_path / "target") not in removed
    monkeypatch.undo()
    if exchange:  # the exchange needs no os.rename: the swap went through
        assert _contents(tmp_path / "target") == new
        assert sorted(p.name for p in tmp_path.iterdir()) == ["target"]


def test_replace_dir_replaces_the_folder_and_leaves_nothing_beside_it(tmp_path):
    for exchange in (True, False):
        target = tmp_path / f"t{exchange}"
        _folder(target, "old")
        new_dir = atomic.make_temp_dir_beside(target)
        (new_dir / "a.txt").write_text("new")
        if exchange:
            atomic.replace_dir(new_dir, target)
        else:
            real = atomic._renameat2_exchange
            atomic._renameat2_exchange = lambda a, b: False
            try:
                atomic.replace_dir(new_dir, target)
            finally:
                atomic._renameat2_exchange = real
        assert _contents(target) == {"a.txt": "new"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tFalse", "tTrue"]
