"""data-tools collect: frame-only recordings with ground truth kept apart, and the ingest round trip."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic import psnr

from data_tools.cli import main
from data_tools.collect import CollectConfig, collect
from vision_mscp.data import open_dataset
from vision_mscp.envs.maze_core import generate_level, level_seeds
from vision_mscp.errors import UserError

MAZE = "vision_mscp/ProcgenMaze-v0"


def maze_cfg(**kw) -> CollectConfig:
    return CollectConfig(**{"env": MAZE, "levels": 3, "episodes": 4, "max_steps": 40, **kw})


def test_maze_dataset_frames_and_ground_truth_agree(tmp_path):
    collect(maze_cfg(), tmp_path / "ds", fmt="dataset", progress=False)
    ds = open_dataset(tmp_path / "ds")
    assert ds.num_episodes == 4 and ds.episodes.lengths.tolist() == [41] * 4
    cells, actions, levels = ds.sidecar("agent_cell"), ds.sidecar("actions"), ds.sidecar("level_id")
    train = set(level_seeds("train", 3).tolist())
    for e in range(4):
        sl = slice(ds.episodes.starts[e], ds.episodes.stops[e])
        level_id = int(levels[sl][0])
        assert level_id in train and np.all(levels[sl] == level_id)
        level = generate_level(level_id)
        c, a = cells[sl], actions[sl]
        assert tuple(c[0]) == tuple(level.start_cell)
        for t in range(len(c) - 1):  # every recorded action explains the next cell
            assert tuple(level.next_cell(tuple(c[t]), int(a[t]))) == tuple(c[t + 1])
        assert a[-1] == -1
        for t in (0, 17, 40):  # frames are exactly the env's renders of those cells
            np.testing.assert_array_equal(ds.frames[sl][t], level.render_agent_at(tuple(c[t])))
    assert [int(levels[s]) for s in ds.episodes.starts] == [int(x) for x in level_seeds("train", 3)[[0, 1, 2, 0]]]


def test_noisy_oracle_covers_more_of_the_maze_than_random(tmp_path):
    def coverage(policy):
        collect(maze_cfg(policy=policy, levels=1, episodes=2, max_steps=150), tmp_path / policy, fmt="dataset",
                progress=False)
        cells = open_dataset(tmp_path / policy).sidecar("agent_cell")
        return len({tuple(c) for c in cells})

    assert coverage("noisy-oracle") > 1.5 * coverage("random")


@pytest.mark.parametrize("fmt", ["mp4", "png"])
def test_collect_then_ingest_round_trip(tmp_path, fmt):
    cfg = maze_cfg()
    collect(cfg, tmp_path / "direct", fmt="dataset", progress=False)
    collect(cfg, tmp_path / "rec", fmt=fmt, progress=False)
    assert main(["ingest", str(tmp_path / "rec"), "--out", str(tmp_path / "ds"), "-q"]) == 0
    direct, ds = open_dataset(tmp_path / "direct"), open_dataset(tmp_path / "ds")
    np.testing.assert_array_equal(ds.episodes.starts, direct.episodes.starts)
    np.testing.assert_array_equal(ds.episodes.stops, direct.episodes.stops)
    if fmt == "png":
        np.testing.assert_array_equal(ds.frames[:], direct.frames[:])
    else:
        assert psnr(ds.frames[:], direct.frames[:]) >= 30.0
    for name in ("agent_cell", "actions", "level_id"):  # ground truth stays aligned, in the sidecar
        np.testing.assert_array_equal(ds.sidecar(name), direct.sidecar(name))


def test_stride_keeps_ground_truth_aligned(tmp_path):
    collect(maze_cfg(episodes=2), tmp_path / "rec", fmt="png", progress=False)
    assert main(["ingest", str(tmp_path / "rec"), "--out", str(tmp_path / "ds"), "--stride", "3", "-q"]) == 0
    ds = open_dataset(tmp_path / "ds")
    cells = ds.sidecar("agent_cell")
    level = generate_level(int(ds.sidecar("level_id")[0]))
    for t in range(0, 14):
        np.testing.assert_array_equal(ds.frames[t], level.render_agent_at(tuple(cells[t])))


def test_workers_do_not_change_the_output(tmp_path):
    collect(maze_cfg(), tmp_path / "one", fmt="dataset", progress=False)
    collect(maze_cfg(), tmp_path / "two", fmt="dataset", workers=2, progress=False)
    np.testing.assert_array_equal(open_dataset(tmp_path / "one").frames[:], open_dataset(tmp_path / "two").frames[:])


def test_bad_arguments(tmp_path, capsys):
    assert main(["collect", "--env", "Nope-v0", "--out", str(tmp_path / "x")]) == 1
    assert "unknown environment" in capsys.readouterr().err
    collect(maze_cfg(episodes=1), tmp_path / "x", fmt="dataset", progress=False)
    assert main(["collect", "--env", MAZE, "--out", str(tmp_path / "x"), "-q"]) == 1
    assert "already exists" in capsys.readouterr().err


def test_mujoco_point_maze_collect(tmp_path):
    cfg = CollectConfig(env="vision_mscp/PointMaze-UMaze-v0", episodes=2, max_steps=30)
    collect(cfg, tmp_path / "ds", fmt="dataset", progress=False)
    ds = open_dataset(tmp_path / "ds")
    xy = ds.sidecar("agent_xy")
    assert ds.num_episodes == 2 and ds.frame_shape == (64, 64, 3)
    first = slice(ds.episodes.starts[0], ds.episodes.stops[0])
    moved = np.linalg.norm(xy[first][-1] - xy[first][0])
    assert moved > 0.5  # the waypoint controller drives the ball
    assert ds.sidecar("actions").shape == (ds.num_frames, 2)
    assert np.abs(ds.frames[first][0].astype(int) - ds.frames[first][-1].astype(int)).mean() > 1.0


def test_overwrite_replaces_only_a_collection_or_dataset_of_ours(tmp_path, capsys):
    small = maze_cfg(episodes=1, max_steps=5)
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "thesis.txt").write_text("four years")
    assert main(["collect", "--env", MAZE, "--levels", "1", "--episodes", "1", "--max-steps", "5", "--format",
                 "png", "--out", str(docs), "--overwrite", "-q"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "docs: not a vision-mscp dataset" in err[0], err
    assert (docs / "thesis.txt").read_text() == "four years"

    collect(small, tmp_path / "rec", fmt="png", progress=False)
    (tmp_path / "rec" / "frames" / "mine.txt").write_text("mine")
    with pytest.raises(UserError, match="mine.txt: is not part of the collection"):
        collect(small, tmp_path / "rec", fmt="mp4", overwrite=True, progress=False)
    assert (tmp_path / "rec" / "frames" / "mine.txt").read_text() == "mine"
    (tmp_path / "rec" / "frames" / "mine.txt").unlink()
    collect(small, tmp_path / "rec", fmt="mp4", overwrite=True, progress=False)  # ours: replaced
    collect(small, tmp_path / "rec", fmt="dataset", overwrite=True, progress=False)  # a collection -> a dataset
    assert open_dataset(tmp_path / "rec").num_episodes == 1
