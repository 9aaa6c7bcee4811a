"""Reading a LeRobot v3.0 or v2.1 dataset: recognising its root, its episodes, its per-frame columns.

:func:`read_lerobot` reads the metadata and the data files (not the frames: :mod:`data_tools.lerobot.decode`
decodes those). Anything inconsistent is a one-line :class:`~data_tools.readers.BadSourceError`
naming the file and the episode.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data_tools.lerobot.format import (
    _LEGACY_INFO_PATH,
    _ROOT_SEARCH_DEPTH,
    BOOKKEEPING_COLUMNS,
    CHUNKS_SIZE,
    INFO_PATH,
    MAX_ROW_VALUES,
    SUPPORTED_VERSIONS,
)
from data_tools.sources import BadSourceError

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

