"""LeRobot datasets: ingest v3.0 and v2.1 (episodes, cameras, columns, bad metadata), export v3.0, round trips.

The fixtures follow LeRobot's published layouts (``lerobot/datasets/utils.py``: DEFAULT_DATA_PATH,
DEFAULT_VIDEO_PATH, DEFAULT_EPISODES_PATH; v2.1's episode_XXXXXX files and jsonl metadata), written
with pyarrow and PyAV: 3 short episodes, 2 cameras (an AV1 one, as LeRobot's encoder writes, and an
H.264 one), float action and state vectors, scalar reward and done columns and an image feature
stored in the parquet files. Nothing is downloaded.
"""

from __future__ import annotations

import json
import os
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from synthetic import expect_data_tools_error as expect_cli_error
from synthetic import psnr, tree_bytes
from synthetic import run_data_tools as run_cli

from data_tools.frames import fit_square
from data_tools.lerobot import column_to_numpy, sidecar_name
from vision_mscp.data import open_dataset

FPS = 10
LENGTHS = (5, 7, 6)
TOP, WRIST, DEPTH = "observation.images.top", "observation.images.wrist", "observation.images.depth"
# camera: (height, width, encoder, options) -- LeRobot encodes AV1 (libsvtav1, g=2, crf=30) by default
CAMERAS = {
    TOP: (96, 128, "libsvtav1", {"g": "2", "crf": "30", "preset": "12"}),
    WRIST: (64, 64, "libx264", {"g": "2", "crf": "18"}),
}
# which episodes share a video file, per camera (v3.0): the wrist camera's third episode starts file-001
FILES = {TOP: [0, 0, 0], WRIST: [0, 0, 1]}
DATA_FILES = [0, 0, 1]  # the data parquet file of each episode (v3.0)

# Measured on these fixtures (PyAV 18.1 and its FFmpeg's libsvtav1 / libx264, v3.0 and v2.1 alike), each
# frame ingested against its original fitted to 64x64: top (AV1 crf 30, 96x128 cropped and area-resized)
# 42.0-47.4 dB; wrist (H.264 crf 18 at 64x64: chroma at 32x32, PyAV's own RGB -> yuv420p; a plain PyAV
# decode of the file is 32.6 dB too) 32.5-32.8 dB. Any two different frames of a camera are at most
# 18.0 dB apart, so each threshold (3 dB below the lowest frame) also fails a frame from the wrong time,
# and check_frames asks, besides, that every frame is 10 dB nearer its own original than any other.
MIN_PSNR = {TOP: 39.0, WRIST: 30.0}






# ---------------------------------------------------------------- fixtures in LeRobot's layouts


def camera_frames(n: int, h: int, w: int, seed: int) -> np.ndarray:
    """Smooth frames (codecs keep them) that differ a lot from every other frame: red rises with the
    frame's index, green and blue waves move by 1.3 rad a frame."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    yy, xx = yy / h, xx / w
    phase = np.random.default_rng(seed).uniform(0, 2 * np.pi, 3)
    out = np.empty((n, h, w, 3), np.uint8)
    for t in range(n):
        wave = [np.sin(2 * np.pi * (xx * (1 + 0.5 * c) + 0.7 * yy) + phase[c] + 1.3 * t) for c in range(3)]
        level = [0.15 + 0.7 * t / max(1, n - 1) + 0.1 * wave[0], 0.5 + 0.35 * wave[1], 0.5 + 0.35 * wave[2]]
        out[t] = np.clip(255 * np.stack(level, axis=-1), 0, 255).astype(np.uint8)
    return out


def encode(path: Path, frames: np.ndarray, camera: str) -> None:
    """An MP4 of RGB frames at FPS, as LeRobot's encoder writes one (yuv420p)."""
    h, w, codec, options = CAMERAS[camera]
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=FPS)
        s.width, s.height, s.pix_fmt, s.options = w, h, "yuv420p", options
        for i, f in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            vf.pts, vf.time_base = i, Fraction(1, FPS)
            c.mux(s.encode(vf))
        c.mux(s.encode())


def columns(e: int, n: int, start: int) -> dict[str, np.ndarray]:
    """The per-frame values of episode e (n frames, global index from start)."""
    t = np.arange(n)
    return {
        "action": np.stack([100 * e + t, -(100 * e + t) / 2], axis=1).astype(np.float32),
        "observation.state": np.stack([np.full(n, e), t, start + t], axis=1).astype(np.float32) / 4,
        "next.reward": (t / 10).astype(np.float32),
        "next.done": t == n - 1,
    }


def data_table(rows: list[dict]) -> pa.Table:
    """A LeRobot data table: bookkeeping, fixed-size action vectors, list state vectors, scalars, an image struct."""
    cat = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    n = len(cat["index"])
    png = pa.array([{"bytes": b"\x89PNG fake", "path": None}] * n,
                   pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
    return pa.table({
        "action": pa.FixedSizeListArray.from_arrays(pa.array(cat["action"].reshape(-1)), 2),
        "observation.state": pa.array(list(cat["observation.state"]), pa.list_(pa.float32())),
        "next.reward": pa.array(cat["next.reward"]),
        "next.done": pa.array(cat["next.done"]),
        DEPTH: png,
        "timestamp": pa.array(cat["timestamp"].astype(np.float32)),
        "frame_index": pa.array(cat["frame_index"]),
        "episode_index": pa.array(cat["episode_index"]),
        "index": pa.array(cat["index"]),
        "task_index": pa.array(np.zeros(n, np.int64)),
    })


def features() -> dict:
    out = {}
    for cam, (h, w, codec, _) in CAMERAS.items():
        out[cam] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                    "info": {"video.height": h, "video.width": w, "video.codec": codec.removeprefix("lib")[:4],
                             "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": FPS,
                             "video.channels": 3, "has_audio": False}}
    out[DEPTH] = {"dtype": "image", "shape": [8, 8, 3], "names": ["height", "width", "channels"]}
    out["action"] = {"dtype": "float32", "shape": [2], "names": ["vx", "vy"]}
    out["observation.state"] = {"dtype": "float32", "shape": [3], "names": ["e", "t", "i"]}
    out["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
    out["next.done"] = {"dtype": "bool", "shape": [1], "names": None}
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        out[k] = {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
    return out


def make_lerobot(root: Path, version: str = "v3.0") -> dict:
    """A LeRobot dataset of 3 episodes and 2 cameras at ``root``; returns what was written (frames, columns)."""
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1: errors only
    total = sum(LENGTHS)
    frames = {cam: camera_frames(total, h, w, seed=i) for i, (cam, (h, w, _, _)) in enumerate(CAMERAS.items())}
    starts = np.cumsum((0, *LENGTHS))[:-1]
    rows = []
    for e, (n, s) in enumerate(zip(LENGTHS, starts, strict=True)):
        t = np.arange(n)
        rows.append({"index": s + t, "episode_index": np.full(n, e), "frame_index": t, "timestamp": t / FPS,
                     **columns(e, n, s)})
    info = {"codebase_version": version, "robot_type": "test", "total_episodes": 3, "total_frames": total,
            "total_tasks": 1, "chunks_size": 1000, "fps": FPS, "splits": {"train": "0:3"}, "features": features()}
    meta = root / "meta"
    meta.mkdir(parents=True)
    if version == "v3.0":
        info |= {"data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
                 "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                 "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"}
        for f in sorted(set(DATA_FILES)):
            path = root / f"data/chunk-000/file-{f:03d}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(data_table([r for r, g in zip(rows, DATA_FILES, strict=True) if g == f]), path)
        ep_rows: dict[str, list] = {"episode_index": [0, 1, 2], "tasks": [["reach"]] * 3, "length": list(LENGTHS),
                                    "data/chunk_index": [0] * 3, "data/file_index": DATA_FILES,
                                    "dataset_from_index": starts.tolist(),
                                    "dataset_to_index": (starts + LENGTHS).tolist()}
        for cam in CAMERAS:
            offset: dict[int, int] = {}
            for e, n in enumerate(LENGTHS):
                f = FILES[cam][e]
                t0 = offset.get(f, 0)
                ep_rows.setdefault(f"videos/{cam}/chunk_index", []).append(0)
                ep_rows.setdefault(f"videos/{cam}/file_index", []).append(f)
                ep_rows.setdefault(f"videos/{cam}/from_timestamp", []).append(t0 / FPS)
                ep_rows.setdefault(f"videos/{cam}/to_timestamp", []).append((t0 + n) / FPS)
                offset[f] = t0 + n
            for f in offset:
                idx = [i for i, e in enumerate(np.repeat(np.arange(3), LENGTHS)) if FILES[cam][e] == f]
                encode(root / f"videos/{cam}/chunk-000/file-{f:03d}.mp4", frames[cam][idx], cam)
        ep_rows["meta/episodes/chunk_index"] = [0] * 3
        ep_rows["meta/episodes/file_index"] = [0] * 3
        ep_rows["stats/action/mean"] = [r["action"].mean(axis=0).tolist() for r in rows]
        (meta / "episodes" / "chunk-000").mkdir(parents=True)
        pq.write_table(pa.table(ep_rows), meta / "episodes" / "chunk-000" / "file-000.parquet")
        pq.write_table(pa.table({"task_index": [0], "task": ["reach"]}), meta / "tasks.parquet")
    else:
        info |= {"total_chunks": 1, "total_videos": 6,
                 "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                 "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"}
        (root / "data" / "chunk-000").mkdir(parents=True)
        for e, (n, s) in enumerate(zip(LENGTHS, starts, strict=True)):
            pq.write_table(data_table([rows[e]]), root / f"data/chunk-000/episode_{e:06d}.parquet")
            for cam in CAMERAS:
                encode(root / f"videos/chunk-000/{cam}/episode_{e:06d}.mp4", frames[cam][s : s + n], cam)
        (meta / "episodes.jsonl").write_text("".join(json.dumps({"episode_index": e, "tasks": ["reach"], "length": n})
                                                     + "\n" for e, n in enumerate(LENGTHS)))
        (meta / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "reach"}) + "\n")
        (meta / "episodes_stats.jsonl").write_text("".join(json.dumps({"episode_index": e, "stats": {}}) + "\n"
                                                           for e in range(3)))
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    (meta / "stats.json").write_text(json.dumps({"action": {"mean": [0.0, 0.0]}}))
    return {"frames": frames, "columns": {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}}


@pytest.fixture(scope="module", params=["v3.0", "v2.1"])
def lerobot(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"lerobot-{request.param}") / "ds"
    return root, make_lerobot(root, request.param), request.param


def ingest_json(capsys, *args) -> dict:
    capsys.readouterr()
    assert run_cli("ingest", *args, "-q", "--json") == 0
    return json.loads(capsys.readouterr().out)


def fitted(frames: np.ndarray, size: int = 64) -> np.ndarray:
    return np.stack([fit_square(f, size, "crop") for f in frames])


def check_frames(got: np.ndarray, originals: np.ndarray, camera: str) -> None:
    """Each frame within the camera's codec loss of its own original, and far from every other frame."""
    ref = fitted(originals)
    own = [psnr(g, r) for g, r in zip(got, ref, strict=True)]
    assert min(own) >= MIN_PSNR[camera], (camera, min(own))
    for i, g in enumerate(got):
        others = [psnr(g, r) for j, r in enumerate(ref) if j != i]
        assert max(others) < own[i] - 10, (camera, i, own[i], max(others))


# ---------------------------------------------------------------- ingest


def test_ingest_keeps_episodes_frames_and_columns(lerobot, tmp_path, capsys):
    root, made, version = lerobot
    summary = ingest_json(capsys, root, "--out", tmp_path / "ds")
    ds = open_dataset(tmp_path / "ds")
    assert ds.episodes.lengths.tolist() == list(LENGTHS)  # not one episode of every frame of a file
    assert ds.num_frames == summary["frames"] == sum(LENGTHS) and ds.fps == FPS
    check_frames(ds.frames[:], made["frames"][TOP], TOP)  # the first camera of info.json by default
    assert sorted(ds.sidecar_names) == ["action", "next_done", "next_reward", "observation_state"]
    for column in ("action", "observation.state", "next.reward", "next.done"):
        got = ds.sidecar(sidecar_name(column))
        np.testing.assert_array_equal(got, made["columns"][column])
        assert got.dtype == made["columns"][column].dtype
    notes = "\n".join(summary["notes"])
    assert f"LeRobot {version} dataset, 3 episode(s) at 10 fps; frames from camera {TOP}" in notes
    assert f"other cameras: {WRIST}; pick one with --camera" in notes
    assert f"'{DEPTH}'" in notes and "image feature" in notes  # not kept, and said so
    assert "'observation.state' -> 'observation_state'" in notes
    assert not summary["ignored"]  # no "unsupported" parquet files any more
    src = ds.info["sources"][0]
    assert src["kind"] == "lerobot" and src["lerobot"] == {"codebase_version": version, "camera": TOP, "episodes": 3}
    assert src["original_size"] == [96, 128] and len(src["sha256"]) == 64


def test_camera_picks_the_other_video(lerobot, tmp_path, capsys):
    root, made, _ = lerobot
    summary = ingest_json(capsys, root, "--out", tmp_path / "ds", "--camera", WRIST)
    ds = open_dataset(tmp_path / "ds")
    assert ds.episodes.lengths.tolist() == list(LENGTHS)
    check_frames(ds.frames[:], made["frames"][WRIST], WRIST)  # v3.0: its third episode is in another file
    np.testing.assert_array_equal(ds.sidecar("action"), made["columns"]["action"])
    assert f"frames from camera {WRIST} (other cameras: {TOP}" in "\n".join(summary["notes"])


def test_stride_and_max_episode_len_keep_the_columns_aligned(tmp_path, capsys):
    made = make_lerobot(tmp_path / "lr")
    ingest_json(capsys, tmp_path / "lr", "--out", tmp_path / "ds", "--stride", "2", "--max-episode-len", "3",
                "--camera", WRIST)
    ds = open_dataset(tmp_path / "ds")
    keep = np.concatenate([s + np.arange(0, n, 2) for s, n in zip(np.cumsum((0, *LENGTHS)), LENGTHS, strict=False)])
    assert ds.episodes.lengths.tolist() == [3, 3, 1, 3]  # 3, 4 (split 3 + 1), 3 frames
    np.testing.assert_array_equal(ds.sidecar("action"), made["columns"]["action"][keep])
    assert min(psnr(a, b) for a, b in zip(ds.frames[:], fitted(made["frames"][WRIST][keep]), strict=True)) >= MIN_PSNR[WRIST]


def test_episodes_placed_out_of_order_in_a_file_are_found(tmp_path, capsys):
    root = tmp_path / "lr"
    made = make_lerobot(root)
    frames = made["frames"][WRIST]  # file-000 now holds episode 1 (7 frames), then episode 0 (5 frames)
    encode(root / f"videos/{WRIST}/chunk-000/file-000.mp4", np.concatenate([frames[5:12], frames[:5]]), WRIST)
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(path)
    for name, values in (("from_timestamp", [0.7, 0.0, 0.0]), ("to_timestamp", [1.2, 0.7, 0.6])):
        col = f"videos/{WRIST}/{name}"
        t = t.set_column(t.column_names.index(col), col, pa.array(values))
    pq.write_table(t, path)
    ingest_json(capsys, root, "--out", tmp_path / "ds", "--camera", WRIST)
    ds = open_dataset(tmp_path / "ds")
    assert ds.episodes.lengths.tolist() == list(LENGTHS)
    check_frames(ds.frames[:], frames, WRIST)  # in episode order, each episode's own frames


def test_a_lerobot_root_inside_a_folder_is_found_and_not_read_file_by_file(tmp_path, capsys):
    make_lerobot(tmp_path / "all" / "lr")
    summary = ingest_json(capsys, tmp_path / "all", "--out", tmp_path / "ds")
    assert summary["episodes"] == 3 and summary["files"] == 1


def test_other_versions_are_one_line_naming_what_is_supported(tmp_path, capsys):
    root = tmp_path / "lr"
    make_lerobot(root, "v2.1")
    info = json.loads((root / "meta/info.json").read_text())
    for version in ("v2.0", "v4.0"):
        (root / "meta/info.json").write_text(json.dumps({**info, "codebase_version": version}))
        expect_cli_error(capsys, ["ingest", root, "--out", tmp_path / "ds"], f"'{version}' is not supported",
                         "v3.0 and v2.1")
    legacy = tmp_path / "old"
    (legacy / "meta_data").mkdir(parents=True)
    (legacy / "meta_data" / "info.json").write_text(json.dumps({"codebase_version": "v1.6", "fps": 10}))
    expect_cli_error(capsys, ["ingest", legacy, "--out", tmp_path / "ds"], "'v1.6' is not supported")
    assert not (tmp_path / "ds").exists()


def _set_v30_length(root: Path, episode: int, length: int) -> None:
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(path)
    lengths = t["length"].to_pylist()
    lengths[episode] = length
    pq.write_table(t.set_column(t.column_names.index("length"), "length", pa.array(lengths)), path)


def test_a_length_that_disagrees_is_one_line_naming_the_episode(tmp_path, capsys):
    out = tmp_path / "ds"
    v3 = tmp_path / "v3"
    make_lerobot(v3, "v3.0")
    _set_v30_length(v3, 1, 8)  # the video span says 7
    expect_cli_error(capsys, ["ingest", v3, "--out", out], "episode 1", "spans 7 frames", "length is 8")

    v21 = tmp_path / "v21"
    made = make_lerobot(v21, "v2.1")
    lines = (v21 / "meta/episodes.jsonl").read_text().splitlines()
    lines[2] = json.dumps({"episode_index": 2, "tasks": ["reach"], "length": 5})
    (v21 / "meta/episodes.jsonl").write_text("\n".join(lines) + "\n")
    info = json.loads((v21 / "meta/info.json").read_text())
    (v21 / "meta/info.json").write_text(json.dumps({**info, "total_frames": 17}))
    expect_cli_error(capsys, ["ingest", v21, "--out", out], "episode 2", "6 row(s)", "length is 5")

    # the data agree with the metadata, the video has a frame more
    lines[2] = json.dumps({"episode_index": 2, "tasks": ["reach"], "length": 6})
    (v21 / "meta/episodes.jsonl").write_text("\n".join(lines) + "\n")
    (v21 / "meta/info.json").write_text(json.dumps(info))
    extra = np.concatenate([made["frames"][TOP][12:], made["frames"][TOP][:1]])
    encode(v21 / f"videos/chunk-000/{TOP}/episode_000002.mp4", extra, TOP)
    expect_cli_error(capsys, ["ingest", v21, "--out", out], "episode_000002.mp4", "episode 2",
                     "has 7 frames", "length is 6")

    # a v3.0 chunk file shorter than the episodes placed in it
    v3b = tmp_path / "v3b"
    made = make_lerobot(v3b, "v3.0")
    encode(v3b / f"videos/{WRIST}/chunk-000/file-001.mp4", made["frames"][WRIST][12:16], WRIST)
    expect_cli_error(capsys, ["ingest", v3b, "--out", out, "--camera", WRIST], "file-001.mp4", "episode 2",
                     "ends after 4 of the episode's 6 frames")
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


def test_bad_camera_a_file_inside_the_root_and_camera_without_lerobot_are_one_line(tmp_path, capsys):
    root = tmp_path / "lr"
    make_lerobot(root)
    out = tmp_path / "ds"
    expect_cli_error(capsys, ["ingest", root, "--out", out, "--camera", "observation.images.side"],
                     "observation.images.side", f"its cameras: {TOP}, {WRIST}")
    expect_cli_error(capsys, ["ingest", root, "--out", out, "--camera", DEPTH], "image feature")
    expect_cli_error(capsys, ["ingest", root / f"videos/{TOP}/chunk-000/file-000.mp4", "--out", out],
                     "is part of the LeRobot dataset", "give the dataset's root folder")
    expect_cli_error(capsys, ["ingest", root / "data", "--out", out], "is part of the LeRobot dataset")
    mp4 = root / f"videos/{TOP}/chunk-000/file-000.mp4"
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "clip.mp4").write_bytes(mp4.read_bytes())
    expect_cli_error(capsys, ["ingest", tmp_path / "plain", "--out", out, "--camera", TOP],
                     "--camera", "no source is one")
    (root / "data/chunk-000/file-001.parquet").write_bytes(b"not parquet")
    expect_cli_error(capsys, ["ingest", root, "--out", out], "file-001.parquet", "cannot read the parquet file")
    assert not out.exists()


def test_column_conversion():
    assert column_to_numpy(pa.chunked_array([pa.array([[1, 2], [3, 4]]), pa.array([[5, 6]])])).tolist() == \
        [[1, 2], [3, 4], [5, 6]]
    assert column_to_numpy(pa.array([[[1.0], [2.0]], [[3.0], [4.0]]])).shape == (2, 2, 1)
    assert column_to_numpy(pa.array([[1], [2, 3]])) == "rows of different lengths"
    assert column_to_numpy(pa.array([1.0, None])) == "has missing values"
    assert "not numbers" in column_to_numpy(pa.array(["a", "b"]))
    assert sidecar_name("observation.images.top") == "observation_images_top"


# ---------------------------------------------------------------- export, and ours back


@pytest.fixture(scope="module")
def maze(tmp_path_factory):
    root = tmp_path_factory.mktemp("maze")
    assert run_cli("collect", "--env", "vision_mscp/ProcgenMaze-v0", "--levels", "2", "--episodes", "3",
                   "--max-steps", "20", "--format", "dataset", "--out", root / "ds", "-q") == 0
    return root / "ds"


def decode_like_lerobot(root: Path) -> np.ndarray:
    """Every frame as LeRobot finds it: in its episode's file, at from_timestamp + timestamp."""
    info = json.loads((root / "meta/info.json").read_text())
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    data = pq.read_table(root / "data/chunk-000/file-000.parquet").to_pylist()
    key = "observation.image"
    out = []
    for row in data:
        ep = eps[row["episode_index"]]
        path = root / info["video_path"].format(video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"],
                                                file_index=ep[f"videos/{key}/file_index"])
        want = ep[f"videos/{key}/from_timestamp"] + row["timestamp"]
        with av.open(str(path)) as c:
            frame = min(c.decode(c.streams.video[0]), key=lambda f: abs(f.time - want))
        assert abs(frame.time - want) < 1e-4  # LeRobot's default tolerance
        out.append(frame.to_ndarray(format="rgb24"))
    return np.stack(out)


def test_export_writes_lerobot_v30(maze, tmp_path, capsys):
    out = tmp_path / "lr"
    assert run_cli("export", maze, "--format", "lerobot", "--out", out) == 0
    assert "note: action: from the sidecar 'actions', int16 [1] a frame" in capsys.readouterr().out
    src = open_dataset(maze)
    n, e = src.num_frames, src.num_episodes
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert files == ["data/chunk-000/file-000.parquet", "meta/data_tools_export.json",
                     "meta/episodes/chunk-000/file-000.parquet", "meta/info.json", "meta/stats.json",
                     "meta/tasks.parquet", "videos/observation.image/chunk-000/file-000.mp4"]
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 15
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (e, n, 1)
    assert info["splits"] == {"train": f"0:{e}"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    feats = info["features"]
    assert feats["observation.image"]["dtype"] == "video" and feats["observation.image"]["shape"] == [64, 64, 3]
    assert feats["observation.image"]["info"]["video.pix_fmt"] == "yuv420p"
    assert feats["action"] == {"dtype": "int16", "shape": [1], "names": None}
    assert "observation.state" not in feats  # the maze has no state sidecar
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert data.column_names == ["action", "timestamp", "frame_index", "episode_index", "index", "task_index"]
    assert set(data.column_names) | {"observation.image"} == set(feats)
    np.testing.assert_array_equal(data["action"].to_numpy(), src.sidecar("actions"))
    np.testing.assert_array_equal(data["index"].to_numpy(), np.arange(n))
    ep_of, _ = src.episodes.per_frame(n)
    np.testing.assert_array_equal(data["episode_index"].to_numpy(), ep_of)
    frame_index = np.arange(n) - src.episodes.starts[ep_of]
    np.testing.assert_array_equal(data["frame_index"].to_numpy(), frame_index)
    np.testing.assert_allclose(data["timestamp"].to_numpy(), frame_index / 15, atol=1e-6)
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert eps["length"] == src.episodes.lengths.tolist() and eps["tasks"] == [["reach the goal"]] * e
    assert eps["dataset_from_index"] == src.episodes.starts.tolist()
    assert eps["dataset_to_index"] == src.episodes.stops.tolist()
    np.testing.assert_allclose(eps["videos/observation.image/from_timestamp"], src.episodes.starts / 15)
    np.testing.assert_allclose(eps["videos/observation.image/to_timestamp"], src.episodes.stops / 15)
    stats = json.loads((out / "meta/stats.json").read_text())
    frames = src.frames[:].astype(np.float64) / 255
    img = stats["observation.image"]
    assert np.asarray(img["mean"]).shape == (3, 1, 1) and img["count"] == [n]
    np.testing.assert_allclose(np.asarray(img["mean"]).ravel(), frames.mean(axis=(0, 1, 2)))
    np.testing.assert_allclose(np.asarray(img["std"]).ravel(), frames.std(axis=(0, 1, 2)), atol=1e-9)
    np.testing.assert_allclose(np.asarray(img["max"]).ravel(), frames.max(axis=(0, 1, 2)))
    a = src.sidecar("actions")
    assert stats["action"] == {"min": [a.min()], "max": [a.max()], "mean": [pytest.approx(a.mean())],
                               "std": [pytest.approx(a.std())], "count": [n]}
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert set(stats[k]) == {"min", "max", "mean", "std", "count"}
    assert eps["stats/action/count"] == [[int(x)] for x in src.episodes.lengths]
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert tasks.to_pydict() == {"task_index": [0], "task": ["reach the goal"]}
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # pandas: task is the index
    with av.open(str(out / "videos/observation.image/chunk-000/file-000.mp4")) as c:
        s = c.streams.video[0]
        assert (s.codec_context.name, s.codec_context.pix_fmt, s.frames) == ("h264", "yuv420p", n)
    assert psnr(decode_like_lerobot(out), src.frames[:]) > 26  # LeRobot's way of finding frames finds ours


# Measured (libx264 crf 18, the 63 frames of the 3 maze episodes collected above): at --video-scale 1
# (64x64, chroma at 32x32) 27.9 dB, every frame 27.1-28.8 dB; at --video-scale 2 45.8 dB, every frame
# 44.6-47.5 dB. A maze frame against the one a step later is 27.2-27.8 dB (the agent moved a cell), so
# only the scale-2 threshold (42 dB, 2.6 dB below the lowest frame) also proves every frame is in its
# place; at scale 1 the threshold (26 dB) bounds the codec loss and the frames' places come from the
# scale-2 run, the same code with another video.
ROUND_TRIP_PSNR = {1: 26.0, 2: 42.0}


@pytest.mark.parametrize("scale", [1, 2])
def test_round_trip_keeps_episodes_actions_and_frames(maze, tmp_path, capsys, scale):
    out = tmp_path / "lr"
    assert run_cli("export", maze, "--format", "lerobot", "--out", out, "--video-scale", scale) == 0
    info = json.loads((out / "meta/info.json").read_text())
    assert info["features"]["observation.image"]["shape"] == [64 * scale, 64 * scale, 3]
    summary = ingest_json(capsys, out, "--out", tmp_path / "back")
    src, back = open_dataset(maze), open_dataset(tmp_path / "back")
    np.testing.assert_array_equal(back.episodes.starts, src.episodes.starts)
    np.testing.assert_array_equal(back.episodes.stops, src.episodes.stops)
    assert back.sidecar_names == ["action"] and back.fps == src.fps
    np.testing.assert_array_equal(back.sidecar("action"), src.sidecar("actions"))
    assert back.sidecar("action").dtype == src.sidecar("actions").dtype
    per_frame = [psnr(a, b) for a, b in zip(back.frames[:], src.frames[:], strict=True)]
    assert min(per_frame) >= ROUND_TRIP_PSNR[scale], min(per_frame)
    if scale == 2:  # every frame nearer its own original than any other frame that differs from it
        for i, f in enumerate(back.frames[:]):
            differ = [j for j in range(src.num_frames) if not np.array_equal(src.frames[j], src.frames[i])]
            assert max(psnr(f, src.frames[j]) for j in differ) < ROUND_TRIP_PSNR[2] - 10
    assert "frames from camera observation.image (its only camera)" in "\n".join(summary["notes"])


def test_an_ingested_lerobot_dataset_exports_its_action_and_state(tmp_path, capsys):
    made = make_lerobot(tmp_path / "lr")
    ingest_json(capsys, tmp_path / "lr", "--out", tmp_path / "ds", "--camera", WRIST)
    assert run_cli("export", tmp_path / "ds", "--format", "lerobot", "--out", tmp_path / "again",
                   "--with-sidecar", "--task", "pick") == 0
    data = pq.read_table(tmp_path / "again/data/chunk-000/file-000.parquet")
    assert data.column_names[:4] == ["action", "observation.state", "next_done", "next_reward"]
    np.testing.assert_array_equal(column_to_numpy(data["action"]), made["columns"]["action"])
    np.testing.assert_array_equal(column_to_numpy(data["observation.state"]), made["columns"]["observation.state"])
    feats = json.loads((tmp_path / "again/meta/info.json").read_text())["features"]
    assert feats["observation.state"] == {"dtype": "float32", "shape": [3], "names": ["state_0", "state_1", "state_2"]}
    assert feats["next_done"]["dtype"] == "bool"
    assert pq.read_table(tmp_path / "again/meta/tasks.parquet")["task"].to_pylist() == ["pick"]
    summary = ingest_json(capsys, tmp_path / "again", "--out", tmp_path / "back")
    back = open_dataset(tmp_path / "back")
    assert back.episodes.lengths.tolist() == list(LENGTHS)
    np.testing.assert_array_equal(back.sidecar("observation_state"), made["columns"]["observation.state"])
    assert summary["frames"] == sum(LENGTHS)
    # and to OGBench: LeRobot's action becomes the npz's actions, not a placeholder
    assert run_cli("export", tmp_path / "ds", "--format", "npz", "--out", tmp_path / "lr.npz") == 0
    assert "actions: from the dataset's sidecar 'action', float32 [18, 2]" in capsys.readouterr().out
    with np.load(tmp_path / "lr.npz") as z:
        assert "actions_placeholder" not in z.files
        np.testing.assert_array_equal(z["actions"], made["columns"]["action"])
        np.testing.assert_array_equal(np.flatnonzero(z["terminals"]), np.cumsum(LENGTHS) - 1)


def test_export_replaces_only_an_export_of_ours(maze, tmp_path, capsys):
    out = tmp_path / "lr"
    assert run_cli("export", maze, "--format", "lerobot", "--out", out) == 0
    assert run_cli("export", maze, "--format", "lerobot", "--out", out, "--video-scale", "2") == 0  # ours: replaced
    assert json.loads((out / "meta/info.json").read_text())["features"]["observation.image"]["shape"][0] == 128
    (out / "meta" / "notes.txt").write_text("mine")
    before = tree_bytes(out)
    expect_cli_error(capsys, ["export", maze, "--format", "lerobot", "--out", out], "notes.txt", "not part of")
    assert tree_bytes(out) == before
    other = tmp_path / "someone"
    (other / "meta").mkdir(parents=True)
    (other / "meta" / "info.json").write_text("{}")
    expect_cli_error(capsys, ["export", maze, "--format", "lerobot", "--out", other], "not a LeRobot export")
    assert (other / "meta" / "info.json").read_text() == "{}"
    expect_cli_error(capsys, ["export", maze, "--format", "lerobot", "--out", maze / "lr"], "inside the dataset")
    expect_cli_error(capsys, ["export", maze, "--format", "lerobot", "--out", out, "--compress"], "--compress")
    expect_cli_error(capsys, ["export", maze, "--format", "npz", "--out", tmp_path / "x.npz", "--video-scale", "2"],
                     "--video-scale applies to --format lerobot")
    (tmp_path / "empty").mkdir()
    assert run_cli("export", maze, "--format", "lerobot", "--out", tmp_path / "empty") == 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


def test_a_failed_export_leaves_nothing(maze, tmp_path, monkeypatch):
    import data_tools.lerobot.writer as lr

    def boom(*args, **kwargs):
        raise RuntimeError("encoder died")

    monkeypatch.setattr(lr, "_tasks_table", boom)
    with pytest.raises(RuntimeError, match="encoder died"):
        lr.export_lerobot(maze, tmp_path / "lr")
    assert list(tmp_path.iterdir()) == []
