"""Checks on vision_mscp/training/evaluate.py that the mutation run (scripts/mutation.sh evaluate) showed missing.

The maze runs are a few steps on 16x16 frames; the MuJoCo path runs on a scripted stand-in env (no physics), so
its successes and episode lengths are known by hand."""

from __future__ import annotations

import argparse
import json
import re
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from gymnasium import spaces

import vision_mscp.envs.procgen_vector as procgen_vector
from vision_mscp.commands import evaluate as evaluate_command
from vision_mscp.config import OnlineConfig, config_from_dict
from vision_mscp.envs.maze_core import TEST_LEVEL_START, level_seeds, moving_actions
from vision_mscp.errors import UserError
from vision_mscp.training import evaluate as ev

MAZE_SHAPE = (16, 16, 3)


def maze_cfg(**online):
    base = {"num_levels": 4, "distribution_mode": "small", "max_episode_steps": 6, "eval_episodes": 3,
            "eval_num_envs": 3, "eval_random_action_prob": 0.0}
    return config_from_dict({"online": {**base, **online}})


def mujoco_cfg(**online):
    base = {"env_id": "vision_mscp/PointMaze-UMaze-v0", "max_episode_steps": 20, "eval_episodes": 5,
            "eval_num_envs": 2, "eval_random_action_prob": 0.0, "eval_seed": 3}
    return config_from_dict({"online": {**base, **online}})


# ----------------------------------------------------------------------------- levels, summaries, random moves


def test_maze_levels_without_a_level_count_are_any_training_seed_from_start_level():
    levels = ev.maze_eval_levels(maze_cfg(num_levels=0, start_level=500_000), "train", 200)
    assert levels.shape == (200,) and levels.min() >= 500_000 and levels.max() < TEST_LEVEL_START
    assert len(np.unique(levels)) > 190


def test_maze_levels_come_from_the_runs_pool_each_once_while_it_lasts():
    levels = ev.maze_eval_levels(maze_cfg(num_levels=20, start_level=10), "train", 20)
    assert sorted(levels.tolist()) == list(range(10, 30))  # a permutation of the pool
    one = ev.maze_eval_levels(maze_cfg(num_levels=1, start_level=7), "train", 5)
    np.testing.assert_array_equal(one, [7] * 5)
    np.testing.assert_array_equal(ev.maze_eval_levels(maze_cfg(), "test", 3), level_seeds("test", 3))
    with pytest.raises(ValueError, match=r"^maze splits are train and test, got 'tasks'$"):
        ev.maze_eval_levels(maze_cfg(), "tasks", 3)


def test_maze_training_levels_are_fixed_by_the_eval_seed():
    """Every method and seed is scored on the same training levels: a function of online.eval_seed alone."""
    for num_levels in (0, 50):
        a = ev.maze_eval_levels(maze_cfg(num_levels=num_levels), "train", 30)
        np.testing.assert_array_equal(a, ev.maze_eval_levels(maze_cfg(num_levels=num_levels), "train", 30))
        other = ev.maze_eval_levels(maze_cfg(num_levels=num_levels, eval_seed=1), "train", 30)
        assert not np.array_equal(a, other)


def test_summary_of_successes_and_of_no_episode():
    assert ev._summary(np.array([True, False, True, False]), np.array([3, 9, 5, 9])) == {
        "success_rate": 0.5, "num_successes": 2, "num_episodes": 4, "mean_success_length": 4.0}
    assert ev._summary(np.zeros(0, bool), np.zeros(0, np.int64)) == {
        "success_rate": 0.0, "num_successes": 0, "num_episodes": 0, "mean_success_length": None}


def test_maze_random_moves_are_the_four_directions_when_asked():
    space = spaces.Discrete(15)
    moves = ev.random_moves(maze_cfg(random_actions="moving"), space, np.random.default_rng(0), 500)
    assert set(moves.tolist()) == set(moving_actions("procgen15").tolist())
    moves = ev.random_moves(maze_cfg(random_actions="all"), space, np.random.default_rng(0), 500)
    assert len(set(moves.tolist())) == 15


def test_mix_random_uses_the_draw_and_leaves_the_callers_actions_alone():
    actions = np.full(50, 4)
    out = ev._mix_random(actions, spaces.Discrete(15), np.random.default_rng(0), 1.0, lambda n: np.full(n, 9))
    np.testing.assert_array_equal(out, np.full(50, 9))
    np.testing.assert_array_equal(actions, np.full(50, 4))
    out = ev._mix_random(actions, spaces.Discrete(15), np.random.default_rng(0), 1.0)
    assert len(set(out.tolist())) > 5
    np.testing.assert_array_equal(actions, np.full(50, 4))


# ----------------------------------------------------------------------------- the maze path


class _SpyMazeEnv(procgen_vector.ProcgenMazeVectorEnv):
    made: list = []

    def __init__(self, num_envs, **kwargs):
        _SpyMazeEnv.made.append({"num_envs": num_envs, **kwargs, "resets": [], "actions": []})
        super().__init__(num_envs, **kwargs)

    def reset(self, *, seed=None, options=None):
        _SpyMazeEnv.made[-1]["resets"].append(seed)
        return super().reset(seed=seed, options=options)

    def step(self, actions):
        _SpyMazeEnv.made[-1]["actions"].append(np.array(actions, copy=True))
        return super().step(actions)


@pytest.fixture
def spy_maze(monkeypatch):
    _SpyMazeEnv.made = []
    monkeypatch.setattr(procgen_vector, "ProcgenMazeVectorEnv", _SpyMazeEnv)
    return _SpyMazeEnv.made


def _noop(obs, goal, env):
    return np.full(len(obs), 4, np.int64)


def test_maze_evaluation_envs_use_far_dead_end_goals_and_the_protocols_reset_seeds(spy_maze):
    cfg = maze_cfg(goal_mode="random", eval_seed=2, eval_episodes=5, eval_num_envs=2)
    res = ev.evaluate_policy(_noop, cfg, MAZE_SHAPE)
    assert set(res) == {"train", "test"} and res["test"]["num_episodes"] == 5
    assert [m["goal_mode"] for m in spy_maze] == ["dead_end_far"] * 6
    assert [m["num_envs"] for m in spy_maze] == [2, 2, 1] * 2
    # eval_seed * 100_003 + salt * 10_007 + the chunk's first episode; salt 1 for train, 2 for test
    expect = [2 * 100_003 + salt * 10_007 + c for salt in (1, 2) for c in (0, 2, 4)]
    assert [m["resets"] for m in spy_maze] == [[s] for s in expect]


def test_maze_evaluation_random_moves_come_from_the_configured_draw_and_generator(spy_maze):
    cfg = maze_cfg(eval_random_action_prob=1.0, random_actions="moving", eval_seed=4, eval_num_envs=1,
                   eval_episodes=1, max_episode_steps=1)
    ev.evaluate_policy(_noop, cfg, MAZE_SHAPE, splits=("train",))
    sent = spy_maze[0]["actions"][0]
    # one env, one step, prob 1: rng.random(1) to decide, then draw(1) of the four directions
    rng = np.random.default_rng([4, 1, 7])
    rng.random(1)
    np.testing.assert_array_equal(sent, rng.choice(moving_actions("procgen15"), size=1))
    cfg = maze_cfg(eval_random_action_prob=1.0, random_actions="moving", max_episode_steps=4)
    ev.evaluate_policy(_noop, cfg, MAZE_SHAPE, splits=("train",))
    assert set(np.concatenate(spy_maze[1]["actions"]).tolist()) <= set(moving_actions("procgen15").tolist())


def test_maze_evaluation_is_reproducible_with_random_moves(spy_maze):
    cfg = maze_cfg(eval_random_action_prob=0.5, max_episode_steps=8)
    first = ev.evaluate_policy(_noop, cfg, MAZE_SHAPE, splits=("train",))
    second = ev.evaluate_policy(_noop, cfg, MAZE_SHAPE, splits=("train",))
    assert first == second
    np.testing.assert_array_equal(np.stack(spy_maze[0]["actions"]), np.stack(spy_maze[1]["actions"]))


def test_evaluation_runs_only_the_splits_asked_and_refuses_the_others():
    assert set(ev.evaluate_policy(_noop, maze_cfg(max_episode_steps=2), MAZE_SHAPE, splits=("test",))) == {"test"}
    with pytest.raises(UserError, match=r"^evaluation split 'tasks' does not apply to vision_mscp/ProcgenMaze-v0; "
                                        r"use \('train', 'test'\)$"):
        ev.evaluate_policy(_noop, maze_cfg(), MAZE_SHAPE, splits=("tasks",))


# ----------------------------------------------------------------------------- the MuJoCo path, on a scripted env


class _ScriptedEnv:
    """Task k (1..5) succeeds at step k + 1; a random task (None) is truncated at step 3. Its state is
    [task, t, 0, 0], its image that value in every pixel, its goal [task, -1, 0, 0]. The tasks in
    ``fail_tasks`` are truncated at step 3 as a random one."""

    fail_tasks: tuple[int, ...] = ()

    def __init__(self, kwargs, log):
        self.kwargs, self.log = kwargs, log
        self.task = kwargs.get("task_id")
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.t, self.steps_after_end, self.ended = 0, 0, False
        log.append(self)

    def _obs(self):
        v = np.array([0 if self.task is None else self.task, self.t, 0, 0], np.float32)
        return {"state": v, "image": np.full((2, 2, 3), 10 * v[0] + v[1], np.float32),
                "goal": np.array([v[0], -1, 0, 0], np.float32)}

    def reset(self, seed=None):
        self.seed = seed
        return self._obs(), {}

    def step(self, action):
        if self.ended:
            self.steps_after_end += 1
        self.t += 1
        failing = self.task is None or self.task in self.fail_tasks
        term = not failing and self.t == self.task + 1
        trunc = failing and self.t == 3
        self.ended = self.ended or term or trunc
        return self._obs(), 0.0, term, trunc, {}

    def close(self):
        pass


@pytest.fixture
def scripted(monkeypatch):
    log = []
    monkeypatch.setattr(ev, "make_mujoco_env", lambda env_id, kwargs: _ScriptedEnv(kwargs, log))
    return log


def test_mujoco_tasks_round_robin_succeed_with_their_lengths(scripted):
    seen = []

    def act(obs, goal, envs):
        seen.append((obs.copy(), goal.copy()))
        return np.zeros((len(obs), 2), np.float32)

    res = ev.evaluate_policy(act, mujoco_cfg(), (4,), splits=("tasks",))
    assert res == {"tasks": {"success_rate": 1.0, "num_successes": 5, "num_episodes": 5,
                             "mean_success_length": (2 + 3 + 4 + 5 + 6) / 5, "task_success_rates": [1.0] * 5}}
    assert [e.task for e in scripted] == [1, 2, 3, 4, 5]
    assert all(e.steps_after_end == 0 for e in scripted), "an ended episode was stepped again"
    # chunks of 2, 2, 1 envs; env i of a chunk starting at c resets with 3 * 100_003 + 3 * 10_007 + c + i
    assert [e.seed for e in scripted] == [3 * 100_003 + 3 * 10_007 + c for c in (0, 1, 2, 3, 4)]
    obs, goal = seen[0]  # the first chunk's first step: states at t = 0, the envs' goals
    np.testing.assert_array_equal(obs, [[1, 0, 0, 0], [2, 0, 0, 0]])
    np.testing.assert_array_equal(goal, [[1, -1, 0, 0], [2, -1, 0, 0]])
    obs, _ = seen[1]  # after one step
    np.testing.assert_array_equal(obs[:, :2], [[1, 1], [2, 1]])


def test_mujoco_tasks_report_each_tasks_success(scripted, monkeypatch):
    monkeypatch.setattr(_ScriptedEnv, "fail_tasks", (2, 4))
    res = ev.evaluate_policy(lambda o, g, e: np.zeros((len(o), 2), np.float32), mujoco_cfg(), (4,), splits=("tasks",),
                             episodes=7)["tasks"]  # tasks 1 2 3 4 5 1 2
    assert res["task_success_rates"] == [1.0, 0.0, 1.0, 0.0, 1.0] and res["num_successes"] == 4
    assert "(per task: 100 0 100 0 100)" in ev.format_results({"tasks": res})
    three = ev.evaluate_policy(lambda o, g, e: np.zeros((len(o), 2), np.float32), mujoco_cfg(), (4,),
                               splits=("tasks",), episodes=3)["tasks"]
    assert three["task_success_rates"] == [1.0, 0.0, 1.0, None, None]  # tasks 4 and 5 not run


def test_mujoco_tasks_cycle_through_the_five_tasks(scripted):
    ev.evaluate_policy(lambda o, g, e: np.zeros((len(o), 2), np.float32), mujoco_cfg(), (4,), splits=("tasks",),
                       episodes=7)
    assert [e.task for e in scripted] == [1, 2, 3, 4, 5, 1, 2]


def test_mujoco_random_goals_and_pixel_observations(scripted):
    seen = []

    def act(obs, goal, envs):
        seen.append(obs.copy())
        return np.zeros((len(obs), 2), np.float32)

    res = ev.evaluate_policy(act, mujoco_cfg(eval_goals="random", eval_episodes=3), (2, 2, 3))
    assert res == {"random": {"success_rate": 0.0, "num_successes": 0, "num_episodes": 3,
                              "mean_success_length": None}}
    assert [e.task for e in scripted] == [None] * 3
    assert all(e.kwargs["obs_type"] == "pixels" for e in scripted)
    assert seen[0].shape == (2, 2, 2, 3) and (seen[1] == 1).all()  # images: 10 * task + t, task 0, t = 1


def test_mujoco_single_env_chunks(scripted):
    res = ev.evaluate_policy(lambda o, g, e: np.zeros((len(o), 2), np.float32), mujoco_cfg(eval_num_envs=1),
                             (4,), episodes=2)
    assert res["tasks"]["num_episodes"] == 2 and [e.task for e in scripted] == [1, 2]


# ----------------------------------------------------------------------------- the agent's evaluation and the command


class _SamplingAgent:
    """Records the temperature of every act() and one torch draw (the agent's sampling noise)."""

    def __init__(self):
        self.base = SimpleNamespace(obs_shape=MAZE_SHAPE)
        self.temperatures, self.draws = [], []

    def act(self, obs, goal, temperature=0.0):
        self.temperatures.append(temperature)
        self.draws.append(float(torch.rand(())))
        return np.full(len(obs), 4, np.int64)


def test_agent_act_fn_passes_the_temperature():
    agent = _SamplingAgent()
    ev.agent_act_fn(agent, 0.7)(np.zeros((2, 1)), np.zeros((2, 1)), None)
    assert agent.temperatures == [0.7]


def test_evaluate_agent_samples_reproducibly_at_a_temperature_and_leaves_the_torch_rng_alone():
    cfg = maze_cfg(max_episode_steps=2, eval_seed=5)
    runs = []
    for state in (1, 2):
        torch.manual_seed(state)
        before = torch.get_rng_state()
        agent = _SamplingAgent()
        res = ev.evaluate_agent(agent, cfg, episodes=2, temperature=0.5)
        assert torch.equal(torch.get_rng_state(), before)
        assert set(agent.temperatures) == {0.5} and res["train"]["num_episodes"] == 2
        runs.append(agent.draws)
    assert runs[0] == runs[1]
    torch.manual_seed(5)
    assert runs[0][0] == float(torch.rand(()))  # seeded with online.eval_seed


def _parse(*argv):
    parser = argparse.ArgumentParser()
    evaluate_command.register(parser.add_subparsers())
    return parser, parser.parse_args(["evaluate", *argv])


def test_the_evaluate_command_line():
    _, args = _parse("--run", "R")
    assert (args.run, args.episodes, args.device, args.temperature, args.json, args.output) == (
        "R", None, "auto", 0.0, False, None)  # the configs' default device, as every command's
    assert args.func is evaluate_command.cmd_evaluate
    _, args = _parse("--run", "R", "--episodes", "3", "--device", "cuda", "--temperature", "0.5", "--json",
                     "--output", "o.json")
    assert (args.episodes, args.device, args.temperature, args.json, args.output) == (3, "cuda", 0.5, True, "o.json")
    assert _parse("--run", "R", "--out", "p.json")[1].output == "p.json"  # --out, as every command; --output kept
    parser, _ = _parse("--run", "R")
    with pytest.raises(SystemExit) as stop:
        parser.parse_args(["evaluate"])  # --run is required
    assert stop.value.code == 2


def _help(*argv) -> None:
    """Print the help of ``vision-mscp [argv] --help`` (read it with capsys)."""
    parser = argparse.ArgumentParser(prog="vision-mscp")
    evaluate_command.register(parser.add_subparsers())
    with pytest.raises(SystemExit):
        parser.parse_args([*argv, "--help"])


def test_the_evaluate_help_states_the_protocol_with_the_configs_defaults(capsys):
    """The help is where a user reads the protocol: its counts and its share of random moves must be the
    config's defaults, and each option's line says what the option does."""
    n, p = OnlineConfig().eval_episodes, round(100 * OnlineConfig().eval_random_action_prob)
    _help()
    top = " ".join(capsys.readouterr().out.split())
    assert re.search(rf"(?<!\S)goal-reaching success of an online run \({n} train \+ {n} held-out maze levels\)(?!\S)",
                     top)
    _help("evaluate")
    text = " ".join(capsys.readouterr().out.split())
    description = (
        r"Evaluate an online run \(vision-mscp online --out RUN\) with the references' protocol: dead-end goals far "
        rf"from the start, greedy actions with {p}% random moves, success = reaching the goal cell within the time "
        rf"limit; {n} episodes on training levels and {n} on held-out test levels \(MuJoCo mazes: the fixed tasks "
        r"1\.\.5\)\. Reports success per split and the mean episode length of the successes\.")
    assert re.search(rf"(?<!\S){description}(?!\S)", text)
    for line in (r"--run RUN online run directory \(model\.pt or a checkpoint\)",
                 r"--episodes EPISODES episodes per split \(default: online\.eval_episodes\)",
                 r"--device DEVICE torch device: auto \(cuda if present, else cpu\), cpu, cuda\[:N\], mps \(default auto\)",
                 r"--temperature TEMPERATURE 0 \(default\): greedy actions, the protocol's; > 0: sample the slow SCP "
                 r"and the policy with their std / logits scaled by it, as when exploring \(1\.0\)",
                 r"--json print one JSON object",
                 r"--out FILE, --output FILE also write the JSON to FILE \(atomically\); --output: the old spelling, kept "
                 r"for one release"):
        assert re.search(rf"(?<!\S){line}(?!\S)", text), line


def test_format_results():
    results = {"train": {"success_rate": 0.62, "num_successes": 31, "num_episodes": 50, "mean_success_length": 23.44},
               "test": {"success_rate": 0.0, "num_successes": 0, "num_episodes": 50, "mean_success_length": None}}
    assert ev.format_results(results) == (
        "train: 62.0% (31/50), mean success length 23.4; test: 0.0% (0/50), mean success length n/a")


@pytest.mark.parametrize("as_json, episodes", [(True, None), (False, None), (True, 4)])
def test_cmd_evaluate_prints_and_writes_the_results(tmp_path, monkeypatch, capsys, as_json, episodes):
    cfg = maze_cfg(method="mscp")
    agent = object()
    results = {"train": {"success_rate": 0.5, "num_successes": 1, "num_episodes": 2, "mean_success_length": 3.0}}
    loaded, evaluated = [], []
    monkeypatch.setattr(evaluate_command, "load_online", lambda run, device: loaded.append((run, device)) or (agent, cfg))
    monkeypatch.setattr(evaluate_command, "evaluate_agent", lambda a, c, episodes, temperature: evaluated.append(
        (a, c, episodes, temperature)) or results)
    out_file = tmp_path / "out.json"
    argv = ["--run", str(tmp_path / "run"), "--device", "cpu", "--temperature", "0.25", "--output", str(out_file)]
    _, args = _parse(*argv, *(["--json"] if as_json else []), *(["--episodes", str(episodes)] if episodes else []))
    assert args.func(args) == 0
    assert loaded == [(str(tmp_path / "run"), "cpu")] and evaluated == [(agent, cfg, episodes, 0.25)]
    written = json.loads(out_file.read_text())
    assert set(written) == {"run", "method", "env_id", "temperature", "revisit_temperature", "episodes_per_split",
                            "splits", "seconds"}
    assert written["run"] == str(tmp_path / "run") and written["method"] == "mscp"
    assert written["revisit_temperature"] == 0.0  # the run's online.greedy_revisit_temperature
    assert written["env_id"] == "vision_mscp/ProcgenMaze-v0" and written["temperature"] == 0.25
    assert written["episodes_per_split"] == (episodes or 3) and written["splits"] == results  # else online.eval_episodes
    assert isinstance(written["seconds"], float) and 0 <= written["seconds"] < 5
    printed = capsys.readouterr().out.strip()
    if as_json:
        assert json.loads(printed) == written
    else:
        assert printed == "train: 50.0% (1/2), mean success length 3.0"


def test_cmd_evaluate_reports_its_seconds_to_the_hundredth(tmp_path, monkeypatch, capsys):
    cfg = maze_cfg(method="mscp")
    clock = iter([10.0, 11.23456])
    monkeypatch.setattr(evaluate_command, "load_online", lambda run, device: (object(), cfg))
    monkeypatch.setattr(evaluate_command, "evaluate_agent", lambda a, c, episodes, temperature: {})
    monkeypatch.setattr(evaluate_command.time, "perf_counter", lambda: next(clock, 11.23456))
    _, args = _parse("--run", str(tmp_path / "run"), "--json")
    assert args.func(args) == 0
    assert json.loads(capsys.readouterr().out)["seconds"] == 1.23
