"""``--json`` on the commands that report something: one JSON object on stdout, the figures the readable
report gives. On a tiny maze dataset, a 4-step pretraining and a 24-env-step online run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from data_tools.cli import main as data_tools_main
from vision_mscp.cli import main

ROOT = Path(__file__).resolve().parents[1]
MAZE_ID = "vision_mscp/ProcgenMaze-v0"
TINY = [
    "network.pixel_encoder=impala_small", "network.encoder_proj_dim=16", "network.value_hidden_dims=[16]",
    "network.scp_hidden_dims=[16]", "network.goal_rep_mlp_dims=[16]", "network.policy_hidden_dims=[16]",
    "train.batch_size=8", "train.device=cpu", "train.log_every=2", "train.checkpoint_every=4", "train.steps=4",
]
ONLINE = [
    "online.num_envs=2", "online.num_levels=2", "online.distribution_mode=small", "online.max_episode_steps=6",
    "online.env_steps=24", "online.warmup_steps=2", "online.batch_size=6", "online.replay_capacity=100",
    "online.eval_every=0", "online.eval_episodes=2", "online.eval_num_envs=2", "online.log_every=8",
    "online.checkpoint_every=1000", "train.device=cpu", "train.cpu_bf16=false",
]

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # shared cores: see conftest.py


def _sets(items):
    return [x for kv in items for x in ("--set", kv)]


def _json(capsys, code_expected: int, argv: list[str], entry=main) -> dict:
    """Run a command; its stdout must be exactly one JSON object."""
    assert entry(argv) == code_expected
    out = capsys.readouterr().out
    return json.loads(out)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(dataset, pretraining run, online run) made through the commands, with --json."""
    root = tmp_path_factory.mktemp("cli_json")
    ds, pre, onl = root / "ds", root / "pre", root / "online"
    capture = pytest.MonkeyPatch()
    try:
        import io
        import sys

        capture.setattr(sys, "stdout", io.StringIO())
        assert data_tools_main(["collect", "--env", MAZE_ID, "--levels", "2", "--episodes", "4", "--max-steps", "30",
                                "--size", "16", "--distribution", "small", "--format", "dataset", "--out", str(ds),
                                "-q", "--json"]) == 0
        collected = json.loads(sys.stdout.getvalue())
        capture.setattr(sys, "stdout", io.StringIO())
        assert main(["pretrain", "--config", str(ROOT / "configs/tiny_cpu.yaml"), "--dataset", str(ds),
                     "--out", str(pre), "-q", "--json", *_sets(TINY)]) == 0
        pretrained = json.loads(sys.stdout.getvalue())
        capture.setattr(sys, "stdout", io.StringIO())
        assert main(["online", "--config", str(ROOT / "configs/online_procgen_maze_cpu.yaml"), "--pretrained",
                     str(pre), "--out", str(onl), "-q", "--json", *_sets(ONLINE)]) == 0
        online = json.loads(sys.stdout.getvalue())
    finally:
        capture.undo()
    return {"ds": ds, "pre": pre, "online": onl, "collected": collected, "pretrained": pretrained, "onl": online}


def test_collect_pretrain_and_online_print_their_summaries(runs):
    c = runs["collected"]
    assert c["episodes"] == 4 and c["frames"] > 4 and c["format"] == "dataset" and c["out"] == str(runs["ds"])
    p = runs["pretrained"]
    assert p["steps"] == 4 and p["finished"] is True and p["last_metrics"] and p["dataset"] == str(runs["ds"])
    assert p == {**json.loads((runs["pre"] / "summary.json").read_text()), **p}  # what the run wrote, and more
    o = runs["onl"]
    assert o["env_steps"] == 24 and o["finished"] is True and o["method"] == "mscp"
    assert set(o["final_eval"]) == {"train", "test"} and "last_metrics" in o


def test_pretrain_json_of_a_finished_run(runs, capsys):
    again = _json(capsys, 0, ["pretrain", "--out", str(runs["pre"]), "--resume", "-q", "--json"])
    assert again["already_finished"] is True and again["steps"] == 4


def test_data_tools_check_json(runs, capsys):
    report = _json(capsys, 0, ["check", str(runs["ds"]), "--json"], data_tools_main)
    assert report == {"dir": str(runs["ds"]), "ok": True, "problems": []}


def test_data_tools_check_json_of_a_corrupt_dataset(runs, tmp_path, capsys):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(runs["ds"], bad)
    with open(bad / "episodes.npy", "ab") as f:
        f.write(b"x")
    report = _json(capsys, 1, ["check", str(bad), "--json"], data_tools_main)
    assert report["ok"] is False and report["problems"] and all(isinstance(p, str) for p in report["problems"])


def test_value_map_json(runs, tmp_path, capsys):
    png = tmp_path / "vm.png"
    argv = ["value-map", "--run", str(runs["pre"]), "--env", MAZE_ID, "--level", "1", "--png", str(png)]
    report = _json(capsys, 0, [*argv, "--json"])
    assert report["png"] == str(png) and png.is_file() and report["run"] == str(runs["pre"])
    assert -1 <= report["spearman"] <= 1 and -1 <= report["spearman_wall_blind"] <= 1
    assert main(argv) == 0
    assert f"Spearman(V, -true distance) = {report['spearman']:.3f}" in capsys.readouterr().out


def test_viz_json(runs, tmp_path, capsys):
    png = tmp_path / "v.png"
    report = _json(capsys, 0, ["viz", "--run", str(runs["online"]), "--env", MAZE_ID, "--level", "1",
                               "--max-steps", "2", "--png", str(png), "--json"])
    assert report["wrote"] == {"png": str(png)} and png.is_file()
    assert 1 <= report["states"] <= 3 and report["stop_reason"] and report["mode"]
    assert report["true_distance_start"] >= 0 and report["true_distance_end"] >= 0


def test_viz_dataset_json(runs, tmp_path, capsys):
    out = tmp_path / "d.rrd"
    report = _json(capsys, 0, ["viz-dataset", str(runs["ds"]), "--out", str(out), "--episodes", "0-1", "--json"])
    assert report["wrote"] == {"rrd": str(out)} and out.is_file()
    assert report["episodes"] == 2 and report["frames"] > 2
    assert Path(report["dataset"]).resolve() == runs["ds"].resolve()


def test_experiment_dry_run_and_report_only_json(tmp_path, capsys):
    import yaml

    path = tmp_path / "exp.yaml"
    path.write_text(yaml.safe_dump({
        "name": "tiny", "dataset": {"collect": ["--env", MAZE_ID, "--levels", "2"]},
        "pretrain": {"config": str(ROOT / "configs/tiny_cpu.yaml"), "set": []},
        "online": {"config": str(ROOT / "configs/online_procgen_maze_cpu.yaml"), "set": []},
        "methods": ["mscp", "online_only"]}, sort_keys=False))
    out = tmp_path / "out"
    plan = _json(capsys, 0, ["experiment", str(path), "--seeds", "1", "--out", str(out), "--dry-run", "--json"])
    assert plan["experiment"] == "tiny" and plan["seeds"] == [0]
    jobs = {j["name"]: j for j in plan["jobs"]}
    assert jobs["online/mscp/seed_0"]["deps"] == ["pretrain/seed_0"] and jobs["online/mscp/seed_0"]["status"] == "absent"
    assert jobs["online/mscp/seed_0"]["action"] == "new" and "--set online.method=mscp" in jobs["online/mscp/seed_0"]["command"]
    assert not out.exists()
    assert main(["experiment", str(path), "--seeds", "1", "--out", str(out), "--dry-run"]) == 0
    text = capsys.readouterr().out
    for j in plan["jobs"]:  # the readable plan says the same
        assert f"{j['name']} [{j['action']}]" in text and j["command"] in text

    from vision_mscp.experiments import prepare_manifest

    out.mkdir()
    prepare_manifest(out, [])
    report = _json(capsys, 0, ["experiment", str(path), "--out", str(out), "--report-only", "--json"])
    assert report["experiment"] == "tiny" and [Path(p).name for p in report["wrote"]] == [
        "results.md", "results.csv", "curves.png"]
    assert all(Path(p).is_file() for p in report["wrote"])
