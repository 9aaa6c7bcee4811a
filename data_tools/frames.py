"""Frame processing shared by every reader: colour conversion, bit depth, square fit, resize."""

from __future__ import annotations

from fractions import Fraction

import cv2
import numpy as np

FIT_MODES = ("crop", "pad")


class FrameFormatError(ValueError):
    """A frame of a shape or dtype that cannot be turned into RGB uint8."""


def to_uint8(frame: np.ndarray) -> np.ndarray:
    """Bring an 8-bit, 16-bit (shifted down) or boolean frame to uint8.

    Float and other integer frames are refused: their scale is a property of the whole recording,
    decided once for it (``data_tools.array_sources.array_pixel_converter``), never frame by frame.
    """
    if frame.dtype == np.uint8:
        return frame
    if frame.dtype == np.uint16:
        return (frame >> 8).astype(np.uint8)
    if frame.dtype == np.bool_:
        return frame.astype(np.uint8) * 255
    raise FrameFormatError(f"unsupported pixel type {frame.dtype} (convert the recording's frames to uint8 first)")


def to_rgb(frame: np.ndarray, bgr: bool = False) -> np.ndarray:
    """(H, W), (H, W, 1), (H, W, 3) or (H, W, 4) -> (H, W, 3) RGB uint8.

    Grayscale becomes 3 equal channels; RGBA drops alpha. ``bgr`` marks OpenCV channel order.
    """
    frame = to_uint8(np.asarray(frame))
    if frame.ndim == 2:
        frame = frame[:, :, None]
    if frame.ndim != 3:
        raise FrameFormatError(f"a frame must be (H, W) or (H, W, C), got shape {frame.shape}")
    c = frame.shape[2]
    if c == 1:
        return np.repeat(frame, 3, axis=2)
    if c == 3:
        return frame[:, :, ::-1] if bgr else frame
    if c == 4:
        return frame[:, :, 2::-1] if bgr else frame[:, :, :3]
    raise FrameFormatError(f"a frame needs 1, 3 or 4 channels, got {c}")


def fit_square(frame: np.ndarray, size: int, fit: str = "crop") -> np.ndarray:
    """Centre-crop (or pad with black) to a square, then resize to ``size`` with area interpolation."""
    h, w = frame.shape[:2]
    if h != w:
        if fit == "crop":
            s = min(h, w)
            y0, x0 = (h - s) // 2, (w - s) // 2
            frame = frame[y0 : y0 + s, x0 : x0 + s]
        elif fit == "pad":
            s = max(h, w)
            out = np.zeros((s, s, frame.shape[2]), dtype=frame.dtype)
            y0, x0 = (s - h) // 2, (s - w) // 2
            out[y0 : y0 + h, x0 : x0 + w] = frame
            frame = out
        else:
            raise ValueError(f"fit must be one of {FIT_MODES}, got {fit!r}")
    return area_resize_square(np.ascontiguousarray(frame), size)


def area_resize_square(frame: np.ndarray, size: int) -> np.ndarray:
    """Resize a square frame to ``size`` with area interpolation (as ``cv2.INTER_AREA``).

    While the side is a multiple of ``2 * size``, the frame is first halved with bilinear
    interpolation: at exactly half size each output pixel is the mean of a 2x2 block, and every
    output pixel's boundary then falls between whole 2x2 blocks, so the result is the same area
    average (to the rounding of each halving, at most 1 level). OpenCV 5's INTER_AREA is slow at
    large ratios, and the halvings plus a last small INTER_AREA cost about a third of it. Halvings are
    not exact when the side is not such a multiple (off by whole levels), so such frames take the
    one INTER_AREA. Videos do not come here (see :class:`VideoFrameFitter`); image folders spend
    longer decoding each frame than resizing it. Timings: docs/benchmarks.md, "Ingest".
    """
    while frame.shape[0] > size and frame.shape[0] % (2 * size) == 0:
        half = frame.shape[0] // 2
        frame = cv2.resize(frame, (half, half), interpolation=cv2.INTER_LINEAR)
    if frame.shape[0] == size:
        return frame
    return cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)


def process_frame(frame: np.ndarray, size: int, fit: str = "crop", bgr: bool = False) -> np.ndarray:
    """Any supported frame -> (size, size, 3) RGB uint8.

    The square fit and resize run first, on the decoder's own contiguous buffer, and the channel
    work (BGR -> RGB, gray -> 3 channels, dropping alpha) runs on the small result: this is
    several times faster than converting the full-size frame first.
    """
    frame = to_uint8(np.asarray(frame))
    if frame.ndim == 3 and frame.shape[2] == 4:
        frame = frame[:, :, :3]  # alpha is last in both RGBA and BGRA
    elif frame.ndim == 3 and frame.shape[2] == 1:
        frame = frame[:, :, 0]
    if frame.ndim not in (2, 3) or (frame.ndim == 3 and frame.shape[2] != 3):
        raise FrameFormatError(f"a frame must be (H, W) or (H, W, 1|3|4), got shape {frame.shape}")
    small = fit_square(frame if frame.ndim == 3 else frame[:, :, None], size, fit)
    if small.ndim == 2 or small.shape[2] == 1:  # cv2.resize drops a single channel axis
        return cv2.cvtColor(small, cv2.COLOR_GRAY2RGB)
    return cv2.cvtColor(small, cv2.COLOR_BGR2RGB) if bgr else np.ascontiguousarray(small)


class TimeSelector:
    """Which frames to keep when subsampling by ``stride``, or to ``fps`` from ``source_fps``,
    frame by frame (decoders do not know the frame count)."""

    def __init__(self, stride: int = 1, fps: float | None = None, source_fps: float | None = None):
        if fps is not None and (not source_fps or source_fps <= 0):
            raise ValueError("--fps needs the source frame rate, which is unknown here; give --source-fps or use --stride")
        self.stride = max(1, int(stride))
        self.ratio = None if fps is None or fps >= (source_fps or 0) else source_fps / fps
        self._next = 0.0

    def keep(self, i: int) -> bool:
        if self.ratio is None:
            return i % self.stride == 0
        if i >= round(self._next):
            self._next += self.ratio
            return True
        return False

    def output_fps(self, source_fps: float | None) -> float | None:
        if source_fps is None:
            return None
        return source_fps / self.ratio if self.ratio else source_fps / self.stride


class VideoFrameFitter:
    """Decoded video frames (``av.VideoFrame``) -> (size, size, 3) RGB uint8, inside FFmpeg.

    An FFmpeg filter graph turns the frame upright (its display-matrix rotation, as players and
    OpenCV do), centre-crops or pads it to a square (like :func:`fit_square`), area-resizes it
    (libswscale's ``area``) and converts it to RGB, in one pass over the decoder's own YUV planes,
    in FFmpeg's C code. With ``size=None`` it only turns the frame upright and converts it, at
    native size; frames no larger than ``size`` are converted here and fitted by
    :func:`fit_square`. It does in one pass what OpenCV's BGR conversion and :func:`process_frame`
    do in two, in less time than either (``benchmarks/bench_ingest.py``; docs/benchmarks.md,
    "Ingest"). It is also closer to the recorded frames (see
    ``tests/test_ingest.py::test_video_frames_are_as_close_to_the_recording_as_opencv_decoding``).
    The graph is built for the first frame and rebuilt when the size, pixel format or rotation
    changes.
    """

    def __init__(self, size: int | None, fit: str = "crop"):
        if fit not in FIT_MODES:
            raise ValueError(f"fit must be one of {FIT_MODES}, got {fit!r}")
        self.size, self.fit = size, fit
        self._key: tuple | None = None
        self._graph = None

    def filters(self, width: int, height: int, rotation: int) -> list[tuple[str, str]]:
        """The filter chain, as (filter, arguments) pairs, for a frame of this geometry."""
        chain: list[tuple[str, str]] = []
        turn = round(rotation) % 360  # the display matrix's angle, counter-clockwise
        if turn == 90:
            chain.append(("transpose", "cclock"))
        elif turn == 270:
            chain.append(("transpose", "clock"))
        elif turn == 180:
            chain += [("hflip", ""), ("vflip", "")]
        if turn in (90, 270):
            width, height = height, width
        side = self._square_side(width, height)
        if self.size is None or side <= self.size:
            # Frames no larger than ``size`` (after the square fit) are only converted here, with
            # the bicubic chroma OpenCV converts with, and fitted by fit_square as before.
            chain.append(("format", "rgb24"))
            return chain
        # Area averaging over full-resolution chroma: closer to the recorded frames than OpenCV's
        # BGR frames through process_frame (43 dB against 40 dB on our maze videos).
        flags = "area+full_chroma_int+accurate_rnd"
        if self.fit == "crop":
            if width != height:
                chain.append(("crop", f"w={side}:h={side}"))  # centred by default
            chain += [("scale", f"w={self.size}:h={self.size}:flags={flags}"), ("format", "rgb24")]
        else:  # shrink the whole frame, then pad it with black bars in RGB
            w, h = (max(1, round(v * self.size / side)) for v in (width, height))
            chain += [("scale", f"w={w}:h={h}:flags={flags}"), ("format", "rgb24")]
            if (w, h) != (self.size, self.size):
                chain.append(("pad", f"w={self.size}:h={self.size}:x=(ow-iw)/2:y=(oh-ih)/2:color=black"))
        return chain

    def _square_side(self, width: int, height: int) -> int:
        """The side of the square a frame is cropped (or padded) to."""
        return min(width, height) if self.fit == "crop" else max(width, height)

    def _build(self, frame) -> None:
        import av

        graph = av.filter.Graph()
        # One thread: FFmpeg's default (one per core) slices each small scale across threads and
        # waits on them, which made decoding + fitting slower on 2 cores (docs/benchmarks.md,
        # "Ingest"). Ingest's workers share out the cores.
        graph.threads = 1
        nodes = [graph.add_buffer(width=frame.width, height=frame.height, format=frame.format.name,
                                  time_base=frame.time_base or Fraction(1, 1000))]
        for name, args in self.filters(frame.width, frame.height, frame.rotation):
            nodes.append(graph.add(name, args) if args else graph.add(name))
        nodes.append(graph.add("buffersink"))
        for a, b in zip(nodes[:-1], nodes[1:], strict=True):
            a.link_to(b)
        graph.configure()
        self._graph = graph

    def __call__(self, frame) -> np.ndarray:
        import av

        key = (frame.width, frame.height, frame.format.name, round(frame.rotation) % 360)
        try:
            if key != self._key:
                self._build(frame)
                self._key = key
            self._graph.push(frame)
            rgb = self._graph.pull().to_ndarray()
        except av.FFmpegError as exc:
            self._key = None
            raise FrameFormatError(f"cannot convert a {frame.width}x{frame.height} {frame.format.name} frame ({exc})") from None
        if self.size is not None and rgb.shape[:2] != (self.size, self.size):
            return fit_square(rgb, self.size, self.fit)
        return rgb
