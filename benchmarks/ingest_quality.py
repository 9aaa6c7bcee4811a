"""How close ingested video frames are to the frames that were recorded, in PSNR.

    .venv/bin/python benchmarks/ingest_quality.py [--episodes 8] [--max-steps 100]

Records the same maze episodes twice with ``data-tools collect`` (same seed): as H.264 videos (4x
upscaled, as ``collect --format mp4`` writes them) and as exact PNG frames. It then ingests the
videos and compares the 64x64 frames with the PNGs:
- ingest as it is (PyAV decoding, the fit in FFmpeg's filter graph: ``VideoFrameFitter``);
- what ingest did before it used PyAV: OpenCV's BGR frames through ``process_frame``.
Both see the same H.264 loss; the difference between them is the decoding and the fit.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from data_tools.frames import process_frame
from data_tools.ingest import ingest
from vision_mscp.data import open_dataset


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def opencv_frames(path: Path, size: int = 64) -> np.ndarray:
    cap, out = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG), []
    while True:
        ok, frame = cap.read()
        if not ok:
            return np.stack(out)
        out.append(process_frame(frame, size, bgr=True))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--max-steps", type=int, default=100)
    ap.add_argument("--video-scale", type=int, default=4, help="as data-tools collect --video-scale")
    args = ap.parse_args()
    t0 = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix="ingest-quality-"))
    try:
        report(args, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"({time.perf_counter() - t0:.1f} s)")


def report(args: argparse.Namespace, tmp: Path) -> None:
    cli = str(Path(sys.executable).with_name("data-tools"))
    common = ["collect", "--env", "vision_mscp/ProcgenMaze-v0", "--distribution", "small", "--levels",
              str(args.episodes), "--episodes", str(args.episodes), "--max-steps", str(args.max_steps), "-q"]
    for fmt in ("mp4", "png"):
        subprocess.run([cli, *common, "--format", fmt, "--video-scale", str(args.video_scale),
                        "--out", str(tmp / fmt)], check=True, capture_output=True)
    videos = sorted((tmp / "mp4" / "frames").glob("*.mp4"))
    truth = [np.stack([cv2.imread(str(p))[:, :, ::-1] for p in sorted((tmp / "png" / "frames" / v.stem).glob("*.png"))])
             for v in videos]
    ds = open_dataset(ingest(videos, tmp / "ds", progress=False).out)
    ours = [ds.frames[a:b] for a, b in zip(ds.episodes.starts, ds.episodes.stops, strict=True)]
    old = [opencv_frames(v) for v in videos]
    rec = np.concatenate(truth)
    print(f"{len(videos)} maze episodes, {len(rec)} frames of 64x64, recorded as H.264 at "
          f"{64 * args.video_scale}x{64 * args.video_scale}; PSNR against the exact frames:")
    print(f"  data-tools ingest (PyAV, FFmpeg filter graph)          {psnr(np.concatenate(ours), rec):6.2f} dB")
    print(f"  OpenCV decoding + process_frame (ingest until PyAV)    {psnr(np.concatenate(old), rec):6.2f} dB")
    print(f"  the two against each other                             {psnr(np.concatenate(ours), np.concatenate(old)):6.2f} dB")


if __name__ == "__main__":
    main()
