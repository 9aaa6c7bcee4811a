"""Readers, one per kind of recording: video files, image folders, .npy/.npz arrays, LeRobot datasets.

:func:`discover_sources` turns the paths a user gives into a list of :class:`Source` s (one
episode-producing recording each); :func:`decode_source` decodes one of them, processes every
frame (:mod:`data_tools.frames`) and streams the result into a part file, so that no reader ever
holds a whole long video in memory. A folder whose ``meta/info.json`` names a LeRobot
``codebase_version`` is one source of many episodes, read by :mod:`data_tools.lerobot`; the
.npy/.npz arrays are read by :mod:`data_tools.array_sources`.
"""

from __future__ import annotations

import hashlib
import os
import re
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from data_tools.array_sources import _iter_array
from data_tools.array_sources import array_pixel_converter as array_pixel_converter  # re-exported
from data_tools.collect import COLLECTION_MARKER, read_collection_truth
from data_tools.frames import FrameFormatError, TimeSelector, VideoFrameFitter, process_frame
from data_tools.lerobot import enclosing_lerobot_root, is_lerobot_root
from data_tools.sources import (
    BadSourceError,
    DecodeCancelled,
    DecodeOptions,
    Source,
    SourceMeta,
    SourceResult,
    _split_lengths,
    _write_sidecar,
    frames_per_batch,
)
from vision_mscp.data import sha256_file
from vision_mscp.data.writer import NpyAppender
from vision_mscp.errors import UserError

VIDEO_EXTS = {".mp4", ".webm", ".avi", ".mkv", ".mov", ".gif"}
IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".webp"}
ARRAY_EXTS = {".npy", ".npz"}
# Containers whose frame count is stored in the file (for Matroska/WebM: the DURATION tag its muxer
# writes on closing), so a short decode means truncation.
_COUNTED_CONTAINERS = {".mp4", ".mov", ".avi", ".mkv", ".webm"}


def natural_key(path: Path | str) -> list:
    """Sort key that puts frame_2 before frame_10."""
    name = Path(path).name.lower()
    return [int(tok) if tok.isdigit() else tok for tok in re.split(r"(\d+)", name)]


def discover_sources(
    paths: Sequence[str | os.PathLike],
    on_bad: Callable[[Path, str], None] | None = None,
    duplicates: list[tuple[Path, Path]] | None = None,
) -> tuple[list[Source], list[tuple[Path, str]]]:
    """Sources under the given paths (folders searched recursively), and files ignored, with reasons.

    A folder that is a LeRobot dataset root (``meta/info.json`` with a ``codebase_version``) is
    one source of kind ``"lerobot"`` and is not searched further; a path inside one is refused
    (its videos hold several episodes each). Raises :class:`UserError` for a path that does not
    exist, a folder with nothing to ingest, and a non-image file inside a folder of images. A broken or looping link inside a folder is a
    :class:`BadSourceError`, or, with ``on_bad``, reported to it (path, reason) and left out. A
    recording reached twice (a file given twice, a folder and a file or folder inside it, links to
    one file) is taken once; with ``duplicates``, each repeat is appended as (repeat, first).
    """
    sources: list[Source] = []
    ignored: list[tuple[Path, str]] = []
    for raw in paths:
        p = Path(raw)
        if p.is_symlink() and not p.exists():
            raise UserError(f"{p}: a broken or looping link ({os.readlink(p)}); fix or remove it")
        if not p.exists():
            raise UserError(f"{p}: no such file or folder; check the path")
        _refuse_part_of_lerobot(p)
        if p.is_file():
            kind = _file_kind(p)
            if kind is None:
                if p.suffix.lower() in IMAGE_EXTS:
                    raise UserError(f"{p}: a single image is not a recording; give the folder that holds the frames")
                raise UserError(
                    f"{p}: unsupported file type {p.suffix or '(none)'}; give videos "
                    f"({', '.join(sorted(VIDEO_EXTS))}), image folders, or .npy/.npz arrays"
                )
            sources.append(Source(kind, p, truth=read_collection_truth(p)))
            continue
        found_before = len(sources)
        for dirpath, dirnames, filenames in os.walk(p):
            dirnames[:] = sorted((d for d in dirnames if not d.startswith(".")), key=natural_key)
            d = Path(dirpath)
            if is_lerobot_root(d):  # its episodes and columns come from its metadata, not file by file
                dirnames[:] = []
                sources.append(Source("lerobot", d))
                continue
            if COLLECTION_MARKER in filenames:  # a collection: frames/ are recordings, ground_truth/ is not
                dirnames[:] = [d for d in dirnames if d != "ground_truth"]
                filenames = [f for f in filenames if f != COLLECTION_MARKER]
            files = []
            for f in sorted((d / f for f in filenames if not f.startswith(".")), key=natural_key):
                if f.is_symlink() and not f.exists():
                    reason = f"a broken or looping link ({os.readlink(f)})"
                    if on_bad is None:
                        raise BadSourceError(f"{f}: {reason}; fix or remove it (or pass --skip-bad)")
                    on_bad(f, reason)
                    continue
                files.append(f)
            images = [f for f in files if f.suffix.lower() in IMAGE_EXTS]
            others = [f for f in files if f.suffix.lower() not in IMAGE_EXTS]
            for f in others:
                kind = _file_kind(f)
                if kind is not None:
                    sources.append(Source(kind, f))
                elif images:
                    raise BadSourceError(
                        f"{f}: not an image, in the image folder {d}; move it out of the folder or delete it"
                    )
                elif f.suffix.lower() == ".parquet":
                    ignored.append((f, "unsupported file type .parquet (a LeRobot dataset is read from its root, "
                                       "the folder holding meta/info.json)"))
                else:
                    ignored.append((f, f"unsupported file type {f.suffix or '(none)'}"))
            if images:
                sources.append(Source("images", d, tuple(images)))
        sources[found_before:] = [
            Source(s.kind, s.path, s.files, read_collection_truth(s.path)) for s in sources[found_before:]
        ]
        if len(sources) == found_before:
            what = ("is empty" if not any(p.iterdir())
                    else "holds no videos, image folders, .npy/.npz arrays or LeRobot datasets")
            raise UserError(f"{p}: the folder {what}; nothing to ingest")
    return _unique_sources(sources, duplicates), ignored


def _refuse_part_of_lerobot(p: Path) -> None:
    """Refuse a path inside a LeRobot dataset: its files hold several episodes each, and its columns live apart."""
    if is_lerobot_root(p):
        return
    root = enclosing_lerobot_root(p)
    if root is not None:
        raise UserError(f"{p}: is part of the LeRobot dataset {root}; give the dataset's root folder {root} (and "
                        "--camera KEY to choose a camera), so that its episodes and columns are kept")


def _unique_sources(sources: list[Source], duplicates: list[tuple[Path, Path]] | None) -> list[Source]:
    """The sources without repeats of a recording (same real path), first occurrence kept."""
    seen: dict[Path, Path] = {}
    out = []
    for s in sources:
        key = Path(os.path.realpath(s.path))
        if key in seen:
            if duplicates is not None:
                duplicates.append((s.path, seen[key]))
            continue
        seen[key] = s.path
        out.append(s)
    return out


def _file_kind(p: Path) -> str | None:
    ext = p.suffix.lower()
    if ext in VIDEO_EXTS:
        return "video"
    if ext in ARRAY_EXTS:
        return "array"
    return None


# ---------------------------------------------------------------------------------------------
# Frame iterators: each yields raw frames (any supported layout) and reports metadata.


def _iter_video(path: Path, meta: SourceMeta, threads: int = 1) -> Iterator:
    """Decoded frames of a video file: ``av.VideoFrame`` s (PIL arrays for a GIF).

    FFmpeg (through PyAV) decodes on ``threads`` threads of its own (frame and slice threading)
    and releases the GIL while it works. The frames stay in the decoder's pixel format;
    :class:`~data_tools.frames.VideoFrameFitter` turns them into small RGB frames.
    """
    if path.suffix.lower() == ".gif":
        yield from _iter_gif(path, meta)
        return
    if path.stat().st_size == 0:
        raise BadSourceError(f"{path}: the file is empty (zero frames); remove it")
    import av

    try:
        container = av.open(str(path), mode="r")
    except (av.FFmpegError, OSError, ValueError) as exc:
        raise BadSourceError(
            f"{path}: cannot open the video (unreadable, corrupt or truncated: {_reason(exc)}); re-encode or remove it"
        ) from None
    with container:
        if not container.streams.video:
            raise BadSourceError(f"{path}: the file holds no video stream; give a video file")
        stream = container.streams.video[0]
        ctx = stream.codec_context
        ctx.thread_count = max(1, int(threads))
        ctx.thread_type = "AUTO" if threads > 1 else "SLICE"
        rate = stream.average_rate or stream.guessed_rate
        fps = float(rate) if rate else None
        meta.source_fps = fps if fps and np.isfinite(fps) and 0 < fps < 1000 else None
        meta.reported_frames = int(stream.frames) if stream.frames and stream.frames > 0 else None
        if meta.reported_frames is None and meta.source_fps:
            meta.reported_frames = _frames_from_duration_tag(stream.metadata.get("DURATION"), meta.source_fps)
        decoded = 0
        try:
            for frame in container.decode(stream):
                decoded += 1
                yield frame
        except av.FFmpegError as exc:
            raise BadSourceError(
                f"{path}: corrupt or truncated video (decoding failed after {decoded} frames: {_reason(exc)}); "
                "re-encode or remove it"
            ) from None


def _reason(exc: BaseException) -> str:
    """FFmpeg's words for an error, without PyAV's errno and file name."""
    return str(getattr(exc, "strerror", None) or exc).rstrip(".").lower()


def _frames_from_duration_tag(tag: str | None, fps: float) -> int | None:
    """Frames that a Matroska/WebM stream's DURATION tag ("HH:MM:SS.nnnnnnnnn") promises at ``fps``."""
    m = re.fullmatch(r"(\d+):(\d\d):(\d\d(?:\.\d+)?)", (tag or "").strip())
    if not m:
        return None
    seconds = int(m[1]) * 3600 + int(m[2]) * 60 + float(m[3])
    return round(seconds * fps) if seconds > 0 else None


def _iter_gif(path: Path, meta: SourceMeta) -> Iterator[np.ndarray]:
    from PIL import Image, ImageSequence, UnidentifiedImageError

    try:
        img = Image.open(path)
    except (UnidentifiedImageError, OSError) as exc:
        raise BadSourceError(f"{path}: cannot open the GIF ({exc}); re-encode or remove it") from None
    with img:
        durations = []
        try:
            for frame in ImageSequence.Iterator(img):
                durations.append(frame.info.get("duration", 0) or 0)
                yield np.asarray(frame.convert("RGB"))
        except (OSError, ValueError, EOFError) as exc:
            raise BadSourceError(f"{path}: the GIF is corrupt or truncated ({exc}); re-encode or remove it") from None
        mean_ms = float(np.mean(durations)) if durations else 0.0
        meta.source_fps = 1000.0 / mean_ms if mean_ms > 0 else None


def _iter_images(source: Source, meta: SourceMeta) -> Iterator[np.ndarray]:
    meta.bgr = True
    first_shape: tuple[int, int] | None = None
    first_file: Path | None = None
    for f in source.files:
        frame = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if frame is None:
            raise BadSourceError(f"{f}: not a readable image (corrupt, truncated or not an image); replace or remove it")
        h, w = frame.shape[:2]
        if first_shape is None:
            first_shape, first_file = (h, w), f
        elif (h, w) != first_shape and h * first_shape[1] != w * first_shape[0]:
            raise BadSourceError(
                f"{f}: frame is {w}x{h} but {first_file.name} is {first_shape[1]}x{first_shape[0]}; "
                "frames of one folder must share a size (or an aspect ratio); split the folder"
            )
        yield frame


# ---------------------------------------------------------------------------------------------


def source_sha256(source: Source) -> str:
    """sha256 of the file, or for an image folder the sha256 of its (name, sha256) manifest."""
    if source.kind != "images":
        return sha256_file(source.path)
    h = hashlib.sha256()
    for f in source.files:
        h.update(f"{f.name}\0{sha256_file(f)}\n".encode())
    return h.hexdigest()


def decode_source(source: Source, options: DecodeOptions, part_path: Path, decoder_threads: int = 1,
                  cancel: threading.Event | None = None) -> SourceResult:
    """Decode and process one source into ``part_path`` (a .npy of uint8 (T, S, S, 3)).

    Videos decode on ``decoder_threads`` FFmpeg threads (``data_tools.ingest.decoder_threads``
    shares out the cores) and are fitted in FFmpeg's filter graph; GIFs, image folders and arrays
    go through :func:`~data_tools.frames.process_frame`. Only the frames kept by ``--stride`` or
    ``--fps`` are processed. Once ``cancel`` is set, the next frame raises
    :class:`DecodeCancelled` and the part file is removed. A LeRobot dataset root goes to
    :func:`data_tools.lerobot.decode_lerobot`.
    """
    if source.kind == "lerobot":
        from data_tools.lerobot import decode_lerobot

        return decode_lerobot(source, options, part_path, decoder_threads, cancel)
    meta = SourceMeta()
    frames, fitter = _open_frames(source, meta, decoder_threads, options)
    seen = _write_part(frames, fitter, meta, options, source.path, part_path, cancel)
    _check_frame_count(source, meta, seen.decoded, part_path)
    if source.truth is not None:
        meta.sidecar = _read_truth(source.truth, seen.decoded)
    kept_arr = np.asarray(seen.kept, dtype=np.int64)
    lengths = _episode_lengths(kept_arr, meta.terminals, seen.decoded, options.max_episode_len)
    sidecar_path = _write_sidecar(part_path, meta.sidecar, kept_arr)
    src_fps = meta.source_fps or options.source_fps
    return SourceResult(
        source=source,
        part_path=part_path,
        num_frames=len(seen.kept),
        episode_lengths=lengths,
        sha256=source_sha256(source),
        original_size=seen.original_size,
        source_fps=src_fps,
        fps=seen.selector.output_fps(src_fps) if seen.selector else None,
        decoded_frames=seen.decoded,
        sidecar_path=sidecar_path,
        skipped_keys=list(meta.skipped_keys),
    )


def _open_frames(source: Source, meta: SourceMeta, decoder_threads: int,
                 options: DecodeOptions) -> tuple[Iterator, VideoFrameFitter | None]:
    """The raw frames of a source (read lazily, filling ``meta``), and the fitter of a video's frames (else None)."""
    fitter: VideoFrameFitter | None = None
    if source.kind == "video":
        frames = _iter_video(source.path, meta, decoder_threads)
        if source.path.suffix.lower() != ".gif":
            fitter = VideoFrameFitter(options.size, options.fit)
    elif source.kind == "images":
        frames = _iter_images(source, meta)
    else:
        frames = _iter_array(source.path, meta)
    return frames, fitter


@dataclass
class _Decoded:
    """What one pass over a source's frames saw."""

    decoded: int = 0  # raw frames read
    kept: list[int] = field(default_factory=list)  # indices of the frames kept by --stride / --fps
    selector: TimeSelector | None = None  # None where there was no frame
    original_size: tuple[int, int] | None = None  # (height, width) of the first frame before processing


def _write_part(frames: Iterator, fitter: VideoFrameFitter | None, meta: SourceMeta, options: DecodeOptions,
                where: Path, part_path: Path, cancel: threading.Event | None) -> _Decoded:
    """Stream the processed frames into the part file ``part_path``; on any error it is removed."""
    out = NpyAppender(part_path, (options.size, options.size, 3), np.uint8, fsync=False)  # a temporary
    try:
        seen = _process_frames(frames, fitter, meta, options, where, out, cancel)
        out.close()
    except BaseException:
        out.abort()
        part_path.unlink(missing_ok=True)
        raise
    return seen


def _process_frames(frames: Iterator, fitter: VideoFrameFitter | None, meta: SourceMeta, options: DecodeOptions,
                    where: Path, out: NpyAppender, cancel: threading.Event | None) -> _Decoded:
    """Fit every frame that ``--stride`` / ``--fps`` keeps and append them to ``out`` in batches."""
    seen = _Decoded()
    batch: list[np.ndarray] = []
    for i, raw in enumerate(frames):
        if cancel is not None and cancel.is_set():
            raise DecodeCancelled(f"{where}: cancelled")
        if seen.selector is None:
            src_fps = meta.source_fps or options.source_fps
            try:
                seen.selector = TimeSelector(options.stride, options.fps, src_fps)
            except ValueError as exc:
                raise BadSourceError(f"{where}: {exc}") from None
            seen.original_size = (raw.height, raw.width) if fitter else tuple(int(v) for v in np.shape(raw)[:2])
        seen.decoded += 1
        if not seen.selector.keep(i):
            continue
        try:
            batch.append(fitter(raw) if fitter else process_frame(raw, options.size, options.fit, bgr=meta.bgr))
        except FrameFormatError as exc:
            raise BadSourceError(f"{where}: frame {i}: {exc}") from None
        seen.kept.append(i)
        if len(batch) >= frames_per_batch(options.size):
            out.append(np.stack(batch))
            batch.clear()
    if batch:
        out.append(np.stack(batch))
    return seen


def _check_frame_count(source: Source, meta: SourceMeta, decoded: int, part_path: Path) -> None:
    """Refuse (removing the part file) a recording with no frames, or a video with fewer than its container says."""
    where = source.path
    if decoded == 0:
        part_path.unlink(missing_ok=True)
        raise BadSourceError(f"{where}: the recording has zero frames; remove it")
    if (
        meta.reported_frames
        and source.path.suffix.lower() in _COUNTED_CONTAINERS
        and decoded < 0.9 * meta.reported_frames - 1
    ):
        part_path.unlink(missing_ok=True)
        raise BadSourceError(
            f"{where}: truncated or corrupt video (decoded {decoded} of {meta.reported_frames} frames); re-encode or remove it"
        )


def _read_truth(truth: Path, decoded: int) -> dict[str, np.ndarray]:
    """The ground truth that data-tools collect recorded, one row per decoded frame (else a BadSourceError)."""
    with np.load(truth) as z:
        sidecar = {k: z[k] for k in z.files}
    bad = [k for k, v in sidecar.items() if len(v) != decoded]
    if bad:
        raise BadSourceError(
            f"{truth}: ground truth {bad[0]!r} has {len(sidecar[bad[0]])} rows for {decoded} "
            "decoded frames; the collection is inconsistent, collect it again"
        )
    return sidecar


def _episode_lengths(kept: np.ndarray, terminals: np.ndarray | None, decoded: int, max_len: int | None) -> list[int]:
    """Episode lengths among the kept frames: cut after each terminal frame, then into pieces of at most ``max_len``."""
    cuts: list[int] = []
    if terminals is not None:
        # an episode ends on each frame with terminals == 1; map to positions among kept frames
        ends = np.flatnonzero(terminals[: decoded] > 0)
        cuts = sorted({int(np.searchsorted(kept, e, side="right")) for e in ends})
    return _split_lengths(len(kept), cuts, max_len)
