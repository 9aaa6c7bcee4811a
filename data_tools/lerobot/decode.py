"""Decoding a LeRobot dataset's camera into a part file (``data-tools ingest ROOT``).

The frames of one camera, episode after episode, checked against the episodes' lengths and the
decoded frames' own timestamps; the sidecar holds the rows of the frames kept.
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from data_tools.lerobot.reader import Episode, _bad, _one_line, read_lerobot
from data_tools.sources import DecodeCancelled, SourceResult, _split_lengths, _write_sidecar, frames_per_batch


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
