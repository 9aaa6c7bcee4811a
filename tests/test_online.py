"""The online phase: every method preset, Eq. 12's weight, online-only policy data, exact resume, evaluation."""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import vision_mscp.agents.online as online_module
from data_tools.collect import CollectConfig, collect
from vision_mscp.agents.presets import PRESETS, method_spec
from vision_mscp.commands import evaluate as evaluate_command
from vision_mscp.commands import online as online_command
from vision_mscp.config import load_config
from vision_mscp.data import GoalSampler, open_dataset
from vision_mscp.data.replay import ReplayBuffer
from vision_mscp.envs.maze_core import TEST_LEVEL_START, level_seeds
from vision_mscp.errors import UserError
from vision_mscp.training import online as online_loop
from vision_mscp.training.checkpoint import CHECKPOINT_DIR, load_checkpoint
from vision_mscp.training.evaluate import _mix_random, evaluate_policy
from vision_mscp.training.online import build_online_config, load_online, online
from vision_mscp.training.pretrain import pretrain

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "network.pixel_encoder=impala_small", "network.encoder_proj_dim=16", "network.value_hidden_dims=[16]",
    "network.scp_hidden_dims=[16]", "network.goal_rep_mlp_dims=[16]", "network.policy_hidden_dims=[16]",
    "train.batch_size=8", "train.device=cpu", "train.log_every=2", "train.checkpoint_every=4",
]
MAZE_ONLINE = [
    "online.num_envs=2", "online.num_levels=2", "online.distribution_mode=small", "online.max_episode_steps=6",
    "online.env_steps=24", "online.warmup_steps=2", "online.batch_size=6", "online.replay_capacity=100",
    "online.eval_every=0", "online.eval_episodes=2", "online.log_every=8", "online.checkpoint_every=1000",
    "online.update=full", "online.policy_goal_rep_grad=true", "online.update_ratio=0.25",  # Algorithm 2 itself
]


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # shared cores: see conftest.py


@pytest.fixture(scope="module")
def maze(tmp_path_factory):
    """A tiny 16x16 small-maze dataset (with its actions sidecar) and a 4-step pretraining run on it."""
    root = tmp_path_factory.mktemp("online")
    ds = root / "ds"
    collect(CollectConfig(env="vision_mscp/ProcgenMaze-v0", levels=2, episodes=4, max_steps=30, frame_size=16,
                          distribution="small"), ds, fmt="dataset", progress=False)
    pre = root / "pre"
    pretrain(load_config(ROOT / "configs/tiny_cpu.yaml", [*TINY, f"data.path={ds}", "train.steps=4"]), pre,
             progress=False)
    return ds, pre


def maze_cfg(pre, *extra):
    return build_online_config(ROOT / "configs/online_procgen_maze_cpu.yaml", pre,
                               [*MAZE_ONLINE, "train.device=cpu", "train.cpu_bf16=false", *extra])


def state(path: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path)["agent"]


def group(sd: dict[str, torch.Tensor], prefix: str) -> list[torch.Tensor]:
    return [v for k, v in sorted(sd.items()) if k.startswith(prefix)]


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return len(a) == len(b) > 0 and all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


# ----------------------------------------------------------------------------- presets


@pytest.mark.parametrize("method", list(PRESETS))
def test_every_preset_runs_the_same_loop(maze, tmp_path, method):
    ds, pre = maze
    cfg = maze_cfg(pre, f"online.method={method}")
    s = online(cfg, tmp_path / method, pretrained=pre, progress=False)
    assert s["finished"] and s["env_steps"] == 24 and s["grad_steps"] > 0
    assert set(s["final_eval"]) == {"train", "test"} and s["final_eval"]["test"]["num_episodes"] == 2
    m = s["last_metrics"]
    assert np.isfinite(m["policy_loss"]) and m["skipped"] == 0.0
    spec = method_spec(method)
    if not spec.collect_online:  # the oracle never steps the env
        assert m["replay_frames"] == 0 and m["episodes"] == 0
    else:
        assert m["replay_frames"] > 0
    before, after = state(pre / "model.pt"), state(tmp_path / method / "model.pt")
    pretrained_slow = group(before, "slow_scp.")
    final_slow = group(after, "base.slow_scp.")
    if method == "mscp_no_scp_tuning":
        assert same(pretrained_slow, final_slow), "frozen SCPs must keep the pretrained weights"
    else:
        assert not same(pretrained_slow, final_slow)
    # the saved agent reloads and acts
    agent, cfg2 = load_online(tmp_path / method)
    assert cfg2.online.method == method
    obs = np.zeros((3, 16, 16, 3), np.uint8)
    a = agent.act(obs, obs)
    assert a.shape == (3,) and a.dtype == np.int64 and (0 <= a).all() and (a < 15).all()


def test_a_run_whose_value_goes_stale_says_so_and_a_sound_one_does_not(maze, tmp_path, capsys):
    ds, pre = maze
    for tune_value in (False, True):
        cfg = maze_cfg(pre, f"online.tune_value={str(tune_value).lower()}", "online.env_steps=8")
        online(cfg, tmp_path / f"tv_{tune_value}", pretrained=pre, progress=False)
        warned = "warning: online.policy_goal_rep_grad=true moves phi" in capsys.readouterr().err
        assert warned == (not tune_value)


def test_online_only_starts_from_fresh_networks_and_others_from_pretrained(maze):
    ds, pre = maze
    pre_sd = state(pre / "model.pt")
    blob = load_checkpoint(pre / "model.pt")
    for method, expect_pretrained in (("online_only", False), ("mscp", True)):
        cfg = maze_cfg(pre, f"online.method={method}")
        agent = online_loop.build_agent(cfg, (16, 16, 3), online_module.ActionSpec("discrete", 15),
                                        torch.device("cpu"), blob["agent"])
        got = agent.state_dict()
        assert same(group(pre_sd, "value_net."), group(got, "base.value_net.")) == expect_pretrained


def test_presets_set_the_switches_of_eq12():
    assert method_spec("hiql").fast_guidance is False and method_spec("mscp").fast_guidance is True
    assert method_spec("mscp_no_Al").slow_guidance is False and method_spec("mscp_no_Al").policy_goal == "subgoal"
    assert method_spec("mscp_no_slow").policy_goal == "goal"
    gcivl = method_spec("gcivl")  # the final goal, A_l from V alone
    assert gcivl.policy_goal == "goal" and gcivl.slow_guidance and not gcivl.fast_guidance
    assert method_spec("oracle_hiql").policy_data == "offline" and not method_spec("oracle_hiql").collect_online
    assert all(method_spec(m).policy_data == "online" for m in PRESETS if m != "oracle_hiql")
    with pytest.raises(UserError, match="unknown method"):
        method_spec("sac")


# ----------------------------------------------------------------------------- one update, by hand


@pytest.fixture()
def state_agent():
    """A small state-vector agent (D = 4, 2-d continuous actions) and batches from a random walk."""
    from vision_mscp.agents.mscp import MSCPAgent
    from vision_mscp.config import config_from_dict

    def make(method: str = "mscp", **online_over):
        cfg = config_from_dict({"network": {"goal_rep_mlp_dims": [16], "value_hidden_dims": [16],
                                            "scp_hidden_dims": [16], "policy_hidden_dims": [16]},
                                "agent": {"slow_horizon": 3, "fast_coef": 3.0},
                                "online": {"method": method, **online_over}})
        base = MSCPAgent((4,), cfg.network, cfg.agent, seed=0)
        return online_module.OnlineMSCP(base, online_module.ActionSpec("continuous", 2), method_spec(method),
                                        cfg.online, seed=1)

    rng = np.random.default_rng(0)
    walk = np.cumsum(rng.normal(size=(200, 4)), axis=0).astype(np.float32)
    rb = ReplayBuffer(300, (4,), 1, obs_dtype=np.float32, action_shape=(2,), action_dtype=np.float32, seed=0)
    rb.begin(walk[:1])
    for t in range(1, 200):
        done = np.array([t % 40 == 0])
        rb.add(rng.uniform(-0.9, 0.9, size=(1, 2)), walk[t : t + 1], done, walk[t : t + 1])
    offline = GoalSampler(-walk, EpisodeIndexOf(200), seed=1)
    return make, rb, offline


def EpisodeIndexOf(n: int):  # noqa: N802 - a tiny factory
    from vision_mscp.data.dataset import EpisodeIndex

    return EpisodeIndex(np.array([0, n // 2]), np.array([n // 2, n]))


def test_eq12_weight_against_hand_computed_values(state_agent):
    make, rb, _ = state_agent
    agent = make("mscp")
    batch, actions = rb.sample(3, ks=(1, 3))
    tb = agent.base.batch_to_torch(batch)
    a = torch.as_tensor(actions)
    w = torch.zeros(3, 10)
    adv_low = torch.tensor([0.5, 3.0, -1.0])
    adv_fast = torch.tensor([-0.1, 1.0, 0.0])
    loss, info = agent.policy_loss(tb, a, w, adv_low, adv_fast)
    # beta = 1, C_f = 3: exp(0.5 - 0.3), exp(3 + 3) clipped at 100, exp(-1)
    expected = torch.tensor([np.exp(0.2), 100.0, np.exp(-1.0)], dtype=torch.float32)
    log_prob = agent.policy_head.log_prob(agent._policy_features(tb.observations, w), a)
    torch.testing.assert_close(loss, -(expected * log_prob).mean())
    torch.testing.assert_close(info["policy_weight_mean"], expected.mean())
    assert info["policy_weight_clipped"] == pytest.approx(1 / 3)
    # hiql is the same code with C_f = 0: weight exp(A_l)
    hiql = make("hiql")
    loss_h, info_h = hiql.policy_loss(tb, a, w, adv_low, adv_fast)
    torch.testing.assert_close(info_h["policy_weight_mean"], torch.exp(adv_low).mean())


def test_advantages_of_one_update_are_the_papers(state_agent, monkeypatch):
    """A_l = V(s_{t+1}, s_{t+h}) - V(s_t, s_{t+h}), r_f = -||phi([s_{t+1}; s_t]) - s~||, A_f = r_f - V_f(s_t, w)."""
    make, rb, offline = state_agent
    seen = {}
    real = online_module.policy_awr_loss

    def spy(log_prob, adv_low, adv_fast, beta, fast_coef, max_weight):
        seen.update(adv_low=adv_low, adv_fast=adv_fast, fast_coef=fast_coef)
        return real(log_prob, adv_low, adv_fast, beta, fast_coef, max_weight)

    monkeypatch.setattr(online_module, "policy_awr_loss", spy)
    for method in ("mscp", "mscp_no_Al", "mscp_no_scp_tuning"):
        agent = make(method)
        on, on_a = rb.sample(16, ks=(1, 3))
        off = offline.sample(16, ks=(1, 3))
        agent.online_losses(agent.base.batch_to_torch(on), agent.base.batch_to_torch(off),
                            torch.as_tensor(on_a), None)
        b = agent.base
        s, s1, xh, gp = on.observations, on.next_observations, on.targets[3], on.planner_goals
        a_l = b.value(s1, xh) - b.value(s, xh)
        z1 = b.goal_rep(s1, s)
        r_f = -torch.linalg.vector_norm(z1 - b.plan(s, gp, "fast"), dim=-1)
        w = b.goal_rep(xh, s)
        with torch.no_grad():
            enc = b.value_net.state_encoder(torch.as_tensor(s))
            v_f = agent.fast_value(torch.cat([enc, w], -1))[0]
        expect_low = torch.zeros(16) if method == "mscp_no_Al" else a_l
        torch.testing.assert_close(seen["adv_low"], expect_low, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(seen["adv_fast"], r_f - v_f, rtol=1e-4, atol=1e-5)
        assert seen["fast_coef"] == 3.0


def test_planner_subgoal_option_uses_the_slow_scp(state_agent):
    make, rb, _ = state_agent
    agent = make("mscp", policy_subgoal="planner")
    on, _ = rb.sample(8, ks=(1, 3))
    tb = agent.base.batch_to_torch(on)
    w, z_next = agent.policy_goal_latents(tb)
    torch.testing.assert_close(w, agent.base.plan(on.observations, on.planner_goals, "slow"))
    assert torch.equal(w, z_next)
    assert torch.allclose(w.norm(dim=-1), torch.full((8,), 10**0.5))


def _policy_grads(agent, on_tb, off_tb, on_a, off_a=None):
    for p in agent.parameters():
        p.grad = None
    losses, _ = agent.online_losses(on_tb, off_tb, on_a, off_a)
    losses["policy_loss"].backward()
    return [p.grad.clone() for p in agent._own_groups["policy"]], losses


def test_offline_batches_never_reach_the_policy_loss(state_agent):
    make, rb, offline = state_agent
    agent = make("mscp")
    on, on_a = rb.sample(16, ks=(1, 3))
    off1, off2 = offline.sample(16, ks=(1, 3)), offline.sample(16, ks=(1, 3))
    off2.observations = off2.observations * 5.0 + 7.0  # very different offline frames
    on_tb, on_a = agent.base.batch_to_torch(on), torch.as_tensor(on_a)
    g1, l1 = _policy_grads(agent, on_tb, agent.base.batch_to_torch(off1), on_a)
    g2, l2 = _policy_grads(agent, on_tb, agent.base.batch_to_torch(off2), on_a)
    for a, b in zip(g1, g2, strict=True):
        assert torch.equal(a, b)
    assert not torch.equal(l1["value_loss"], l2["value_loss"])  # the offline batch does reach V
    # a passive method refuses ground-truth actions
    with pytest.raises(UserError, match="only oracle_hiql"):
        agent.online_losses(on_tb, agent.base.batch_to_torch(off1), on_a, torch.zeros(16, 2))
    # ... whereas the oracle's policy learns from the offline batch only
    oracle = make("oracle_hiql")
    off_a = torch.as_tensor(np.random.default_rng(0).uniform(-0.9, 0.9, (16, 2)), dtype=torch.float32)
    h1, _ = _policy_grads(oracle, None, oracle.base.batch_to_torch(off1), None, off_a)
    h2, _ = _policy_grads(oracle, None, oracle.base.batch_to_torch(off2), None, off_a)
    assert not all(torch.equal(a, b) for a, b in zip(h1, h2, strict=True))


def test_policy_gradient_reaches_the_goal_representation_only_when_asked(state_agent):
    make, rb, offline = state_agent
    on, on_a = rb.sample(16, ks=(1, 3))
    off = offline.sample(16, ks=(1, 3))
    for flag in (False, True):
        agent = make("mscp", policy_goal_rep_grad=flag)
        for p in agent.parameters():
            p.grad = None
        losses, _ = agent.online_losses(agent.base.batch_to_torch(on), agent.base.batch_to_torch(off),
                                        torch.as_tensor(on_a))
        losses["policy_loss"].backward()
        grads = [p.grad for p in agent.base.value_net.goal_rep.parameters()]
        reached = any(g is not None and g.abs().sum() > 0 for g in grads)
        assert reached == flag
        assert ("value" in agent.active) == (agent.tune_value or flag)


def test_a_frozen_value_under_a_moving_phi_is_flagged(state_agent):
    make, _, _ = state_agent
    assert make("mscp", update="full", tune_value=False, policy_goal_rep_grad=True).value_goes_stale
    assert not make("mscp", update="full", tune_value=True, policy_goal_rep_grad=True).value_goes_stale
    assert not make("mscp", update="full", tune_value=False, policy_goal_rep_grad=False).value_goes_stale
    assert not make("online_only", update="full", tune_value=False, policy_goal_rep_grad=True).value_goes_stale


def test_policy_on_the_value_encoder_trains_no_encoder_of_its_own(state_agent):
    """online.policy_encoder=value: pi_l is a head over [enc_v(s) ; w]; its loss never moves enc_v, yet it learns."""
    make, rb, offline = state_agent
    # hiql (C_f = 0) with V frozen: the Eq. 12 weights stay fixed, so a falling loss is the head's own learning
    own, shared = make("mscp"), make("hiql", policy_encoder="value", tune_value=False, tune_scps=False)
    assert own.policy_encoder is not None and shared.policy_encoder is None
    head_params = {id(p) for p in shared.policy_head.parameters()}
    assert {id(p) for p in shared._own_groups["policy"]} == head_params
    on, on_a = rb.sample(32, ks=(1, 3))
    off = offline.sample(32, ks=(1, 3))
    tuned = make("mscp", policy_encoder="value")  # even with V tuned, the policy loss sends no gradient into enc_v
    losses, _ = tuned.online_losses(tuned.base.batch_to_torch(on), tuned.base.batch_to_torch(off), torch.as_tensor(on_a))
    losses["policy_loss"].backward()
    assert all(p.grad is None for p in tuned.base.value_net.state_encoder.parameters())
    assert any(p.grad is not None for p in tuned.policy_head.parameters())
    enc_before = [p.detach().clone() for p in shared.base.value_net.parameters()]
    tb = shared.base.batch_to_torch(on)
    w, _ = shared.policy_goal_latents(tb)
    a = torch.as_tensor(on_a)

    def policy_loss() -> float:  # Eq. 12 on this batch: what the head's steps minimise
        with torch.no_grad():
            losses, _ = shared.online_losses(tb, shared.base.batch_to_torch(off), a)
        return losses["policy_loss"].item()

    start = policy_loss()
    for _ in range(30):
        shared.online_update(on, off, on_a)
    assert all(torch.equal(b, p) for b, p in zip(enc_before, shared.base.value_net.parameters(), strict=True))
    assert policy_loss() < 0.99 * start  # the head alone fits the batch's weighted actions (3% in 30 steps)


def test_nonfinite_updates_are_skipped_then_stop_the_run(state_agent):
    make, rb, offline = state_agent
    agent = make("mscp")
    on, on_a = rb.sample(8, ks=(1, 3))
    off = offline.sample(8, ks=(1, 3))
    on.observations = on.observations * np.nan
    before = [p.detach().clone() for p in agent.parameters()]
    with pytest.warns(RuntimeWarning, match="step skipped"):
        out = agent.online_update(on, off, on_a)
    assert out["skipped"] == 1.0 and all(torch.equal(a, b) for a, b in zip(before, agent.parameters(), strict=True))
    with (pytest.raises(online_module.NonFiniteLossError, match="gradient steps in a row"),
          pytest.warns(RuntimeWarning, match="step skipped")):
        for _ in range(agent.cfg.max_consecutive_nonfinite):
            agent.online_update(on, off, on_a)


# ----------------------------------------------------------------------------- resume


def _rows(path: Path, cols: list[str]) -> list[list[str]]:
    with open(path, newline="") as f:
        return [[r[c] for c in cols] for r in csv.DictReader(f)]


def test_resume_mid_run_equals_the_uninterrupted_run(maze, tmp_path):
    ds, pre = maze
    extra = ["online.env_steps=48", "online.checkpoint_every=16", "online.eval_every=24", "online.log_every=8"]
    t = time.perf_counter()
    full = online(maze_cfg(pre, *extra), tmp_path / "full", pretrained=pre, progress=False)
    assert 0 < full["seconds"] <= time.perf_counter() - t  # three checkpoints must not count their time twice
    s = online(maze_cfg(pre, *extra), tmp_path / "cut", pretrained=pre, progress=False, stop_after=13)
    assert not s["finished"] and s["env_steps"] == 26  # killed after round 13; last checkpoint at 16 env steps
    s = online(maze_cfg(pre, *extra), tmp_path / "cut", resume=True, progress=False)  # pretrained from run info
    assert s["finished"] and s["env_steps"] == 48
    a, b = state(tmp_path / "full" / "model.pt"), state(tmp_path / "cut" / "model.pt")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    ra = ReplayBuffer.load(next((tmp_path / "full" / CHECKPOINT_DIR).glob("replay_*")))
    rb_ = ReplayBuffer.load(next((tmp_path / "cut" / CHECKPOINT_DIR).glob("replay_*")))
    assert ra.num_frames == rb_.num_frames > 0 and ra.episodes_added == rb_.episodes_added
    np.testing.assert_array_equal(ra.frames_at(np.arange(ra.num_frames)), rb_.frames_at(np.arange(rb_.num_frames)))
    np.testing.assert_array_equal(ra.actions_at(np.arange(ra.num_frames)), rb_.actions_at(np.arange(ra.num_frames)))
    cols = ["step", "policy_loss", "value_loss", "grad_steps", "replay_frames"]
    assert _rows(tmp_path / "full" / "metrics.csv", cols) == _rows(tmp_path / "cut" / "metrics.csv", cols)
    ecols = ["step", "train_success_rate", "test_success_rate", "grad_steps"]
    assert _rows(tmp_path / "full" / "eval.csv", ecols) == _rows(tmp_path / "cut" / "eval.csv", ecols)
    assert len(_rows(tmp_path / "full" / "eval.csv", ecols)) == 2  # at 24 and at the end


def test_sigterm_checkpoints_the_round_it_stops_at_and_resume_equals_the_uninterrupted_run(maze, tmp_path,
                                                                                        monkeypatch):
    import signal

    ds, pre = maze
    extra = ["online.env_steps=48", "online.checkpoint_every=1000", "online.eval_every=24", "online.log_every=8"]
    full = online(maze_cfg(pre, *extra), tmp_path / "full", pretrained=pre, progress=False)
    real_build = online_loop.build_agent

    def build_with_a_signal(*args, **kwargs):  # SIGTERM arrives during the 2nd gradient step
        agent = real_build(*args, **kwargs)
        update, calls = agent.online_update, [0]

        def online_update(*a, **k):
            calls[0] += 1
            if calls[0] == 2:
                signal.raise_signal(signal.SIGTERM)
            return update(*a, **k)

        agent.online_update = online_update
        return agent

    monkeypatch.setattr(online_loop, "build_agent", build_with_a_signal)
    s = online(maze_cfg(pre, *extra), tmp_path / "cut", pretrained=pre, progress=False)
    monkeypatch.setattr(online_loop, "build_agent", real_build)
    assert not s["finished"] and s["stopped_by"] == "SIGTERM" and s["grad_steps"] == 2
    steps = [p.name for p in (tmp_path / "cut" / CHECKPOINT_DIR).glob("step_*.pt")]
    assert steps == [f"step_{s['env_steps']:08d}.pt"]  # written where it stopped, off the schedule
    s = online(maze_cfg(pre, *extra), tmp_path / "cut", resume=True, progress=False)
    assert s["finished"] and s["grad_steps"] == full["grad_steps"]
    a, b = state(tmp_path / "full" / "model.pt"), state(tmp_path / "cut" / "model.pt")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    cols = ["step", "policy_loss", "value_loss", "grad_steps", "replay_frames"]
    assert _rows(tmp_path / "full" / "metrics.csv", cols) == _rows(tmp_path / "cut" / "metrics.csv", cols)


def test_a_second_run_in_the_same_dir_needs_resume_and_the_network_is_the_pretrained_one(maze, tmp_path):
    ds, pre = maze
    online(maze_cfg(pre, "online.env_steps=4"), tmp_path / "r", pretrained=pre, progress=False)
    with pytest.raises(UserError, match="already holds a run"):
        online(maze_cfg(pre, "online.env_steps=4"), tmp_path / "r", pretrained=pre, progress=False)
    with pytest.raises(UserError, match="network.value_hidden_dims"):
        maze_cfg(pre, "network.value_hidden_dims=[32]")
    with pytest.raises(UserError, match="give --run RUN"):
        online(maze_cfg(None, "online.method=mscp"), tmp_path / "r2", progress=False)


# ----------------------------------------------------------------------------- evaluation


def _eval_cfg(*extra):
    return load_config(ROOT / "configs/online_procgen_maze_cpu.yaml",
                       ["online.num_levels=20", "online.distribution_mode=small", "online.max_episode_steps=100",
                        "online.eval_episodes=20", "online.eval_num_envs=20", *extra])


def test_evaluation_protocol_with_oracle_and_random_policies():
    cfg = _eval_cfg("online.eval_random_action_prob=0.0")
    seen = {}

    def oracle(obs, goal, env):
        if id(env) not in seen:  # first step of a batch of episodes: record the tasks
            # (the env is kept alive with them, so a later batch's env cannot reuse its id)
            seen[id(env)] = (env, [(lv, tuple(a), tuple(g)) for lv, a, g in zip(env.levels, env.agent_cells,
                                                                               env.goal_cells, strict=True)])
        return env.oracle_actions()

    res = evaluate_policy(oracle, cfg, (16, 16, 3))
    assert res["train"]["success_rate"] == 1.0 and res["test"]["success_rate"] == 1.0
    tasks = [t for _, batch in seen.values() for t in batch]
    assert len(tasks) == 40
    train_pool = set(level_seeds("train", 20).tolist())
    for i, (level, start, goal) in enumerate(tasks):
        assert (level.seed in train_pool) if i < 20 else (level.seed >= TEST_LEVEL_START)
        assert start == tuple(level.start_cell)
        free = {tuple(c) for c in level.free_cells().tolist()}
        degree = sum((goal[0] + dr, goal[1] + dc) in free for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0)))
        assert degree == 1, "goals are dead ends"
        dist = level.bfs_distances(start)
        ends = [c for c in free if sum((c[0] + dr, c[1] + dc) in free
                                       for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0))) == 1 and c != start]
        assert dist[goal] >= 0.5 * max(dist[c] for c in ends), "goals are far from the start"
    # greedy shortest paths: the mean success length is the mean maze distance
    expect = np.mean([level.bfs_distances(s)[g] for level, s, g in tasks[:20]])
    assert res["train"]["mean_success_length"] == pytest.approx(expect)

    rng = np.random.default_rng(0)
    random_res = evaluate_policy(lambda o, g, e: rng.integers(0, 15, len(o)), _eval_cfg(), (16, 16, 3))
    assert random_res["train"]["success_rate"] < 0.5 and random_res["test"]["success_rate"] < 0.5
    noisy = evaluate_policy(oracle, _eval_cfg(), (16, 16, 3))  # the 5% random moves barely hurt the oracle
    assert noisy["train"]["success_rate"] >= 0.95 and noisy["test"]["success_rate"] >= 0.95
    assert noisy["train"]["mean_success_length"] >= res["train"]["mean_success_length"]
    # the time limit counts: the oracle cannot reach far goals in 2 steps
    short = evaluate_policy(oracle, _eval_cfg("online.max_episode_steps=2"), (16, 16, 3))
    assert short["train"]["num_successes"] == 0 and short["train"]["mean_success_length"] is None


def test_random_moves_replace_five_percent_of_the_actions():
    from gymnasium import spaces

    rng = np.random.default_rng(0)
    out = _mix_random(np.full(40_000, 4), spaces.Discrete(15), rng, 0.05)
    changed = (out != 4).mean()
    assert 0.05 * 14 / 15 - 0.005 < changed < 0.05 * 14 / 15 + 0.005  # a random move may redraw 4


# ----------------------------------------------------------------------------- CLI and state PointMaze


def _parser():
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    online_command.register(sub)
    evaluate_command.register(sub)
    return parser


def test_cli_online_then_evaluate_json(maze, tmp_path, capsys):
    ds, pre = maze
    parser = _parser()
    sets = [x for kv in [*MAZE_ONLINE, "train.device=cpu", "online.env_steps=8"] for x in ("--set", kv)]
    args = parser.parse_args(["online", "--config", str(ROOT / "configs/online_procgen_maze_cpu.yaml"),
                              "--pretrained", str(pre), "--out", str(tmp_path / "run"), "-q", *sets])
    assert args.func(args) == 0
    capsys.readouterr()
    args = parser.parse_args(["evaluate", "--run", str(tmp_path / "run"), "--json", "--episodes", "2"])
    assert args.func(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["splits"]) == {"train", "test"} and out["splits"]["train"]["num_episodes"] == 2
    # --run names the pretraining run to start from, as in every other command; --pretrained still works
    run_args = parser.parse_args(["online", "--run", "P", "--out", "O"])
    assert run_args.pretrained == "P" == parser.parse_args(["online", "--pretrained", "P", "--out", "O"]).pretrained


def test_state_pointmaze_runs_with_a_tanh_gaussian_policy(tmp_path):
    ds = tmp_path / "pm"
    collect(CollectConfig(env="vision_mscp/PointMaze-UMaze-v0", episodes=3, max_steps=20, frame_size=16), ds,
            fmt="dataset", progress=False)
    assert open_dataset(ds).sidecar("state").shape[1] == 4
    pre = tmp_path / "pre"
    pretrain(load_config(ROOT / "configs/pointmaze_state.yaml",
                         [f"data.path={ds}", "train.steps=2", "train.batch_size=8", "train.device=cpu",
                          "network.goal_rep_mlp_dims=[16]", "network.value_hidden_dims=[16]",
                          "network.scp_hidden_dims=[16]", "network.policy_hidden_dims=[16]", "agent.slow_horizon=3"]),
             pre, progress=False)
    cfg = build_online_config(ROOT / "configs/online_pointmaze_state.yaml", pre, [
        "online.env_id=vision_mscp/PointMaze-UMaze-v0", "online.num_envs=2", "online.env_steps=24",
        "online.max_episode_steps=8", "online.warmup_steps=2", "online.batch_size=8", "online.replay_capacity=100",
        "online.eval_every=0", "online.eval_episodes=2", "train.device=cpu"])
    s = online(cfg, tmp_path / "run", pretrained=pre, progress=False)
    assert s["finished"] and s["grad_steps"] > 0 and set(s["final_eval"]) == {"tasks"}
    agent, _ = load_online(tmp_path / "run")
    a = agent.act(np.zeros((2, 4), np.float32), np.ones((2, 4), np.float32), temperature=1.0)
    assert a.shape == (2, 2) and a.dtype == np.float32 and (np.abs(a) <= 1).all()


def test_resume_of_a_finished_run_says_so_and_keeps_its_summary(maze, tmp_path, capsys):
    import hashlib

    from vision_mscp.cli import main

    ds, pre = maze
    run = tmp_path / "r"
    s = online(maze_cfg(pre, "online.env_steps=4"), run, pretrained=pre, progress=False)
    assert s["final_eval"] and s["last_metrics"]

    def digests():
        return {str(p.relative_to(run)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(run.rglob("*")) if p.is_file()}

    before = digests()
    capsys.readouterr()
    assert main(["online", "--out", str(run), "--resume", "-q"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and "already finished at 4 env steps; nothing to do" in out[0], out
    assert digests() == before


def test_state_antmaze_configs_pretrain_and_fine_tune_on_navigate_data(tmp_path):
    ds = tmp_path / "am"
    collect(CollectConfig(env="vision_mscp/AntMaze-UMaze-v0", episodes=2, max_steps=20, frame_size=16,
                          policy="navigate"), ds, fmt="dataset", progress=False)
    assert open_dataset(ds).sidecar("state").shape[1] == 29
    pre = tmp_path / "pre"
    cfg = load_config(ROOT / "configs/antmaze_state.yaml",
                      [f"data.path={ds}", "train.steps=2", "train.batch_size=8", "train.device=cpu",
                       "network.goal_rep_mlp_dims=[16]", "network.value_hidden_dims=[16]",
                       "network.scp_hidden_dims=[16]", "network.policy_hidden_dims=[16]", "agent.slow_horizon=3"])
    assert cfg.network.value_state_dims == 2 and cfg.agent.value_init == -100.0
    pretrain(cfg, pre, progress=False)
    cfg = build_online_config(ROOT / "configs/online_antmaze_state.yaml", pre, [
        "online.num_envs=2", "online.env_steps=24", "online.max_episode_steps=8", "online.warmup_steps=2",
        "online.batch_size=8", "online.replay_capacity=100", "online.eval_every=0", "online.eval_episodes=2",
        "train.device=cpu"])
    assert cfg.online.env_id == "vision_mscp/AntMaze-UMaze-v0" and cfg.online.max_seconds == 5400
    s = online(cfg, tmp_path / "run", pretrained=pre, progress=False)
    assert s["finished"] and s["grad_steps"] > 0 and set(s["final_eval"]) == {"tasks"}
    agent, _ = load_online(tmp_path / "run")
    a = agent.act(np.zeros((2, 29), np.float32), np.ones((2, 29), np.float32), temperature=1.0)
    assert a.shape == (2, 8) and (np.abs(a) <= 1).all()
