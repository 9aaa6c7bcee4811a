"""benchmarks/value_probe.py: its ground-truth distances and one short run of each mode."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from data_tools.collect import CollectConfig, collect
from vision_mscp.data import open_dataset
from vision_mscp.envs.maze_core import generate_level

ROOT = Path(__file__).resolve().parents[1]


def load_probe():
    spec = importlib.util.spec_from_file_location("value_probe", ROOT / "benchmarks" / "value_probe.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def maze_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("probe") / "data"
    cfg = CollectConfig(env="vision_mscp/ProcgenMaze-v0", levels=3, episodes=6, max_steps=40, distribution="small")
    collect(cfg, out, fmt="dataset")
    return out


def test_true_distance_is_the_maze_distance_between_the_agent_cells(maze_data):
    probe = load_probe()
    ds = open_dataset(maze_data)
    truth = probe.TrueDistance(ds, "small")
    level_id, cell = np.asarray(ds.sidecar("level_id")), np.asarray(ds.sidecar("agent_cell"))
    rng = np.random.default_rng(0)
    i, j = rng.integers(len(level_id), size=300), rng.integers(len(level_id), size=300)
    d = truth(i, j)
    same = level_id[i] == level_id[j]
    assert same.any() and (~same).any()
    assert np.all(d[~same] == -1)
    for a, b, got in zip(i[same], j[same], d[same], strict=True):
        level = generate_level(int(level_id[a]), "small")
        assert got == level.distance(tuple(cell[a]), tuple(cell[b]))
    # one env step moves the agent at most one cell; a frame is at distance 0 from itself
    episode_of, _ = ds.episodes.per_frame(len(level_id))
    t = np.flatnonzero(episode_of[:-1] == episode_of[1:])
    assert np.all(truth(t, t) == 0)
    assert np.all(truth(t, t + 1) <= 1)


@pytest.mark.parametrize("mode", ["td", "supervised"])
def test_a_short_run_prints_the_value_metrics(maze_data, mode, monkeypatch, capsys):
    probe = load_probe()
    monkeypatch.setattr(sys, "argv", ["value_probe.py", "--data", str(maze_data), "--mode", mode, "--steps", "2",
                                      "--eval-every", "1", "--batch-size", "8", "--threads", "1"])
    probe.main()
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert rows[0]["mode"] == mode
    assert [r["step"] for r in rows[1:]] == [1, 2]
    for r in rows[1:]:
        assert np.isfinite(r["loss"])
        for key in ("train", "test", "train_manhattan", "test_manhattan"):
            assert -1.0 <= r[key] <= 1.0
