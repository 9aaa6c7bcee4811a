"""Building a passive dataset on disk: :class:`DatasetWriter`, :func:`write_dataset`, :class:`NpyAppender`.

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
import os
import shutil
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vision_mscp import __version__
from vision_mscp.atomic import atomic_write_json, make_temp_dir_beside, replace_dir
from vision_mscp.data.checks import check_replaceable_dataset
from vision_mscp.data.dataset import PassiveDataset, open_dataset
from vision_mscp.data.layout import (
    DATASET_FORMAT,
    EPISODES_FILE,
    FRAMES_FILE,
    INFO_FILE,
    SCHEMA_VERSION,
    SIDECAR_DIR,
    plain_name,
    sha256_file,
)
from vision_mscp.errors import UserError


def _json_safe(value: Any) -> Any:
    """``value`` with numpy scalars, paths, tuples and non-string keys made plain JSON."""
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
        if not plain_name(name):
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
