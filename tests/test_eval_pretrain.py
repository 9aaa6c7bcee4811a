"""eval-pretrain's metrics, checked on oracle and adversarial stand-ins for the agent."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vision_mscp.envs.maze_core import level_seeds
from vision_mscp.training.eval_pretrain import LevelStates, evaluate_pretraining, rankdata, spearman

H = 3


def test_rankdata_and_spearman_match_definitions():
    x = np.array([3.0, 1.0, 4.0, 1.0, 5.0])
    np.testing.assert_array_equal(rankdata(x), [3.0, 1.5, 4.0, 1.5, 5.0])
    rng = np.random.default_rng(0)
    a = rng.normal(size=200)
    assert spearman(a, np.exp(a)) == pytest.approx(1.0)  # monotone transform
    assert spearman(a, -a**3) == pytest.approx(-1.0)
    assert abs(spearman(a, rng.normal(size=200))) < 0.2


class OracleAgent:
    """Knows the maze: V = -distance, phi = a one-hot of the goal cell, plans the true subgoal."""

    def __init__(self, levels: list[LevelStates], sabotage: bool = False, hedge: bool = False):
        self.obs_shape = levels[0].frames.shape[1:]
        self.lookup = {}
        for li, lv in enumerate(levels):
            for ci, f in enumerate(lv.frames):
                self.lookup[f.tobytes()] = (li, ci)
        self.levels = levels
        self.sabotage = sabotage
        self.hedge = hedge
        self.dim = max(len(lv.cells) for lv in levels)

    def _ids(self, frames):
        return [self.lookup[np.asarray(f).tobytes()] for f in frames]

    def value(self, s, g):
        return torch.tensor([-self.levels[a[0]].dist[a[1], b[1]] for a, b in zip(self._ids(s), self._ids(g), strict=True)],
                            dtype=torch.float32)

    def goal_rep(self, g, s):
        z = torch.zeros(len(g), self.dim)
        for r, (_, ci) in enumerate(self._ids(g)):
            z[r, ci] = self.dim**0.5  # length sqrt(d), as phi's
        return z

    def plan(self, s, g, which, normalize=True):
        k = H if which == "slow" else 1
        z = torch.zeros(len(s), self.dim)
        for r, (a, b) in enumerate(zip(self._ids(s), self._ids(g), strict=True)):
            d = self.levels[a[0]].dist
            # the cell k steps along a shortest path: d(s, x) = min(k, d(s, g)) and d(x, g) = d(s, g) - that
            want = min(k, d[a[1], b[1]])
            on_path = np.flatnonzero((d[a[1]] == want) & (d[:, b[1]] == d[a[1], b[1]] - want))
            x = on_path[0]
            if self.sabotage:  # a planner that always proposes staying put
                x = a[1]
            z[r, x] = self.dim**0.5
            if self.hedge:  # the mean of every cell that far from s, toward the goal or not
                z[r] = 0.0
                ring = np.flatnonzero(d[a[1]] == want)
                z[r, ring] = self.dim**0.5 / len(ring)
        return z if not normalize or not self.hedge else z * self.dim**0.5 / z.norm(dim=1, keepdim=True)


def test_oracle_scores_perfectly_and_sabotage_scores_badly(monkeypatch):
    seeds = level_seeds("train", 3)
    built = {}
    orig = LevelStates.build

    def cached(seed, dist, size):
        if (seed, dist) not in built:
            built[(seed, dist)] = orig(seed, dist, size)
        return built[(seed, dist)]

    monkeypatch.setattr(LevelStates, "build", staticmethod(cached))
    all_levels = [cached(s, "small", 64) for s in [*seeds, *level_seeds("test", 3)]]
    r = evaluate_pretraining(OracleAgent(all_levels), H, seeds, "small", test_levels=3, value_pairs=1000, scp_pairs=60)
    assert r["value_spearman_train"] == pytest.approx(1.0) and r["value_spearman_test"] == pytest.approx(1.0)
    assert 0.5 < r["manhattan_spearman_test"] < 1.0  # the wall-blind baseline is good, not perfect
    assert r["value_wall_spearman_test"] == pytest.approx(1.0)
    assert r["value_manhattan_spearman_test"] == pytest.approx(r["manhattan_spearman_test"])
    assert r["subgoal_progress_test"] == pytest.approx(1.0)
    assert r["subgoal_any_progress_test"] == 1.0 and r["fast_scp_next_state_acc_test"] == 1.0
    assert r["slow_subgoal_length_test"] == pytest.approx(1.0)  # one latent, not a mean of several
    bad = evaluate_pretraining(OracleAgent(all_levels, sabotage=True), H, seeds, "small", test_levels=3,
                               value_pairs=500, scp_pairs=60)
    assert bad["subgoal_progress_test"] == 0.0 and bad["subgoal_any_progress_test"] == 0.0
    assert bad["fast_scp_next_state_acc_test"] == 0.0
    hedged = evaluate_pretraining(OracleAgent(all_levels, hedge=True), H, seeds, "small", test_levels=3,
                                  value_pairs=200, scp_pairs=60)
    # a mean over n one-hot latents has length 1 / sqrt(n) of theirs: below 1 wherever a ring has two cells or more
    assert 0.3 < hedged["slow_subgoal_length_test"] < 0.9


class WallBlindAgent(OracleAgent):
    """V = -Manhattan distance between the true cells: knows where the agent is, not the walls."""

    def value(self, s, g):
        return torch.tensor([-np.abs(self.levels[a[0]].cells[a[1]] - self.levels[b[0]].cells[b[1]]).sum()
                             for a, b in zip(self._ids(s), self._ids(g), strict=True)], dtype=torch.float32)


def test_a_wall_blind_value_scores_the_manhattan_baseline_and_zero_on_walls(monkeypatch):
    seeds = level_seeds("train", 3)
    levels = [LevelStates.build(x, "small", 64) for x in [*seeds, *level_seeds("test", 3)]]
    built = {(lv.level.seed, "small"): lv for lv in levels}
    monkeypatch.setattr(LevelStates, "build", staticmethod(lambda seed, dist, size: built[(seed, dist)]))
    r = evaluate_pretraining(WallBlindAgent(levels), H, seeds, "small", test_levels=3, value_pairs=1000, scp_pairs=20)
    assert r["value_spearman_test"] == pytest.approx(r["manhattan_spearman_test"])
    assert r["value_manhattan_spearman_test"] == pytest.approx(1.0)
    assert r["value_wall_spearman_test"] == 0.0
