"""The ceilings: lookahead agents that know the maze's dynamics, scored on stand-ins with a known answer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vision_mscp.config import RunConfig
from vision_mscp.envs.maze_core import generate_level, get_renderer, level_seeds, move_action, moving_actions
from vision_mscp.training.ceilings import (
    ceiling_success,
    exact_discounted_value,
    protocol_config,
    value_table_metrics,
)

TRAIN = level_seeds("train", 4)
TEST = level_seeds("test", 8)  # the test split plays one held-out level an episode


class MazeTruthAgent:
    """V, phi and both SCPs computed from the true maze distances (a frame names its level and cell).

    ``value_sign=-1`` is the exact value; +1 prefers far cells (greedy descent must then fail).
    phi([x ; s]) is a one-hot of x's cell index; the slow SCP proposes the cell ``h`` steps along the
    shortest path, the fast SCP the next one.
    """

    obs_shape = (64, 64, 3)

    def __init__(self, seeds, value_sign: float = -1.0, noise: float = 0.0, h: int = 3):
        self.where: dict[bytes, tuple[int, int]] = {}
        self.dist: dict[int, np.ndarray] = {}
        self.value_sign, self.noise, self.h = value_sign, noise, h
        self.rng = np.random.default_rng(0)
        self.dim = 0
        for seed in seeds:
            level = generate_level(int(seed), "small")
            frames = get_renderer(64, level.world_dim).render_cells(level, level.free_cells())
            self.dist[int(seed)] = level.all_pairs_distances()
            self.dim = max(self.dim, len(frames))
            for i, f in enumerate(frames):
                self.where[f.tobytes()] = (int(seed), i)

    def _ids(self, frames):
        out = []
        for f in frames:
            key = np.asarray(f).tobytes()
            if key not in self.where:
                raise LookupError("a frame of a level this stand-in was not built for")
            out.append(self.where[key])
        return out

    def value(self, s, g):
        d = [self.dist[a[0]][a[1], b[1]] for a, b in zip(self._ids(s), self._ids(g), strict=True)]
        v = -self.value_sign * exact_discounted_value(np.array(d), 0.99)
        return torch.tensor(v + self.noise * self.rng.normal(size=len(d)), dtype=torch.float32)

    def goal_rep(self, g, s):
        z = torch.zeros(len(g), self.dim)
        for r, (_, i) in enumerate(self._ids(g)):
            z[r, i] = 1.0
        return z

    def plan(self, s, g, which="slow", temperature=0.0):
        k = self.h if which == "slow" else 1
        z = torch.zeros(len(s), self.dim)
        for r, (a, b) in enumerate(zip(self._ids(s), self._ids(g), strict=True)):
            d = self.dist[a[0]]
            step = min(k, d[a[1], b[1]])
            x = np.flatnonzero((d[a[1]] == step) & (d[:, b[1]] == d[a[1], b[1]] - step))[0]
            z[r, x] = 1.0
        return z


def _protocol(random_prob: float = 0.0) -> RunConfig:
    return protocol_config(RunConfig(), TRAIN, "small", max_steps=60, random_action_prob=random_prob)


@pytest.fixture(scope="module")
def truth():
    return MazeTruthAgent([*TRAIN, *TEST])


def test_exact_value_and_true_planners_reach_every_goal(truth):
    res = ceiling_success(truth, _protocol(), episodes=8)
    for name in ("value_greedy", "slow_greedy", "fast_greedy"):
        assert {split: r["num_successes"] for split, r in res[name].items()} == {"train": 8, "test": 8}, name


def test_a_value_that_prefers_far_cells_never_reaches_a_far_goal():
    res = ceiling_success(MazeTruthAgent([*TRAIN, *TEST], value_sign=+1.0), _protocol(), 8, ["value_greedy"])
    assert res["value_greedy"]["train"]["num_successes"] == 0
    assert res["value_greedy"]["test"]["num_successes"] == 0


def test_a_noisy_value_scores_between_the_exact_and_the_reversed_one():
    levels = [generate_level(int(s), "small") for s in TEST]
    rng = np.random.default_rng(0)
    exact = value_table_metrics(MazeTruthAgent(TEST), levels, 6, rng)
    noisy = value_table_metrics(MazeTruthAgent(TEST, noise=3.0), levels, 6, np.random.default_rng(0))
    every_goal = max(len(lv.free_cells()) for lv in levels)
    reversed_ = value_table_metrics(MazeTruthAgent(TEST, value_sign=+1.0), levels, every_goal, np.random.default_rng(0))
    assert exact["value_step_accuracy"] == 1.0
    # a value that prefers far cells is right only where there is no choice, at a dead end (one neighbour):
    # with every cell a goal, that is D * (K - 1) of the K * (K - 1) pairs of a level with D dead ends
    right = sum(len(lv.dead_end_cells()) * (len(lv.free_cells()) - 1) for lv in levels)
    assert reversed_["step_pairs"] == sum(len(lv.free_cells()) * (len(lv.free_cells()) - 1) for lv in levels)
    assert reversed_["value_step_accuracy"] * reversed_["step_pairs"] == pytest.approx(right)
    assert 0.3 < noisy["value_step_accuracy"] < 0.95
    assert exact["step_pairs"] == noisy["step_pairs"] > 0
    # on the same pairs, the wall-blind baseline beats a value that is right only at dead ends, not the exact one
    assert reversed_["value_step_accuracy"] < reversed_["manhattan_step_accuracy"] < 1.0


def test_value_by_distance_of_the_exact_value_is_the_discounted_distance(truth):
    levels = [generate_level(int(s), "small") for s in TRAIN]
    bins = value_table_metrics(truth, levels, 5, np.random.default_rng(1), bin_width=1)["value_by_distance"]
    for b in bins:  # one distance a bin: every V in it is the exact value, no spread
        assert b["distance"][0] == b["distance"][1]
        assert b["mean_value"] == pytest.approx(b["exact_value"], abs=1e-4)
        assert b["std_value"] == pytest.approx(0.0, abs=1e-4)
    assert sum(b["count"] for b in bins) == sum(len(lv.free_cells()) * 5 for lv in levels)


def test_random_moves_in_the_protocol_cost_the_exact_value_some_steps(truth):
    clean = ceiling_success(truth, _protocol(0.0), 8, ["value_greedy"])["value_greedy"]["test"]
    shaky = ceiling_success(truth, _protocol(0.5), 8, ["value_greedy"])["value_greedy"]["test"]
    assert shaky["mean_success_length"] is None or shaky["mean_success_length"] > clean["mean_success_length"]


def test_protocol_config_needs_a_contiguous_range_of_training_levels():
    cfg = protocol_config(RunConfig(), np.array([3, 4, 5, 3]), "small", 100, 0.05)
    assert (cfg.online.num_levels, cfg.online.start_level, cfg.online.max_episode_steps) == (3, 3, 100)
    with pytest.raises(ValueError, match="contiguous"):
        protocol_config(RunConfig(), np.array([0, 2]), "small", 100, 0.05)


def test_move_actions_are_the_pure_directions():
    assert [move_action("procgen15", d) for d in ((0, -1), (1, 0), (-1, 0), (0, 1), (0, 0))] == [1, 3, 5, 7, 4]
    assert moving_actions("procgen15").tolist() == [1, 3, 5, 7]
    assert sorted(moving_actions("compact5").tolist()) == [1, 2, 3, 4]
