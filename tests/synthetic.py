"""Shared test helpers: synthetic recordings (smooth frames, so video codecs keep them, and index-coded frames),
and running the data-tools command line in-process."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def smooth_frames(n: int, h: int = 64, w: int = 64, seed: int = 0) -> np.ndarray:
    """RGB uint8 (n, h, w, 3): soft gradients with a moving blob; codecs reproduce these well."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    phase = rng.uniform(0, 2 * np.pi, 3)
    out = np.empty((n, h, w, 3), np.uint8)
    for t in range(n):
        cx, cy = w * (0.3 + 0.4 * t / max(1, n - 1)), h * 0.5
        blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * (0.15 * w) ** 2))
        for c in range(3):
            base = 0.5 + 0.25 * np.sin(2 * np.pi * xx / w + phase[c] + 0.1 * t) * np.cos(2 * np.pi * yy / h)
            out[t, :, :, c] = np.clip(255 * (0.6 * base + 0.4 * blob), 0, 255).astype(np.uint8)
    return out


def index_frames(n: int, size: int = 8, start: int = 0) -> np.ndarray:
    """Frames whose pixels encode their index (decode with :func:`frame_index`)."""
    idx = np.arange(start, start + n)
    out = np.zeros((n, size, size, 3), np.uint8)
    out[..., 0] = (idx % 256)[:, None, None]
    out[..., 1] = (idx // 256 % 256)[:, None, None]
    out[..., 2] = (idx // 65536)[:, None, None]
    return out


def frame_index(frames: np.ndarray) -> np.ndarray:
    """Inverse of :func:`index_frames` for a batch (..., H, W, 3)."""
    px = frames[..., 0, 0, :].astype(np.int64)
    return px[..., 0] + 256 * px[..., 1] + 65536 * px[..., 2]


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def write_video(path: Path, frames_rgb: np.ndarray, fps: float = 30.0, fourcc: str = "mp4v") -> Path:
    h, w = frames_rgb.shape[1:3]
    if Path(path).suffix.lower() == ".gif":
        from PIL import Image

        imgs = [Image.fromarray(f) for f in frames_rgb]
        imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
        return Path(path)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert writer.isOpened(), f"cannot write {path} with {fourcc}"
    for f in frames_rgb:
        writer.write(np.ascontiguousarray(f[:, :, ::-1]))
    writer.release()
    return Path(path)


def write_image_folder(folder: Path, frames_rgb: np.ndarray, ext: str = "png", pattern: str = "frame_{}") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames_rgb):
        params = [cv2.IMWRITE_WEBP_QUALITY, 101] if ext == "webp" else []
        assert cv2.imwrite(str(folder / f"{pattern.format(i)}.{ext}"), np.ascontiguousarray(f[..., ::-1]), params)
    return folder


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file under root with its bytes (to prove a folder was left byte-identical)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(Path(root).rglob("*")) if p.is_file()}


def run_data_tools(*args) -> int:
    """``data-tools ARGS`` in this process (paths may be Path objects); its exit status."""
    from data_tools.cli import main

    return main([str(a) for a in args])


def expect_data_tools_error(capsys, args, *needles) -> str:
    """Run ``data-tools ARGS``: it must fail with exactly one ``error:`` line on stderr holding every needle."""
    rc = run_data_tools(*args)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0
    assert len(err) == 1 and err[0].startswith("error: "), err
    for n in needles:
        assert n in err[0], err[0]
    return err[0]
