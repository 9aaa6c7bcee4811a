"""benchmarks/goal_distances.py: the true distances of the sampler's value goals."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load_benchmark

from data_tools.collect import CollectConfig, collect
from vision_mscp.config import load_config
from vision_mscp.data import open_dataset


@pytest.fixture(scope="module")
def script():
    return load_benchmark("goal_distances")


@pytest.fixture(scope="module")
def maze_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("goals") / "data"
    collect(CollectConfig(env="vision_mscp/ProcgenMaze-v0", levels=3, episodes=6, max_steps=60, distribution="small"),
            out, fmt="dataset")
    return open_dataset(out)


def test_current_goals_fall_in_the_first_bin_and_random_ones_mostly_on_other_levels(script, maze_data):
    only_current = load_config(None, ["data.p_current=1.0", "data.p_future=0.0", "data.p_random=0.0"])
    r = script.goal_distance_shares(maze_data, only_current, "small", samples=2000)
    assert r["same_level_share"] == 1.0 and r["value_goals_share_of_batch"][0] == 1.0
    only_random = load_config(None, ["data.p_current=0.0", "data.p_future=0.0", "data.p_random=1.0"])
    r = script.goal_distance_shares(maze_data, only_random, "small", samples=4000)
    assert 0.2 < r["same_level_share"] < 0.5  # 3 levels: about a third of random goals share the level
    assert np.isclose(sum(r["value_goals_share_of_batch"]), r["same_level_share"], atol=1e-3)


def test_future_goals_are_nearer_than_uniform_pairs_of_the_level(script, maze_data):
    only_future = load_config(None, ["data.p_current=0.0", "data.p_future=1.0", "data.p_random=0.0",
                                     "data.future_offset=truncated_geometric"])
    r = script.goal_distance_shares(maze_data, only_future, "small", samples=4000)
    assert r["same_level_share"] == 1.0 and r["value_goals_share_of_batch"][0] < 1.0
    assert np.isclose(sum(r["uniform_pairs_share"]), 1.0)
    mean_bin = lambda shares: float(np.dot(shares, np.arange(len(shares))) / np.sum(shares))  # noqa: E731
    assert mean_bin(r["value_goals_share_of_batch"]) < mean_bin(r["uniform_pairs_share"])
