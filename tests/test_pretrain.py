"""The pretraining loop: resume after an interruption (and after a kill), run-directory rules, DDP."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from data_tools.collect import CollectConfig, collect
from vision_mscp.config import load_config
from vision_mscp.data import open_dataset
from vision_mscp.envs.maze_layouts import maze_layout
from vision_mscp.errors import UserError
from vision_mscp.training.checkpoint import latest_checkpoint, list_checkpoints, load_checkpoint
from vision_mscp.training.eval_pretrain import evaluate_state_maze
from vision_mscp.training.pretrain import load_pretrained, pretrain

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "network.pixel_encoder=impala_small", "network.encoder_proj_dim=32", "network.value_hidden_dims=[32]",
    "network.scp_hidden_dims=[32]", "network.goal_rep_mlp_dims=[32]", "train.batch_size=8", "train.device=cpu",
    "train.log_every=2", "train.checkpoint_every=4",
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("pretrain") / "ds"
    collect(CollectConfig(env="vision_mscp/ProcgenMaze-v0", levels=2, episodes=4, max_steps=30, frame_size=16,
                          distribution="small"), out, fmt="dataset", progress=False)
    return out


def tiny_cfg(dataset, *extra):
    return load_config(ROOT / "configs/tiny_cpu.yaml", [*TINY, f"data.path={dataset}", *extra])


def params(run_dir):
    return load_checkpoint(latest_checkpoint(run_dir))["agent"]


def assert_same_state(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)


def test_resume_reaches_the_uninterrupted_state(dataset, tmp_path):
    pretrain(tiny_cfg(dataset, "train.steps=12"), tmp_path / "full", progress=False)
    # interrupted after step 6: the last checkpoint is at step 4, steps 5-6 are lost and redone
    s = pretrain(tiny_cfg(dataset, "train.steps=12"), tmp_path / "cut", progress=False, stop_after=6)
    assert not s["finished"] and [st for st, _ in list_checkpoints(tmp_path / "cut")] == [4]
    s = pretrain(tiny_cfg(dataset, "train.steps=12"), tmp_path / "cut", resume=True, progress=False)
    assert s["finished"] and s["steps"] == 12
    assert_same_state(params(tmp_path / "full"), params(tmp_path / "cut"))
    # the metrics log equals the uninterrupted one, row for row (timings aside)
    full = (tmp_path / "full" / "metrics.csv").read_text().splitlines()
    cut = (tmp_path / "cut" / "metrics.csv").read_text().splitlines()
    assert [r.split(",")[:4] for r in full] == [r.split(",")[:4] for r in cut]
    agent, cfg = load_pretrained(tmp_path / "cut")
    assert cfg.train.steps == 12 and agent.obs_shape == (16, 16, 3)


def pretrain_whole_and_interrupted(dataset, tmp_path, extra: tuple[str, ...], stop_after: int) -> None:
    """RUN "full" in one go; RUN "cut" stopped after ``stop_after`` steps, then resumed to the end."""
    pretrain(tiny_cfg(dataset, *extra), tmp_path / "full", progress=False)
    pretrain(tiny_cfg(dataset, *extra), tmp_path / "cut", progress=False, stop_after=stop_after)
    pretrain(tiny_cfg(dataset, *extra), tmp_path / "cut", resume=True, progress=False)


def test_resume_with_sparse_scp_updates_keeps_the_schedule_and_the_log(dataset, tmp_path):
    pretrain_whole_and_interrupted(dataset, tmp_path, ("train.steps=10", "agent.scp_update_every=3"), stop_after=5)
    assert_same_state(params(tmp_path / "full"), params(tmp_path / "cut"))
    def rows(run):  # every figure but the timings
        with open(tmp_path / run / "metrics.csv") as f:
            return [{k: v for k, v in r.items() if not k.endswith("_per_s")} for r in csv.DictReader(f)]

    full = rows("full")
    assert full == rows("cut") and len(full) == 5
    # rows of steps 1-2, 3-4, 5-6, 7-8, 9-10: the SCPs trained at updates 0, 3, 6 and 9, none in steps 5-6
    assert [r["slow_scp_loss"] != "" for r in full] == [True, True, False, True, True]
    assert all(r["value_loss"] != "" for r in full)


def test_killed_process_resumes_and_loses_nothing(dataset, tmp_path):
    cmd = [sys.executable, "-m", "vision_mscp", "pretrain", "--config", str(ROOT / "configs/tiny_cpu.yaml"),
           "--dataset", str(dataset), "--out", str(tmp_path / "run"), "-q"]
    sets = [x for kv in [*TINY, "train.steps=24"] for x in ("--set", kv)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd + sets, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and not any(st >= 8 for st, _ in list_checkpoints(tmp_path / "run")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = [st for st, _ in list_checkpoints(tmp_path / "run")]
    assert done and max(done) < 24, "the process should have been killed mid-run"
    rc = subprocess.run(cmd + sets + ["--resume"], env=env, capture_output=True, text=True)
    assert rc.returncode == 0, rc.stderr
    # the reference runs uninterrupted in the same kind of process (same thread count, same float order)
    ref_cmd = [c if c != str(tmp_path / "run") else str(tmp_path / "ref") for c in cmd]
    assert subprocess.run(ref_cmd + sets, env=env, capture_output=True).returncode == 0
    assert_same_state(params(tmp_path / "ref"), params(tmp_path / "run"))


def test_run_directory_rules(dataset, tmp_path):
    pretrain(tiny_cfg(dataset, "train.steps=2"), tmp_path / "run", progress=False)
    with pytest.raises(UserError, match="already holds a run"):
        pretrain(tiny_cfg(dataset, "train.steps=2"), tmp_path / "run", progress=False)
    with pytest.raises(UserError, match="different settings.*agent.lr"):
        pretrain(tiny_cfg(dataset, "train.steps=4", "agent.lr=0.5"), tmp_path / "run", resume=True, progress=False)
    with pytest.raises(UserError, match="nothing to resume"):
        pretrain(tiny_cfg(dataset, "train.steps=2"), tmp_path / "new", resume=True, progress=False)
    # train.steps may grow on resume, and train.threads change
    s = pretrain(tiny_cfg(dataset, "train.steps=4", "train.threads=1"), tmp_path / "run", resume=True, progress=False)
    assert s["steps"] == 4


def test_cli_errors_are_one_line(dataset, tmp_path, capsys):
    from vision_mscp.cli import main

    assert main(["pretrain", "--config", str(ROOT / "configs/tiny_cpu.yaml"), "--dataset", str(tmp_path / "nope"),
                 "--out", str(tmp_path / "r")]) == 1
    assert "no such dataset" in capsys.readouterr().err
    assert main(["pretrain", "--config", str(ROOT / "configs/tiny_cpu.yaml"), "--dataset", str(dataset),
                 "--out", str(tmp_path / "r"), "--set", "agent.bogus=1"]) == 1
    assert "agent.bogus" in capsys.readouterr().err


def test_ddp_two_cpu_processes_keep_replicas_equal(dataset, tmp_path):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "vision_mscp", "pretrain", "--config", str(ROOT / "configs/tiny_cpu.yaml"), "--dataset", str(dataset),
           "--out", str(tmp_path / "ddp"), "-q"]
    sets = [x for kv in [*TINY, "train.steps=4"] for x in ("--set", kv)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    rc = subprocess.run(cmd + sets, env=env, capture_output=True, text=True, timeout=300)
    assert rc.returncode == 0, rc.stderr[-3000:]
    summary = json.loads((tmp_path / "ddp" / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["replica_max_abs_diff"] == 0.0
    # the ranks saw different batches and averaged gradients, so DDP differs from one process alone
    pretrain(tiny_cfg(dataset, "train.steps=4"), tmp_path / "single", progress=False)
    a, b = params(tmp_path / "ddp"), params(tmp_path / "single")
    assert any(not torch.allclose(a[k], b[k]) for k in a if a[k].is_floating_point())


def test_state_observations_from_the_sidecar(tmp_path):
    collect(CollectConfig(env="vision_mscp/PointMaze-UMaze-v0", episodes=3, max_steps=40), tmp_path / "pm",
            fmt="dataset", progress=False)
    cfg = load_config(ROOT / "configs/pointmaze_state.yaml",
                      [f"data.path={tmp_path / 'pm'}", "train.steps=30", "train.batch_size=16", "train.log_every=10",
                       "network.goal_rep_mlp_dims=[32]", "network.value_hidden_dims=[32]",
                       "network.scp_hidden_dims=[32]", "agent.slow_horizon=5", "agent.lr=1e-3",
                       "agent.value_init=0"])  # from -100 the loss needs more than 30 steps to fall
    s = pretrain(cfg, tmp_path / "run", progress=False)
    assert s["finished"]
    agent, _ = load_pretrained(tmp_path / "run")
    assert agent.obs_shape == (4,) and not agent.pixels
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()
    first, last = (float(r.split(",")[1]) for r in (rows[1], rows[-1]))
    assert last < first  # the value loss falls
    from vision_mscp.cli import main

    assert main(["eval-pretrain", "--run", str(tmp_path / "run"), "--env", "vision_mscp/PointMaze-UMaze-v0",
                 "--pairs", "300", "--episodes", "5"]) == 0
    report = json.loads((tmp_path / "run" / "eval_pretrain.json").read_text())
    assert report["pairs"] > 250
    assert report["exact_greedy_success"] == 1.0 and 0.0 <= report["value_greedy_success"] <= 1.0
    assert len(report["value_greedy_task_success"]) == 5 and report["ceiling_protocol"]["episodes"] == 5
    assert report["euclidean_spearman_geodesic"] > 0.5  # the UMaze geodesic is mostly Euclidean-ordered
    # the command scored the run's agent on the dataset's states: the same figure, computed here
    ds = open_dataset(tmp_path / "pm")
    states = np.asarray(ds.sidecar("state"))
    direct = evaluate_state_maze(agent, ds, states, "umaze", pairs=300, seed=0)
    assert report["value_spearman_geodesic"] == pytest.approx(direct["value_spearman_geodesic"], abs=1e-9)
    # and the score is the value's: minus the geodesic distance scores 1, minus the Euclidean distance the baseline
    maze = maze_layout("umaze")

    def oracle(kind):
        def value(s, g):
            s, g = np.asarray(s), np.asarray(g)
            if kind == "euclidean":
                return torch.as_tensor(-np.linalg.norm(s[:, :2] - g[:, :2], axis=1))
            return torch.as_tensor([-maze.bfs_distances(maze.xy_to_cell(b[:2]))[maze.xy_to_cell(a[:2])] * maze.unit
                                    for a, b in zip(s, g, strict=True)])
        return SimpleNamespace(value=value)

    assert evaluate_state_maze(oracle("geodesic"), ds, states, "umaze", pairs=300)["value_spearman_geodesic"] == 1.0
    euclid = evaluate_state_maze(oracle("euclidean"), ds, states, "umaze", pairs=300)
    assert euclid["value_spearman_geodesic"] == pytest.approx(euclid["euclidean_spearman_geodesic"])
    assert euclid["value_spearman_geodesic"] < 0.999  # the walls make the two differ
    with pytest.raises(UserError, match="no sidecar 'qpos'"):
        pretrain(load_config(ROOT / "configs/pointmaze_state.yaml", [f"data.path={tmp_path / 'pm'}",
                                                                     "data.observations=qpos"]),
                 tmp_path / "bad", progress=False)


def test_sigterm_writes_a_checkpoint_where_it_stops(dataset, tmp_path):
    """SIGTERM mid-run: exit 143 and a checkpoint at the step reached, equal to a run of that many steps."""
    cmd = [sys.executable, "-m", "vision_mscp", "pretrain", "--config", str(ROOT / "configs/tiny_cpu.yaml"),
           "--dataset", str(dataset), "-q"]
    sets = [x for kv in [*TINY[:-1], "train.checkpoint_every=100000"] for x in ("--set", kv)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = tmp_path / "run"
    proc = subprocess.Popen([*cmd, "--out", str(run), *sets, "--set", "train.steps=100000"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    metrics = run / "metrics.csv"
    while time.time() < deadline and not (metrics.exists() and len(metrics.read_text().splitlines()) >= 4):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "--resume" in err.splitlines()[-1]
    done = [st for st, _ in list_checkpoints(run)]
    assert len(done) == 1 and 6 <= done[0] < 100000  # no scheduled checkpoint: this one is the stop's
    assert json.loads(out.splitlines()[-1])["steps"] == done[0]
    # the stopped state is exactly that of a run of done[0] steps
    ref = tmp_path / "ref"
    assert subprocess.run([*cmd, "--out", str(ref), *sets, "--set", f"train.steps={done[0]}"], env=env,
                          capture_output=True).returncode == 0
    assert_same_state(params(ref), params(run))
    # and it resumes
    rc = subprocess.run([*cmd, "--out", str(run), *sets, "--set", f"train.steps={done[0] + 2}", "--resume"],
                        env=env, capture_output=True, text=True)
    assert rc.returncode == 0, rc.stderr
    assert [st for st, _ in list_checkpoints(run)][-1] == done[0] + 2


def _digests(run_dir: Path) -> dict[str, str]:
    import hashlib

    return {str(p.relative_to(run_dir)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(run_dir.rglob("*")) if p.is_file()}


def test_resume_of_a_finished_run_says_so_and_keeps_its_summary(dataset, tmp_path, capsys):
    from vision_mscp.cli import main

    run = tmp_path / "run"
    pretrain(tiny_cfg(dataset, "train.steps=4"), run, progress=False)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["last_metrics"]
    before = _digests(run)
    capsys.readouterr()
    assert main(["pretrain", "--out", str(run), "--resume", "-q"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and "already finished at step 4; nothing to do" in out[0], out
    assert _digests(run) == before  # summary.json, model.pt, checkpoints and logs untouched
    # killed after the final checkpoint but before model.pt and summary.json: resume completes them
    (run / "summary.json").unlink()
    (run / "model.pt").unlink()
    s = pretrain(tiny_cfg(dataset, "train.steps=4"), run, resume=True, progress=False)
    assert s["finished"] and s["last_metrics"] == summary["last_metrics"]
    assert json.loads((run / "summary.json").read_text())["last_metrics"] == summary["last_metrics"]


def test_a_corrupt_dataset_is_refused_before_the_run_and_no_verify_skips_the_sha256(dataset, tmp_path, capsys):
    import os
    import shutil

    from vision_mscp.cli import main

    copy = Path(shutil.copytree(dataset, tmp_path / "ds"))
    frames = copy / "frames.npy"
    raw = bytearray(frames.read_bytes())
    raw[-7] ^= 0x10  # one flipped bit in a pixel
    frames.write_bytes(bytes(raw))
    st = frames.stat()
    os.utime(frames, ns=(st.st_atime_ns, st.st_mtime_ns - 3600 * 10**9))
    args = ["pretrain", "--config", str(ROOT / "configs/tiny_cpu.yaml"), "--dataset", str(copy), "-q",
            *[x for kv in [*TINY, "train.steps=1"] for x in ("--set", kv)]]
    assert main([*args, "--out", str(tmp_path / "r1")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "frames.npy: sha256 differs" in err[0], err
    assert not (tmp_path / "r1").exists()
    assert main([*args, "--out", str(tmp_path / "r2"), "--no-verify"]) == 0
    assert json.loads((tmp_path / "r2" / "summary.json").read_text())["finished"]


@pytest.mark.parametrize("option, stop_after", [("data.augment=d4", 5), ("agent.lr_warmup_steps=6", 3)])
def test_an_optional_setting_is_wired_in_and_resumes_exactly(dataset, tmp_path, option, stop_after):
    # stopped mid-ramp for the warm-up: the rate of a resumed step must come from the restored update count
    pretrain_whole_and_interrupted(dataset, tmp_path, ("train.steps=8", option), stop_after=stop_after)
    assert_same_state(params(tmp_path / "full"), params(tmp_path / "cut"))
    pretrain(tiny_cfg(dataset, "train.steps=8"), tmp_path / "plain", progress=False)
    changed, plain = params(tmp_path / "full"), params(tmp_path / "plain")
    assert any(not torch.equal(changed[k], plain[k]) for k in plain), f"{option} changed nothing"


def test_d4_pretraining_on_frames_that_are_not_square_is_a_user_error(tmp_path):
    from vision_mscp.data import write_dataset
    ds = write_dataset(tmp_path / "wide", [np.zeros((6, 16, 20, 3), np.uint8)])
    with pytest.raises(UserError, match=r"data\.augment=d4 turns square frames, and these are 16x20"):
        pretrain(tiny_cfg(ds.root, "train.steps=2", "data.augment=d4"), tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


def test_a_crop_that_hides_changing_pixels_is_warned_of_and_one_that_keeps_them_is_not(dataset, tmp_path, capsys):
    # the 16 px small mazes change only in their central 9 tiles (pixels 4..12): a 10 px crop keeps them, a 6 px one
    # cuts into the maze, as the 64 px recipe's crop would on frames collected at another size
    pretrain(tiny_cfg(dataset, "train.steps=1", "network.frame_crop=10"), tmp_path / "kept", progress=False)
    assert "warning" not in capsys.readouterr().err
    pretrain(tiny_cfg(dataset, "train.steps=1", "network.frame_crop=6"), tmp_path / "cut", progress=False)
    err = capsys.readouterr().err
    assert f"network.frame_crop=6 hides pixels that change in {dataset.resolve()}" in err
    share = re.search(r"\((\d+)% of the frames checked differ from the first outside the central 6x6\)", err)
    assert share is not None and int(share.group(1)) >= 50, err  # at least every frame of the other level


@pytest.mark.parametrize("flat, other, rate_key", [("slow", "fast", "agent.scp_lr"),
                                                     ("fast", "slow", "agent.fast_scp_lr")])
def test_a_planner_whose_encoder_stopped_depending_on_its_input_is_warned_of_once(dataset, tmp_path, monkeypatch,
                                                                                   capsys, flat, other, rate_key):
    import vision_mscp.agents.mscp as mscp_module

    class Flat(torch.nn.Module):  # wraps an encoder: the same features for every input
        def __init__(self, enc):
            super().__init__()
            self.enc, self.out_dim = enc, enc.out_dim

        def forward(self, x):
            f = self.enc(x)
            return f.mean(dim=0, keepdim=True).expand_as(f)

    build = mscp_module.MSCPAgent._build_planner
    calls = []

    def flat_slow(self):
        planner = build(self)
        calls.append(1)
        if len(calls) % 2 == (1 if flat == "slow" else 0):  # each agent builds the slow SCP first, then the fast one
            planner.encoder = Flat(planner.encoder)
        return planner

    monkeypatch.setattr(mscp_module.MSCPAgent, "_build_planner", flat_slow)
    pretrain(tiny_cfg(dataset, "train.steps=6"), tmp_path / "run", progress=False)
    err = capsys.readouterr().err
    assert err.count("SCP's encoder gives every (g, s) nearly the same features") == 1
    assert f"warning: step 2: the {flat} SCP's encoder" in err and f"the {other} SCP" not in err
    assert err.rstrip().endswith(f"or a lower {rate_key}")  # the rate of the planner that collapsed
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert all(float(r[f"{flat}_feature_std"]) < 1e-6 < float(r[f"{other}_feature_std"]) for r in rows)
