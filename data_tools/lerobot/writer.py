"""Writing LeRobot v3.0 (``data-tools export --format lerobot``): one chunk and file of each kind.

:func:`export_lerobot` checks the target and builds the folder beside it; :func:`_write_lerobot`
writes its files one step each: the video, the data, the episodes, the tasks, info.json,
stats.json and the marker that lists them.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from data_tools.lerobot.format import (
    BOOKKEEPING_COLUMNS,
    CHUNKS_SIZE,
    DATA_PATH,
    DEFAULT_TASK,
    EPISODES_PATH,
    EXPORT_COLUMNS,
    EXPORT_MARKER,
    IMAGE_KEY,
    INFO_PATH,
    VIDEO_PATH,
    _feature,
)
from vision_mscp import __version__
from vision_mscp.errors import UserError


def _feature_stats(values: np.ndarray) -> dict[str, list]:
    """LeRobot's per-feature statistics over the rows of ``values`` (N, ...): min, max, mean, std, count."""
    v = values.astype(np.float64).reshape(len(values), -1)
    return {"min": v.min(axis=0).tolist(), "max": v.max(axis=0).tolist(), "mean": v.mean(axis=0).tolist(),
            "std": v.std(axis=0).tolist(), "count": [len(values)]}


class _ImageStats:
    """Per-channel min, max, mean and std of frames in [0, 1], shaped (3, 1, 1) as LeRobot's image statistics."""

    def __init__(self) -> None:
        self.n = 0
        self.pixels = 0
        self.sum = np.zeros(3)
        self.sumsq = np.zeros(3)
        self.min = np.full(3, np.inf)
        self.max = np.full(3, -np.inf)

    def add(self, frames: np.ndarray) -> None:
        px = frames.reshape(-1, 3).astype(np.float64) / 255.0
        self.n += len(frames)
        self.pixels += len(px)
        self.sum += px.sum(axis=0)
        self.sumsq += (px * px).sum(axis=0)
        self.min = np.minimum(self.min, px.min(axis=0))
        self.max = np.maximum(self.max, px.max(axis=0))

    def result(self) -> dict[str, list]:
        mean = self.sum / self.pixels
        std = np.sqrt(np.maximum(self.sumsq / self.pixels - mean * mean, 0.0))

        def c11(v: np.ndarray) -> list:
            return [[[float(x)]] for x in v]

        return {"min": c11(self.min), "max": c11(self.max), "mean": c11(mean), "std": c11(std), "count": [self.n]}


def _export_columns(ds, with_sidecar: bool) -> tuple[dict[str, np.ndarray], list[str]]:
    """The per-frame LeRobot features taken from the dataset's sidecars, and a note on each."""
    names = set(ds.sidecar_names)
    columns: dict[str, np.ndarray] = {}
    source: dict[str, str] = {}
    notes: list[str] = []
    missing: list[str] = []
    for feature, candidates in EXPORT_COLUMNS:
        name = next((c for c in candidates if c in names), None)
        if name is None:
            missing.append(f"{feature}: not written (the dataset has no {' or '.join(repr(c) for c in candidates)} "
                         "sidecar)")
            continue
        columns[feature], source[feature] = np.asarray(ds.sidecar(name)), name
    if with_sidecar:
        for name in ds.sidecar_names:
            if name in source.values():
                continue
            if name in BOOKKEEPING_COLUMNS or name == IMAGE_KEY or name in columns:
                raise UserError(f"{ds.root}: sidecar {name!r} clashes with a LeRobot column; rename it")
            columns[name], source[name] = np.asarray(ds.sidecar(name)), name
    for feature, arr in list(columns.items()):
        if arr.dtype.kind not in "biuf" or arr.ndim > 2:
            del columns[feature]
            notes.append(f"{feature}: not written (sidecar {source[feature]!r} is {arr.dtype} of shape "
                         f"{list(arr.shape[1:])} a frame; LeRobot columns written here are numbers or vectors)")
            continue
        notes.append(f"{feature}: from the sidecar {source[feature]!r}, {arr.dtype} {list(arr.shape[1:]) or [1]} a frame")
    return columns, notes + missing


def _arrow_column(arr: np.ndarray):
    import pyarrow as pa

    if arr.ndim == 1:
        return pa.array(arr)
    return pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(arr).reshape(-1)), int(arr.shape[1]))


def _tasks_table(task: str):
    """meta/tasks.parquet as LeRobot writes it with pandas: the task strings are the index (named ``task``)."""
    import pyarrow as pa

    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array([task], pa.string())})
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def check_export_target(out: Path, source_root: Path) -> None:
    """Refuse an ``--out`` that is a link, a file, the dataset (or inside it, or holding it), or a folder not ours.

    A folder that ``data-tools export --format lerobot`` wrote (``meta/data_tools_export.json``
    lists every file in it) or an empty folder is replaced; anything else would be lost.
    """
    if out.is_symlink():
        raise UserError(f"{out}: is a symbolic link; give the folder itself or another --out (nothing was touched)")
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file, not a folder; choose another --out (nothing was touched)")
    target, src = Path(os.path.realpath(out)), Path(os.path.realpath(source_root))
    if target == src or src in target.parents or target in src.parents:
        raise UserError(f"{out}: is, holds or lies inside the dataset {source_root}; choose an --out beside it "
                        "(nothing was touched)")
    if not out.exists() or not any(out.iterdir()):
        return
    marker = out / EXPORT_MARKER
    try:
        mine = json.loads(marker.read_text())
    except (OSError, ValueError):
        mine = None
    if not isinstance(mine, dict) or (mine.get("writer") or {}).get("tool") != "data-tools export" \
            or not isinstance(mine.get("files"), list):
        raise UserError(f"{out}: already exists and is not a LeRobot export of data-tools (no {EXPORT_MARKER}); move "
                        "it away or choose another --out (nothing was touched)")
    files = {str(f) for f in mine["files"]} | {EXPORT_MARKER}
    folders = {p.as_posix() for f in files for p in Path(f).parents if p.as_posix() != "."}
    for dirpath, dirnames, filenames in os.walk(out):
        rel_dir = Path(dirpath).relative_to(out)
        for name in dirnames + filenames:
            rel = (rel_dir / name).as_posix()
            is_dir = name in dirnames and not (Path(dirpath) / name).is_symlink()
            if (rel in folders) if is_dir else (rel in files):
                continue
            raise UserError(f"{out / rel}: is not part of the LeRobot export {out}, which would be replaced; move it "
                            "out first (nothing was touched)")


def export_lerobot(path: str | os.PathLike, out: str | os.PathLike, *, fps: float | None = None, video_scale: int = 1,
                   task: str = DEFAULT_TASK, with_sidecar: bool = False, notes: list[str] | None = None) -> Path:
    """Write the dataset at ``path`` as a LeRobot v3.0 dataset folder ``out``, atomically.

    One chunk and file each: ``data/chunk-000/file-000.parquet`` (``index``, ``episode_index``,
    ``frame_index``, ``timestamp``, ``task_index``, and ``action`` / ``observation.state`` from the
    sidecars, see :data:`EXPORT_COLUMNS`; with ``with_sidecar`` every other sidecar under its own
    name), ``meta/episodes/chunk-000/file-000.parquet``, the frames as ``observation.image`` in
    ``videos/observation.image/chunk-000/file-000.mp4`` (H.264, yuv420p, ``video_scale`` times
    upscaled with nearest neighbour), ``meta/info.json``, ``meta/stats.json`` and
    ``meta/tasks.parquet`` (the one ``task``). The folder is built beside ``out`` and renamed onto
    it; an existing ``out`` must be an export of ours (or empty). Notes are appended to ``notes``.
    """
    from vision_mscp.atomic import make_temp_dir_beside, replace_dir
    from vision_mscp.data.dataset import open_dataset

    ds = open_dataset(path)
    out = Path(out)
    check_export_target(out, ds.root)
    fps = float(fps or ds.fps or 0)
    if not fps:
        raise UserError(f"{ds.root}: the dataset records no frame rate (its sources had none or differ); give --fps F")
    if int(video_scale) != video_scale or video_scale < 1:
        raise UserError(f"--video-scale {video_scale}: must be a whole number >= 1")
    if ds.num_frames == 0:
        raise UserError(f"{ds.root}: the dataset has no frames; nothing to export")
    columns, what = _export_columns(ds, with_sidecar)
    tmp = make_temp_dir_beside(out)
    try:
        what += _write_lerobot(ds, tmp, fps, int(video_scale), task, columns)
        replace_dir(tmp, out)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if exc.errno != errno.ENOSPC:
            raise
        raise UserError(f"{out}: no space left on the device; free some space and export again "
                        "(nothing was written)") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if notes is not None:
        notes.extend(what)
    return out



def _write_lerobot(ds, root: Path, fps: float, scale: int, task: str, columns: dict[str, np.ndarray]) -> list[str]:
    """Write every file of the LeRobot v3.0 dataset into the (temporary) folder ``root``; notes on the video."""
    import pyarrow.parquet as pq

    n, starts, lengths = ds.num_frames, ds.episodes.starts, ds.episodes.lengths
    num_eps = len(starts)
    fps_json: float | int = int(fps) if float(fps).is_integer() else fps
    bookkeeping = _bookkeeping(n, starts, lengths, fps)
    per_frame = {**columns, **bookkeeping}
    video_rel, video, codec, whole, per_episode = _write_video(ds, root, fps, scale, bookkeeping["episode_index"],
                                                               num_eps)
    features = _features(video, codec, fps_json, per_frame, bookkeeping)
    _write_data(root, per_frame)
    stats = _write_episodes(root, starts, lengths, fps, task, per_frame, whole, per_episode)
    pq.write_table(_tasks_table(task), root / "meta" / "tasks.parquet")
    _write_info(root, num_eps, n, fps_json, features)
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=4) + "\n")
    _write_marker(root, ds)
    return [f"{IMAGE_KEY}: the frames, {codec} yuv420p {video.width}x{video.height}"
            + (f" ({scale}x nearest upscale)" if scale > 1 else "") + f" at {fps:g} fps in {video_rel}",
            f"{num_eps} episode(s), {n} frames, one task ({task!r})"]


def _bookkeeping(n: int, starts: np.ndarray, lengths: np.ndarray, fps: float) -> dict[str, np.ndarray]:
    """LeRobot's bookkeeping columns of ``n`` frames, in episodes of ``lengths`` frames from ``starts``."""
    num_eps = len(starts)
    return {
        "timestamp": ((np.arange(n) - np.repeat(starts, lengths)) / fps).astype(np.float32),
        "frame_index": np.arange(n, dtype=np.int64) - np.repeat(starts, lengths),
        "episode_index": np.repeat(np.arange(num_eps, dtype=np.int64), lengths),
        "index": np.arange(n, dtype=np.int64),
        "task_index": np.zeros(n, dtype=np.int64),
    }


def _write_video(ds, root: Path, fps: float, scale: int, episode_of: np.ndarray, num_eps: int):
    """The frames as one H.264 file, episodes one after another, with image statistics on the way.

    Returns its path (relative to ``root``), what :func:`~vision_mscp.video.write_mp4` wrote, the
    codec's LeRobot name, and the :class:`_ImageStats` of all frames and of each of the ``num_eps`` episodes.
    """
    from vision_mscp.video import write_mp4

    n = ds.num_frames
    whole, per_episode = _ImageStats(), [_ImageStats() for _ in range(num_eps)]

    def frames() -> Iterator[np.ndarray]:
        block = 256
        for s in range(0, n, block):
            chunk = np.asarray(ds.frames[s : s + block])
            whole.add(chunk)
            eps = episode_of[s : s + len(chunk)]
            for e in np.unique(eps):
                per_episode[e].add(chunk[eps == e])
            yield from chunk

    video_rel = VIDEO_PATH.format(video_key=IMAGE_KEY, chunk_index=0, file_index=0)
    video = write_mp4(root / video_rel, frames(), fps, scale=scale)
    if video.frames != n:
        raise RuntimeError(f"{video_rel}: wrote {video.frames} frames of {n}")
    codec = {"libx264": "h264", "libopenh264": "h264"}.get(video.codec, video.codec)
    return video_rel, video, codec, whole, per_episode


def _features(video, codec: str, fps_json: float | int, per_frame: dict[str, np.ndarray],
              bookkeeping: dict[str, np.ndarray]) -> dict[str, dict]:
    """info.json's ``features``: the video feature ``observation.image``, then every per-frame column."""
    features = {IMAGE_KEY: {
        "dtype": "video", "shape": [video.height, video.width, 3], "names": ["height", "width", "channels"],
        "info": {"video.height": video.height, "video.width": video.width, "video.codec": codec,
                 "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps_json,
                 "video.channels": 3, "has_audio": False},
    }}
    features.update({k: _feature(k, v) for k, v in per_frame.items()})
    for k in bookkeeping:
        features[k]["names"] = None
    return features


def _write_data(root: Path, per_frame: dict[str, np.ndarray]) -> None:
    """data/chunk-000/file-000.parquet: one row per frame, one column per feature but the video."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    data_rel = DATA_PATH.format(chunk_index=0, file_index=0)
    (root / data_rel).parent.mkdir(parents=True)
    pq.write_table(pa.table({k: _arrow_column(v) for k, v in per_frame.items()}), root / data_rel)


def _write_episodes(root: Path, starts: np.ndarray, lengths: np.ndarray, fps: float, task: str,
                    per_frame: dict[str, np.ndarray], whole: _ImageStats,
                    per_episode: list[_ImageStats]) -> dict[str, dict]:
    """The episodes, with their statistics, as LeRobot's meta/episodes/chunk-000/file-000.parquet; the whole's stats."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    num_eps = len(starts)
    stops = starts + lengths
    ep_table: dict[str, list] = {
        "episode_index": list(range(num_eps)),
        "tasks": [[task] for _ in range(num_eps)],
        "length": lengths.tolist(),
        "data/chunk_index": [0] * num_eps,
        "data/file_index": [0] * num_eps,
        "dataset_from_index": starts.tolist(),
        "dataset_to_index": stops.tolist(),
        f"videos/{IMAGE_KEY}/chunk_index": [0] * num_eps,
        f"videos/{IMAGE_KEY}/file_index": [0] * num_eps,
        f"videos/{IMAGE_KEY}/from_timestamp": (starts / fps).tolist(),
        f"videos/{IMAGE_KEY}/to_timestamp": (stops / fps).tolist(),
        "meta/episodes/chunk_index": [0] * num_eps,
        "meta/episodes/file_index": [0] * num_eps,
    }
    stats = {IMAGE_KEY: whole.result(), **{k: _feature_stats(v) for k, v in per_frame.items()}}
    ep_stats = [{IMAGE_KEY: per_episode[e].result(),
                 **{k: _feature_stats(v[starts[e] : stops[e]]) for k, v in per_frame.items()}} for e in range(num_eps)]
    for key in stats:
        for stat in stats[key]:
            ep_table[f"stats/{key}/{stat}"] = [s[key][stat] for s in ep_stats]
    episodes_rel = EPISODES_PATH.format(chunk_index=0, file_index=0)
    (root / episodes_rel).parent.mkdir(parents=True)
    int_cols = {k for k in ep_table if not k.startswith("stats/") and k != "tasks" and "timestamp" not in k}
    pq.write_table(pa.table({k: pa.array(v, pa.int64()) if k in int_cols else pa.array(v)
                             for k, v in ep_table.items()}), root / episodes_rel)
    return stats


def _write_info(root: Path, num_eps: int, n: int, fps_json: float | int, features: dict[str, dict]) -> None:
    """meta/info.json: the version, the totals, the frame rate, the file-name templates and the features."""
    info = {
        "codebase_version": "v3.0",
        "robot_type": None,
        "total_episodes": num_eps,
        "total_frames": n,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps_json,
        "splits": {"train": f"0:{num_eps}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": features,
    }
    (root / INFO_PATH).write_text(json.dumps(info, indent=4) + "\n")


def _write_marker(root: Path, ds) -> None:
    """meta/data_tools_export.json: marks the folder as ours and lists every file written before it."""
    written = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    (root / EXPORT_MARKER).write_text(json.dumps({
        "writer": {"tool": "data-tools export", "version": __version__},
        "format": "LeRobot v3.0",
        "source": str(ds.root.resolve()),
        "files": written,
    }, indent=2) + "\n")
