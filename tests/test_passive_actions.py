"""online.passive_actions=inverse_dynamics: passive rows, their actions inferred online, join Eq. 12's loss."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY_MAZE_ONLINE, load_benchmark, tiny_maze_pretraining

import vision_mscp.agents.online as online_module
from vision_mscp.agents.mscp import MSCPAgent
from vision_mscp.agents.presets import method_spec
from vision_mscp.config import config_from_dict
from vision_mscp.errors import UserError
from vision_mscp.training.online import build_online_config, build_online_run, load_online, online

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _agent(kind: str = "continuous", lr: float = 3e-4, **online_over) -> online_module.OnlineMSCP:
    cfg = config_from_dict({"network": {"goal_rep_mlp_dims": [16], "value_hidden_dims": [16], "encoder_proj_dim": 32,
                                        "scp_hidden_dims": [16], "policy_hidden_dims": [32]},
                            "agent": {"slow_horizon": 3, "fast_coef": 3.0, "lr": lr},
                            "online": {"method": "mscp", "policy_encoder": "value", "update": "latent",
                                       "passive_actions": "inverse_dynamics", "fast_value_warm_start": False,
                                       **online_over}})
    base = MSCPAgent((4,), cfg.network, cfg.agent, seed=0)
    return online_module.OnlineMSCP(base, online_module.ActionSpec(kind, 2 if kind == "continuous" else 5),
                                    method_spec("mscp"), cfg.online, seed=1)


def _rows(agent, seed: int) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    frames = np.cumsum(rng.normal(size=(13, 4)), axis=0).astype(np.float32)
    rows = {k: torch.as_tensor(v) for k, v in agent.episode_latents(frames).items()}
    rows["actions"] = torch.as_tensor(rng.uniform(-0.9, 0.9, size=(12, 2)), dtype=torch.float32)
    return rows


def test_passive_rows_join_v_f_and_eq12_as_a_mean_over_both_sets_of_rows():
    agent = _agent()
    online_rows, passive = _rows(agent, 0), _rows(agent, 1)
    both, _ = agent.latent_losses(online_rows, passive)
    alone, _ = agent.latent_losses(online_rows)
    labelled, _ = agent.latent_losses(passive)
    for name in ("policy_loss", "fast_value_loss"):  # equal row counts: the mean of the two means
        torch.testing.assert_close(both[name], (alone[name] + labelled[name]) / 2)
    other = {**passive, "actions": torch.full_like(passive["actions"], 0.95)}  # the passive actions are the ones used
    assert not torch.allclose(agent.latent_losses(online_rows, other)[0]["policy_loss"], both["policy_loss"])


def _moves(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States and next states where action a < 4 adds 1 to entry a and action 4 stays."""
    s = rng.normal(size=(n, 4)).astype(np.float32)
    a = rng.integers(0, 5, size=n)
    s1 = s + np.eye(5, 4, dtype=np.float32)[a]
    return s, s1, a


def test_the_inverse_dynamics_model_learns_which_action_made_a_transition_and_leaves_the_rest_alone():
    agent = _agent("discrete", lr=3e-3)
    rng = np.random.default_rng(0)
    frozen = {k: v.clone() for k, v in agent.base.state_dict().items()}
    policy = [p.detach().clone() for p in agent.policy_head.parameters()]
    s, s1, a = _moves(rng, 500)
    before = float(np.mean(agent.label_actions(s, s1) == a))
    for _ in range(300):
        s, s1, a = _moves(rng, 64)
        out = agent.inverse_dynamics_update(s, s1, a)
    s, s1, a = _moves(rng, 500)
    after = float(np.mean(agent.label_actions(s, s1) == a))
    assert before < 0.5 and after > 0.9 and out["inverse_dynamics_loss"] < 0.5
    assert all(torch.equal(v, agent.base.state_dict()[k]) for k, v in frozen.items())
    assert all(torch.equal(p, q) for p, q in zip(policy, agent.policy_head.parameters(), strict=True))


def test_passive_actions_are_refused_off_the_latent_update_naming_the_key():
    with pytest.raises(UserError, match="online.passive_actions=inverse_dynamics .* online.update=latent"):
        config_from_dict({}, ["online.update=full", "online.passive_actions=inverse_dynamics"])
    with pytest.raises(UserError, match="online.passive_goals must be >= 0"):
        config_from_dict({}, ["online.passive_goals=-1"])
    with pytest.raises(UserError, match="online.inverse_dynamics_capacity .* one whole episode"):
        config_from_dict({}, ["online.update=latent", "online.passive_actions=inverse_dynamics",
                              "online.policy_encoder=value", "online.inverse_dynamics_capacity=10"])


MAZE_ONLINE = [*TINY_MAZE_ONLINE, "online.passive_actions=inverse_dynamics", "online.passive_goals=3"]


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    return tiny_maze_pretraining(tmp_path_factory.mktemp("passive"), frame_size=32)


def test_every_passive_transition_is_cached_with_its_goals(pretrained, tmp_path):
    from vision_mscp.data import open_dataset

    cfg = build_online_config(ROOT / "configs/online_procgen_maze_cpu.yaml", pretrained, MAZE_ONLINE)
    run = build_online_run(cfg, tmp_path / "run", pretrained)
    episodes = open_dataset(cfg.data.path).episodes
    frames = run.passive.frames
    t = np.concatenate([np.arange(a, b - 1) for a, b in zip(episodes.starts, episodes.stops, strict=True)])
    moves = t[np.abs(frames[t + 1].astype(int) - frames[t].astype(int)).reshape(len(t), -1).max(axis=1) > 8]
    assert 0 < len(moves) < len(t)  # the collector's noisy oracle bumps into walls now and then
    np.testing.assert_array_equal(run.passive.starts, moves)  # the still transitions show no action: left out
    assert run.passive.rows.num_transitions == 3 * len(moves) == len(run.passive.row_transition)


def test_a_run_labels_the_passive_rows_with_q_and_resumes_to_the_uninterrupted_one(pretrained, tmp_path):
    cfg = build_online_config(ROOT / "configs/online_procgen_maze_cpu.yaml", pretrained,
                              [*MAZE_ONLINE, "online.passive_relabel_every=2"])
    summary = online(cfg, tmp_path / "a", pretrained=pretrained, progress=False)
    assert summary["finished"] and summary["grad_steps"] > 0
    online(cfg, tmp_path / "b", pretrained=pretrained, progress=False, stop_after=10)  # past the checkpoint at 16
    online(cfg, tmp_path / "b", pretrained=pretrained, resume=True, progress=False)
    a, _ = load_online(tmp_path / "a")
    b, _ = load_online(tmp_path / "b")
    assert all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())
    from vision_mscp.training.checkpoint import load_checkpoint

    ckpt = load_checkpoint(max((tmp_path / "a/checkpoints").glob("step_*.pt")))
    assert ckpt["loop"]["passive_labelled_at"] > 0 and len(ckpt["passive_labels"]) > 0  # labelled, and saved
    fresh = build_online_run(cfg, tmp_path / "c", pretrained)
    assert any(not torch.equal(v, fresh.agent.inverse_dynamics.state_dict()[k])
               for k, v in a.inverse_dynamics.state_dict().items())
    import csv

    with open(tmp_path / "a/metrics.csv") as f:
        rows = list(csv.DictReader(f))
    q_losses = [float(r["inverse_dynamics_loss"]) for r in rows if r.get("inverse_dynamics_loss")]
    assert q_losses and all(np.isfinite(q_losses))
    probe = load_benchmark("policy_moves")  # the docs' probe of pi_l's moves and q's labels runs on such a run
    shares = probe.subgoal_moves(a, cfg, 1)
    assert shares["pairs"] > 0 and abs(shares["closer"] + shares["wall"] + shares["away"] - 1) < 1e-9
    named = probe.labelled_moves(a, cfg, cfg.data.path)
    assert named["moves"] > 0 and 0.0 <= named["named"] <= 1.0


def test_passive_actions_without_a_dataset_say_which_key_to_set(pretrained, tmp_path):
    cfg = build_online_config(ROOT / "configs/online_procgen_maze_cpu.yaml", pretrained,
                              [*MAZE_ONLINE, "data.path="])
    with pytest.raises(UserError, match="data.path=DIR"):
        build_online_run(cfg, tmp_path / "run", pretrained)


def test_the_motion_cnn_sees_the_same_move_alike_wherever_it_happens():
    from vision_mscp.nets.encoders import MotionCNN

    torch.manual_seed(0)
    cnn = MotionCNN(3)

    def pair(row: int, col: int, step: tuple[int, int]) -> torch.Tensor:
        """s_{t+1} - s_t of a 3x3 blob that moves by ``step`` from (row, col)."""
        s, s1 = torch.zeros(1, 3, 32, 32), torch.zeros(1, 3, 32, 32)
        s[0, :, row : row + 3, col : col + 3] = 1.0
        s1[0, :, row + step[0] : row + step[0] + 3, col + step[1] : col + step[1] + 3] = 1.0
        return s1 - s

    with torch.no_grad():
        here, there = cnn(pair(8, 8, (0, 3))), cnn(pair(16, 20, (0, 3)))  # shifted by multiples of the stride, 4
        other = cnn(pair(8, 8, (3, 0)))
    torch.testing.assert_close(here, there)
    assert not torch.allclose(here, other)


def test_passive_rows_feed_a_policy_with_its_own_state_encoder():
    """State mazes give pi_l its own encoder over the whole state: the passive rows carry s_t for it."""
    agent = _agent(policy_encoder="own")
    online_rows, passive = _rows(agent, 0), _rows(agent, 1)
    assert "observations" in passive
    both, _ = agent.latent_losses(online_rows, passive)
    alone, _ = agent.latent_losses(online_rows)
    labelled, _ = agent.latent_losses(passive)
    torch.testing.assert_close(both["policy_loss"], (alone["policy_loss"] + labelled["policy_loss"]) / 2)
    s, s1, _ = _moves(np.random.default_rng(0), 8)
    assert agent.label_actions(s, s1).shape == (8, 2)  # continuous actions: q's mode, in [-1, 1]
