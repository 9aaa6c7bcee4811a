"""``data-tools preview``: a contact sheet (PNG) or a video (MP4) a person can look at."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from vision_mscp.atomic import atomic_output_file
from vision_mscp.data.dataset import open_dataset
from vision_mscp.errors import UserError
from vision_mscp.video import write_mp4


def _label(img: np.ndarray, text: str, scale: float = 0.35) -> np.ndarray:
    """Draw white text with a dark outline in the top-left corner (img is RGB uint8)."""
    for color, thick in (((0, 0, 0), 3), ((255, 255, 255), 1)):
        cv2.putText(img, text, (2, 10), cv2.FONT_HERSHEY_SIMPLEX, scale, color, thick, cv2.LINE_AA)
    return img


def pick_episodes(num_episodes: int, count: int) -> np.ndarray:
    """Evenly spread episode ids (all of them when there are few)."""
    if num_episodes <= count:
        return np.arange(num_episodes)
    return np.unique(np.linspace(0, num_episodes - 1, count).round().astype(int))


def contact_sheet(path: str | os.PathLike, episodes: int = 8, per_row: int = 10, scale: int = 2) -> np.ndarray:
    """An RGB image: one row per episode, ``per_row`` frames spread evenly through it."""
    ds = open_dataset(path)
    h, w = ds.frame_shape[:2]
    th, tw = h * scale, w * scale
    ids = pick_episodes(ds.num_episodes, episodes)
    gap = 2
    sheet = np.full((len(ids) * (th + gap) + gap, per_row * (tw + gap) + gap, 3), 40, np.uint8)
    for r, e in enumerate(ids):
        start, stop = int(ds.episodes.starts[e]), int(ds.episodes.stops[e])
        frames_idx = np.unique(np.linspace(start, stop - 1, min(per_row, stop - start)).round().astype(int))
        for c, t in enumerate(frames_idx):
            tile = cv2.resize(np.asarray(ds.frames[t]), (tw, th), interpolation=cv2.INTER_NEAREST)
            _label(tile, f"ep{e} t{t - start}" if c == 0 else f"t{t - start}")
            y, x = gap + r * (th + gap), gap + c * (tw + gap)
            sheet[y : y + th, x : x + tw] = tile
    return sheet


def write_preview(path: str | os.PathLike, out: str | os.PathLike, episodes: int = 8, per_row: int = 10,
                  max_frames: int = 2000, fps: float | None = None, scale: int = 4) -> Path:
    """Write a PNG contact sheet or an H.264 MP4 of the first frames of evenly spread episodes."""
    out = Path(out)
    ext = out.suffix.lower()
    if ext == ".png":
        sheet = contact_sheet(path, episodes, per_row)
        ok, buf = cv2.imencode(".png", sheet[:, :, ::-1])
        if not ok:
            raise UserError(f"{out}: PNG encoding failed")
        with atomic_output_file(out) as tmp:
            tmp.write_bytes(buf.tobytes())
        return out
    if ext != ".mp4":
        raise UserError(f"{out}: preview writes .png (contact sheet) or .mp4 (video); choose one of those")
    ds = open_dataset(path)
    h, w = ds.frame_shape[:2]
    size = (w * scale, h * scale)
    video_fps = fps or ds.fps or 15.0
    ids = pick_episodes(ds.num_episodes, episodes)

    def labelled_frames() -> Iterator[np.ndarray]:
        budget = max_frames
        for e in ids:
            start, stop = int(ds.episodes.starts[e]), int(ds.episodes.stops[e])
            for t in range(start, min(stop, start + budget)):
                frame = cv2.resize(np.asarray(ds.frames[t]), size, interpolation=cv2.INTER_NEAREST)
                yield _label(frame, f"episode {e}  t={t - start}", 0.45)
            budget -= min(stop - start, budget)
            if budget <= 0:
                break

    write_mp4(out, labelled_frames(), video_fps)  # H.264, written atomically
    return out
