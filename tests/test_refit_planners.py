"""benchmarks/refit_planners.py: the SCPs train on a run's frozen value and the copy loads as a pretraining run."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from conftest import load_benchmark

from data_tools.collect import CollectConfig, collect
from vision_mscp.config import load_config
from vision_mscp.training.pretrain import load_pretrained, pretrain

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def run(tmp_path_factory, one_torch_thread):
    root = tmp_path_factory.mktemp("refit")
    collect(CollectConfig(env="vision_mscp/ProcgenMaze-v0", levels=2, episodes=4, max_steps=30, frame_size=16,
                          distribution="small"), root / "ds", fmt="dataset", progress=False)
    cfg = load_config(ROOT / "configs/tiny_cpu.yaml", [
        "network.pixel_encoder=impala_small", "network.encoder_proj_dim=32", "network.value_hidden_dims=[32]",
        "network.scp_hidden_dims=[32]", "network.goal_rep_mlp_dims=[32]", "train.batch_size=8", "train.device=cpu",
        f"data.path={root / 'ds'}", "train.steps=4"])
    pretrain(cfg, root / "run", progress=False)
    return root / "run"


def _same(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True))


@pytest.mark.parametrize("keep_own", [False, True])
def test_the_value_stays_and_the_planners_train(run, tmp_path, keep_own, capsys):
    bench = load_benchmark("refit_planners")
    before, _ = load_pretrained(run)
    errors = bench.refit(run, tmp_path / "out", steps=3, keep_own=keep_own, seed=1)
    assert set(errors) == {"slow", "fast"} and all(e >= 0 for e in errors.values())
    assert "step 3: slow latent_mse" in capsys.readouterr().out
    after, _ = load_pretrained(tmp_path / "out")
    assert _same(after.value_net, before.value_net) and _same(after.target_value_net, before.target_value_net)
    assert not _same(after.slow_scp, before.slow_scp) and not _same(after.fast_scp, before.fast_scp)


def test_fresh_planners_start_from_a_new_initialisation_and_continued_ones_from_the_runs(run, tmp_path):
    bench = load_benchmark("refit_planners")
    before, _ = load_pretrained(run)
    fresh, own = tmp_path / "fresh", tmp_path / "own"
    bench.refit(run, fresh, steps=1, keep_own=False, seed=1)
    bench.refit(run, own, steps=1, keep_own=True, seed=1)
    drift = {name: sum(float((a - b).abs().sum()) for a, b in zip(
        load_pretrained(path)[0].slow_scp.state_dict().values(), before.slow_scp.state_dict().values(),
        strict=True)) for name, path in (("fresh", fresh), ("own", own))}
    assert drift["own"] < drift["fresh"]  # one step from the run's planner, against a new draw of every weight


def test_planner_layers_reads_each_layer_and_its_output_spread_is_the_feature_std(run):
    """benchmarks/planner_layers.py: the encoder's output row is what pretraining logs as *_feature_std."""
    layers = load_benchmark("planner_layers")
    figures = layers.layer_figures(run, batch=16)
    agent, cfg = load_pretrained(run)
    from vision_mscp.data import open_dataset
    from vision_mscp.data.sampler import passive_goal_sampler
    from vision_mscp.training.pretrain import training_observations

    ds = open_dataset(cfg.data.path)
    sampler = passive_goal_sampler(training_observations(ds, cfg.data.observations), ds.episodes, cfg, seed=0)
    tb = agent.batch_to_torch(sampler.sample(16, ks=agent.target_offsets))
    t = agent.scp_targets(tb)
    for name in ("slow", "fast"):
        rows = figures[name]
        assert [r["layer"] for r in rows] == ["CNN output", "proj.0 (pre-activation)", "output"]
        _, _, _, _, spread = getattr(agent, f"{name}_scp").awr_loss(
            agent.pair_input(tb.planner_goals, tb.observations), t[f"z_{name}"], t[f"adv_{name}"], 1.0, 100.0)
        assert rows[-1]["spread"] == pytest.approx(float(spread), rel=1e-4)
        assert rows[-1]["across"] == pytest.approx(1.0, abs=0.05)  # a LayerNorm's rows
        assert rows[0]["mean"] >= 0  # after the CNN's ReLU
