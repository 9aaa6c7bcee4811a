"""The on-disk format of a passive dataset: its files, ``meta/info.json``, and reading them checked.

Layout of a dataset directory (schema version 1)::

    DIR/
      frames.npy        uint8 (N, H, W, 3), a plain .npy file, opened memory-mapped
      episodes.npy      int64 (E, 2): [start, stop) frame index of each episode, in order
      sidecar/          optional ground truth, never read by passive training
        NAME.npy        per-frame arrays aligned with frames (N, ...), e.g. agent_xy, actions
      meta/info.json    schema version, sizes, counts, fps, provenance, file sizes and sha256

Frames are one contiguous array, so a batch of random indices is a single memory-mapped
gather: no decoding, and the dataset is never loaded whole. Episodes tile [0, N) with no gaps.

:mod:`vision_mscp.data.writer` builds a dataset, :mod:`vision_mscp.data.dataset` opens one,
:mod:`vision_mscp.data.checks` reports what is wrong with one.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from vision_mscp import __version__
from vision_mscp.errors import DatasetError

SCHEMA_VERSION = 1
FRAMES_FILE = "frames.npy"
EPISODES_FILE = "episodes.npy"
SIDECAR_DIR = "sidecar"
INFO_FILE = "meta/info.json"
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


def open_npy(path: Path, mmap: bool) -> np.ndarray:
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


def read_info(root: Path) -> dict[str, Any]:
    """``root``'s ``meta/info.json``, checked against the schema, or a DatasetError saying what is wrong."""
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
        if not plain_name(name):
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
        names |= {f"{SIDECAR_DIR}/{n}.npy" for n in sidecar if isinstance(n, str) and plain_name(n)}
    return names


def plain_name(name: str) -> bool:
    """A sidecar name is a plain word: letters, digits and underscores (no path, no dots)."""
    return bool(name) and name.replace("_", "").isalnum() and name.isascii()

