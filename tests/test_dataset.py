"""The on-disk dataset: round trip, validation errors, checksums, atomic writes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from synthetic import index_frames, tree_bytes

from data_tools.cli import main as data_tools_main
from vision_mscp.data import DatasetWriter, open_dataset, verify_dataset, write_dataset
from vision_mscp.data.writer import NpyAppender
from vision_mscp.errors import DatasetError, UserError


def make(tmp_path, lengths=(5, 1, 7), name="ds", sidecar=True):
    eps, start = [], 0
    for n in lengths:
        eps.append(index_frames(n, start=start))
        start += n
    sides = [{"agent_xy": np.arange(n * 2, dtype=np.float32).reshape(n, 2)} for n in lengths] if sidecar else None
    return write_dataset(tmp_path / name, eps, sidecars=sides, fps=10.0)


def test_round_trip_frames_episodes_sidecar_and_info(tmp_path):
    ds = make(tmp_path)
    assert ds.num_frames == 13 and ds.num_episodes == 3
    assert isinstance(ds.frames, np.memmap)  # memory-mapped, not loaded
    assert ds.episodes.starts.tolist() == [0, 5, 6] and ds.episodes.stops.tolist() == [5, 6, 13]
    np.testing.assert_array_equal(ds.frames[[12, 0, 7]], np.concatenate([index_frames(13)[[12]], index_frames(13)[[0, 7]]]))
    assert ds.sidecar("agent_xy").shape == (13, 2)
    info = json.loads((ds.root / "meta/info.json").read_text())
    assert info["schema_version"] == 1 and info["fps"] == 10.0
    assert info["num_frames"] == 13 and info["height"] == 8 and info["writer"]["version"]
    assert set(info["files"]) == {"frames.npy", "episodes.npy", "sidecar/agent_xy.npy"}
    assert verify_dataset(ds.root) == []


def test_npy_appender_writes_a_standard_npy(tmp_path):
    rows = np.random.default_rng(0).integers(0, 255, (11, 3, 4, 2), dtype=np.uint8)
    w = NpyAppender(tmp_path / "a.npy", (3, 4, 2), np.uint8)
    w.append(rows[:4])
    w.append(rows[4:])
    w.close()
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), rows)


@pytest.mark.parametrize("written", [11, 9])  # as expected, and fewer rows than expected
def test_npy_appender_hashes_while_writing_when_it_knows_the_row_count(tmp_path, written):
    from vision_mscp.data import sha256_file

    rows = np.random.default_rng(1).integers(0, 255, (written, 3, 4, 2), dtype=np.uint8)
    w = NpyAppender(tmp_path / "a.npy", (3, 4, 2), np.uint8, expected_rows=11)
    for i in range(0, written, 2):  # many small appends: the hash must keep their order
        w.append(rows[i : i + 2])
    w.close()
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), rows)
    assert w.sha256 == (sha256_file(tmp_path / "a.npy") if written == 11 else None)


def test_a_dataset_written_with_its_frame_count_known_checks_clean(tmp_path):
    frames = np.random.default_rng(2).integers(0, 255, (30, 8, 8, 3), dtype=np.uint8)
    with DatasetWriter(tmp_path / "ds", 8, 8, expected_frames=30) as w:
        w.add_episode(frames[:12])
        w.add_episode(frames[12:])
    assert verify_dataset(tmp_path / "ds") == []
    with DatasetWriter(tmp_path / "short", 8, 8, expected_frames=40) as w:  # a wrong count costs a re-read
        w.add_episode(frames)
    assert verify_dataset(tmp_path / "short") == []
    np.testing.assert_array_equal(open_dataset(tmp_path / "short").frames[:], frames)


def test_unknown_schema_version_is_a_clear_error(tmp_path):
    ds = make(tmp_path)
    info_path = ds.root / "meta/info.json"
    info = json.loads(info_path.read_text())
    info["schema_version"] = 99
    info_path.write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="unknown schema version 99"):
        open_dataset(ds.root)


def test_missing_and_truncated_files_are_clear_errors(tmp_path):
    ds = make(tmp_path)
    frames = ds.root / "frames.npy"
    data = frames.read_bytes()
    frames.write_bytes(data[:-100])
    with pytest.raises(DatasetError, match=r"frames\.npy: truncated"):
        open_dataset(ds.root)
    frames.unlink()
    with pytest.raises(DatasetError, match=r"frames\.npy: file is missing"):
        open_dataset(ds.root)
    (ds.root / "meta/info.json").write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        open_dataset(ds.root)
    with pytest.raises(DatasetError, match="no such dataset"):
        open_dataset(tmp_path / "nope")


def test_check_reports_a_flipped_byte(tmp_path, capsys):
    ds = make(tmp_path)
    assert data_tools_main(["check", str(ds.root)]) == 0
    frames = ds.root / "frames.npy"
    raw = bytearray(frames.read_bytes())
    raw[-5] ^= 0xFF
    frames.write_bytes(bytes(raw))
    assert open_dataset(ds.root, checksums=False).num_frames == 13  # sizes and shapes only
    with pytest.raises(DatasetError, match=r"frames\.npy: sha256 differs from the one in meta/info\.json"):
        open_dataset(ds.root)
    assert data_tools_main(["check", str(ds.root)]) == 1
    out = capsys.readouterr().out
    assert "CORRUPT" in out and "frames.npy: sha256 mismatch" in out


def test_writer_failure_leaves_nothing_and_existing_dataset_identical(tmp_path):
    ds = make(tmp_path)
    before = tree_bytes(ds.root)
    with pytest.raises(RuntimeError, match="boom mid-write"), DatasetWriter(ds.root, 8, 8, overwrite=True) as w:
        w.add_episode(index_frames(4))
        raise RuntimeError("boom mid-write")
    assert tree_bytes(ds.root) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no temporaries left


def test_writer_refuses_existing_output_without_overwrite(tmp_path):
    make(tmp_path)
    with pytest.raises(UserError, match="already exists"):
        DatasetWriter(tmp_path / "ds", 8, 8)


def test_writer_append_via_base_copies_and_extends(tmp_path):
    ds = make(tmp_path)
    with DatasetWriter(ds.root, 8, 8, base=ds) as w:
        w.add_episode(index_frames(3, start=13), sidecar={"agent_xy": np.zeros((3, 2), np.float32)})
    new = open_dataset(ds.root)
    assert new.num_frames == 16 and new.num_episodes == 4
    np.testing.assert_array_equal(new.frames[:], index_frames(16))


def test_episode_boundaries_must_tile_frames(tmp_path):
    ds = make(tmp_path, sidecar=False)
    np.save(ds.root / "episodes.npy", np.array([[0, 5], [6, 13]], np.int64))
    with pytest.raises(DatasetError, match="do not tile"):
        open_dataset(ds.root)


def dead_pid() -> int:
    """The pid of a process that has ended (and been reaped)."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_the_next_write_removes_temporaries_of_ended_processes_only(tmp_path):
    import os

    from vision_mscp.atomic import _host_tag, atomic_write_text, make_temp_dir_beside

    host, dead = _host_tag(), dead_pid()
    stale_dir = tmp_path / f".tmp-ds.{host}-{dead}.abc123"
    stale_dir.mkdir()
    (stale_dir / "frames.npy").write_bytes(b"x" * 100)
    stale_file = tmp_path / f".tmp-info.json.{host}-{dead}.zz9"
    stale_file.write_text("{")
    alive = tmp_path / f".tmp-ds.{host}-{os.getpid()}.live01"  # a write in progress in a live process
    other_host = tmp_path / f".tmp-ds.otherhost-{dead}.abc123"  # another machine on a shared disk
    other_name = tmp_path / f".tmp-ds2.{host}-{dead}.abc123"  # another output's: left to its own writes
    for d in (alive, other_host, other_name):
        d.mkdir()
    new = make_temp_dir_beside(tmp_path / "ds")
    assert not stale_dir.exists() and stale_file.exists()
    assert alive.exists() and other_host.exists() and other_name.exists() and new.exists()
    atomic_write_text(tmp_path / "info.json", "{}")
    assert not stale_file.exists() and (tmp_path / "info.json").read_text() == "{}"


@pytest.mark.parametrize("name", ["/etc/hostname", "../../outside", "a/b", "..", "x.y", ""])
def test_a_sidecar_name_that_is_a_path_is_refused_on_open(tmp_path, capsys, name):
    outside = tmp_path / "outside.npy"
    np.save(outside, np.arange(13))
    ds = make(tmp_path)
    info_path = ds.root / "meta/info.json"
    info = json.loads(info_path.read_text())
    info["sidecar"][name] = {"shape": [], "dtype": "<i8"}
    info_path.write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="is not a plain name"):
        open_dataset(ds.root)
    assert data_tools_main(["export", str(ds.root), "--out", str(tmp_path / "x.npz"), "--with-sidecar"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "info.json: sidecar name" in err[0], err
    assert not (tmp_path / "x.npz").exists()


def test_files_outside_the_dataset_listed_in_info_are_refused(tmp_path):
    ds = make(tmp_path)
    info_path = ds.root / "meta/info.json"
    info = json.loads(info_path.read_text())
    info["files"]["/etc/hostname"] = {"bytes": 1, "sha256": "0" * 64}
    info_path.write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"lists '/etc/hostname', which is not a file of the dataset"):
        open_dataset(ds.root)


def test_a_sidecar_file_linking_outside_the_dataset_is_not_read(tmp_path, capsys):
    ds = make(tmp_path)
    outside = tmp_path / "secret.npy"
    np.save(outside, np.zeros((13, 2), np.float32))
    link = ds.root / "sidecar" / "agent_xy.npy"
    link.unlink()
    link.symlink_to(outside)
    with pytest.raises(DatasetError, match="agent_xy.npy: leads outside the dataset"):
        open_dataset(ds.root).sidecar("agent_xy")
    assert data_tools_main(["export", str(ds.root), "--out", str(tmp_path / "x.npz"), "--with-sidecar"]) == 1
    assert "leads outside" in capsys.readouterr().err


# ----------------------------------------------------------------------------- corrupt datasets are refused on open


def _rewrite_info(root, **changes):
    path = root / "meta/info.json"
    info = json.loads(path.read_text())
    info.update(changes)
    path.write_text(json.dumps(info))
    return info


def _age(path, seconds=3600):
    """Give a file an old mtime, as a dataset written long ago has (fresh files are hashed on every open)."""
    import os

    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns - int(seconds * 1e9)))


def test_one_channel_frames_where_info_says_three_are_refused(tmp_path):
    ds = make(tmp_path, sidecar=False)
    np.save(ds.root / "frames.npy", index_frames(13)[..., :1])  # (13, 8, 8, 1)
    from vision_mscp.data import sha256_file

    fp = ds.root / "frames.npy"
    info = json.loads((ds.root / "meta/info.json").read_text())
    info["files"]["frames.npy"] = {"bytes": fp.stat().st_size, "sha256": sha256_file(fp)}
    _rewrite_info(ds.root, files=info["files"])
    with pytest.raises(DatasetError, match=r"frames\.npy: frames are \(8, 8, 1\), meta/info\.json says \(8, 8, 3\)"):
        open_dataset(ds.root, checksums=False)


def test_an_empty_files_list_is_corrupt_for_open_and_check(tmp_path, capsys):
    ds = make(tmp_path)
    _rewrite_info(ds.root, files={})
    with pytest.raises(DatasetError, match="no size and sha256 recorded for episodes.npy"):
        open_dataset(ds.root, checksums=False)
    assert data_tools_main(["check", str(ds.root)]) == 1
    assert "CORRUPT" in capsys.readouterr().out


def test_a_wrong_sha256_or_retiled_episodes_are_refused_unless_checksums_are_off(tmp_path):
    ds = make(tmp_path, lengths=(4, 4, 5), sidecar=False)
    np.save(ds.root / "episodes.npy", np.array([[0, 6], [6, 8], [8, 13]], np.int64))  # tiles, same size
    with pytest.raises(DatasetError, match=r"episodes\.npy: sha256 differs"):
        open_dataset(ds.root)
    assert open_dataset(ds.root, checksums=False).episodes.lengths.tolist() == [6, 2, 5]

    ds = make(tmp_path, name="ds2", sidecar=False)
    info = json.loads((ds.root / "meta/info.json").read_text())
    info["files"]["frames.npy"]["sha256"] = "0" * 64
    _rewrite_info(ds.root, files=info["files"])
    with pytest.raises(DatasetError, match=r"frames\.npy: sha256 differs"):
        open_dataset(ds.root)


def test_a_recorded_byte_size_or_sidecar_shape_that_disagrees_is_refused(tmp_path):
    ds = make(tmp_path)
    info = json.loads((ds.root / "meta/info.json").read_text())
    info["files"]["episodes.npy"]["bytes"] += 8
    _rewrite_info(ds.root, files=info["files"])
    with pytest.raises(DatasetError, match=r"episodes\.npy: \d+ bytes, meta/info\.json says \d+"):
        open_dataset(ds.root, checksums=False)
    ds = make(tmp_path, name="ds2")
    _rewrite_info(ds.root, sidecar={"agent_xy": {"shape": [3], "dtype": "<f4"}})
    with pytest.raises(DatasetError, match=r"agent_xy\.npy: <f4 rows of shape \[2\], meta/info\.json says <f4 \[3\]"):
        open_dataset(ds.root, checksums=False).sidecar("agent_xy")


def test_frames_are_hashed_once_after_each_change(tmp_path, monkeypatch):
    from vision_mscp.data import dataset as dataset_mod

    ds = make(tmp_path, sidecar=False)
    frames = ds.root / "frames.npy"
    _age(frames)
    hashed = []
    real = dataset_mod.sha256_file
    monkeypatch.setattr(dataset_mod, "sha256_file", lambda p, *a: (hashed.append(p.name), real(p, *a))[1])
    open_dataset(ds.root)
    open_dataset(ds.root)
    assert hashed == ["episodes.npy", "frames.npy", "episodes.npy"]  # the small file on every open
    raw = bytearray(frames.read_bytes())
    raw[-3] ^= 0x01
    frames.write_bytes(bytes(raw))
    _age(frames, 1800)  # changed: a new mtime (even an old one) means hashing it again
    with pytest.raises(DatasetError, match=r"frames\.npy: sha256 differs"):
        open_dataset(ds.root)


def test_a_fresh_file_is_not_trusted_from_the_cache(tmp_path, monkeypatch):
    from vision_mscp.data import dataset as dataset_mod

    ds = make(tmp_path, sidecar=False)  # its frames.npy was written just now
    hashed = []
    real = dataset_mod.sha256_file
    monkeypatch.setattr(dataset_mod, "sha256_file", lambda p, *a: (hashed.append(p.name), real(p, *a))[1])
    open_dataset(ds.root)
    open_dataset(ds.root)
    assert hashed.count("frames.npy") == 2  # a change within its mtime's tick could go unseen: hash again
