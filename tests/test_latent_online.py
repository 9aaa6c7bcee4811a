"""online.update=latent: cached per-transition latents on a frozen trunk give the full update's losses."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY_MAZE_ONLINE, tiny_maze_pretraining

import vision_mscp.agents.online as online_module
from vision_mscp.agents.mscp import MSCPAgent
from vision_mscp.agents.presets import method_spec
from vision_mscp.config import config_from_dict
from vision_mscp.data.latent_replay import LatentReplay
from vision_mscp.data.replay import ReplayBuffer
from vision_mscp.errors import UserError
from vision_mscp.training.online import build_online_config, load_online, online

ROOT = Path(__file__).resolve().parents[1]
H = 3

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _agent(method: str = "mscp", **online_over) -> online_module.OnlineMSCP:
    cfg = config_from_dict({"network": {"goal_rep_mlp_dims": [16], "value_hidden_dims": [16],
                                        "scp_hidden_dims": [16], "policy_hidden_dims": [16]},
                            "agent": {"slow_horizon": H, "fast_coef": 3.0},
                            "online": {"method": method, "policy_encoder": "value", "tune_value": False,
                                       "tune_scps": False, **online_over}})
    base = MSCPAgent((4,), cfg.network, cfg.agent, seed=0)
    return online_module.OnlineMSCP(base, online_module.ActionSpec("continuous", 2), method_spec(method),
                                    cfg.online, seed=1)


def _episode(n: int = 12, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    frames = np.cumsum(rng.normal(size=(n + 1, 4)), axis=0).astype(np.float32)
    return frames, rng.uniform(-0.9, 0.9, size=(n, 2)).astype(np.float32)


def _full_batch(frames: np.ndarray, goal_index: np.ndarray | None = None):
    """The sampler's batch of every transition of one episode, with the planner goal at its last frame (or, with
    ``goal_index`` (K, T), K rows a transition toward those frames, k-major as :meth:`episode_latents` orders them)."""
    from vision_mscp.data.sampler import GoalBatch

    n = len(frames) - 1
    last = np.full(n, n) if goal_index is None else np.asarray(goal_index).reshape(-1)
    t = np.tile(np.arange(n), len(last) // n)
    b = GoalBatch(idx=t, next_idx=t + 1, value_goal_idx=last, planner_goal_idx=last,
                  target_idx={1: np.minimum(t + 1, last), H: np.minimum(t + H, last)},
                  rewards=-np.ones(n, np.float32), masks=np.ones(n, np.float32))
    b.observations, b.next_observations = frames[t], frames[t + 1]
    b.value_next_observations, b.value_goals, b.planner_goals = frames[t + 1], frames[last], frames[last]
    b.targets = {k: frames[v] for k, v in b.target_idx.items()}
    return b


@pytest.mark.parametrize("method, encoder, goals", [
    ("mscp", "value", 0), ("hiql", "value", 0), ("mscp_no_Al", "value", 0), ("mscp_no_slow", "value", 0),
    ("gcivl", "value", 0), ("mscp", "own", 0), ("mscp", "value", 3), ("gcivl", "value", 3), ("mscp", "own", 2)])
def test_a_cached_update_equals_the_full_update_of_the_same_frozen_networks(method, encoder, goals):
    """Same networks, same transitions: the cached rows give the full path's losses and gradients (with pi_l's own
    encoder, its gradients too), toward the episode's last frame or toward ``goals`` future frames a transition."""
    frames, actions = _episode()
    n = len(actions)
    full, cached = _agent(method, policy_encoder=encoder), _agent(method, update="latent", policy_encoder=encoder)
    cached.load_state_dict(full.state_dict())
    goal_index = None
    if goals:  # near goals too, so that s_{min(t+h, j)} differs from s_{t+h} on some rows
        t = np.arange(n)
        goal_index = np.stack([np.minimum(t + 1 + k, n) for k in range(goals)])
        goal_index[-1] = n
    tb = full.base.batch_to_torch(_full_batch(frames, goal_index))
    actions = np.tile(actions, (max(goals, 1), 1))
    losses_full, metrics_full = full.online_losses(tb, None, torch.as_tensor(actions))
    rows = cached.episode_latents(frames, goal_index)
    assert len(rows["goal_latent"]) == len(actions)
    rows["actions"] = actions
    losses_cached, metrics_cached = cached.latent_losses({k: torch.as_tensor(v) for k, v in rows.items()})
    assert set(losses_full) == {"fast_value_loss", "policy_loss"} == set(losses_cached)
    for k in losses_full:
        torch.testing.assert_close(losses_cached[k], losses_full[k], rtol=1e-5, atol=1e-6)
    for k in ("adv_low_mean", "adv_fast_mean", "fast_reward_mean", "policy_weight_mean"):
        torch.testing.assert_close(metrics_cached[k], metrics_full[k], rtol=1e-5, atol=1e-6)
    sum(losses_full.values()).backward()
    sum(losses_cached.values()).backward()
    for (name, a), b in zip(full.policy_head.named_parameters(), cached.policy_head.parameters(), strict=True):
        torch.testing.assert_close(b.grad, a.grad, rtol=1e-4, atol=1e-7, msg=name)
    assert ("observations" in rows) == (encoder == "own")
    if encoder == "own":
        np.testing.assert_array_equal(rows["observations"], np.tile(frames[:-1], (max(goals, 1), 1)))
        for (name, a), b in zip(full.policy_encoder.named_parameters(), cached.policy_encoder.parameters(),
                                strict=True):
            torch.testing.assert_close(b.grad, a.grad, rtol=1e-4, atol=1e-7, msg=name)


def test_latent_updates_move_only_the_policy_and_v_f():
    agent = _agent(update="latent")
    lr = LatentReplay(100, seed=0)
    for seed in range(3):
        frames, actions = _episode(seed=seed)
        rows = agent.episode_latents(frames)
        rows["actions"] = actions
        lr.add_episode(rows)
    frozen = {k: v.clone() for k, v in agent.base.state_dict().items()}
    own = [p.detach().clone() for p in [*agent.policy_head.parameters(), *agent.fast_value.parameters()]]
    for _ in range(5):
        out = agent.latent_update(lr.sample(16))
    assert out["skipped"] == 0.0 and agent.num_updates == 5
    assert all(torch.equal(v, agent.base.state_dict()[k]) for k, v in frozen.items())
    after = [*agent.policy_head.parameters(), *agent.fast_value.parameters()]
    assert all(not torch.equal(a, b) for a, b in zip(own, after, strict=True))


@pytest.mark.parametrize("kind, given, expected", [("discrete", np.int32, torch.int64),
                                                     ("continuous", np.float64, torch.float32)])
def test_a_latent_update_hands_the_losses_actions_in_the_policys_dtype(monkeypatch, kind, given, expected):
    agent = _agent(update="latent")
    agent.action_spec = online_module.ActionSpec(kind, 2)
    frames, actions = _episode()
    rows = agent.episode_latents(frames)
    rows["actions"] = (np.arange(len(actions)) % 2).astype(given) if kind == "discrete" else actions.astype(given)
    seen = {}

    def spy(tb, passive=None):
        seen["actions"] = tb["actions"]
        return {"policy_loss": sum(p.sum() for p in agent.policy_head.parameters()) * 0.0}, {}

    monkeypatch.setattr(agent, "latent_losses", spy)
    agent.latent_update(rows)
    assert seen["actions"].dtype == expected
    np.testing.assert_array_equal(seen["actions"].numpy(), rows["actions"].astype(np.float32 if kind == "continuous"
                                                                                   else np.int64))


def test_v_f_starts_at_the_first_batch_mean_reward_only_when_asked():
    frames, actions = _episode()
    for warm in (True, False):
        agent = _agent(update="latent", fast_value_warm_start=warm)
        rows = agent.episode_latents(frames)
        rows["actions"] = actions
        batch = {k: torch.as_tensor(v) for k, v in rows.items()}
        agent.latent_losses(batch)
        bias = agent.fast_value.heads[0].net[-1].bias.item()
        assert bias == (pytest.approx(float(rows["fast_reward"].mean()), rel=1e-5) if warm else 0.0)


def test_latent_replay_evicts_whole_episodes_and_resumes_exactly(tmp_path):
    lr = LatentReplay(10, seed=3)
    for n, v in ((4, 1.0), (5, 2.0), (3, 3.0)):  # the third evicts the first: 5 + 3 rows left
        lr.add_episode({"x": np.full((n, 2), v, np.float32), "a": np.arange(n)})
    assert lr.num_episodes == 2 and lr.num_transitions == 8
    assert sorted(set(lr.rows()["x"][:, 0].tolist())) == [2.0, 3.0]
    lr.save(tmp_path / "lr")
    back = LatentReplay.load(tmp_path / "lr")
    for _ in range(3):
        a, b = lr.sample(6), back.sample(6)
        assert all(np.array_equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="share one positive length"):
        lr.add_episode({"x": np.zeros((2, 2), np.float32), "a": np.arange(3)})
    with pytest.raises(UserError, match="does not fit"):
        lr.add_episode({"x": np.zeros((11, 2), np.float32), "a": np.arange(11)})


def test_the_replay_hands_every_committed_episode_to_its_listener():
    got = []
    rb = ReplayBuffer(50, (1,), 2, obs_dtype=np.float32, action_shape=(), action_dtype=np.int64,
                      on_commit=lambda f, a: got.append((f[:, 0].tolist(), a.tolist())))
    rb.begin(np.array([[0.0], [10.0]], np.float32))
    rb.add(np.array([1, 2]), np.array([[1.0], [11.0]], np.float32), np.array([False, False]))
    rb.add(np.array([3, 4]), np.array([[100.0], [12.0]], np.float32), np.array([True, False]),
           final_obs=np.array([[2.0], [0.0]], np.float32))
    assert got == [([0.0, 1.0, 2.0], [1, 3, -1])]


# ----------------------------------------------------------------------------- the loop


MAZE_ONLINE = TINY_MAZE_ONLINE


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    return tiny_maze_pretraining(tmp_path_factory.mktemp("latent"))


def test_the_latent_loop_trains_the_policy_and_keeps_the_pretrained_networks(pretrained, tmp_path):
    cfg = build_online_config(ROOT / "configs/online_procgen_maze_cpu.yaml", pretrained, MAZE_ONLINE)
    summary = online(cfg, tmp_path / "run", pretrained=pretrained, progress=False)
    assert summary["finished"] and summary["grad_steps"] > 0 and summary["grad_steps"] % 4 == 0  # 4 a round
    assert {"train", "test"} == set(summary["final_eval"]) == set(summary["final_eval_sampled"])
    agent, _ = load_online(tmp_path / "run")
    from vision_mscp.training.pretrain import load_pretrained

    base, _ = load_pretrained(pretrained)
    assert all(torch.equal(v, agent.base.state_dict()[k]) for k, v in base.state_dict().items())


def test_a_wall_clock_budget_ends_the_run_finished_evaluated_and_with_exit_status_0(pretrained, tmp_path, capsys):
    from vision_mscp.cli import main

    sets = [*MAZE_ONLINE, "online.env_steps=4000", "online.max_seconds=1e-6"]
    argv = ["online", "--config", str(ROOT / "configs/online_procgen_maze_cpu.yaml"), "--pretrained", str(pretrained),
            "--out", str(tmp_path / "run"), "-q", *[x for kv in sets for x in ("--set", kv)]]
    assert main(argv) == 0
    summary = json.loads((tmp_path / "run/summary.json").read_text())
    assert summary["finished"] and summary["ended_by"] == "online.max_seconds=1e-06" and "stopped_by" not in summary
    assert 0 < summary["env_steps"] < 4000 and {"train", "test"} == set(summary["final_eval"])
    assert "Traceback" not in capsys.readouterr().err


def test_latent_goals_caches_k_rows_a_transition_toward_frames_of_its_future(pretrained, tmp_path, monkeypatch):
    seen = []
    original = online_module.OnlineMSCP.episode_latents

    def spy(self, frames, goal_index=None, chunk=256):
        rows = original(self, frames, goal_index, chunk)
        seen.append((len(frames) - 1, goal_index, len(rows["goal_latent"])))
        return rows

    monkeypatch.setattr(online_module.OnlineMSCP, "episode_latents", spy)
    cfg = build_online_config(ROOT / "configs/online_procgen_maze_cpu.yaml", pretrained,
                              [*MAZE_ONLINE, "online.latent_goals=3"])
    online(cfg, tmp_path / "run", pretrained=pretrained, progress=False)
    assert len(seen) > 3
    draws = []
    for n, goal_index, rows in seen:
        assert goal_index.shape == (3, n) and rows == 3 * n
        t = np.arange(n)
        assert np.all(goal_index > t) and np.all(goal_index <= n)
        draws.append((goal_index - t) / (n - t))  # where in the future each goal fell, in (0, 1]
    draws = np.concatenate([d.reshape(-1) for d in draws])
    assert draws.min() < 0.5 < draws.max()  # not always the last frame: spread over the future
    replay = LatentReplay.load(max((tmp_path / "run/checkpoints").glob("latents_*")))
    assert replay.num_transitions > 0 and replay.num_transitions % 3 == 0  # whole episodes of 3 rows a transition


def test_a_goal_index_outside_a_transitions_future_is_refused():
    agent = _agent(update="latent")
    frames, _ = _episode(n=5)
    for bad in (np.arange(5), np.full(5, 6), np.full((2, 4), 5)):  # j = t, j > T, the wrong length
        with pytest.raises(ValueError):
            agent.episode_latents(frames, bad)


@pytest.mark.parametrize("goals", [0, 2])
def test_an_interrupted_latent_run_resumes_to_the_uninterrupted_one(pretrained, tmp_path, goals):
    cfg = build_online_config(ROOT / "configs/online_procgen_maze_cpu.yaml", pretrained,
                              [*MAZE_ONLINE, f"online.latent_goals={goals}"])
    online(cfg, tmp_path / "a", pretrained=pretrained, progress=False)
    online(cfg, tmp_path / "b", pretrained=pretrained, progress=False, stop_after=10)  # past the checkpoint at 16
    online(cfg, tmp_path / "b", pretrained=pretrained, resume=True, progress=False)
    a, _ = load_online(tmp_path / "a")
    b, _ = load_online(tmp_path / "b")
    assert all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())


def test_methods_without_a_pretrained_trunk_run_the_full_update(pretrained, tmp_path):
    """online_only has no trunk to freeze: its preset forces Algorithm 2's full update, which trains V."""
    cfg = build_online_config(ROOT / "configs/online_procgen_maze_cpu.yaml", None,
                              [*MAZE_ONLINE, "online.method=online_only", f"data.path={pretrained.parent / 'ds'}"])
    summary = online(cfg, tmp_path / "run", progress=False)
    assert summary["finished"] and summary["grad_steps"] > 0
    agent, _ = load_online(tmp_path / "run")
    assert agent.update_mode == "full" and agent.tune_value and agent.tune_scps
    from vision_mscp.training.online import build_agent

    new = build_agent(cfg, agent.base.obs_shape, agent.action_spec, torch.device("cpu"), None)  # the start
    assert any(not torch.equal(v, new.base.value_net.state_dict()[k])
               for k, v in agent.base.value_net.state_dict().items())


def test_a_preset_that_forces_the_full_update_may_train_phi_through_the_policy():
    """online_only runs the full update whatever online.update says, so phi's policy gradient is allowed there;
    a latent-update method with it is refused, naming the key."""
    cfg = config_from_dict({}, ["online.update=latent", "online.policy_goal_rep_grad=true", "online.method=online_only",
                                "online.policy_encoder=value"])
    assert cfg.online.policy_goal_rep_grad
    with pytest.raises(UserError, match="online.policy_goal_rep_grad=false"):
        config_from_dict({}, ["online.update=latent", "online.policy_goal_rep_grad=true", "online.method=mscp",
                              "online.policy_encoder=value"])


def test_the_latent_mode_needs_a_pretrained_run(pretrained, tmp_path):
    cfg = build_online_config(ROOT / "configs/online_procgen_maze_cpu.yaml", None,
                              [*MAZE_ONLINE, f"data.path={pretrained.parent / 'ds'}"])
    with pytest.raises(UserError, match="give --run RUN"):
        online(cfg, tmp_path / "run", progress=False)
