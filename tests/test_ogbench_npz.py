"""OGBench .npz both ways: ``data-tools export`` writes what ``ogbench.load_dataset`` reads, and ingest reads it back.

Every dataset here is made by the test itself (data-tools collect, or the synthetic helpers);
nothing is downloaded. The tests that call OGBench's loader skip where ``ogbench`` is not installed
(it is in the ``dev`` extra).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from synthetic import index_frames
from synthetic import run_data_tools as run_cli

from data_tools.export import MUJOCO_QPOS_QVEL, PLACEHOLDER_KEY, export_npz
from data_tools.ingest import ingest
from data_tools.sources import DecodeOptions
from vision_mscp.data import DatasetWriter, open_dataset

MAZE = "vision_mscp/ProcgenMaze-v0"




def need_ogbench():
    """``ogbench`` (the dev extra), or a skip that says why."""
    try:
        import ogbench.utils
    except ImportError as exc:  # pragma: no cover - depends on the environment
        pytest.skip(f"ogbench is not importable ({exc}); pip install -e '.[dev]' to run OGBench's own loader")
    return ogbench.utils


@pytest.fixture(scope="module")
def maze(tmp_path_factory):
    """A collected maze dataset (2 levels, 3 episodes of 8 moves: 9 frames each) with its actions sidecar."""
    root = tmp_path_factory.mktemp("maze") / "ds"
    assert run_cli("collect", "--env", MAZE, "--distribution", "small", "--levels", 2, "--episodes", 3,
                   "--max-steps", 8, "--format", "dataset", "--out", root, "-q") == 0
    return open_dataset(root)


def episode_ends(ds) -> list[int]:
    return (ds.episodes.stops - 1).tolist()


def test_export_of_a_collected_maze_loads_in_ogbench_with_its_actions(maze, tmp_path, capsys):
    og = need_ogbench()
    out = tmp_path / "maze.npz"
    assert run_cli("export", maze.root, "--format", "npz", "--out", out) == 0
    printed = capsys.readouterr().out
    assert "actions: from the dataset's sidecar" in printed and "placeholder" not in printed
    n = maze.num_frames
    actions = np.asarray(maze.sidecar("actions"))
    with np.load(out) as z:
        assert set(z.files) == {"observations", "terminals", "actions"}
        assert z["observations"].dtype == np.uint8 and z["observations"].shape == (n, 64, 64, 3)
        np.testing.assert_array_equal(z["observations"], maze.frames[:])
        assert z["terminals"].dtype == np.float32 and z["terminals"].shape == (n,)
        assert np.flatnonzero(z["terminals"]).tolist() == episode_ends(maze)
        assert set(np.unique(z["terminals"])) == {0.0, 1.0}
        assert z["actions"].dtype == np.int32 and z["actions"].shape == (n,)  # discrete: int32 (N,)
        np.testing.assert_array_equal(z["actions"], actions)

    # OGBench's loader, regular: transitions (s_t, a_t, s_t+1) within episodes, the last frame of each dropped
    d = og.load_dataset(str(out), ob_dtype=np.uint8)
    keep = np.ones(n, bool)
    keep[episode_ends(maze)] = False
    assert d["observations"].dtype == np.uint8 and d["observations"].shape == (n - maze.num_episodes, 64, 64, 3)
    np.testing.assert_array_equal(d["observations"], maze.frames[:][keep])
    np.testing.assert_array_equal(d["next_observations"], maze.frames[:][np.roll(keep, 1)])
    np.testing.assert_array_equal(d["actions"], actions[keep].astype(np.float32))
    assert (d["actions"] >= 0).all()  # the -1 of each episode's last frame is never a transition's action
    new_ends = np.flatnonzero(d["terminals"])
    assert new_ends.tolist() == (np.cumsum(maze.episodes.lengths - 1) - 1).tolist()

    # compact: every frame, the last of each episode invalid
    c = og.load_dataset(str(out), compact_dataset=True)
    assert c["observations"].shape == (n, 64, 64, 3) and c["observations"].dtype == np.float32
    assert np.flatnonzero(c["valids"] == 0).tolist() == episode_ends(maze)


def test_export_without_actions_writes_a_flagged_placeholder_that_ingest_drops(tmp_path, capsys):
    og = need_ogbench()
    frames = index_frames(12, size=8)
    np.save(tmp_path / "a.npy", frames)
    ds = open_dataset(ingest([tmp_path / "a.npy"], tmp_path / "ds", DecodeOptions(size=8, max_episode_len=5),
                             progress=False).out)
    assert ds.sidecar_names == [] and ds.episodes.lengths.tolist() == [5, 5, 2]
    out = tmp_path / "x.npz"
    assert run_cli("export", ds.root, "--out", out) == 0
    assert "actions: a placeholder (zeros, float32 [12, 1]" in capsys.readouterr().out
    with np.load(out) as z:
        assert set(z.files) == {"observations", "terminals", "actions", PLACEHOLDER_KEY}
        assert z["actions"].dtype == np.float32 and z["actions"].shape == (12, 1) and not z["actions"].any()
        assert z[PLACEHOLDER_KEY].shape == () and bool(z[PLACEHOLDER_KEY]) is True
    d = og.load_dataset(str(out), ob_dtype=np.uint8)
    assert d["actions"].shape == (12 - 3, 1) and d["observations"].shape == (9, 8, 8, 3)

    # back in: frames and episodes kept, the placeholder never becomes ground truth
    summary = ingest([out], tmp_path / "back", DecodeOptions(size=8), progress=False)
    back = open_dataset(summary.out)
    np.testing.assert_array_equal(back.frames[:], frames)
    assert back.episodes.lengths.tolist() == [5, 5, 2]
    assert back.sidecar_names == []
    assert any("'actions'" in n and "placeholder" in n for n in summary.notes), summary.notes


def test_the_help_says_the_actions_may_be_a_placeholder(capsys):
    with pytest.raises(SystemExit):
        run_cli("export", "--help")
    text = " ".join(capsys.readouterr().out.split())
    assert "PLACEHOLDER" in text and "zeros float32 (N,1)" in text and "never real actions" in text


def test_round_trip_export_ingest_keeps_frames_episodes_and_the_actions_sidecar(maze, tmp_path):
    out = tmp_path / "maze.npz"
    export_npz(maze.root, out)
    back = open_dataset(ingest([out], tmp_path / "back", DecodeOptions(size=64), progress=False).out)
    np.testing.assert_array_equal(back.frames[:], maze.frames[:])
    assert back.episodes.starts.tolist() == maze.episodes.starts.tolist()
    assert back.episodes.stops.tolist() == maze.episodes.stops.tolist()
    assert back.sidecar_names == ["actions"]
    np.testing.assert_array_equal(back.sidecar("actions"), maze.sidecar("actions"))

    # with --with-sidecar every ground-truth array comes back, once
    export_npz(maze.root, tmp_path / "all.npz", with_sidecar=True)
    with np.load(tmp_path / "all.npz") as z:
        assert set(z.files) == {"observations", "terminals", "actions", "agent_cell", "level_id"}
    full = open_dataset(ingest([tmp_path / "all.npz"], tmp_path / "full", DecodeOptions(size=64), progress=False).out)
    assert full.sidecar_names == maze.sidecar_names
    for name in maze.sidecar_names:
        np.testing.assert_array_equal(full.sidecar(name), maze.sidecar(name))

    # and out again: the same file contents
    export_npz(back.root, tmp_path / "again.npz")
    with np.load(out) as a, np.load(tmp_path / "again.npz") as b:
        assert a.files == b.files
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k])
            assert a[k].dtype == b[k].dtype


def test_our_qpos_qvel_split_matches_the_compiled_mujoco_models():
    pytest.importorskip("mujoco")
    from vision_mscp.envs.maze_layouts import maze_layout
    from vision_mscp.envs.mujoco_model import build_maze_model

    for robot, (nq, nv) in MUJOCO_QPOS_QVEL.items():
        model = build_maze_model(robot, maze_layout("umaze"))
        assert (model.nq, model.nv) == (nq, nv), robot


def test_a_collected_point_maze_exports_its_state_as_qpos_and_qvel(tmp_path):
    og = need_ogbench()
    root = tmp_path / "pm"
    assert run_cli("collect", "--env", "vision_mscp/PointMaze-UMaze-v0", "--episodes", 2, "--max-steps", 4,
                   "--format", "dataset", "--out", root, "-q") == 0
    ds = open_dataset(root)
    state, actions = np.asarray(ds.sidecar("state")), np.asarray(ds.sidecar("actions"))
    out = export_npz(root, tmp_path / "pm.npz")
    with np.load(out) as z:
        assert set(z.files) == {"observations", "terminals", "actions", "qpos", "qvel"}
        assert z["qpos"].dtype == z["qvel"].dtype == np.float32
        np.testing.assert_array_equal(np.concatenate([z["qpos"], z["qvel"]], axis=1), state)
        assert z["qpos"].shape == (ds.num_frames, 2) and z["qvel"].shape == (ds.num_frames, 2)
        assert z["actions"].dtype == np.float32 and z["actions"].shape == (ds.num_frames, 2)
        np.testing.assert_array_equal(z["actions"], actions)
    # OGBench's add_info keys, masked like the observations; agent_xy is qpos[:2] for the point
    d = og.load_dataset(str(out), ob_dtype=np.uint8, add_info=True)
    keep = np.ones(ds.num_frames, bool)
    keep[episode_ends(ds)] = False
    np.testing.assert_array_equal(d["qpos"], state[keep, :2])
    np.testing.assert_array_equal(d["qvel"], state[keep, 2:])
    np.testing.assert_allclose(d["qpos"], np.asarray(ds.sidecar("agent_xy"))[keep])
    assert d["actions"].shape == (int(keep.sum()), 2)


def _state_dataset(root, env: str | None, width: int):
    rng = np.random.default_rng(0)
    state = rng.normal(size=(7, width)).astype(np.float32)
    extra = {"collect": {"env": env}} if env else None
    with DatasetWriter(root, 8, 8, extra_info=extra) as w:
        w.add_episode(index_frames(4, size=8), sidecar={"state": state[:4]})
        w.add_episode(index_frames(3, size=8, start=4), sidecar={"state": state[4:]})
    return state


def test_an_ant_state_splits_at_15_and_an_unknown_state_is_not_guessed(tmp_path):
    state = _state_dataset(tmp_path / "ant", "vision_mscp/AntMaze-Medium-v0", 29)
    notes: list[str] = []
    with np.load(export_npz(tmp_path / "ant", tmp_path / "ant.npz", notes=notes)) as z:
        np.testing.assert_array_equal(z["qpos"], state[:, :15])
        np.testing.assert_array_equal(z["qvel"], state[:, 15:])
        assert np.flatnonzero(z["terminals"]).tolist() == [3, 6]
    assert any("split at nq = 15" in n for n in notes), notes

    # a state of unknown origin: no qpos/qvel invented; --with-sidecar exports it under its own name
    _state_dataset(tmp_path / "other", None, 4)
    notes = []
    with np.load(export_npz(tmp_path / "other", tmp_path / "o.npz", notes=notes)) as z:
        assert "qpos" not in z.files and "qvel" not in z.files and "state" not in z.files
    assert any("no qpos/qvel" in n for n in notes), notes
    with np.load(export_npz(tmp_path / "other", tmp_path / "o2.npz", with_sidecar=True)) as z:
        assert "state" in z.files and "qpos" not in z.files


def test_ingest_keeps_ogbench_per_step_keys_and_notes_the_others(tmp_path, capsys):
    n = 10
    obs = index_frames(n, size=8)
    terminals = np.zeros(n, bool)  # OGBench's own files store bool terminals
    terminals[[3, 9]] = True
    arrays = {
        "observations": obs, "terminals": terminals,
        "actions": np.linspace(-1, 1, n * 2, dtype=np.float32).reshape(n, 2),
        "qpos": np.arange(n * 15, dtype=np.float32).reshape(n, 15),
        "qvel": np.arange(n * 14, dtype=np.float32).reshape(n, 14),
        "button_states": np.arange(n * 3, dtype=np.int64).reshape(n, 3),
        "next_observations": obs,
        "goal_cells": np.zeros((2, 2), np.int64),  # first dimension is not N
        "observation_interval": np.asarray(1, np.int32),  # one value, not per step
    }
    np.savez(tmp_path / "og.npz", **arrays)
    assert run_cli("ingest", tmp_path / "og.npz", "--out", tmp_path / "ds", "--size", 8, "--json", "-q") == 0
    summary = json.loads(capsys.readouterr().out)
    ds = open_dataset(tmp_path / "ds")
    np.testing.assert_array_equal(ds.frames[:], obs)
    assert ds.episodes.lengths.tolist() == [4, 6]
    assert ds.sidecar_names == ["actions", "button_states", "qpos", "qvel"]
    for k in ds.sidecar_names:
        np.testing.assert_array_equal(ds.sidecar(k), arrays[k])
    notes = "\n".join(summary["notes"])
    assert "'goal_cells'" in notes and "first dimension 2, not the 10 steps" in notes
    assert "'observation_interval'" in notes and "not one per step" in notes
    assert "'next_observations'" in notes
    # and out again with OGBench's names
    with np.load(export_npz(ds.root, tmp_path / "out.npz")) as z:
        assert set(z.files) == {"observations", "terminals", "actions", "qpos", "qvel", "button_states"}
        for k in ("actions", "qpos", "qvel", "button_states"):
            np.testing.assert_array_equal(z[k], arrays[k])
        np.testing.assert_array_equal(z["terminals"], terminals.astype(np.float32))
