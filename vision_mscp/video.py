"""Writing video: H.264 MP4s that browsers, players and ``data-tools ingest`` read.

Every command that writes video (``data-tools collect --format mp4``, ``data-tools preview
--out F.mp4``, ``vision-mscp viz --mp4``) goes through :func:`write_mp4`. What it writes:

* **H.264** (libx264, PyAV's bundled FFmpeg) in an MP4 container; MPEG-4 Part 2 (OpenCV's ``mp4v``,
  what was written before) is not played by browsers;
* **yuv420p**, the only pixel format every browser decodes: converted from RGB with the BT.601
  matrix, limited range, and tagged so (``bt470bg`` = BT.601 matrix, BT.709 = sRGB primaries, sRGB
  transfer), so decoders that read the tag and those that assume BT.601 for small untagged video
  agree. Chroma is area-averaged over each 2x2 block: with an even ``scale`` every block lies inside
  one upscaled pixel, so colours survive exactly but for rounding (swscale's default bilinear
  chroma bleeds across the maze's cell edges: 45 dB instead of 51 dB after ingest);
* **even width and height** (4:2:0 needs them): frames are first upscaled ``scale`` times with
  nearest neighbour (an even ``scale`` always gives even sides); a side still odd is then padded
  by one pixel on the right or bottom, repeating the last column or row, so no pixel of the
  picture is resampled;
* ``crf`` 18 by default (``preset medium``, one encoder thread): maze frames upscaled 4x come
  back through ingest at about 51 dB PSNR (OpenCV's ``mp4v``: 43 dB), in a tenth of the ``mp4v``
  file size (docs/benchmarks.md, "Ingest"; ``tests/test_video.py`` checks it);
* ``movflags=+faststart``: the ``moov`` index is written before the ``mdat`` data, so a browser
  starts playing before the whole file has arrived;
* atomically: to a temporary beside the target, renamed onto it once complete
  (:func:`vision_mscp.atomic.atomic_output_file`).

If the FFmpeg build has no libx264 it falls back, with a one-line note on stderr, to
libopenh264 (still H.264) and then to FFmpeg's own MPEG-4 Part 2 encoder (not playable in browsers).
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from vision_mscp.atomic import atomic_output_file
from vision_mscp.errors import UserError

DEFAULT_CRF = 18
DEFAULT_PRESET = "medium"
PIX_FMT = "yuv420p"
_ENCODERS = ("libx264", "libopenh264", "mpeg4")  # in order of preference


@dataclass(frozen=True)
class VideoInfo:
    """What :func:`write_mp4` wrote: the encoded frame count, size (after upscaling and padding) and codec."""

    path: Path
    frames: int
    width: int
    height: int
    fps: float
    codec: str


@functools.cache
def pick_encoder() -> str:
    """The encoder :func:`write_mp4` uses: libx264 where PyAV's FFmpeg has it (a note on stderr otherwise)."""
    import av

    available = set(av.codecs_available)
    for name in _ENCODERS:
        if name in available:
            if name != _ENCODERS[0]:
                kind = "H.264" if name == "libopenh264" else "MPEG-4 Part 2, which browsers do not play"
                print(f"note: this FFmpeg has no libx264 encoder; writing MP4 video with {name} ({kind})",
                      file=sys.stderr)
            return name
    raise RuntimeError(f"this FFmpeg has none of the video encoders {', '.join(_ENCODERS)}")


def even_size(width: int, height: int) -> tuple[int, int]:
    """The (width, height) a frame is padded to: each side rounded up to an even number."""
    return width + width % 2, height + height % 2


def _prepare(frame: np.ndarray, scale: int) -> np.ndarray:
    """One RGB frame upscaled ``scale`` times (nearest) and edge-padded to even sides."""
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"frames must be (height, width, 3) RGB uint8, got {frame.dtype} {frame.shape}")
    if scale > 1:  # exact pixel repetition at whole scales, twice as fast as numpy's repeat
        size = (frame.shape[1] * scale, frame.shape[0] * scale)
        frame = cv2.resize(np.ascontiguousarray(frame), size, interpolation=cv2.INTER_NEAREST)
    h, w = frame.shape[:2]
    if h % 2 or w % 2:
        frame = np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    return np.ascontiguousarray(frame)


@contextlib.contextmanager
def _as_user_error(out: Path) -> Iterator[None]:
    """FFmpeg's errors (a full disk, an encoder that refuses its settings) as one line naming ``out``."""
    import av

    try:
        yield
    except av.FFmpegError as exc:
        raise UserError(f"{out}: cannot write the video ({exc})") from exc


def _frame_rate(fps: float) -> Fraction:
    if not (np.isfinite(fps) and 0 < fps <= 1000):
        raise ValueError(f"fps must lie in (0, 1000], got {fps}")
    return Fraction(fps).limit_denominator(1001)  # 15 -> 15/1, 29.97 -> 2997/100, 30000/1001 stays


def write_mp4(path: str | os.PathLike, frames: Iterable[np.ndarray], fps: float, *, scale: int = 1,
              crf: int = DEFAULT_CRF, preset: str = DEFAULT_PRESET, threads: int = 1) -> VideoInfo:
    """Write RGB uint8 frames (an array ``(T, H, W, 3)`` or any iterable of ``(H, W, 3)`` frames) as an H.264 MP4.

    Frames are streamed to the encoder one at a time, so an iterator need not fit in memory. Each
    frame is upscaled ``scale`` times with nearest neighbour, then padded to even sides by
    repeating its last column or row (see :func:`even_size`); all frames must share a size. The
    file is ``yuv420p``, ``fps`` frames a second (constant), ``crf`` quality (libx264: 0 lossless,
    18 visually lossless, 23 FFmpeg's default), its ``moov`` atom first (``+faststart``), and
    appears at ``path`` only once complete. libx264 runs on ``threads`` threads (0: FFmpeg's
    choice, a thread and a half per core): on one, the file is the same on every machine, and for
    our small frames no slower on 2 cores and 18% smaller (frame threads cost lookahead).

    Raises :class:`~vision_mscp.errors.UserError` when FFmpeg fails (naming ``path``), and
    :class:`ValueError` for no frames, frames of another type, layout or size, a ``scale`` below 1
    or an ``fps`` outside (0, 1000].
    """
    import av
    from av.video.reformatter import ColorPrimaries, ColorRange, Colorspace, ColorTrc, Interpolation

    if int(scale) != scale or scale < 1:
        raise ValueError(f"scale must be a whole number >= 1, got {scale}")
    scale = int(scale)
    rate = _frame_rate(float(fps))
    codec = pick_encoder()
    out = Path(path)
    n = 0
    with atomic_output_file(out) as tmp, _as_user_error(out):
        with av.open(str(tmp), mode="w", format="mp4", options={"movflags": "+faststart"}) as container:
            stream = None
            for raw in frames:
                frame = _prepare(raw, scale)
                if stream is None:
                    height, width = frame.shape[:2]
                    stream = container.add_stream(codec, rate=rate)
                    stream.width, stream.height, stream.pix_fmt = width, height, PIX_FMT
                    cc = stream.codec_context
                    cc.time_base = 1 / rate
                    cc.colorspace, cc.color_range = Colorspace.ITU601, ColorRange.MPEG
                    cc.color_primaries, cc.color_trc = ColorPrimaries.BT709, ColorTrc.IEC61966_2_1
                    if codec == "libx264":
                        stream.options = {"crf": str(crf), "preset": preset, "threads": str(threads)}
                    else:  # no CRF: a generous bit rate
                        cc.bit_rate = max(2_000_000, int(width * height * float(rate) * 0.5))
                elif frame.shape[:2] != (height, width):
                    raise ValueError(f"frame {n} is {frame.shape[1]}x{frame.shape[0]} after scaling and padding; "
                                     f"the first was {width}x{height}: all frames must share a size")
                vf = av.VideoFrame.from_ndarray(frame, format="rgb24").reformat(
                    format=PIX_FMT, dst_colorspace=Colorspace.ITU601, dst_color_range=ColorRange.MPEG,
                    interpolation=Interpolation.AREA)
                vf.pts, vf.time_base = n, 1 / rate
                container.mux(stream.encode(vf))
                n += 1
            if stream is None:
                raise ValueError(f"{out}: no frames to write")
            container.mux(stream.encode())  # flush the encoder's delayed frames
    return VideoInfo(out, n, width, height, float(fps), codec)
