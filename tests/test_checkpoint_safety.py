"""Checkpoints and model files hold tensors and plain data only: a file with a pickled object is refused
without running it, a broken file gets one line, and the maze env and RNG states round-trip exactly."""

from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode

from data_tools.collect import CollectConfig, collect
from vision_mscp.cli import main
from vision_mscp.config import load_config
from vision_mscp.envs.procgen_vector import ProcgenMazeVectorEnv
from vision_mscp.errors import UserError
from vision_mscp.training.checkpoint import (
    latest_checkpoint,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from vision_mscp.training.online import build_online_config, online
from vision_mscp.training.pretrain import pretrain

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "network.pixel_encoder=impala_small", "network.encoder_proj_dim=16", "network.value_hidden_dims=[16]",
    "network.scp_hidden_dims=[16]", "network.goal_rep_mlp_dims=[16]", "network.policy_hidden_dims=[16]",
    "train.batch_size=8", "train.device=cpu", "train.log_every=2", "train.checkpoint_every=2",
]
ONLINE = [
    "online.num_envs=2", "online.num_levels=2", "online.distribution_mode=small", "online.max_episode_steps=6",
    "online.env_steps=24", "online.warmup_steps=2", "online.batch_size=6", "online.replay_capacity=100",
    "online.eval_every=0", "online.eval_episodes=2", "online.log_every=8", "online.checkpoint_every=4",
    "train.device=cpu", "train.cpu_bf16=false",
]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


class Payload:
    """Pickles as a call of exec that writes a marker file: what a hostile model.pt would carry."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return exec, (f"open({str(self.marker)!r}, 'w').write('the payload ran')",)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A tiny dataset, a finished 4-step pretraining run and an online run stopped with a checkpoint."""
    root = tmp_path_factory.mktemp("safety")
    ds = root / "ds"
    collect(CollectConfig(env="vision_mscp/ProcgenMaze-v0", levels=2, episodes=4, max_steps=30, frame_size=16,
                          distribution="small"), ds, fmt="dataset", progress=False)
    pre = root / "pre"
    pretrain(load_config(ROOT / "configs/tiny_cpu.yaml", [*TINY, f"data.path={ds}", "train.steps=4"]), pre,
             progress=False)
    on = root / "online"
    cfg = build_online_config(ROOT / "configs/online_procgen_maze_cpu.yaml", pre, ONLINE)
    s = online(cfg, on, pretrained=pre, progress=False, stop_after=3)
    assert not s["finished"] and latest_checkpoint(on) is not None
    return ds, pre, on


def _copy_run(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


# ----------------------------------------------------------------------------- what is saved


def test_checkpoints_and_models_hold_only_tensors_and_plain_data(runs):
    ds, pre, on = runs
    files = [pre / "model.pt", latest_checkpoint(pre), latest_checkpoint(on)]
    for f in files:
        assert torch.serialization.get_unsafe_globals_in_checkpoint(f) == [], f
        blob = torch.load(f, weights_only=True)  # no allowed globals at all
        assert isinstance(blob, dict)
    env_state = torch.load(latest_checkpoint(on), weights_only=True)["env_state"]
    assert env_state["env"]["format"] == "ProcgenMazeVectorEnv state" and len(env_state["env"]["sub_envs"]) == 2


def test_plain_data_refuses_objects_and_converts_numpy():
    from vision_mscp.training.checkpoint import plain_data

    out = plain_data({"a": np.float32(1.5), "b": [np.int64(3), (np.arange(3),)], "c": None})
    assert out["a"] == 1.5 and type(out["a"]) is float and out["b"][0] == 3 and type(out["b"][0]) is int
    assert torch.equal(out["b"][1][0], torch.arange(3))
    with pytest.raises(TypeError, match=r"checkpoint\.x\[1\]: a pathlib.*PosixPath is not plain data"):
        plain_data({"x": [1, Path("/")]})


def test_rng_states_round_trip_through_a_plain_checkpoint(tmp_path):
    gens = {"pcg": np.random.default_rng(3), "mt": np.random.Generator(np.random.MT19937(5))}
    random.seed(1)
    np.random.seed(2)  # noqa: NPY002 - the global state is part of what is saved
    torch.manual_seed(4)
    for g in gens.values():
        g.random(7)
    path = save_checkpoint(tmp_path, 1, {"rng": rng_state(gens)})
    assert torch.serialization.get_unsafe_globals_in_checkpoint(path) == []
    expected = (random.random(), np.random.random(), torch.rand(1).item(),  # noqa: NPY002
                gens["pcg"].random(), gens["mt"].random())
    set_rng_state(load_checkpoint(path)["rng"], gens)
    got = (random.random(), np.random.random(), torch.rand(1).item(),  # noqa: NPY002
           gens["pcg"].random(), gens["mt"].random())
    assert got == expected


def test_a_checkpoint_of_an_earlier_version_with_numpy_arrays_still_resumes(runs, tmp_path):
    ds, pre, on = runs
    run = _copy_run(pre, tmp_path / "pre")
    (run / "summary.json").unlink()
    (run / "model.pt").unlink()
    ckpt = latest_checkpoint(run)
    blob = torch.load(ckpt, weights_only=True)
    blob["rng"]["numpy_global"] = np.random.get_state()  # noqa: NPY002 - as earlier versions saved it
    torch.save(blob, ckpt)
    assert torch.serialization.get_unsafe_globals_in_checkpoint(ckpt) != []
    s = pretrain(load_config(run / "config.yaml"), run, resume=True, progress=False)
    assert s["finished"]


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP])
def test_maze_vector_env_state_is_plain_and_continues_exactly(mode, tmp_path):
    kw = {"num_envs": 3, "num_levels": 5, "distribution_mode": "small", "frame_size": 16,
          "max_episode_steps": 7, "autoreset_mode": mode}
    a = ProcgenMazeVectorEnv(**kw)
    a.reset(seed=11)
    rng = np.random.default_rng(0)
    for _ in range(9):
        a.step(rng.integers(0, 15, 3))
    torch.save({"s": a.get_state()}, tmp_path / "s.pt")
    assert torch.serialization.get_unsafe_globals_in_checkpoint(tmp_path / "s.pt") == []
    b = ProcgenMazeVectorEnv(**kw)
    b.set_state(torch.load(tmp_path / "s.pt", weights_only=True)["s"])
    for _ in range(40):  # several episodes each: the levels and goals drawn next come from the restored RNGs
        actions = rng.integers(0, 15, 3)
        oa, ra, ta, ua, ia = a.step(actions)
        ob, rb, tb, ub, ib = b.step(actions)
        np.testing.assert_array_equal(oa["image"], ob["image"])
        np.testing.assert_array_equal(oa["goal"], ob["goal"])
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(ua, ub)
        for key in ("agent_cell", "goal_cell", "level_seed", "elapsed_steps", "distance"):
            np.testing.assert_array_equal(ia[key], ib[key])
    other = ProcgenMazeVectorEnv(**{**kw, "frame_size": 32})
    with pytest.raises(ValueError, match="frame_size=16, this one 32"):
        other.set_state(a.get_state())


# ----------------------------------------------------------------------------- what is refused


def _payload_file(path: Path, marker: Path, base: Path | None = None) -> None:
    blob = torch.load(base, weights_only=True) if base is not None else {}
    blob["agent"] = {"w": Payload(marker)}
    torch.save(blob, path)


def test_a_payload_model_or_checkpoint_is_refused_and_never_runs(runs, tmp_path, capsys):
    ds, pre, on = runs
    marker = tmp_path / "MARKER"
    bad_pre = _copy_run(pre, tmp_path / "bad_pre")
    _payload_file(bad_pre / "model.pt", marker, pre / "model.pt")
    bad_on = _copy_run(on, tmp_path / "bad_on")
    _payload_file(latest_checkpoint(bad_on), marker, latest_checkpoint(on))
    resumable_pre = _copy_run(pre, tmp_path / "resumable_pre")
    for f in ("model.pt", "summary.json"):
        (resumable_pre / f).unlink()
    _payload_file(latest_checkpoint(resumable_pre), marker, latest_checkpoint(pre))
    commands = {
        "eval-pretrain": ["eval-pretrain", "--run", str(bad_pre), "--test-levels", "1", "--pairs", "10"],
        "evaluate": ["evaluate", "--run", str(bad_on)],
        "viz": ["value-map", "--run", str(bad_pre), "--env", "vision_mscp/ProcgenMaze-v0", "--level", "0",
                "--png", str(tmp_path / "v.png")],
        "online --pretrained": ["online", "--config", str(ROOT / "configs/online_procgen_maze_cpu.yaml"),
                                "--pretrained", str(bad_pre), "--out", str(tmp_path / "new_on"), "-q",
                                *[x for kv in ONLINE for x in ("--set", kv)]],
        "online --resume": ["online", "--out", str(bad_on), "--resume", "-q"],
        "pretrain --resume": ["pretrain", "--out", str(resumable_pre), "--resume", "-q"],
    }
    for name, argv in commands.items():
        assert main(argv) == 1, name
        line = _one_error_line(capsys)
        assert ".pt: holds a Python object (exec)" in line and "could run code" in line, (name, line)
        assert not marker.exists(), name
    assert not (tmp_path / "new_on").exists()
    # the payload is real: an unrestricted load would have run it
    torch.load(bad_pre / "model.pt", weights_only=False)
    assert marker.read_text() == "the payload ran"


@pytest.mark.parametrize("kind, reason", [
    ("random", "not a file written by torch.save"),
    ("text", "not a file written by torch.save"),
    ("empty", "empty"),
    ("truncated", "truncated or damaged"),
    ("a list", "holds a list, not a vision-mscp checkpoint"),
])
def test_a_broken_model_file_gets_one_line_with_the_reason(runs, tmp_path, capsys, kind, reason):
    ds, pre, on = runs
    run = _copy_run(pre, tmp_path / "run")
    model = run / "model.pt"
    good = model.read_bytes()
    if kind == "random":
        model.write_bytes(os.urandom(5000))
    elif kind == "text":
        model.write_text("this is not a model\n" * 50)
    elif kind == "empty":
        model.write_bytes(b"")
    elif kind == "truncated":
        model.write_bytes(good[: len(good) // 2])
    else:
        torch.save([1, 2], model)
    assert main(["eval-pretrain", "--run", str(run), "--test-levels", "1", "--pairs", "10"]) == 1
    line = _one_error_line(capsys)
    assert f"{model}: {reason}" in line and "Errno" not in line, line


@pytest.mark.parametrize("change", ["extra key", "missing key", "other shape"])
def test_weights_that_do_not_fit_the_networks_get_one_line_naming_the_file(runs, tmp_path, capsys, change):
    """A model.pt of another version (a buffer it had, a layer it lacks or sized otherwise) is a one-line error."""
    ds, pre, on = runs
    run = _copy_run(pre, tmp_path / "run")
    model = run / "model.pt"
    blob = torch.load(model, weights_only=True)
    name = next(iter(blob["agent"]))
    if change == "extra key":
        blob["agent"]["policy_head.action_class"] = torch.zeros(3)
    elif change == "missing key":
        del blob["agent"][name]
    else:
        blob["agent"][name] = torch.zeros(*blob["agent"][name].shape[:-1], blob["agent"][name].shape[-1] + 1)
    torch.save(blob, model)
    assert main(["eval-pretrain", "--run", str(run), "--test-levels", "1", "--pairs", "10"]) == 1
    line = _one_error_line(capsys)
    assert f"{model}: its weights do not fit the networks that its config builds" in line, line
    assert "rerun the command that wrote it" in line and ("action_class" in line or name in line), line
    online_args = [f"--set={s}" for s in ONLINE]
    assert main(["online", "--config", str(ROOT / "configs/online_procgen_maze_cpu.yaml"), "--pretrained", str(run),
                 "--out", str(tmp_path / "on"), "-q", *online_args]) == 1
    line = _one_error_line(capsys)
    assert f"{run}: its weights do not fit the networks that its config builds" in line, line


def test_load_checkpoint_of_a_folder_or_a_missing_file_is_one_line(tmp_path):
    (tmp_path / "dir.pt").mkdir()
    with pytest.raises(UserError, match=r"dir\.pt: cannot be read \(Is a directory\)"):
        load_checkpoint(tmp_path / "dir.pt")
    with pytest.raises(UserError, match=r"nope\.pt: checkpoint not found"):
        load_checkpoint(tmp_path / "nope.pt")


def test_an_online_checkpoint_with_a_pickled_env_state_is_refused(runs, tmp_path, capsys):
    import pickle

    ds, pre, on = runs
    run = _copy_run(on, tmp_path / "on")
    ckpt = latest_checkpoint(run)
    blob = torch.load(ckpt, weights_only=True)
    blob["env_state"] = pickle.dumps({"env": "as earlier versions saved it"})
    torch.save(blob, ckpt)
    assert main(["online", "--out", str(run), "--resume", "-q"]) == 1
    line = _one_error_line(capsys)
    assert str(ckpt) in line and "env state was written by an earlier vision-mscp as a pickle" in line
