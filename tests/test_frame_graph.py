"""The frame graph (data.frame_graph): identical frames join episodes, and its distances bound the value."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from data_tools.collect import CollectConfig, collect
from vision_mscp.config import load_config
from vision_mscp.data import EpisodeIndex, GoalSampler, open_dataset
from vision_mscp.data.frame_graph import UNKNOWN, FrameGraph, frame_state_ids
from vision_mscp.data.sampler import passive_goal_sampler
from vision_mscp.errors import UserError

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from value_probe import TrueDistance  # noqa: E402  (ground truth, read by tests only)

GAMMA = 0.9


def frames_of(states: list[int]) -> np.ndarray:
    """One 4x4 RGB frame per state id, identical for identical ids."""
    return np.stack([np.full((4, 4, 3), s, np.uint8) for s in states])


def episodes(*lengths: int) -> EpisodeIndex:
    stops = np.cumsum(lengths)
    return EpisodeIndex(starts=stops - np.asarray(lengths), stops=stops)


# two episodes that cross at state 2: A = 1 2 3, B = 4 2 5; episode C = 6 7 shares nothing
CROSSING = [1, 2, 3, 4, 2, 5, 6, 7]
CROSSING_EPISODES = episodes(3, 3, 2)


def test_episodes_that_share_a_frame_join_and_their_paths_cross():
    g = FrameGraph.build(frames_of(CROSSING), CROSSING_EPISODES)
    assert g.summary()["states"] == 7 and g.summary()["components"] == 2
    i, j = np.array([0, 3, 0, 2, 0, 4, 6, 1]), np.array([5, 2, 3, 0, 6, 1, 7, 4])
    # 1 -> 2 -> 5 crosses into B; 4 -> 2 -> 3 into A; no recorded step leads back to 4 or from 3 to 1
    # (directed); C is apart; two frames of state 2 in different episodes are 0 steps apart
    np.testing.assert_array_equal(g.distance(i, j), [2, 2, UNKNOWN, UNKNOWN, UNKNOWN, 0, 1, 0])


def test_random_goals_of_the_component_never_leave_it():
    g = FrameGraph.build(frames_of(CROSSING), CROSSING_EPISODES)
    rng = np.random.default_rng(0)
    goals = g.same_component_frames(rng, np.full(4000, 6))
    assert set(goals.tolist()) == {6, 7}
    goals = g.same_component_frames(rng, np.full(6000, 0))
    assert set(goals.tolist()) == {0, 1, 2, 3, 4, 5}
    assert np.bincount(goals).min() > 800  # uniform over the component's frames, about 1,000 each


def test_a_component_over_the_size_limit_falls_back_to_unknown():
    g = FrameGraph.build(frames_of(CROSSING), CROSSING_EPISODES, max_component_states=3)
    assert g.summary()["components_left_out"] == 1  # the joined A + B (5 states); C (2) keeps its table
    np.testing.assert_array_equal(g.distance(np.array([0, 6]), np.array([5, 7])), [UNKNOWN, 1])
    g = FrameGraph.build(frames_of(CROSSING), CROSSING_EPISODES, max_table_entries=25)  # A + B's 5 x 5 fits, C's not
    assert g.summary()["components_left_out"] == 1
    np.testing.assert_array_equal(g.distance(np.array([0, 6]), np.array([5, 7])), [2, UNKNOWN])


def test_the_sampler_bounds_cross_episode_pairs_and_counts_identical_frames_as_reached():
    frames = frames_of(CROSSING)
    s = GoalSampler(frames, CROSSING_EPISODES, gamma=GAMMA, p_current=0.0, p_future=0.0, p_random=1.0, seed=0,
                    frame_graph=FrameGraph.build(frames, CROSSING_EPISODES), random_goals="component")
    b = s.sample_indices(5000)
    d = s.frame_graph.distance(b.idx, b.value_goal_idx)
    expect = np.where(d >= 0, -(1 - GAMMA ** np.maximum(d, 0)) / (1 - GAMMA), -1 / (1 - GAMMA))
    np.testing.assert_allclose(b.value_bounds, expect, rtol=1e-6)
    cross = (b.idx == 0) & (b.value_goal_idx == 5)  # A's first frame to B's last: only the joined graph knows
    assert cross.any() and np.allclose(b.value_bounds[cross], -(1 - GAMMA ** 2) / (1 - GAMMA))
    same = (b.idx == 1) & (b.value_goal_idx == 4)  # state 2 seen in A and in B: reached, though not the same index
    assert same.any() and np.all(b.rewards[same] == 0) and np.all(b.masks[same] == 0)
    other = b.value_goal_idx != b.idx
    assert np.all(b.rewards[other & (d != 0)] == -1)
    without = GoalSampler(frames, CROSSING_EPISODES, gamma=GAMMA, p_current=0.0, p_future=0.0, p_random=1.0, seed=0)
    b0 = without.sample_indices(5000)  # the episode bound alone: cross pairs get the trivial bound
    pick = (b0.idx == 0) & (b0.value_goal_idx == 5)
    assert pick.any() and np.allclose(b0.value_bounds[pick], -1 / (1 - GAMMA))


def test_without_repeated_frames_the_graph_is_the_episode_bound():
    frames = frames_of(list(range(10)))
    eps = episodes(4, 6)
    kwargs = dict(gamma=GAMMA, p_current=0.2, p_future=0.5, p_random=0.3, future_offset="truncated_geometric")
    a = GoalSampler(frames, eps, seed=3, **kwargs).sample_indices(3000)
    b = GoalSampler(frames, eps, seed=3, frame_graph=FrameGraph.build(frames, eps), **kwargs).sample_indices(3000)
    np.testing.assert_array_equal(a.value_goal_idx, b.value_goal_idx)
    np.testing.assert_allclose(a.value_bounds, b.value_bounds)
    np.testing.assert_array_equal(a.rewards, b.rewards)


def test_component_goals_need_the_graph_and_the_config_says_which_key():
    frames = frames_of(CROSSING)
    with pytest.raises(ValueError, match="frame_graph"):
        GoalSampler(frames, CROSSING_EPISODES, random_goals="component")
    with pytest.raises(UserError, match="data.random_goals=component .* data.frame_graph=true"):
        load_config(None, ["data.random_goals=component"])


def test_a_component_goal_share_sends_the_rest_of_the_random_goals_anywhere():
    frames = frames_of(CROSSING)
    graph = FrameGraph.build(frames, CROSSING_EPISODES)
    kwargs = dict(gamma=GAMMA, p_current=0.0, p_future=0.0, p_random=1.0, frame_graph=graph, random_goals="component")
    from_c = lambda share: GoalSampler(frames, CROSSING_EPISODES, seed=0, component_goal_share=share,  # noqa: E731
                                       **kwargs).sample_indices(8000)
    b = from_c(0.25)
    outside = graph.component_of[graph.state_of[b.value_goal_idx]] != graph.component_of[graph.state_of[b.idx]]
    # a goal drawn anywhere leaves the state's component 3/8 or 5/8 of the time (C has 2 of the 8 frames, A + B 6)
    in_c = graph.component_of[graph.state_of[b.idx]] == graph.component_of[graph.state_of[6]]
    expect = 0.75 * np.where(in_c, 6 / 8, 2 / 8)
    assert outside.mean() == pytest.approx(expect.mean(), abs=0.02)
    b1 = from_c(1.0)  # the whole share: every goal in the component, the draws as without the key
    assert not (graph.component_of[graph.state_of[b1.value_goal_idx]]
                != graph.component_of[graph.state_of[b1.idx]]).any()
    np.testing.assert_array_equal(b1.value_goal_idx, GoalSampler(frames, CROSSING_EPISODES, seed=0, **kwargs)
                                  .sample_indices(8000).value_goal_idx)
    with pytest.raises(ValueError, match="component_goal_share"):
        GoalSampler(frames, CROSSING_EPISODES, component_goal_share=1.5, **kwargs)
    with pytest.raises(UserError, match="data.component_goal_share"):
        load_config(None, ["data.component_goal_share=-0.1"])


@pytest.fixture(scope="module")
def maze_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("graph") / "data"
    collect(CollectConfig(env="vision_mscp/ProcgenMaze-v0", levels=3, episodes=12, max_steps=60,
                          distribution="small"), out, fmt="dataset")
    return open_dataset(out)


def test_on_the_maze_the_graph_joins_each_level_and_never_claims_a_shorter_path_than_the_truth(maze_data):
    cfg = load_config(None, ["data.frame_graph=true", "data.random_goals=component", "agent.discount=0.99",
                             "data.future_offset=truncated_geometric"])
    s = passive_goal_sampler(maze_data.frames, maze_data.episodes, cfg, seed=0)
    level = np.asarray(maze_data.sidecar("level_id"))
    assert s.frame_graph.summary()["components"] == len(np.unique(level))  # frames only, yet one per level
    b = s.sample_indices(20000)
    assert np.all(level[b.value_goal_idx] == level[b.idx])  # component goals stay on the state's level
    d = TrueDistance(maze_data, "small")(b.idx, b.value_goal_idx)
    exact = -(1 - 0.99 ** d) / (1 - 0.99)
    assert np.all(b.value_bounds <= exact + 1e-4)  # sound: a recorded path is never shorter than the shortest
    assert np.mean(np.isclose(b.value_bounds, exact, atol=1e-4)) > 0.9  # and the noisy oracle covers most pairs
    assert np.all((b.rewards == 0) == (d == 0))  # reached exactly when the agent stands on the goal's cell


def test_lossy_copies_of_a_state_merge_within_the_tolerance_and_distinct_states_never_do():
    rng = np.random.default_rng(0)
    base = rng.integers(40, 200, size=(5, 8, 8, 3))  # 5 states, far apart in every pooled pixel
    visits = np.array([0, 1, 2, 3, 2, 1, 4, 0, 3])
    noisy = np.clip(base[visits] + rng.integers(-3, 4, size=(len(visits), 8, 8, 3)), 0, 255).astype(np.uint8)
    eps = episodes(4, 5)
    exact = FrameGraph.build(noisy, eps, tolerance=0)
    assert exact.summary()["states"] == len(visits) and exact.summary()["components"] == 2
    merged = FrameGraph.build(noisy, eps, tolerance=8)
    assert merged.summary()["states"] == 5 and merged.summary()["components"] == 1
    assert len(set(zip(merged.state_of.tolist(), visits.tolist(), strict=True))) == 5  # one id per true state
    near = base[[0, 0]].astype(np.int64)
    near[1, :4, :4] += 40  # one 4x4 block 40 brighter: another state, whatever the tolerance below 40
    near = np.clip(near, 0, 255).astype(np.uint8)
    assert FrameGraph.build(near, episodes(2), tolerance=8).summary()["states"] == 2


def test_too_many_distinct_states_fall_back_to_identical_bytes_only():
    rng = np.random.default_rng(1)
    base = rng.integers(40, 200, size=(5, 8, 8, 3))
    visits = np.array([0, 1, 2, 3, 2, 1, 4, 0, 3])
    noisy = np.clip(base[visits] + rng.integers(-3, 4, size=(len(visits), 8, 8, 3)), 0, 255).astype(np.uint8)
    ids, n = frame_state_ids(noisy, tolerance=8, max_states=4)  # 5 states > 4: no merge by tolerance
    assert n == len(visits) and len(np.unique(ids)) == len(visits)
    ids, n = frame_state_ids(noisy, tolerance=8, max_states=5)
    assert n == 5


def record_graph_targets(monkeypatch) -> list:
    """Wraps the agent's value_loss: the list gets each call's bound_is_target mask (None where none was given)."""
    import vision_mscp.agents.mscp as mscp_module

    targets_given = []
    original_loss = mscp_module.value_loss

    def loss_spy(*args):
        targets_given.append(args[8] if len(args) > 8 else None)
        return original_loss(*args)

    monkeypatch.setattr(mscp_module, "value_loss", loss_spy)
    return targets_given


def test_pretraining_trains_on_the_graphs_bounds_and_goals(maze_data, tmp_path, monkeypatch):
    from test_pretrain import ROOT, TINY

    from vision_mscp.training.pretrain import pretrain

    seen = []
    original = GoalSampler.sample_indices

    def spy(self, *args, **kwargs):
        b = original(self, *args, **kwargs)
        seen.append((self.frame_graph, b))
        return b

    monkeypatch.setattr(GoalSampler, "sample_indices", spy)
    targets_given = record_graph_targets(monkeypatch)
    cfg = load_config(ROOT / "configs/tiny_cpu.yaml", [*TINY, f"data.path={maze_data.root}", "train.steps=3",
                                                        "data.frame_graph=true", "data.random_goals=component",
                                                        "agent.trajectory_value_bound=true",
                                                        "agent.graph_value_target=true"])
    summary = pretrain(cfg, tmp_path / "run", progress=False)
    assert len(targets_given) >= 3 and all(t is not None and t.dtype == torch.bool for t in targets_given)
    np.testing.assert_array_equal(targets_given[-1].cpu().numpy(), seen[-1][1].graph_known)
    assert summary["frame_graph"]["components"] == len(np.unique(np.asarray(maze_data.sidecar("level_id"))))
    graph, batch = seen[-1]
    assert graph is not None and graph.summary()["frames"] == maze_data.num_frames
    level = np.asarray(maze_data.sidecar("level_id"))
    assert np.all(level[batch.value_goal_idx] == level[batch.idx])
    d = graph.distance(batch.idx, batch.value_goal_idx)
    gamma = cfg.agent.discount
    np.testing.assert_allclose(batch.value_bounds[d >= 0], -(1 - gamma ** d[d >= 0]) / (1 - gamma), rtol=1e-5)


def test_the_graph_target_waits_for_its_start_step(maze_data, tmp_path, monkeypatch):
    from test_pretrain import ROOT, TINY

    from vision_mscp.training.pretrain import pretrain

    targets_given = record_graph_targets(monkeypatch)
    cfg = load_config(ROOT / "configs/tiny_cpu.yaml", [*TINY, f"data.path={maze_data.root}", "train.steps=5",
                                                        "data.frame_graph=true", "agent.trajectory_value_bound=true",
                                                        "agent.graph_value_target=true",
                                                        "agent.graph_value_target_start_step=3"])
    pretrain(cfg, tmp_path / "run", progress=False)
    assert len(targets_given) == 5
    assert targets_given[:3] == [None, None, None]  # Eq. 5 with the bound on updates 0, 1 and 2
    assert all(t is not None and t.dtype == torch.bool for t in targets_given[3:])
    with pytest.raises(UserError, match="agent.graph_value_target_start_step must be >= 0"):
        load_config(None, ["agent.graph_value_target_start_step=-1"])


def test_the_graph_target_replaces_an_optimistic_bootstrap_where_the_graph_knows_the_distance():
    from vision_mscp.agents.losses import value_loss

    heads, b = 2, 4
    v = torch.full((heads, b), -1.0, requires_grad=True)
    zeros = torch.zeros(heads, b)  # an optimistic target network: every goal looks one step away
    rewards, masks = torch.full((b,), -1.0), torch.ones(b)
    bounds = torch.tensor([-5.0, -5.0, -0.5, -100.0])
    known = torch.tensor([True, False, True, False])
    loss, _ = value_loss(v, zeros, zeros, rewards, masks, 0.99, 0.7, bounds, known)
    loss.backward()
    # targets: the bound where known (-5 pulls V down, -0.5 up), else max(-1 + 0.99 * 0, bound) = -1 (no gradient)
    assert torch.all(v.grad[:, 0] > 0) and torch.all(v.grad[:, 2] < 0)
    assert torch.all(v.grad[:, [1, 3]] == 0)
    v.grad = None
    loss, _ = value_loss(v, zeros, zeros, rewards, masks, 0.99, 0.7, bounds)  # the bound alone
    loss.backward()
    assert torch.all(v.grad[:, 0] == 0) and torch.all(v.grad[:, 2] < 0)  # a lower bound never pulls V down


def test_the_graph_target_needs_the_graph_and_the_bound():
    with pytest.raises(UserError, match="agent.graph_value_target .* data.frame_graph=true"):
        load_config(None, ["agent.graph_value_target=true", "agent.trajectory_value_bound=true"])
    cfg = load_config(None, ["agent.graph_value_target=true", "agent.trajectory_value_bound=true",
                             "data.frame_graph=true"])
    assert cfg.agent.graph_value_target


def test_the_benchmark_checks_the_graph_against_the_mazes_truth(maze_data):
    from conftest import load_benchmark

    script = load_benchmark("frame_graph")
    graph = FrameGraph.build(maze_data.frames, maze_data.episodes, tolerance=8)
    r = script.check_graph(maze_data, graph, TrueDistance(maze_data, "small"), pairs=3000)
    assert r["impure_states"] == 0 and r["bound_above_truth"] == 0
    assert r["states"] == r["true_states"] and r["components"] == r["levels"]
    assert r["bound_equals_truth"] > 0.9
    broken = FrameGraph.build(maze_data.frames, maze_data.episodes, tolerance=100)  # merges neighbouring cells
    assert script.check_graph(maze_data, broken, TrueDistance(maze_data, "small"), pairs=3000)["impure_states"] > 0
    n = script.noise_and_signal(maze_data, TrueDistance(maze_data, "small"), pairs=500)
    assert n["same_state_max_diff"] == 0.0 and n["other_state_min_diff"] > 8  # lossless frames: no noise
