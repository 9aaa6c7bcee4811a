"""What every kind of recording shares on its way into a dataset: the source, the decode options, the
result of decoding one, the errors, and the helpers that cut episodes and write a source's sidecar.

The readers of each kind (:mod:`data_tools.readers` for videos and image folders,
:mod:`data_tools.array_sources` for .npy/.npz, :mod:`data_tools.lerobot` for LeRobot datasets) import
this module, and nothing here imports them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vision_mscp.errors import UserError


class BadSourceError(UserError):
    """One recording cannot be read; the message names the file and the problem."""


class DecodeCancelled(Exception):
    """Raised inside :func:`decode_source` when its ``cancel`` event is set (another file failed)."""


@dataclass(frozen=True)
class Source:
    """One recording: a video file, an image folder or an array file."""

    kind: str  # "video", "images", "array" or "lerobot" (a LeRobot dataset root)
    path: Path
    files: tuple[Path, ...] = ()  # the frames of an image folder, in natural order
    truth: Path | None = None  # ground truth of a recording made by data-tools collect


@dataclass(frozen=True)
class DecodeOptions:
    """How frames are processed (see ``data-tools ingest --help``)."""

    size: int = 64
    fit: str = "crop"
    stride: int = 1
    fps: float | None = None
    source_fps: float | None = None
    max_episode_len: int | None = None
    camera: str | None = None  # LeRobot datasets: the video feature to take frames from (None: the first)


@dataclass
class SourceResult:
    """What decoding one source produced (frames are in ``part_path``)."""

    source: Source
    part_path: Path
    num_frames: int
    episode_lengths: list[int]
    sha256: str
    original_size: tuple[int, int] | None  # (height, width) before processing
    source_fps: float | None
    fps: float | None
    decoded_frames: int
    sidecar_path: Path | None = None
    skipped_keys: list[tuple[str, str]] = field(default_factory=list)  # npz keys left out: (key, why)
    notes: list[str] = field(default_factory=list)  # for the ingest summary
    provenance: dict = field(default_factory=dict)  # added to the source's provenance entry


class SourceMeta:
    """What a reader learns about a source while decoding it (its frame rate, the frame count it reports)."""


    def __init__(self) -> None:
        self.source_fps: float | None = None
        self.reported_frames: int | None = None
        self.terminals: np.ndarray | None = None
        self.sidecar: dict[str, np.ndarray] = {}
        self.skipped_keys: list[tuple[str, str]] = []  # npz keys not kept: (key, why)
        self.bgr = False


def _split_lengths(total: int, boundaries: Sequence[int], max_len: int | None) -> list[int]:
    """Episode lengths from cut points (stops), each further split into chunks of at most max_len."""
    lengths: list[int] = []
    start = 0
    for stop in [*boundaries, total]:
        if stop <= start:
            continue
        n = stop - start
        if max_len:
            lengths.extend([max_len] * (n // max_len) + ([n % max_len] if n % max_len else []))
        else:
            lengths.append(n)
        start = stop
    return lengths


_BATCH_BYTES = 64 << 20


def frames_per_batch(size: int) -> int:
    """Processed frames a decoder holds before writing them out: 256, fewer where that passes 64 MiB."""
    return max(1, min(256, _BATCH_BYTES // (size * size * 3)))


def _write_sidecar(part_path: Path, sidecar: dict[str, np.ndarray], kept: np.ndarray) -> Path | None:
    """Save the kept frames' rows of each sidecar array beside the part file; its path (None: no sidecar)."""
    if not sidecar:
        return None
    sidecar_path = part_path.with_suffix(".sidecar.npz")
    np.savez(sidecar_path, **{k: v[kept] for k, v in sidecar.items()})
    return sidecar_path
