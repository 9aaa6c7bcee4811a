"""A passive dataset opened for reading: :func:`open_dataset`, :class:`PassiveDataset`, :class:`EpisodeIndex`.

Opening checks the dataset against its ``meta/info.json`` (format: :mod:`vision_mscp.data.layout`),
sha256 included; the hash of the large frames file is cached between opens.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vision_mscp.atomic import atomic_write_json
from vision_mscp.data.layout import (
    EPISODES_FILE,
    FRAMES_FILE,
    INFO_FILE,
    SIDECAR_DIR,
    open_npy,
    read_info,
    sha256_file,
)
from vision_mscp.errors import DatasetError

_CACHED_FILES = (FRAMES_FILE,)  # hashed once after each change; every other file on every open
_RACY_NS = 1_000_000_000  # a file changed within this long before it was hashed may change again unseen
_CACHE_ENTRIES = 2000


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
        arr = open_npy(path, mmap=mmap)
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
    info = read_info(root)
    frames = open_npy(root / FRAMES_FILE, mmap=True)
    n = int(info["num_frames"])
    channels = info.get("channels", 3)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[0] != n:
        raise DatasetError(
            f"{root / FRAMES_FILE}: expected uint8 ({n}, H, W, C), found {frames.dtype} {frames.shape}; the dataset is corrupt"
        )
    if frames.shape[1:] != (info["height"], info["width"], channels):
        raise DatasetError(f"{root / FRAMES_FILE}: frames are {tuple(frames.shape[1:])}, {INFO_FILE} says "
                           f"{(info['height'], info['width'], channels)}; the dataset is corrupt, re-create it")
    episodes_raw = open_npy(root / EPISODES_FILE, mmap=False)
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
