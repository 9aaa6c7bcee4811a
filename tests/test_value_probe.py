"""benchmarks/value_probe.py: its ground-truth distances and one short run of each mode."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import torch
from conftest import load_benchmark

from data_tools.collect import CollectConfig, collect
from vision_mscp.data import open_dataset
from vision_mscp.envs.maze_core import generate_level, level_seeds
from vision_mscp.training.eval_pretrain import LevelStates


@pytest.fixture(scope="module")
def maze_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("probe") / "data"
    cfg = CollectConfig(env="vision_mscp/ProcgenMaze-v0", levels=3, episodes=6, max_steps=40, distribution="small")
    collect(cfg, out, fmt="dataset")
    return out


def test_true_distance_is_the_maze_distance_between_the_agent_cells(maze_data):
    probe = load_benchmark("value_probe")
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


@pytest.mark.parametrize(("mode", "oracle"), [("td", "true"), ("supervised", "manhattan")])
def test_a_short_run_prints_the_value_metrics(maze_data, mode, oracle, monkeypatch, capsys):
    """Two steps of each mode, scored with an oracle in place of V: minus the true maze distance must score
    1 on both splits, minus the Manhattan distance exactly the Manhattan baseline and 0 within equal
    Manhattan distances (hand-derived values the probe can only print if it scores V on the right pairs)."""
    from vision_mscp.agents import MSCPAgent

    probe = load_benchmark("value_probe")
    ds = open_dataset(maze_data)
    size, dist = ds.frame_shape[0], "small"
    seeds = [*np.unique(np.asarray(ds.sidecar("level_id")))[:10].tolist(), *level_seeds("test", 20).tolist()]
    where = {}  # rendered frame -> (level, cell index), for the levels the probe scores on
    for seed in seeds:
        lv = LevelStates.build(int(seed), dist, size)
        for k, frame in enumerate(lv.frames):
            where[frame.tobytes()] = (lv, k)

    def oracle_value(self, s, g):
        out = []
        for a, b in zip(np.asarray(s), np.asarray(g), strict=True):
            if a.tobytes() not in where or b.tobytes() not in where:  # the greedy ceiling's env frames
                out.append(0.0)
                continue
            (lv, i), (lv_g, j) = where[a.tobytes()], where[b.tobytes()]
            assert lv_g is lv, "a pair across levels"
            d = lv.dist[i, j] if oracle == "true" else np.abs(lv.cells[i] - lv.cells[j]).sum()
            out.append(-float(d))
        return torch.tensor(out)

    monkeypatch.setattr(MSCPAgent, "value", oracle_value)
    monkeypatch.setattr(sys, "argv", ["value_probe.py", "--data", str(maze_data), "--mode", mode, "--steps", "2",
                                      "--eval-every", "1", "--batch-size", "8", "--threads", "1",
                                      "--greedy-episodes", "2"])
    probe.main()
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert rows[0]["mode"] == mode
    assert [r["step"] for r in rows[1:]] == [1, 2]
    for r in rows[1:]:
        assert np.isfinite(r["loss"])
        for split in ("train", "test"):
            assert 0.5 < r[f"{split}_manhattan"] < 0.99  # the wall-blind baseline: good, not perfect
            if oracle == "true":  # and V's best neighbour is always a step closer
                assert r[split] == 1.0 and r[f"{split}_wall"] == 1.0 and r[f"step_acc_{split}"] == 1.0
            else:
                assert r[split] == r[f"{split}_manhattan"] and r[f"{split}_wall"] == 0.0
    assert rows[1]["test_manhattan"] == rows[2]["test_manhattan"]  # the baseline does not depend on V
