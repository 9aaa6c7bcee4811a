"""The on-disk passive dataset: frames only, episode boundaries, provenance, optional sidecars.

Layout of a dataset directory (schema version 1)::

    DIR/
      frames.npy        uint8 (N, H, W, 3), a plain .npy file, opened memory-mapped
      episodes.npy      int64 (E, 2): [start, stop) frame index of each episode, in order
      sidecar/          optional ground truth, never read by passive training
        NAME.npy        per-frame arrays aligned with frames (N, ...), e.g. agent_xy, actions
      meta/info.json    schema version, sizes, counts, fps, provenance, file sizes and sha256

Frames are one contiguous array, so a batch of random indices is a single memory-mapped
gather: no decoding, and the dataset is never loaded whole. Episodes tile [0, N) with no gaps.

A :class:`DatasetWriter` builds a dataset in a hidden temporary directory beside the target
and moves it into place only when it is complete, so a failure never leaves a partial dataset
and never damages an existing one.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import contextlib
import datetime as _dt
import errno
import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vision_mscp import __version__
from vision_mscp.atomic import atomic_write_json, make_temp_dir_beside, replace_dir
from vision_mscp.errors import DatasetError, UserError

SCHEMA_VERSION = 1
FRAMES_FILE = "frames.npy"
EPISODES_FILE = "episodes.npy"
SIDECAR_DIR = "sidecar"
INFO_FILE = "meta/info.json"
_CACHED_FILES = (FRAMES_FILE,)  # hashed once after each change; every other file on every open
_RACY_NS = 1_000_000_000  # a file changed within this long before it was hashed may change again unseen
_CACHE_ENTRIES = 2000
DATASET_FORMAT = "vision-mscp passive dataset"
"""The ``format`` that :class:`DatasetWriter` records in ``meta/info.json``."""
_HASH_CHUNK = 8 << 20


def sha256_file(path: str | os.PathLike, chunk_size: int = _HASH_CHUNK) -> str:
    """The hex sha256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk_size)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def _npy_header(path: Path) -> tuple[tuple[int, ...], np.dtype, int]:
    """(shape, dtype, header length) of a .npy file, or a DatasetError naming the file."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f"unsupported .npy version {version}")
            offset = f.tell()
    except FileNotFoundError:
        raise DatasetError(f"{path}: file is missing; the dataset is incomplete, re-create it with data-tools ingest") from None
    except (ValueError, OSError, SyntaxError) as exc:
        raise DatasetError(f"{path}: not a valid .npy file ({exc}); the dataset is corrupt, re-create it") from None
    if fortran:
        raise DatasetError(f"{path}: Fortran-ordered arrays are not supported; re-create the dataset")
    return tuple(shape), np.dtype(dtype), offset


def _open_npy(path: Path, mmap: bool) -> np.ndarray:
    """Open a .npy file after checking that its size matches its header (no truncation)."""
    shape, dtype, offset = _npy_header(path)
    expected = offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    actual = path.stat().st_size
    if actual < expected:
        raise DatasetError(
            f"{path}: truncated ({actual} of {expected} bytes); the dataset is damaged, re-create it or restore a copy"
        )
    if actual > expected:
        raise DatasetError(f"{path}: {actual - expected} unexpected trailing bytes; the dataset is damaged, re-create it")
    if mmap and int(np.prod(shape)) > 0:
        return np.load(path, mmap_mode="r")
    return np.load(path)


def _read_info(root: Path) -> dict[str, Any]:
    info_path = root / INFO_FILE
    if not root.exists():
        raise DatasetError(f"{root}: no such dataset directory; create one with 'data-tools ingest SRC --out {root}'")
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory; a dataset is a directory made by data-tools ingest")
    try:
        info = json.loads(info_path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{info_path}: missing; {root} is not a dataset (or an incomplete one)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{info_path}: not valid JSON ({exc}); the dataset metadata is corrupt") from None
    if not isinstance(info, dict):
        raise DatasetError(f"{info_path}: expected a JSON object; the dataset metadata is corrupt")
    version = info.get("schema_version")
    if version != SCHEMA_VERSION:
        raise DatasetError(
            f"{info_path}: unknown schema version {version!r} (this vision-mscp {__version__} reads version "
            f"{SCHEMA_VERSION}); upgrade vision-mscp or re-create the dataset"
        )
    for key in ("num_frames", "num_episodes", "height", "width", "files"):
        if key not in info:
            raise DatasetError(f"{info_path}: missing key {key!r}; the dataset metadata is corrupt")
    sidecar = info.get("sidecar", {})
    if not isinstance(sidecar, dict):
        raise DatasetError(f"{info_path}: 'sidecar' must map names to shapes; the dataset metadata is corrupt")
    for name in sidecar:
        if not _plain_name(name):
            raise DatasetError(f"{info_path}: sidecar name {name!r} is not a plain name (letters, digits, "
                               "underscores: no path); the dataset metadata is corrupt or was edited, re-create it")
    if not isinstance(info["files"], dict):
        raise DatasetError(f"{info_path}: 'files' must map file names to sizes; the dataset metadata is corrupt")
    allowed = dataset_file_names(info) - {INFO_FILE}
    for rel in info["files"]:
        if rel not in allowed:
            raise DatasetError(f"{info_path}: lists {rel!r}, which is not a file of the dataset (only "
                               f"{', '.join(sorted(allowed))}); the dataset metadata is corrupt or was edited, re-create it")
    for rel in sorted(allowed):
        meta = info["files"].get(rel)
        if not isinstance(meta, dict) or not isinstance(meta.get("bytes"), int) or not isinstance(meta.get("sha256"), str):
            raise DatasetError(f"{info_path}: no size and sha256 recorded for {rel}; the dataset metadata is corrupt "
                               "or was edited, re-create the dataset")
    for key in ("num_frames", "num_episodes", "height", "width"):
        if not isinstance(info[key], int) or isinstance(info[key], bool) or info[key] < 0:
            raise DatasetError(f"{info_path}: {key} must be a non-negative integer, got {info[key]!r}; the dataset "
                               "metadata is corrupt")
    return info


def written_by_us(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a folder whose ``meta/info.json`` says a :class:`DatasetWriter` wrote it."""
    root = Path(path)
    try:
        info = json.loads((root / INFO_FILE).read_text())
    except (OSError, ValueError):
        return False
    writer = info.get("writer") if isinstance(info, dict) else None
    return isinstance(writer, dict) and info.get("format") == DATASET_FORMAT and writer.get("tool") == "vision-mscp"


def dataset_file_names(info: dict[str, Any]) -> set[str]:
    """The files, relative to the dataset folder, that a dataset with this ``info.json`` consists of."""
    names = {FRAMES_FILE, EPISODES_FILE, INFO_FILE}
    sidecar = info.get("sidecar")
    if isinstance(sidecar, dict):
        names |= {f"{SIDECAR_DIR}/{n}.npy" for n in sidecar if isinstance(n, str) and _plain_name(n)}
    return names


def check_replaceable_dataset(path: str | os.PathLike, flag: str = "--overwrite") -> None:
    """Raise a :class:`UserError` unless replacing ``path`` would delete only a dataset of ours.

    ``path`` must be a real folder (not a link, not a file) whose ``meta/info.json`` was written by
    :class:`DatasetWriter`, holding nothing but that dataset's own files; anything else would be
    lost by a replacement, so it is refused before anything is touched.
    """
    root = Path(path)
    if root.is_symlink():
        raise UserError(f"{root}: is a symbolic link; {flag} replaces only a dataset folder: give the folder itself "
                        f"({os.path.realpath(root)}) or another path (nothing was touched)")
    if not root.is_dir():
        raise UserError(f"{root}: is a file, not a dataset folder; choose another output path (nothing was touched)")
    if not written_by_us(root):
        raise UserError(f"{root}: not a vision-mscp dataset (no {INFO_FILE} written by data-tools); {flag} replaces "
                        "only a dataset: move the folder away or choose another output path (nothing was touched)")
    ours = dataset_file_names(json.loads((root / INFO_FILE).read_text()))
    folders = {str(Path(n).parent) for n in ours} - {"."}
    for dirpath, dirnames, filenames in os.walk(root):
        rel_dir = Path(dirpath).relative_to(root)
        for name in sorted(dirnames) + sorted(filenames):
            rel = (rel_dir / name).as_posix()
            is_dir = name in dirnames and not (Path(dirpath) / name).is_symlink()
            if (rel in folders) if is_dir else (rel in ours):
                continue
            if not is_dir and name.startswith(".tmp-") and any(  # a killed atomic write of one of our files
                    name.startswith(f".tmp-{Path(n).name}.") and str(Path(n).parent) == str(rel_dir) for n in ours):
                continue
            raise UserError(f"{root / rel}: is not part of the dataset {root}, and {flag} would delete it; move it "
                            "out of the dataset folder first (nothing was touched)")


def _plain_name(name: str) -> bool:
    """A sidecar name is a plain word: letters, digits and underscores (no path, no dots)."""
    return bool(name) and name.replace("_", "").isalnum() and name.isascii()


@dataclass(frozen=True)
class EpisodeIndex:
    """Episode boundaries: ``starts[e] <= t < stops[e]`` for the frames of episode ``e``."""

    starts: np.ndarray
    stops: np.ndarray

    @property
    def lengths(self) -> np.ndarray:
        return self.stops - self.starts

    def __len__(self) -> int:
        return len(self.starts)

    def per_frame(self, num_frames: int) -> tuple[np.ndarray, np.ndarray]:
        """(episode id, last frame index of that episode) for every frame index."""
        episode_of = np.repeat(np.arange(len(self.starts)), self.lengths)
        if len(episode_of) != num_frames:
            raise ValueError(f"episodes cover {len(episode_of)} frames, dataset has {num_frames}")
        return episode_of, (self.stops - 1)[episode_of]


def _validate_episodes(episodes: np.ndarray, num_frames: int, where: Path) -> EpisodeIndex:
    if episodes.ndim != 2 or episodes.shape[1] != 2:
        raise DatasetError(f"{where}: expected shape (E, 2), got {episodes.shape}; the dataset is corrupt")
    starts, stops = episodes[:, 0].astype(np.int64), episodes[:, 1].astype(np.int64)
    ok = len(starts) == 0 and num_frames == 0
    if len(starts):
        ok = (
            starts[0] == 0
            and stops[-1] == num_frames
            and bool(np.all(stops > starts))
            and bool(np.all(starts[1:] == stops[:-1]))
        )
    if not ok:
        raise DatasetError(
            f"{where}: episode boundaries do not tile the {num_frames} frames; the dataset is corrupt, re-create it"
        )
    return EpisodeIndex(starts, stops)


class PassiveDataset:
    """A passive dataset opened for reading; frames are memory-mapped, never loaded whole.

    Use :func:`open_dataset`. ``frames[idx]`` with an index array gathers a batch.
    """

    def __init__(self, root: Path, info: dict[str, Any], frames: np.ndarray, episodes: EpisodeIndex):
        self.root = root
        self.info = info
        self.frames = frames
        self.episodes = episodes

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def frame_shape(self) -> tuple[int, ...]:
        return tuple(self.frames.shape[1:])

    @property
    def fps(self) -> float | None:
        return self.info.get("fps")

    def __len__(self) -> int:
        return self.num_frames

    def episode(self, e: int) -> np.ndarray:
        """The frames of episode ``e`` (a memory-mapped view)."""
        return self.frames[self.episodes.starts[e] : self.episodes.stops[e]]

    @property
    def sidecar_names(self) -> list[str]:
        return sorted(self.info.get("sidecar", {}))

    def sidecar(self, name: str, mmap: bool = True) -> np.ndarray:
        """A ground-truth array aligned with frames. For evaluation and the oracle only."""
        if name not in self.info.get("sidecar", {}):
            raise DatasetError(
                f"{self.root}: no sidecar {name!r} (has: {', '.join(self.sidecar_names) or 'none'}); "
                "collect with data-tools collect to get ground truth"
            )
        path = _inside_dataset(self.root, f"{SIDECAR_DIR}/{name}.npy")
        arr = _open_npy(path, mmap=mmap)
        if arr.ndim == 0 or arr.shape[0] != self.num_frames:
            raise DatasetError(f"{path}: {arr.shape[0] if arr.ndim else 0} rows for {self.num_frames} frames; the "
                               "dataset is corrupt, re-create it")
        meta = self.info["sidecar"][name]
        recorded = (list(meta.get("shape", [])), meta.get("dtype")) if isinstance(meta, dict) else None
        if recorded != ([int(d) for d in arr.shape[1:]], arr.dtype.str):
            raise DatasetError(f"{path}: {arr.dtype.str} rows of shape {list(arr.shape[1:])}, {INFO_FILE} says "
                               f"{recorded[1] if recorded else '?'} {recorded[0] if recorded else '?'}; the dataset is "
                               "corrupt, re-create it")
        return arr

    def __repr__(self) -> str:
        return f"PassiveDataset({str(self.root)!r}, frames={self.num_frames}, episodes={self.num_episodes}, shape={self.frame_shape})"


def open_dataset(path: str | os.PathLike, checksums: bool = True) -> PassiveDataset:
    """Open a dataset directory: check its schema, then every file against ``meta/info.json``.

    On every open: schema version, the listed files present with their recorded byte sizes,
    frames of the recorded count, size, channels and dtype, episodes that tile them. With
    ``checksums`` (the default) also the sha256 of every file: ``frames.npy``'s only on the first
    open after it changed (cached by size, mtime and inode in :func:`verified_cache_path`), the
    small ones on every open. Raises :class:`DatasetError` with a one-line message on any problem.
    """
    root = Path(path)
    info = _read_info(root)
    frames = _open_npy(root / FRAMES_FILE, mmap=True)
    n = int(info["num_frames"])
    channels = info.get("channels", 3)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[0] != n:
        raise DatasetError(
            f"{root / FRAMES_FILE}: expected uint8 ({n}, H, W, C), found {frames.dtype} {frames.shape}; the dataset is corrupt"
        )
    if frames.shape[1:] != (info["height"], info["width"], channels):
        raise DatasetError(f"{root / FRAMES_FILE}: frames are {tuple(frames.shape[1:])}, {INFO_FILE} says "
                           f"{(info['height'], info['width'], channels)}; the dataset is corrupt, re-create it")
    episodes_raw = _open_npy(root / EPISODES_FILE, mmap=False)
    if episodes_raw.dtype != np.int64:
        raise DatasetError(f"{root / EPISODES_FILE}: {episodes_raw.dtype} boundaries, expected int64; the dataset is corrupt")
    episodes = _validate_episodes(episodes_raw, n, root / EPISODES_FILE)
    if len(episodes) != int(info["num_episodes"]):
        raise DatasetError(f"{root / EPISODES_FILE}: {len(episodes)} episodes, meta/info.json says {info['num_episodes']}")
    for rel, meta in sorted(info["files"].items()):
        fp = _inside_dataset(root, rel)
        try:
            size = fp.stat().st_size
        except FileNotFoundError:
            raise DatasetError(f"{fp}: file is missing; the dataset is incomplete, re-create it") from None
        if size != meta["bytes"]:
            raise DatasetError(f"{fp}: {size} bytes, {INFO_FILE} says {meta['bytes']}; the dataset is damaged, "
                               "re-create it or restore a copy")
    if checksums:
        _check_sha256(root, info)
    return PassiveDataset(root, info, frames, episodes)


def _inside_dataset(root: Path, rel: str) -> Path:
    """``root / rel``, or a DatasetError where its real path (through links) leaves ``root``'s own folders."""
    path = root / rel
    real_parent = Path(os.path.realpath(root)) / Path(rel).parent
    if real_parent != Path(os.path.realpath(path)).parent:
        raise DatasetError(f"{path}: leads outside the dataset (a link?); a dataset's files are plain files inside "
                           "its folder: re-create the dataset")
    return path


def _file_key(stat: os.stat_result) -> list[int]:
    return [stat.st_size, stat.st_mtime_ns, stat.st_ino]


def verified_cache_path() -> Path:
    """Where the sha256 results of large dataset files are cached: ``$VISION_MSCP_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/vision-mscp``, else ``~/.cache/vision-mscp`` (``verified-datasets.json``).
    Datasets themselves are never written by reading them."""
    base = os.environ.get("VISION_MSCP_CACHE_DIR")
    if not base:
        base = str(Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "vision-mscp")
    return Path(base) / "verified-datasets.json"


def _read_verified_cache() -> dict[str, Any]:
    try:
        cache = json.loads(verified_cache_path().read_text())
    except (OSError, ValueError):
        return {}
    return cache if isinstance(cache, dict) else {}


def _write_verified_cache(entries: dict[str, Any]) -> None:
    cache = _read_verified_cache()  # again: another process may have added entries meanwhile
    cache.update(entries)
    cache = {k: v for k, v in cache.items() if isinstance(v, dict) and os.path.exists(k)}
    newest = sorted(cache, key=lambda k: int(cache[k].get("verified_at_ns", 0)), reverse=True)[:_CACHE_ENTRIES]
    with contextlib.suppress(OSError):  # no cache (read-only home): the file is simply hashed again next time
        atomic_write_json(verified_cache_path(), {k: cache[k] for k in sorted(newest)})


def _check_sha256(root: Path, info: dict[str, Any]) -> None:
    """Hash every listed file against ``meta/info.json``; the large ones only where the cache has no
    result for the file as it is now (same size, mtime and inode, hashed over a second after its mtime)."""
    cache = _read_verified_cache()
    fresh: dict[str, Any] = {}
    for rel, meta in sorted(info["files"].items()):
        fp = root / rel
        stat = fp.stat()
        key = os.path.realpath(fp)
        entry = cache.get(key)
        if (rel in _CACHED_FILES and isinstance(entry, dict) and entry.get("file") == _file_key(stat)
                and entry.get("sha256") == meta["sha256"]
                and stat.st_mtime_ns + _RACY_NS < int(entry.get("verified_at_ns", 0))):
            continue
        started = time.time_ns()
        if sha256_file(fp) != meta["sha256"]:
            raise DatasetError(f"{fp}: sha256 differs from the one in {INFO_FILE}: the file changed or is corrupt; "
                               "restore a copy or re-create the dataset ('data-tools check' lists every problem)")
        if rel in _CACHED_FILES and stat.st_mtime_ns + _RACY_NS < started:  # else a later change could go unseen
            fresh[key] = {"file": _file_key(stat), "sha256": meta["sha256"], "verified_at_ns": started}
    if fresh:
        _write_verified_cache(fresh)


def verify_dataset(path: str | os.PathLike, checksums: bool = True) -> list[str]:
    """Every problem found in a dataset, one line each (empty when it is sound).

    Checks what :func:`open_dataset` checks, then each listed file's size and sha256.
    """
    root = Path(path)
    problems: list[str] = []
    try:
        ds = open_dataset(root, checksums=False)
        info = ds.info
    except DatasetError as exc:
        problems.append(str(exc))
        try:
            info = _read_info(root)
        except DatasetError:
            return problems
    for rel, meta in info.get("files", {}).items():
        fp = root / rel
        if any(p.startswith(f"{fp}:") for p in problems):
            continue  # already reported by the structural checks
        if not fp.exists():
            problems.append(f"{fp}: missing")
            continue
        size = fp.stat().st_size
        if size != meta.get("bytes"):
            problems.append(f"{fp}: size {size} bytes, expected {meta.get('bytes')}")
            continue
        if checksums and sha256_file(fp) != meta.get("sha256"):
            problems.append(f"{fp}: sha256 mismatch (contents changed or corrupted)")
    return problems


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


class NpyAppender:
    """Stream rows into a .npy file; the header is written with the final row count on close.

    The file is a standard .npy (version 1.0, 256-byte header), readable by ``np.load``.

    With ``expected_rows`` the header is written first, and the file's sha256 is computed in a
    background thread while the rows are written (hashlib and file writes release the GIL), so
    :attr:`sha256` is ready at :meth:`close` without reading the file again. If the rows written
    differ from ``expected_rows``, close rewrites the header and :attr:`sha256` is ``None``.
    """

    _HEADER_BYTES = 256  # room for any shape we write; version-1 headers are padded to this

    def __init__(self, path: Path, row_shape: tuple[int, ...], dtype: np.dtype, fsync: bool = True,
                 expected_rows: int | None = None):
        self.path = path
        self.fsync = fsync
        self.row_shape = tuple(row_shape)
        self.dtype = np.dtype(dtype)
        self.rows = 0
        self.expected_rows = expected_rows
        self.sha256: str | None = None
        self._f = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._hasher: cf.ThreadPoolExecutor | None = None
        if expected_rows is None:
            self._f.write(b"\0" * self._HEADER_BYTES)
        else:
            header = self._header(expected_rows)
            self._f.write(header)
            self._hash = hashlib.sha256(header)
            self._hasher = cf.ThreadPoolExecutor(1, thread_name_prefix="sha256")
            self._pending: collections.deque[cf.Future] = collections.deque()

    def _header(self, rows: int) -> bytes:
        header = {"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False,
                  "shape": (rows, *self.row_shape)}
        text = repr(header).encode("latin1")
        magic = b"\x93NUMPY\x01\x00"
        pad = self._HEADER_BYTES - len(magic) - 2 - len(text) - 1
        if pad < 0:
            raise ValueError("shape too long for the fixed .npy header")
        return magic + (len(text) + pad + 1).to_bytes(2, "little") + text + b" " * pad + b"\n"

    def append(self, rows: np.ndarray) -> None:
        rows = np.ascontiguousarray(rows, dtype=self.dtype)
        if rows.shape[1:] != self.row_shape:
            raise ValueError(f"row shape {rows.shape[1:]} != {self.row_shape}")
        data = memoryview(rows.reshape(-1).view(np.uint8))
        if self._hasher is not None:  # one thread, so the updates keep the order of the writes
            if len(self._pending) >= 8:  # bound the rows kept alive for the hasher
                self._pending.popleft().result()
            self._pending.append(self._hasher.submit(self._hash.update, data))
        self._f.write(data)
        self.rows += rows.shape[0]

    def close(self) -> None:
        self._f.flush()
        if self._hasher is not None:
            self._hasher.shutdown(wait=True)
            for f in self._pending:
                f.result()
            self._hasher = None
        if self.rows == self.expected_rows:
            self.sha256 = self._hash.hexdigest()
        else:
            self._f.seek(0)
            self._f.write(self._header(self.rows))
            self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())
        self._f.close()

    def abort(self) -> None:
        if self._hasher is not None:
            self._hasher.shutdown(wait=True, cancel_futures=True)
            self._hasher = None
        with contextlib.suppress(Exception):
            self._f.close()


def _disk_full_error(target: Path) -> UserError:
    return UserError(f"{target}: no space left on the device while writing the dataset; free some space and run again (nothing was written)")


class DatasetWriter:
    """Build a dataset atomically.

    Frames are streamed to a temporary directory beside ``root``; :meth:`commit` (called on a
    clean exit from the ``with`` block) writes ``meta/info.json`` with checksums and moves the
    directory into place. An exception inside the block removes the temporary directory and
    leaves any existing dataset at ``root`` untouched.

    With ``base`` (an open dataset), the new dataset starts as a copy of it: this is how
    ``--append`` works without ever modifying the existing files in place. ``base_sidecars``
    limits which of its sidecars are carried over (all by default). ``expected_frames``, where
    the caller knows the total (base frames included), lets the frames file be hashed while it
    is written instead of read again at commit. ``overwrite`` replaces an existing ``root`` only
    where ``replaceable(root)`` raises nothing (default :func:`check_replaceable_dataset`: a
    dataset of ours holding nothing else).

    Example::

        with DatasetWriter("data/maze", height=64, width=64) as w:
            w.add_episode(frames, source={"path": "run1.mp4", "sha256": "..."})
    """

    def __init__(
        self,
        root: str | os.PathLike,
        height: int,
        width: int,
        channels: int = 3,
        overwrite: bool = False,
        base: PassiveDataset | None = None,
        fps: float | None = None,
        extra_info: dict[str, Any] | None = None,
        base_sidecars: Sequence[str] | None = None,
        expected_frames: int | None = None,
        replaceable: Callable[[Path], None] | None = None,
    ):
        self.root = Path(root)
        self.expected_frames = expected_frames
        self.base_sidecars = None if base_sidecars is None else list(base_sidecars)
        self.height, self.width, self.channels = int(height), int(width), int(channels)
        self.fps = fps
        self.extra_info = dict(extra_info or {})
        self.base = base
        if (self.root.exists() or self.root.is_symlink()) and base is None:
            if not overwrite:
                raise UserError(f"{self.root}: already exists; pass --overwrite to replace it or --append to add to it")
            (replaceable or check_replaceable_dataset)(self.root)
        if base is not None and (base.frame_shape != (self.height, self.width, self.channels)):
            raise UserError(
                f"{base.root}: frames are {base.frame_shape[1]}x{base.frame_shape[0]}, new frames would be "
                f"{self.width}x{self.height}; append with --size {base.frame_shape[0]}"
            )
        self._tmp: Path | None = None
        self._frames: NpyAppender | None = None
        self._episodes: list[tuple[int, int]] = []
        self._sources: list[dict[str, Any]] = []
        self._sidecar: dict[str, NpyAppender] = {}
        self._sidecar_rows_expected = 0
        self._done = False

    # -- context management -------------------------------------------------------------------
    def __enter__(self) -> DatasetWriter:
        self.open()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()

    def open(self) -> None:
        try:
            self._tmp = make_temp_dir_beside(self.root)
            (self._tmp / "meta").mkdir()
            self._frames = NpyAppender(self._tmp / FRAMES_FILE, (self.height, self.width, self.channels), np.uint8,
                                       expected_rows=self.expected_frames)
            if self.base is not None:
                self._copy_base(self.base)
        except OSError as exc:
            self.abort()
            if exc.errno == errno.ENOSPC:
                raise _disk_full_error(self.root) from None
            raise

    def _copy_base(self, base: PassiveDataset) -> None:
        chunk = max(1, (64 << 20) // max(1, int(np.prod(base.frame_shape))))
        for i in range(0, base.num_frames, chunk):
            self._frames.append(base.frames[i : i + chunk])
        self._episodes.extend((int(a), int(b)) for a, b in zip(base.episodes.starts, base.episodes.stops, strict=True))
        self._sources.extend(base.info.get("sources", []))
        for name in base.sidecar_names if self.base_sidecars is None else self.base_sidecars:
            arr = base.sidecar(name)
            w = self._sidecar_writer(name, arr.shape[1:], arr.dtype)
            for i in range(0, len(arr), chunk):
                w.append(arr[i : i + chunk])
        self._sidecar_rows_expected = base.num_frames
        if self.fps is None:
            self.fps = base.fps
        for key, value in base.info.get("extra", {}).items():
            self.extra_info.setdefault(key, value)

    def _sidecar_writer(self, name: str, row_shape: tuple[int, ...], dtype: np.dtype) -> NpyAppender:
        if not _plain_name(name):
            raise ValueError(f"sidecar name {name!r} must be alphanumeric with underscores")
        w = self._sidecar.get(name)
        if w is None:
            (self._tmp / SIDECAR_DIR).mkdir(exist_ok=True)
            w = NpyAppender(self._tmp / SIDECAR_DIR / f"{name}.npy", row_shape, dtype)
            if self._sidecar_rows_expected:
                raise ValueError(f"sidecar {name!r} first appears after frames without it; give it for every episode")
            self._sidecar[name] = w
        return w

    @property
    def num_frames(self) -> int:
        return self._frames.rows if self._frames else 0

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    # -- writing ------------------------------------------------------------------------------
    def add_episode(
        self,
        frames: np.ndarray,
        source: dict[str, Any] | None = None,
        sidecar: dict[str, np.ndarray] | None = None,
    ) -> tuple[int, int]:
        """Append one episode of uint8 frames (T, H, W, C); returns its [start, stop) range.

        ``source`` is provenance (path, sha256, ...); consecutive episodes from the same source
        path are merged into one provenance entry. ``sidecar`` maps names to per-frame arrays.
        """
        if self._frames is None:
            raise RuntimeError("DatasetWriter is not open; use it as a context manager")
        frames = np.asarray(frames)
        if frames.dtype != np.uint8 or frames.shape[1:] != (self.height, self.width, self.channels):
            raise ValueError(f"episode frames must be uint8 (T, {self.height}, {self.width}, {self.channels}), got {frames.dtype} {frames.shape}")
        if len(frames) == 0:
            raise ValueError("an episode needs at least one frame")
        start = self.num_frames
        try:
            self._frames.append(frames)
            names = set(sidecar or {})
            if self._sidecar and names != set(self._sidecar):
                raise ValueError(f"sidecar keys {sorted(names)} differ from earlier episodes' {sorted(self._sidecar)}")
            if names and not self._sidecar and start > 0:
                raise ValueError("sidecar given for this episode but not for earlier ones")
            for name, arr in (sidecar or {}).items():
                arr = np.asarray(arr)
                if len(arr) != len(frames):
                    raise ValueError(f"sidecar {name!r} has {len(arr)} rows for {len(frames)} frames")
                self._sidecar_writer(name, arr.shape[1:], arr.dtype).append(arr)
        except OSError as exc:
            if exc.errno == errno.ENOSPC:
                raise _disk_full_error(self.root) from None
            raise
        self._sidecar_rows_expected = self.num_frames if self._sidecar else 0
        stop = self.num_frames
        self._episodes.append((start, stop))
        if source is not None:
            src = _json_safe(dict(source))
            last = self._sources[-1] if self._sources else None
            if last is not None and last.get("path") == src.get("path") and last.get("frames", [0, 0])[1] == start \
                    and last.get("sha256") == src.get("sha256"):
                last["frames"][1] = stop
                last["episodes"][1] = len(self._episodes)
            else:
                src["frames"] = [start, stop]
                src["episodes"] = [len(self._episodes) - 1, len(self._episodes)]
                self._sources.append(src)
        return start, stop

    def commit(self) -> PassiveDataset:
        """Finish the files, write meta/info.json, move the dataset into place and open it."""
        if self._done:
            raise RuntimeError("already committed")
        try:
            if self.num_frames == 0:
                raise UserError(f"{self.root}: no frames to write; nothing was written")
            self._frames.close()
            for w in self._sidecar.values():
                w.close()
            np.save(self._tmp / EPISODES_FILE, np.asarray(self._episodes, dtype=np.int64).reshape(-1, 2))
            files = {}
            rels = [FRAMES_FILE, EPISODES_FILE] + [f"{SIDECAR_DIR}/{n}.npy" for n in sorted(self._sidecar)]
            for rel in rels:
                fp = self._tmp / rel
                known = self._frames.sha256 if rel == FRAMES_FILE else None  # hashed while written
                files[rel] = {"bytes": fp.stat().st_size, "sha256": known or sha256_file(fp)}
            lengths = np.diff(np.asarray(self._episodes, dtype=np.int64), axis=1)[:, 0]
            info = {
                "schema_version": SCHEMA_VERSION,
                "format": DATASET_FORMAT,
                "height": self.height,
                "width": self.width,
                "channels": self.channels,
                "fps": self.fps,
                "num_frames": self.num_frames,
                "num_episodes": self.num_episodes,
                "episode_length": {"min": int(lengths.min()), "max": int(lengths.max()), "mean": float(lengths.mean())},
                "sources": self._sources,
                "sidecar": {
                    n: {"shape": [int(s) for s in w.row_shape], "dtype": w.dtype.str} for n, w in sorted(self._sidecar.items())
                },
                "files": files,
                "writer": {
                    "tool": "vision-mscp",
                    "version": __version__,
                    "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                },
                "extra": _json_safe(self.extra_info),
            }
            atomic_write_json(self._tmp / INFO_FILE, info)
            replace_dir(self._tmp, self.root)
            self._done = True
            self._tmp = None
        except OSError as exc:
            self.abort()
            if exc.errno == errno.ENOSPC:
                raise _disk_full_error(self.root) from None
            raise
        except BaseException:
            self.abort()
            raise
        return open_dataset(self.root)

    def abort(self) -> None:
        """Throw away everything written so far; an existing dataset at ``root`` is untouched."""
        if self._frames is not None:
            self._frames.abort()
        for w in self._sidecar.values():
            w.abort()
        if self._tmp is not None and self._tmp.exists():
            shutil.rmtree(self._tmp, ignore_errors=True)
        self._tmp = None


def write_dataset(
    root: str | os.PathLike,
    episodes: Iterable[np.ndarray],
    sidecars: Sequence[dict[str, np.ndarray]] | None = None,
    overwrite: bool = False,
    fps: float | None = None,
) -> PassiveDataset:
    """Write a dataset from in-memory episodes in one call (for tests and small tools)."""
    episodes = list(episodes)
    if not episodes:
        raise UserError(f"{root}: no episodes to write")
    h, w, c = episodes[0].shape[1:]
    with DatasetWriter(root, h, w, c, overwrite=overwrite, fps=fps) as writer:
        for i, ep in enumerate(episodes):
            writer.add_episode(ep, sidecar=None if sidecars is None else sidecars[i])
    return open_dataset(root)
