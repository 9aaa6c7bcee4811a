"""data-tools: turn recordings into passive datasets, and look at them."""

import os

# Keep OpenCV's and FFmpeg's own console chatter out of our one-line errors (set before cv2 loads).
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

from vision_mscp import __version__  # noqa: E402

__all__ = ["__version__"]
