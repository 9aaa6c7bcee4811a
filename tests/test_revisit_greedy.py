"""Greedy acting that samples where an episode returns to a frame (online.greedy_revisit_temperature)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import vision_mscp.agents.online as online_module
import vision_mscp.commands.evaluate as evaluate_command
from vision_mscp.agents.mscp import MSCPAgent
from vision_mscp.agents.presets import method_spec
from vision_mscp.config import NetworkConfig, config_from_dict, load_config
from vision_mscp.errors import UserError
from vision_mscp.training import evaluate as ev

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("one_torch_thread")


class StandStillAgent:
    """Stands in for an OnlineMSCP: its greedy action is the no-op; its sampled one a random move (torch's RNG)."""

    def __init__(self):
        self.base = SimpleNamespace(obs_shape=(16, 16, 3))
        self.calls = []

    def act(self, obs, goal, temperature=0.0, sample_rows=None, row_temperature=1.0):
        rows = np.zeros(len(obs), bool) if sample_rows is None else np.asarray(sample_rows)
        self.calls.append((temperature, rows.copy(), row_temperature))
        moves = np.array([1, 3, 5, 7])[torch.randint(0, 4, (len(obs),)).numpy()]
        return np.where(rows | (temperature > 0), moves, 4)


def _maze_cfg(revisit: float):
    return config_from_dict({"online": {"num_levels": 4, "distribution_mode": "small", "max_episode_steps": 300,
                                        "eval_episodes": 20, "eval_num_envs": 20, "eval_random_action_prob": 0.0,
                                        "greedy_revisit_temperature": revisit}})


def test_only_frames_the_episode_stood_on_before_are_sampled():
    agent = StandStillAgent()
    act = ev.RevisitGreedy(agent, temperature=0.5)
    a, b, c = (np.full((2, 2, 3), v, np.uint8) for v in (0, 1, 2))
    act.start_episodes(2)
    for x, y in [(a, b), (b, b), (a, c), (c, a)]:
        act(np.stack([x, y]), np.stack([x, y]), None)
    rows = [r.tolist() for _, r, _ in agent.calls]
    assert rows == [[False, False], [False, True], [True, False], [False, False]]
    assert {(t, rt) for t, _, rt in agent.calls} == {(0.0, 0.5)}  # the subgoal stays greedy
    act.start_episodes(2)  # new episodes forget the frames
    act(np.stack([a, a]), np.stack([a, a]), None)
    assert agent.calls[-1][1].tolist() == [False, False]


def test_continuous_states_count_as_revisited_while_they_stand_still():
    """State vectors never repeat exactly: a row is sampled once no entry has moved by more than the tolerance over
    the whole window; walking rows, a window not yet full and a new episode stay greedy."""
    agent = StandStillAgent()
    act = ev.RevisitGreedy(agent, temperature=0.5)
    k, tol = act.STALL_STEPS, act.STALL_TOLERANCE
    act.start_episodes(3)
    rng = np.random.default_rng(0)
    for t in range(k + 3):
        walking = [0.3 * t, 0.0, 1.0, 0.0]  # 0.3 a step: 3 over the window
        pressed = [5.0, 5.0 + rng.uniform(-0.4, 0.4) * tol, 0.0, 0.0]  # jitter against a wall, inside the tolerance
        slow = [5.0 + 0.9 * tol * t / k, 0.0, 0.0, 0.0]  # just under the tolerance over the window: still
        act(np.array([walking, pressed, slow], np.float32), np.zeros((3, 4), np.float32), None)
    rows = np.array([r for _, r, _ in agent.calls])
    assert not rows[:, 0].any()
    assert not rows[:k, 1:].any() and rows[k:, 1:].all()  # from the first full window on
    act.start_episodes(3)
    act(np.zeros((3, 4), np.float32), np.zeros((3, 4), np.float32), None)
    assert not agent.calls[-1][1].any()
    leave = ev.RevisitGreedy(StandStillAgent(), temperature=0.5)  # a step of more than the tolerance breaks the stall
    leave.start_episodes(1)
    for t in range(k + 1):
        leave(np.array([[0.0 if t < k else 1.1 * tol, 0.0]], np.float32), np.zeros((1, 2), np.float32), None)
    assert not leave.agent.calls[-1][1].any()


def test_a_policy_stuck_in_place_reaches_goals_only_when_revisits_are_sampled():
    results = {}
    for revisit in (0.0, 1.0):
        agent = StandStillAgent()
        torch.manual_seed(7)
        before = torch.get_rng_state()
        results[revisit] = ev.evaluate_agent(agent, _maze_cfg(revisit))["train"]["num_successes"]
        assert torch.equal(torch.get_rng_state(), before)  # the caller's RNG is left as it was
        revisits = np.concatenate([r for _, r, _ in agent.calls])
        assert revisits.any() == (revisit > 0)
    assert results[0.0] == 0 and results[1.0] > 0  # the no-op forever, or a random walk out of the loop
    again = StandStillAgent()
    assert ev.evaluate_agent(again, _maze_cfg(1.0))["train"]["num_successes"] == results[1.0]  # seeded


def _online_agent() -> online_module.OnlineMSCP:
    cfg = config_from_dict({"agent": {"slow_horizon": 3}})
    net = NetworkConfig(goal_rep_mlp_dims=(16,), value_hidden_dims=(16,), scp_hidden_dims=(16,),
                        policy_hidden_dims=(16,))
    base = MSCPAgent((4,), net, cfg.agent, seed=0)
    agent = online_module.OnlineMSCP(base, online_module.ActionSpec("discrete", 15), method_spec("mscp"),
                                     cfg.online, seed=1)
    with torch.no_grad():
        agent.policy_head.logits_net.net[-1].weight.mul_(100.0)  # a policy far from uniform
    return agent


def test_act_draws_only_the_rows_asked_for_and_keeps_the_subgoal_greedy():
    agent = _online_agent()
    obs = np.random.default_rng(0).normal(size=(64, 4)).astype(np.float32)
    goal = obs + 1
    greedy = agent.act(obs, goal)
    rows = np.arange(64) % 2 == 1
    torch.manual_seed(3)
    mixed = agent.act(obs, goal, sample_rows=rows, row_temperature=5.0)
    np.testing.assert_array_equal(mixed[~rows], greedy[~rows])
    assert (mixed[rows] != greedy[rows]).any()
    w = agent.acting_goal(agent.base.as_tensor(obs, "obs"), agent.base.as_tensor(goal, "goal"), 0.0)
    torch.manual_seed(3)
    drawn = agent.policy_head.act(agent._policy_features(agent.base.as_tensor(obs, "obs"), w), 5.0).numpy()
    np.testing.assert_array_equal(mixed[rows], drawn[rows])  # drawn from pi_l at the SCP's mean subgoal
    np.testing.assert_array_equal(agent.act(obs, goal, sample_rows=np.zeros(64, bool)), greedy)


def _parse(*argv):
    parser = argparse.ArgumentParser()
    evaluate_command.register(parser.add_subparsers())
    return parser.parse_args(["evaluate", *argv])


def test_evaluate_can_override_the_runs_revisit_temperature(tmp_path, monkeypatch, capsys):
    cfg = _maze_cfg(1.0)
    seen = []
    monkeypatch.setattr(evaluate_command, "load_online", lambda run, device: (object(), cfg))
    monkeypatch.setattr(evaluate_command, "evaluate_agent", lambda a, c, episodes, temperature: seen.append(
        c.online.greedy_revisit_temperature) or {})
    args = _parse("--run", str(tmp_path), "--json")
    assert args.func(args) == 0 and json.loads(capsys.readouterr().out)["revisit_temperature"] == 1.0
    args = _parse("--run", str(tmp_path), "--json", "--revisit-temperature", "0")
    assert args.func(args) == 0 and json.loads(capsys.readouterr().out)["revisit_temperature"] == 0.0
    assert seen == [1.0, 0.0] and cfg.online.greedy_revisit_temperature == 1.0  # the run's config is not changed
    with pytest.raises(UserError, match="--revisit-temperature must be >= 0"):
        args = _parse("--run", str(tmp_path), "--revisit-temperature", "-1")
        args.func(args)


def test_the_cpu_config_samples_revisits_and_the_paper_scale_configs_do_not():
    assert load_config(ROOT / "configs/online_procgen_maze_cpu.yaml").online.greedy_revisit_temperature == 5.0
    assert load_config(ROOT / "configs/procgen_maze_500.yaml").online.greedy_revisit_temperature == 0.0
    with pytest.raises(UserError, match="online.greedy_revisit_temperature"):
        config_from_dict({"online": {"greedy_revisit_temperature": -0.5}})


def test_the_benchmarks_greedy_over_aliases_sums_a_moves_names():
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from greedy_modes import class_mode, move_classes

    labels = move_classes("procgen15")  # three lefts, down, the no-ops, up, three rights
    assert labels.tolist() == [0, 0, 0, 1, 2, 3, 4, 4, 4, 2, 2, 2, 2, 2, 2]
    assert move_classes("compact5").tolist() == [0, 1, 2, 3, 4]
    probs = torch.tensor([[0.17, 0.17, 0.16, 0.0, 0.2, 0.3] + [0.0] * 9])  # left 0.5 over 3 names, up 0.3
    logits = torch.log(probs + 1e-9)
    assert logits.argmax(-1).item() == 5 and class_mode(logits, labels).item() in (0, 1)


def test_viz_rolls_an_online_run_out_as_evaluate_acts(monkeypatch):
    import vision_mscp.commands.viz as viz_command

    agent = StandStillAgent()
    monkeypatch.setattr(viz_command, "_load_online", lambda run, device: (agent, _maze_cfg(1.0)))
    act = viz_command._online_policy(Path("run"), None, "cpu")
    frame = np.zeros((16, 16, 3), np.uint8)
    assert act(frame, frame, None) == 4  # a new frame: the greedy action
    act(frame, frame, None)  # the same frame again: pi_l sampled
    assert [rows.tolist() for _, rows, _ in agent.calls] == [[False], [True]]


def test_evaluate_goals_picks_the_mujoco_split_and_refuses_the_procgen_maze(tmp_path, monkeypatch, capsys):
    mujoco = config_from_dict({"online": {"env_id": "vision_mscp/PointMaze-Medium-v0"}})
    seen = []
    monkeypatch.setattr(evaluate_command, "evaluate_agent", lambda a, c, episodes, temperature: seen.append(
        c.online.eval_goals) or {})
    monkeypatch.setattr(evaluate_command, "load_online", lambda run, device: (object(), mujoco))
    for argv, expected in (((), "tasks"), (("--goals", "random"), "random"), (("--goals", "tasks"), "tasks")):
        args = _parse("--run", str(tmp_path), "--json", *argv)
        assert args.func(args) == 0
        assert seen[-1] == expected
    assert mujoco.online.eval_goals == "tasks"  # the run's config is not changed
    monkeypatch.setattr(evaluate_command, "load_online", lambda run, device: (object(), _maze_cfg(0.0)))
    args = _parse("--run", str(tmp_path), "--goals", "random")
    with pytest.raises(UserError, match=r"^--goals random: the MuJoCo mazes' evaluation goals; "
                                        r"vision_mscp/ProcgenMaze-v0 is scored on its train and test levels$"):
        args.func(args)
    with pytest.raises(SystemExit):
        _parse("--run", str(tmp_path), "--goals", "everywhere")
