"""Long wandering MuJoCo-maze episodes (``data-tools collect --policy navigate``), the wall-aware value
scores of the MuJoCo mazes (``value_wall_spearman``, ``value_wall_separation``), and the pixel PointMaze config on such data."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from data_tools.cli import main as data_tools_main
from data_tools.collect import CollectConfig, collect, collect_episode
from vision_mscp.config import load_config
from vision_mscp.data import open_dataset
from vision_mscp.envs.maze_layouts import maze_layout
from vision_mscp.errors import UserError
from vision_mscp.training.eval_pretrain import WALL_BIN_WIDTH, evaluate_state_maze, format_report
from vision_mscp.training.pretrain import load_pretrained, pretrain

ROOT = Path(__file__).resolve().parents[1]
UMAZE = "vision_mscp/PointMaze-UMaze-v0"
MEDIUM = "vision_mscp/PointMaze-Medium-v0"


def goal_changes(goal_cell: np.ndarray) -> np.ndarray:
    """Frame indices t where goal_cell[t] differs from goal_cell[t - 1]."""
    return np.flatnonzero(np.abs(np.diff(goal_cell.astype(int), axis=0)).sum(axis=1) > 0) + 1


def test_a_navigate_episode_runs_its_length_and_walks_to_many_goals():
    frames, truth = collect_episode(CollectConfig(env=UMAZE, max_steps=300, policy="navigate"), 0)
    assert frames.shape == (301, 64, 64, 3)  # 300 steps, never cut short by reaching a goal
    assert {k: len(v) for k, v in truth.items()} == dict.fromkeys(["agent_xy", "state", "actions", "level_id",
                                                                   "goal_cell"], 301)
    goals = truth["goal_cell"]
    assert goals.shape == (301, 2) and goals.dtype == np.int16
    assert len({tuple(c) for c in goals}) >= 3
    maze = maze_layout("umaze")
    assert all(maze.is_free(tuple(c)) for c in goals)
    # a new goal is drawn only where the previous one was reached (within the radius of a jittered centre)
    for t in goal_changes(goals):
        assert np.linalg.norm(truth["agent_xy"][t - 1] - maze.cell_to_xy(tuple(goals[t - 1]))) <= 1.0 + np.sqrt(2) + 0.1
    assert np.abs(truth["actions"][:-1]).max() <= 1.0 and (truth["actions"][-1] == 0).all()


def test_navigate_adds_action_noise_and_drives_the_ant():
    clean = collect_episode(CollectConfig(env=UMAZE, max_steps=40, policy="navigate", action_noise=0.0), 0)[1]
    noisy = collect_episode(CollectConfig(env=UMAZE, max_steps=40, policy="navigate", action_noise=0.5), 0)[1]
    assert not np.allclose(clean["actions"], noisy["actions"])
    frames, ant = collect_episode(CollectConfig(env="vision_mscp/AntMaze-UMaze-v0", max_steps=60, policy="navigate"), 0)
    assert frames.shape == (61, 64, 64, 3) and ant["state"].shape == (61, 29) and ant["actions"].shape == (61, 8)
    assert np.linalg.norm(ant["agent_xy"][-1] - ant["agent_xy"][0]) > 0.3  # the gait walks


def test_the_max_steps_default_depends_on_the_policy(tmp_path, capsys):
    assert CollectConfig(env=UMAZE).max_steps == 200
    assert CollectConfig(env=UMAZE, policy="navigate").max_steps == 1000
    assert CollectConfig(env=UMAZE, policy="navigate", max_steps=7).max_steps == 7
    with pytest.raises(SystemExit):
        data_tools_main(["collect", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "navigate" in help_text and "default 1000 for --policy navigate, 200 otherwise" in help_text
    assert data_tools_main(["collect", "--env", UMAZE, "--policy", "navigate", "--episodes", "1", "--format", "dataset",
                            "--out", str(tmp_path / "nav"), "-q", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["config"]["max_steps"] == 1000 and summary["frames"] == 1001
    ds = open_dataset(tmp_path / "nav")
    assert ds.num_episodes == 1 and ds.num_frames == 1001 and "goal_cell" in ds.sidecar_names
    assert len(goal_changes(np.asarray(ds.sidecar("goal_cell")))) >= 5


def test_navigate_is_refused_for_the_procgen_maze_with_one_line(tmp_path, capsys):
    out = tmp_path / "x"
    assert data_tools_main(["collect", "--env", "vision_mscp/ProcgenMaze-v0", "--policy", "navigate", "--out", str(out),
                            "-q"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--policy navigate" in err[0] and "noisy-oracle" in err[0], err
    assert not out.exists()
    with pytest.raises(UserError, match="only for the MuJoCo mazes"):
        collect(CollectConfig(env="vision_mscp/ProcgenMaze-v0", policy="navigate"), out, progress=False)


# ----- the wall-aware score -----


def medium_states(n: int = 3000, seed: int = 0) -> np.ndarray:
    """Positions spread uniformly over the free cells of PointMaze-Medium."""
    maze = maze_layout("medium")
    rng = np.random.default_rng(seed)
    cells = np.asarray(maze.free_cells())[rng.integers(len(maze.free_cells()), size=n)]
    centres = np.stack([maze.cell_to_xy(tuple(c)) for c in cells])
    return (centres + rng.uniform(-0.45, 0.45, size=(n, 2)) * maze.unit).astype(np.float32)


def value_of(kind: str, maze):
    def value(s, g):
        s, g = np.asarray(s, dtype=np.float64), np.asarray(g, dtype=np.float64)
        euclid = np.linalg.norm(s - g, axis=1)
        if kind == "euclidean":
            return torch.as_tensor(-euclid)
        if kind == "euclidean_bin":  # constant within each bin of the score
            return torch.as_tensor(-np.floor(euclid / WALL_BIN_WIDTH))
        if kind == "exact":  # the any-angle geodesic of the continuous maze
            return torch.as_tensor(-maze.any_angle_distances(s, g))
        bfs = {}  # the cell geodesic, one BFS per goal cell
        for cell in {maze.xy_to_cell(p) for p in g}:
            bfs[cell] = maze.bfs_distances(cell)
        return torch.as_tensor([-bfs[maze.xy_to_cell(b)][maze.xy_to_cell(a)] * maze.unit for a, b in zip(s, g, strict=True)])
    return SimpleNamespace(value=value)


@pytest.fixture(scope="module")
def medium_scores():
    """evaluate_state_maze's report for each kind of value of value_of, on the same 3,000 Medium pairs."""
    maze = maze_layout("medium")
    xy = medium_states()
    dataset = SimpleNamespace(sidecar=lambda name: xy)
    return {kind: evaluate_state_maze(value_of(kind, maze), dataset, xy, "medium", pairs=3000, seed=1)
            for kind in ("geodesic", "euclidean", "euclidean_bin", "exact")}


def test_the_wall_score_is_one_for_the_geodesic_and_about_zero_for_the_euclidean_distance(medium_scores):
    scores = medium_scores
    geo, euclid = scores["geodesic"], scores["euclidean"]
    assert geo["value_spearman_geodesic"] == pytest.approx(1.0) and geo["value_wall_spearman"] == pytest.approx(1.0)
    # the wall-blind value ranks far pairs well overall, and knows nothing of walls within a bin
    assert euclid["value_spearman_geodesic"] == pytest.approx(euclid["euclidean_spearman_geodesic"])
    assert euclid["value_spearman_geodesic"] > 0.7
    assert abs(euclid["value_wall_spearman"]) < 0.15
    assert euclid["value_wall_spearman"] == pytest.approx(euclid["euclidean_wall_spearman"], abs=1e-3)  # float32 xy
    assert scores["euclidean_bin"]["value_wall_spearman"] == 0.0
    assert geo["wall_bin_width"] == WALL_BIN_WIDTH and geo["pairs"] == 3000
    report = format_report(geo)
    assert "among pairs of equal Euclidean distance" in report and "1.000 (0 wall-blind, 1 the cell geodesic" in report
    assert "does V see walls" not in format_report({k: v for k, v in geo.items() if "wall" not in k})


def test_the_wall_separation_is_one_for_the_exact_geodesic_and_about_zero_for_the_euclidean_distance(medium_scores):
    scores = medium_scores
    exact, euclid, cells = scores["exact"], scores["euclidean"], scores["geodesic"]
    assert exact["value_wall_separation"] == 1.0 and exact["exact_wall_separation"] == 1.0
    assert abs(euclid["value_wall_separation"]) < 0.15
    assert euclid["value_wall_separation"] == pytest.approx(euclid["euclidean_wall_separation"], abs=1e-3)
    assert exact["value_spearman_exact_geodesic"] == pytest.approx(1.0)
    # the cell-counting score marks the exact geodesic down: within a bin it asks which cells the states are in
    assert exact["value_wall_spearman"] == pytest.approx(exact["exact_wall_spearman"])
    assert exact["value_wall_spearman"] < 0.8 < cells["value_wall_spearman"]
    assert 0.2 < exact["clear_share"] < 0.8 and 0.05 < exact["walled_share"] < 1 - exact["clear_share"]
    report = format_report(exact)
    assert "the wall question alone" in report and "1.000 (Euclidean" in report


# ----- the pixel PointMaze config (and the state one) on a tiny navigate dataset -----


@pytest.fixture(scope="module")
def navigate_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("navigate") / "ds"
    # at the pixel config's 32x32 frames: eval-pretrain must render its walkers' frames at that size, not the env's 64
    collect(CollectConfig(env=MEDIUM, episodes=2, max_steps=60, policy="navigate", frame_size=32), out, fmt="dataset",
            progress=False)
    return out


@pytest.mark.parametrize("config, obs_shape", [("pointmaze_pixels_cpu.yaml", (32, 32, 3)),
                                               ("pointmaze_state.yaml", (4,))])
def test_pointmaze_configs_pretrain_on_navigate_data(navigate_dataset, tmp_path, config, obs_shape, one_torch_thread):
    cfg = load_config(ROOT / "configs" / config, [f"data.path={navigate_dataset}", "train.steps=3", "train.batch_size=8",
                                                  "train.log_every=1", "train.checkpoint_every=1000"])
    assert cfg.network.frame_crop == 0 and cfg.agent.slow_horizon == 25
    assert pretrain(cfg, tmp_path / "run", progress=False)["finished"]
    agent, _ = load_pretrained(tmp_path / "run")
    assert agent.obs_shape == obs_shape
    from vision_mscp.cli import main

    assert main(["eval-pretrain", "--run", str(tmp_path / "run"), "--env", MEDIUM, "--pairs", "200", "--episodes", "2",
                 "--max-steps", "100", "--json"]) == 0
    report = json.loads((tmp_path / "run" / "eval_pretrain.json").read_text())
    assert report["layout"] == "medium" and report["pairs"] == 200
    assert {"value_spearman_geodesic", "value_wall_spearman", "euclidean_wall_spearman", "value_greedy_success",
            "exact_greedy_success", "value_wall_separation", "exact_wall_separation", "value_step_accuracy",
            "slow_step_accuracy", "slow_greedy_success", "slow_subgoal_usable", "slow_subgoal_start_usable"} <= report.keys()
    assert len(report["value_wrong_cells"]) == 5 and 0 <= report["value_step_accuracy"] <= 1
    assert len(report["slow_subgoal_start_usable"]) == 5 and 0 <= report["slow_subgoal_usable"] <= 1
    assert "slow SCP subgoals a straight walk reaches, nearer the goal, from anywhere: " in format_report(report)


def test_eval_pretrain_in_another_layout_than_the_datasets_is_a_one_line_error(navigate_dataset, tmp_path, capsys):
    cfg = load_config(ROOT / "configs/pointmaze_state.yaml", [f"data.path={navigate_dataset}", "train.steps=1",
                                                               "train.batch_size=8", "train.checkpoint_every=1000"])
    pretrain(cfg, tmp_path / "run", progress=False)
    from vision_mscp.cli import main

    code = main(["eval-pretrain", "--run", str(tmp_path / "run"), "--env", "vision_mscp/PointMaze-UMaze-v0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0 and len(err) == 1
    assert "agent_xy positions fall outside the free cells of the umaze maze" in err[0] and "--env" in err[0]
    assert not (tmp_path / "run" / "eval_pretrain.json").exists()
