"""LeRobot datasets: read v3.0 and v2.1 (``data-tools ingest ROOT``), write v3.0 (``data-tools export --format lerobot``).

The layouts, as LeRobot publishes them (``lerobot/datasets/utils.py``; docs/interchange.md):

* **v3.0**: many episodes per file. ``data/chunk-XXX/file-XXX.parquet`` holds one row per frame
  (``index``, ``episode_index``, ``frame_index``, ``timestamp``, ``task_index``, ``action``,
  ``observation.state``, ...); each camera (a feature of dtype ``video``) is one MP4 per chunk file,
  ``videos/<key>/chunk-XXX/file-XXX.mp4``, episodes one after another; ``meta/episodes/chunk-XXX/
  file-XXX.parquet`` has a row per episode with its ``length`` and, per camera,
  ``videos/<key>/{chunk_index, file_index, from_timestamp, to_timestamp}``: where in which file it
  lies. LeRobot reads frame ``t`` of an episode at ``from_timestamp + timestamp`` seconds.
* **v2.1**: one parquet and one MP4 per camera and episode (``data/chunk-000/episode_000000.parquet``,
  ``videos/chunk-000/<key>/episode_000000.mp4``) and ``meta/episodes.jsonl`` (``length`` of each).

Both have ``meta/info.json`` with ``codebase_version``, ``fps``, ``features`` and the ``data_path`` /
``video_path`` templates. Reading keeps every episode: the frames of one camera (``--camera``,
default the first video feature), cut at ``round(from_timestamp * fps)`` .. ``round(to_timestamp *
fps)`` and checked against the episode's ``length`` and the decoded frames' own timestamps; and
every numeric per-frame column as a sidecar, aligned with the frames. Anything inconsistent is a
one-line :class:`~data_tools.readers.BadSourceError` naming the file and the episode.
"""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import re
import shutil
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vision_mscp import __version__
from vision_mscp.errors import UserError

#: the ``codebase_version`` s that ``data-tools ingest`` reads
SUPPORTED_VERSIONS = ("v3.0", "v2.1")
INFO_PATH = "meta/info.json"
_LEGACY_INFO_PATH = "meta_data/info.json"  # LeRobot v1.x
#: per-frame columns that place a row (never sidecars): LeRobot's DEFAULT_FEATURES
BOOKKEEPING_COLUMNS = ("index", "episode_index", "frame_index", "timestamp", "task_index")
#: values a row of a sidecar may hold (as for .npz ground truth)
MAX_ROW_VALUES = 256
_ROOT_SEARCH_DEPTH = 5  # videos/<key>/chunk-000/file-000.mp4 lies 4 folders below its root

# What export writes (LeRobot v3.0's defaults, lerobot/datasets/utils.py)
IMAGE_KEY = "observation.image"
DEFAULT_TASK = "reach the goal"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
#: the file that marks a folder as written by ``data-tools export --format lerobot`` (and lists its files)
EXPORT_MARKER = "meta/data_tools_export.json"
#: LeRobot feature <- our sidecars, first found wins (``action`` / ``observation_state``: a LeRobot ingest)
EXPORT_COLUMNS = (("action", ("actions", "action")), ("observation.state", ("state", "observation_state")))


# ---------------------------------------------------------------------------------------------
# Finding a dataset root


def _info_of(folder: Path) -> tuple[Path, object] | None:
    """(info.json path, its parsed content or None where unreadable) of a would-be LeRobot root."""
    for rel in (INFO_PATH, _LEGACY_INFO_PATH):
        p = folder / rel
        if p.is_file():
            try:
                return p, json.loads(p.read_text())
            except (OSError, ValueError):
                return p, None
    return None


def is_lerobot_root(folder: str | os.PathLike) -> bool:
    """Whether ``folder`` is the root of a LeRobot dataset: its ``meta/info.json`` names a ``codebase_version``.

    An info.json that cannot be parsed counts where the folder also has LeRobot's ``data/`` (the read
    then says what is wrong with it); our own datasets' ``meta/info.json`` has no ``codebase_version``.
    """
    folder = Path(folder)
    found = _info_of(folder)
    if found is None:
        return False
    info = found[1]
    if info is None:
        return (folder / "data").is_dir()
    return isinstance(info, dict) and "codebase_version" in info


def enclosing_lerobot_root(path: str | os.PathLike) -> Path | None:
    """The LeRobot dataset root that ``path`` lies inside (a few folders up), or None."""
    for parent in list(Path(os.path.abspath(path)).parents)[:_ROOT_SEARCH_DEPTH]:
        if is_lerobot_root(parent):
            return parent
    return None


# ---------------------------------------------------------------------------------------------
# Reading the metadata and the per-frame columns


@dataclass
class Episode:
    """Where one episode's frames lie: ``length`` frames from frame ``start`` of ``video``."""

    index: int
    length: int
    video: Path
    start: int
    whole_file: bool  # v2.1: the video holds exactly this episode
    where: Path  # the metadata file that describes it (for messages)
    rows: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # its rows of the data, in frame order


@dataclass
class LeRobotDataset:
    """What :func:`read_lerobot` found: the episodes, the camera, the sidecar columns."""

    root: Path
    version: str
    fps: float
    camera: str
    cameras: list[str]
    image_features: list[str]
    episodes: list[Episode]
    sidecar: dict[str, np.ndarray]  # sidecar name -> one row per data row
    names: dict[str, str]  # sidecar name -> column name
    skipped: list[tuple[str, str]]  # (column, why it is not kept)
    files: list[Path]  # every file read (for the sha256 of the source)
    notes: list[str] = field(default_factory=list)


def _one_line(exc: BaseException) -> str:
    """An error's words on one line (FFmpeg's without PyAV's errno and file name)."""
    return " ".join(str(getattr(exc, "strerror", None) or exc).split()).rstrip(".") or type(exc).__name__


def _bad(message: str):
    from data_tools.readers import BadSourceError

    return BadSourceError(message)


def _read_json(path: Path, what: str = "") -> object:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise _bad(f"{path}: missing; the LeRobot dataset is incomplete (download it again)") from None
    except (OSError, ValueError) as exc:
        raise _bad(f"{path}: not valid JSON{what} ({_one_line(exc)}); the LeRobot metadata is corrupt") from None


def _number(info: dict, key: str, info_path: Path, positive: bool = True) -> float:
    v = info.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or (positive and v <= 0):
        raise _bad(f"{info_path}: {key!r} is {v!r}, not a positive number; the LeRobot metadata is corrupt")
    return float(v)


def _inside(root: Path, rel: str, info_path: Path) -> Path:
    path = root / rel
    if Path(os.path.abspath(root)) not in Path(os.path.abspath(path)).parents:
        raise _bad(f"{info_path}: the path {rel!r} leads outside the dataset; the LeRobot metadata is corrupt")
    return path


def _template(root: Path, info: dict, key: str, info_path: Path, **fields) -> Path:
    tpl = info.get(key)
    if not isinstance(tpl, str):
        raise _bad(f"{info_path}: no {key!r} template; the LeRobot metadata is corrupt")
    try:
        rel = tpl.format(**fields)
    except (KeyError, IndexError, ValueError) as exc:
        raise _bad(f"{info_path}: the {key!r} template {tpl!r} does not fit LeRobot "
                   f"{info.get('codebase_version')} ({_one_line(exc)}); the LeRobot metadata is corrupt") from None
    return _inside(root, rel, info_path)


def _read_parquet(path: Path, columns: list[str] | None = None):
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path, columns=columns)
    except FileNotFoundError:
        raise _bad(f"{path}: missing; the LeRobot dataset is incomplete (download it again)") from None
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise _bad(f"{path}: cannot read the parquet file ({_one_line(exc)}); download it again") from None


def read_lerobot(root: str | os.PathLike, camera: str | None = None) -> LeRobotDataset:
    """Read a LeRobot v3.0 or v2.1 dataset's metadata and per-frame columns (not its frames).

    ``camera`` is the video feature to take frames from (default: the first in info.json).
    Raises a one-line :class:`~data_tools.readers.BadSourceError` for another version, a camera
    that is not there, a missing or unreadable file, or an episode whose metadata, rows and video
    disagree on its length.
    """
    root = Path(root)
    found = _info_of(root)
    if found is None:
        raise _bad(f"{root}: no {INFO_PATH}; not a LeRobot dataset root")
    info_path = found[0]
    info = _read_json(info_path)
    if not isinstance(info, dict):
        raise _bad(f"{info_path}: expected a JSON object; the LeRobot metadata is corrupt")
    version = info.get("codebase_version")
    if version not in SUPPORTED_VERSIONS:
        raise _bad(f"{info_path}: LeRobot codebase_version {version!r} is not supported; data-tools reads LeRobot "
                   f"{' and '.join(SUPPORTED_VERSIONS)} (convert the dataset with LeRobot's converter first)")
    fps = _number(info, "fps", info_path)
    features = info.get("features")
    if not isinstance(features, dict) or not all(isinstance(f, dict) for f in features.values()):
        raise _bad(f"{info_path}: 'features' is not a mapping of feature names to descriptions; the LeRobot "
                   "metadata is corrupt")
    cameras = [k for k, f in features.items() if f.get("dtype") == "video"]
    images = [k for k, f in features.items() if f.get("dtype") == "image"]
    if not cameras:
        also = f"; its image features ({', '.join(images)}), stored in the parquet files, are not read" if images else ""
        raise _bad(f"{info_path}: no video feature (dtype 'video') to take frames from{also}")
    if camera is None:
        camera = cameras[0]
    elif camera not in cameras:
        what = "an image feature stored in the parquet files (not read)" if camera in images else "not a feature"
        raise _bad(f"{root}: --camera {camera}: {what} of this LeRobot dataset; its cameras: {', '.join(cameras)}")
    if version == "v3.0":
        episodes, meta_files = _v30_episodes(root, info, info_path, camera, fps)
        data_files = sorted((root / "data").glob("*/*.parquet"))
        if not data_files:
            raise _bad(f"{root / 'data'}: no parquet files (data/chunk-XXX/file-XXX.parquet); the LeRobot dataset is "
                       "incomplete (download it again)")
    else:
        episodes, meta_files, data_files = _v21_episodes(root, info, info_path, camera)
    _check_totals(info, info_path, episodes)
    ep_of, frame_of, sidecar, names, skipped = _read_data(data_files, features)
    _assign_rows(root, episodes, ep_of, frame_of)
    out = LeRobotDataset(
        root=root, version=version, fps=fps, camera=camera, cameras=cameras, image_features=images,
        episodes=episodes, sidecar=sidecar, names=names, skipped=skipped,
        files=[info_path, *meta_files, *data_files, *sorted({e.video for e in episodes})],
    )
    extra = len(ep_of) - sum(e.length for e in episodes)
    if extra:
        out.notes.append(f"{root}: {extra} row(s) of the data files belong to no episode of the metadata; not ingested")
    return out


def _check_totals(info: dict, info_path: Path, episodes: list[Episode]) -> None:
    """Refuse metadata whose episode or frame totals disagree with the episodes listed (a partial download)."""
    for key, have in (("total_episodes", len(episodes)), ("total_frames", sum(e.length for e in episodes))):
        want = info.get(key)
        if isinstance(want, int) and not isinstance(want, bool) and want != have:
            raise _bad(f"{info_path}: {key} is {want}, but the episode metadata lists {have}; the LeRobot dataset is "
                       "incomplete or inconsistent (download it again)")


def _v30_episodes(root: Path, info: dict, info_path: Path, camera: str,
                  fps: float) -> tuple[list[Episode], list[Path]]:
    """The episodes of a v3.0 dataset (meta/episodes/*/*.parquet), in episode order, placed in the camera's files."""
    files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        raise _bad(f"{root / 'meta' / 'episodes'}: no parquet files (chunk-XXX/file-XXX.parquet); the LeRobot "
                   "dataset is incomplete (download it again)")
    prefix = f"videos/{camera}/"
    cols = ["episode_index", "length", *(prefix + k for k in ("chunk_index", "file_index", "from_timestamp",
                                                                "to_timestamp"))]
    import pyarrow.parquet as pq

    episodes: dict[int, Episode] = {}
    for path in files:
        try:
            present = set(pq.read_schema(path).names)
        except Exception as exc:  # pyarrow raises several kinds for a file that is not parquet
            raise _bad(f"{path}: cannot read the parquet file ({_one_line(exc)}); download it again") from None
        missing = [c for c in cols if c not in present]
        if missing:
            raise _bad(f"{path}: no column {missing[0]!r}; not LeRobot v3.0 episode metadata for camera {camera}")
        table = _read_parquet(path, cols).to_pydict()
        for i, e in enumerate(table["episode_index"]):
            values = [table[c][i] for c in cols]
            if any(v is None for v in values):
                raise _bad(f"{path}: episode {e}: a missing value in {cols[values.index(None)]!r}")
            e, length, chunk, file, t0, t1 = values
            e, length = int(e), int(length)
            if e in episodes:
                raise _bad(f"{path}: episode {e} is listed twice; the LeRobot metadata is corrupt")
            start, stop = round(float(t0) * fps), round(float(t1) * fps)
            if stop - start != length:
                raise _bad(f"{path}: episode {e}: its {camera} video spans {stop - start} frames ({float(t0):.4f} to "
                           f"{float(t1):.4f} s at {fps:g} fps) but its length is {length}; the LeRobot metadata is "
                           "inconsistent")
            if length < 1 or start < 0:
                raise _bad(f"{path}: episode {e}: length {length} from frame {start}; the LeRobot metadata is corrupt")
            video = _template(root, info, "video_path", info_path, video_key=camera, chunk_index=int(chunk),
                              file_index=int(file), episode_chunk=int(chunk), episode_index=e)
            episodes[e] = Episode(e, length, video, start, whole_file=False, where=path)
    return [episodes[e] for e in sorted(episodes)], files


def _v21_episodes(root: Path, info: dict, info_path: Path,
                  camera: str) -> tuple[list[Episode], list[Path], list[Path]]:
    """The episodes of a v2.1 dataset (meta/episodes.jsonl), each with its own parquet and video files."""
    path = root / "meta" / "episodes.jsonl"
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise _bad(f"{path}: missing; the LeRobot dataset is incomplete (download it again)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise _bad(f"{path}: cannot read it ({_one_line(exc)}); download it again") from None
    chunks = info.get("chunks_size", CHUNKS_SIZE)
    if isinstance(chunks, bool) or not isinstance(chunks, int) or chunks < 1:
        raise _bad(f"{info_path}: 'chunks_size' is {chunks!r}, not a positive whole number; the LeRobot metadata is corrupt")
    episodes: dict[int, Episode] = {}
    data_files = {}
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            e, length = row["episode_index"], row["length"]
            if isinstance(e, bool) or isinstance(length, bool) or not isinstance(e, int) or not isinstance(length, int):
                raise ValueError("episode_index and length must be whole numbers")
        except (ValueError, KeyError, TypeError) as exc:
            raise _bad(f"{path}: line {n}: not an episode entry ({_one_line(exc)}); the LeRobot metadata is corrupt") from None
        if e in episodes:
            raise _bad(f"{path}: episode {e} is listed twice; the LeRobot metadata is corrupt")
        if length < 1:
            raise _bad(f"{path}: episode {e}: length {length}; the LeRobot metadata is corrupt")
        where = dict(episode_chunk=e // chunks, episode_index=e, chunk_index=e // chunks, file_index=e)
        video = _template(root, info, "video_path", info_path, video_key=camera, **where)
        data_files[e] = _template(root, info, "data_path", info_path, **where)
        episodes[e] = Episode(e, length, video, 0, whole_file=True, where=path)
    if not episodes:
        raise _bad(f"{path}: lists no episodes; nothing to ingest")
    order = sorted(episodes)
    return [episodes[e] for e in order], [path], [data_files[e] for e in order]


def column_to_numpy(col) -> np.ndarray | str:
    """A pyarrow column of numbers (or of equal-length lists of them, nested) as a numpy array (rows, ...).

    Returns the reason instead where it is not one: text, images (structs), missing values, rows of
    different lengths.
    """
    import pyarrow as pa
    import pyarrow.compute as pc

    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    n, shape = len(arr), []
    while pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type) or pa.types.is_fixed_size_list(arr.type):
        if arr.null_count:
            return "has missing values"
        lengths = pc.list_value_length(arr).to_numpy(zero_copy_only=False)
        if len(lengths) and (lengths != lengths[0]).any():
            return "rows of different lengths"
        shape.append(int(lengths[0]) if len(lengths) else 0)
        arr = pc.list_flatten(arr)
    t = arr.type
    if not (pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t)):
        what = "images or other structures" if pa.types.is_struct(t) else f"{t} values"
        return f"{what}, not numbers"
    if arr.null_count:
        return "has missing values"
    values = arr.to_numpy(zero_copy_only=False)
    return values.reshape(n, *shape)


def sidecar_name(column: str) -> str:
    """The sidecar name of a LeRobot column: every character but letters, digits and ``_`` becomes ``_``."""
    return re.sub(r"[^A-Za-z0-9_]", "_", column)


def _schema_reason(t) -> str | None:
    """Why a column of arrow type ``t`` cannot be a sidecar, read from its type alone (None: it may be one)."""
    import pyarrow as pa

    while pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
        t = t.value_type
    if pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t):
        return None
    return f"{'images or other structures' if pa.types.is_struct(t) else f'{t} values'}, not numbers"


def _read_data(files: list[Path], features: dict) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray],
                                                            dict[str, str], list[tuple[str, str]]]:
    """episode_index and frame_index of every data row, the numeric columns as sidecars, the columns left out.

    Columns that cannot be sidecars by their type (images stored in the parquet, text) are never read.
    """
    import pyarrow.parquet as pq

    try:
        schema = pq.read_schema(files[0])
    except FileNotFoundError:
        raise _bad(f"{files[0]}: missing; the LeRobot dataset is incomplete (download it again)") from None
    except Exception as exc:  # pyarrow raises several kinds for a file that is not parquet
        raise _bad(f"{files[0]}: cannot read the parquet file ({_one_line(exc)}); download it again") from None
    for need in ("episode_index", "frame_index"):
        if need not in schema.names:
            raise _bad(f"{files[0]}: no column {need!r}; not a LeRobot data file")
    skipped: list[tuple[str, str]] = []
    parts: dict[str, list[np.ndarray]] = {}
    for c in schema.names:
        if c in BOOKKEEPING_COLUMNS or c.startswith("__index_level"):
            continue
        why = _schema_reason(schema.field(c).type)
        if why is not None and (features.get(c) or {}).get("dtype") == "image":
            why = "an image feature stored in the parquet files (only video features are read as frames)"
        if why is None:
            parts[c] = []
        else:
            skipped.append((c, why))
    ep_parts, frame_parts = [], []
    for path in files:
        try:
            present = set(pq.read_schema(path).names)
        except FileNotFoundError:
            raise _bad(f"{path}: missing; the LeRobot dataset is incomplete (download it again)") from None
        except Exception as exc:  # pyarrow raises several kinds for a file that is not parquet
            raise _bad(f"{path}: cannot read the parquet file ({_one_line(exc)}); download it again") from None
        wanted = ["episode_index", "frame_index", *parts]
        missing = [c for c in wanted if c not in present]
        if missing:
            raise _bad(f"{path}: no column {missing[0]!r}, which {files[0].name} has; the LeRobot data files disagree")
        table = _read_parquet(path, wanted)
        if table.num_rows == 0:
            continue
        for c, out in (("episode_index", ep_parts), ("frame_index", frame_parts)):
            v = column_to_numpy(table[c])
            if isinstance(v, str) or v.ndim != 1 or v.dtype.kind not in "iu":
                raise _bad(f"{path}: column {c!r} is not whole numbers, one a row; not a LeRobot data file")
            out.append(v.astype(np.int64))
        for c in list(parts):
            v = column_to_numpy(table[c])
            why = v if isinstance(v, str) else None
            if why is None and int(np.prod(v.shape[1:])) > MAX_ROW_VALUES:
                why = f"{int(np.prod(v.shape[1:]))} values a frame, more than the {MAX_ROW_VALUES} of ground truth"
            if why is None and parts[c] and v.shape[1:] != parts[c][0].shape[1:]:
                why = f"rows of shape {list(v.shape[1:])} in {path.name} but {list(parts[c][0].shape[1:])} before"
            if why is not None:
                skipped.append((c, why))
                del parts[c]
                continue
            parts[c].append(v)
    names: dict[str, str] = {}
    for c in parts:
        name = sidecar_name(c)
        if not name.strip("_"):
            raise _bad(f"{files[0]}: column {c!r} has no letters or digits to name its sidecar after; rename it")
        if name in names:
            raise _bad(f"{files[0]}: columns {names[name]!r} and {c!r} would both become sidecar {name!r}; rename one")
        names[name] = c
    if not ep_parts:
        raise _bad(f"{files[0].parent.parent}: the data files hold no rows; the LeRobot dataset is empty")
    sidecar = {name: np.concatenate(parts[c]) for name, c in names.items()}
    return np.concatenate(ep_parts), np.concatenate(frame_parts), sidecar, names, skipped


def _assign_rows(root: Path, episodes: list[Episode], ep_of: np.ndarray, frame_of: np.ndarray) -> None:
    """Give each episode its data rows in frame order; refuse an episode whose rows are not frames 0..length-1."""
    order = np.lexsort((frame_of, ep_of))
    sorted_eps = ep_of[order]
    for ep in episodes:
        lo, hi = np.searchsorted(sorted_eps, ep.index, "left"), np.searchsorted(sorted_eps, ep.index, "right")
        rows = order[lo:hi]
        if len(rows) != ep.length:
            raise _bad(f"{root}: episode {ep.index}: the data files hold {len(rows)} row(s) for it but its length is "
                       f"{ep.length} ({ep.where.relative_to(root)}); the LeRobot dataset is inconsistent")
        if not np.array_equal(frame_of[rows], np.arange(ep.length)):
            raise _bad(f"{root}: episode {ep.index}: its rows' frame_index is not 0..{ep.length - 1}; the LeRobot data "
                       "is inconsistent")
        ep.rows = rows


# ---------------------------------------------------------------------------------------------
# Decoding the camera's frames


class _VideoCursor:
    """The frames of a camera's video files, episode after episode; a file is reopened only to go back in it."""

    def __init__(self, fps: float, threads: int = 1):
        self.fps, self.threads = fps, max(1, int(threads))
        self.path: Path | None = None
        self._container = None
        self._frames: Iterator | None = None
        self._peeked = None
        self.pos = 0  # frames before this index of the open file have been handed out or passed

    def close(self) -> None:
        if self._container is not None:
            self._container.close()
        self._container, self._frames, self._peeked, self.path = None, None, None, None

    def _open(self, path: Path) -> None:
        import av

        self.close()
        if not path.is_file():
            raise _bad(f"{path}: missing; the LeRobot dataset is incomplete (download it again)")
        try:
            container = av.open(str(path), mode="r")
        except (av.FFmpegError, OSError, ValueError) as exc:
            raise _bad(f"{path}: cannot open the video ({_one_line(exc)}); download it again") from None
        if not container.streams.video:
            container.close()
            raise _bad(f"{path}: the file holds no video stream")
        stream = container.streams.video[0]
        ctx = stream.codec_context
        ctx.thread_count = self.threads
        ctx.thread_type = "AUTO" if self.threads > 1 else "SLICE"
        self._container, self.path, self.pos, self._peeked = container, path, 0, None
        self._frames = self._indexed(container, stream, path)

    def _indexed(self, container, stream, path: Path) -> Iterator:
        """(frame index at the dataset's fps from the frame's own timestamp, frame) of each decoded frame."""
        import av

        n = 0
        try:
            for frame in container.decode(stream):
                t = frame.time
                yield (round(t * self.fps) if t is not None else n), frame
                n += 1
        except av.FFmpegError as exc:
            raise _bad(f"{path}: corrupt or truncated video (decoding failed after {n} frames: "
                       f"{_one_line(exc)}); download it again") from None

    def _next(self):
        if self._peeked is not None:
            item, self._peeked = self._peeked, None
            return item
        return next(self._frames, None)

    def episode(self, ep: Episode) -> Iterator:
        """The ``ep.length`` decoded frames (``av.VideoFrame``) of one episode, checked against their timestamps."""
        if self.path != ep.video or ep.start < self.pos:
            self._open(ep.video)
        want, stop = ep.start, ep.start + ep.length
        while want < stop:
            item = self._next()
            if item is None:
                raise _bad(f"{ep.video}: episode {ep.index}: the video ends after {want - ep.start} of the episode's "
                           f"{ep.length} frames (length); the video is truncated or the metadata is wrong")
            idx, frame = item
            if idx < want:
                if idx < ep.start:
                    continue  # an earlier episode's frames
                raise _bad(f"{ep.video}: episode {ep.index}: two frames at {idx / self.fps:.4f} s; the video's frame "
                           f"rate is not the dataset's {self.fps:g} fps")
            if idx > want:
                self._peeked = item
                raise _bad(f"{ep.video}: episode {ep.index}: no frame at {want / self.fps:.4f} s (the next is at "
                           f"{idx / self.fps:.4f} s); the video drops frames or its frame rate is not {self.fps:g} fps")
            self.pos = want + 1
            yield frame
            want += 1
        if ep.whole_file:
            more = 0
            while self._next() is not None:
                more += 1
            if more:
                raise _bad(f"{ep.video}: episode {ep.index}: the video has {ep.length + more} frames but the "
                           f"episode's length is {ep.length}; the LeRobot metadata is inconsistent")


def _manifest_sha256(root: Path, files: list[Path]) -> str:
    """sha256 of the (relative path, sha256) manifest of the files a LeRobot source was read from."""
    from vision_mscp.data import sha256_file

    h = hashlib.sha256()
    for f in files:
        h.update(f"{f.relative_to(root).as_posix()}\0{sha256_file(f)}\n".encode())
    return h.hexdigest()


def decode_lerobot(source, options, part_path: Path, decoder_threads: int = 1,
                   cancel: threading.Event | None = None):
    """Decode a LeRobot dataset root into ``part_path`` (uint8 (T, S, S, 3)) with its sidecar; a SourceResult.

    Every episode is kept (split further by ``--max-episode-len``); ``--stride`` / ``--fps`` subsample
    each episode from its first frame. Frames are fitted as video frames are
    (:class:`~data_tools.frames.VideoFrameFitter`); the sidecar holds the rows of the frames kept.
    """
    from data_tools.frames import FrameFormatError, TimeSelector, VideoFrameFitter
    from data_tools.readers import (
        DecodeCancelled,
        SourceResult,
        _split_lengths,
        _write_sidecar,
        frames_per_batch,
    )
    from vision_mscp.data.writer import NpyAppender

    ds = read_lerobot(source.path, options.camera)
    fitter = VideoFrameFitter(options.size, options.fit)
    size = options.size
    kept_rows: list[int] = []
    lengths: list[int] = []
    decoded = 0
    original: tuple[int, int] | None = None
    selector = None
    cursor = _VideoCursor(ds.fps, decoder_threads)
    out = NpyAppender(part_path, (size, size, 3), np.uint8, fsync=False)  # a temporary
    try:
        batch: list[np.ndarray] = []
        for ep in ds.episodes:
            try:
                selector = TimeSelector(options.stride, options.fps, ds.fps)
            except ValueError as exc:
                raise _bad(f"{source.path}: {exc}") from None
            kept = 0
            for i, frame in enumerate(cursor.episode(ep)):
                if cancel is not None and cancel.is_set():
                    raise DecodeCancelled(f"{source.path}: cancelled")
                decoded += 1
                if original is None:
                    original = (frame.height, frame.width)
                if not selector.keep(i):
                    continue
                try:
                    batch.append(fitter(frame))
                except FrameFormatError as exc:
                    raise _bad(f"{ep.video}: episode {ep.index}, frame {i}: {exc}") from None
                kept_rows.append(int(ep.rows[i]))
                kept += 1
                if len(batch) >= frames_per_batch(size):
                    out.append(np.stack(batch))
                    batch.clear()
            lengths += _split_lengths(kept, [], options.max_episode_len)
        if batch:
            out.append(np.stack(batch))
        out.close()
    except BaseException:
        out.abort()
        part_path.unlink(missing_ok=True)
        raise
    finally:
        cursor.close()
    sidecar_path = _write_sidecar(part_path, ds.sidecar, np.asarray(kept_rows, dtype=np.int64))
    others = [c for c in ds.cameras if c != ds.camera]
    notes = [f"{ds.root}: LeRobot {ds.version} dataset, {len(ds.episodes)} episode(s) at {ds.fps:g} fps; frames "
             f"from camera {ds.camera}" + (f" (other cameras: {', '.join(others)}; pick one with --camera)"
                                          if others else " (its only camera)")]
    renamed = [f"{c!r} -> {n!r}" for n, c in ds.names.items() if n != c]
    if renamed:
        notes.append(f"{ds.root}: columns renamed for the sidecar: {', '.join(renamed)}")
    notes += ds.notes
    return SourceResult(
        source=source,
        part_path=part_path,
        num_frames=len(kept_rows),
        episode_lengths=lengths,
        sha256=_manifest_sha256(ds.root, ds.files),
        original_size=original,
        source_fps=ds.fps,
        fps=selector.output_fps(ds.fps) if selector else ds.fps,
        decoded_frames=decoded,
        sidecar_path=sidecar_path,
        skipped_keys=list(ds.skipped),
        notes=notes,
        provenance={"lerobot": {"codebase_version": ds.version, "camera": ds.camera, "episodes": len(ds.episodes)}},
    )


# ---------------------------------------------------------------------------------------------
# Writing LeRobot v3.0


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


def _feature(key: str, arr: np.ndarray) -> dict:
    """LeRobot's description of a per-frame column: dtype, shape ([1] for one value a frame), names."""
    if arr.ndim == 1:
        return {"dtype": str(arr.dtype), "shape": [1], "names": None}
    short = key.rsplit(".", 1)[-1]
    return {"dtype": str(arr.dtype), "shape": [int(arr.shape[1])], "names": [f"{short}_{i}" for i in range(arr.shape[1])]}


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
    import pyarrow as pa
    import pyarrow.parquet as pq

    from vision_mscp.video import write_mp4

    n, starts, lengths = ds.num_frames, ds.episodes.starts, ds.episodes.lengths
    num_eps = len(starts)
    fps_json: float | int = int(fps) if float(fps).is_integer() else fps
    bookkeeping = {
        "timestamp": ((np.arange(n) - np.repeat(starts, lengths)) / fps).astype(np.float32),
        "frame_index": np.arange(n, dtype=np.int64) - np.repeat(starts, lengths),
        "episode_index": np.repeat(np.arange(num_eps, dtype=np.int64), lengths),
        "index": np.arange(n, dtype=np.int64),
        "task_index": np.zeros(n, dtype=np.int64),
    }
    per_frame = {**columns, **bookkeeping}

    # the frames: one H.264 file, episodes one after another; image statistics on the way
    whole, per_episode = _ImageStats(), [_ImageStats() for _ in range(num_eps)]
    episode_of = bookkeeping["episode_index"]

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
    features = {IMAGE_KEY: {
        "dtype": "video", "shape": [video.height, video.width, 3], "names": ["height", "width", "channels"],
        "info": {"video.height": video.height, "video.width": video.width, "video.codec": codec,
                 "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps_json,
                 "video.channels": 3, "has_audio": False},
    }}
    features.update({k: _feature(k, v) for k, v in per_frame.items()})
    for k in bookkeeping:
        features[k]["names"] = None

    data_rel = DATA_PATH.format(chunk_index=0, file_index=0)
    (root / data_rel).parent.mkdir(parents=True)
    pq.write_table(pa.table({k: _arrow_column(v) for k, v in per_frame.items()}), root / data_rel)

    # episodes, with their statistics, as LeRobot's meta/episodes/chunk-000/file-000.parquet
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

    pq.write_table(_tasks_table(task), root / "meta" / "tasks.parquet")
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
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=4) + "\n")
    written = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    (root / EXPORT_MARKER).write_text(json.dumps({
        "writer": {"tool": "data-tools export", "version": __version__},
        "format": "LeRobot v3.0",
        "source": str(ds.root.resolve()),
        "files": written,
    }, indent=2) + "\n")
    return [f"{IMAGE_KEY}: the frames, {codec} yuv420p {video.width}x{video.height}"
            + (f" ({scale}x nearest upscale)" if scale > 1 else "") + f" at {fps:g} fps in {video_rel}",
            f"{num_eps} episode(s), {n} frames, one task ({task!r})"]
