"""Ingest speed: data-tools ingest against plain OpenCV decoding of the same files, in one run.

    .venv/bin/python benchmarks/bench_ingest.py [--files 8] [--frames 300] [--size 256] [--workers 1 2]

Prints decode-only frames/s (cv2.VideoCapture.read in a loop, one process), ingest frames/s
(decode + colour conversion + area resize to 64x64 + write + sha256) for each worker count, and
their ratios. Target (issue 2): ingest with 1 worker >= 0.8x decode-only; near-linear speed-up
with workers (up to the number of cores).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from synthetic import smooth_frames, write_video  # noqa: E402

from data_tools.ingest import ingest  # noqa: E402
from data_tools.readers import DecodeOptions  # noqa: E402


def decode_only(paths: list[Path]) -> tuple[int, float]:
    t0 = time.perf_counter()
    n = 0
    for p in paths:
        cap = cv2.VideoCapture(str(p), cv2.CAP_FFMPEG)
        while True:
            ok, _ = cap.read()
            if not ok:
                break
            n += 1
        cap.release()
    return n, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--files", type=int, default=8)
    ap.add_argument("--frames", type=int, default=300, help="frames per video")
    ap.add_argument("--size", type=int, default=256, help="source video side in pixels")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=3, help="rounds; each measurement keeps its best")
    args = ap.parse_args()

    cv2.setNumThreads(1)  # one decoder thread, as in each ingest worker
    tmp = Path(tempfile.mkdtemp(prefix="bench-ingest-"))
    try:
        print(f"machine: {os.cpu_count()} cores; {args.files} mp4 files x {args.frames} frames at {args.size}x{args.size}")
        clip = smooth_frames(args.frames, args.size, args.size)
        paths = [write_video(tmp / f"v{i:02d}.mp4", np.roll(clip, i * 7, axis=2), fps=30) for i in range(args.files)]
        decode_only(paths[:1])  # warm the page cache and codec
        import data_tools.readers as readers

        def single_thread() -> tuple[int, float]:
            # one worker with the per-worker threading of a 2-worker pool on 2 cores (1 decoder
            # thread, no overlap): the base of the parallel speed-up
            t0, n = time.perf_counter(), 0
            for i, p in enumerate(paths):
                n += readers.decode_source(readers.Source("video", p), DecodeOptions(size=64), tmp / f"part{i}.npy",
                                           overlap=False, decoder_threads=1).num_frames
            return n, time.perf_counter() - t0

        def run_ingest(w: int) -> tuple[int, float]:
            out = tmp / f"ds-{w}"
            shutil.rmtree(out, ignore_errors=True)
            t0 = time.perf_counter()
            s = ingest(paths, out, DecodeOptions(size=64), workers=w, progress=False)
            return s.frames, time.perf_counter() - t0

        # the measurements take turns, round after round, and each keeps its best round: the speed of
        # shared cores drifts over seconds, and a drift then reaches every measurement alike
        tasks = {"decode": lambda: decode_only(paths), "single": single_thread,
                 **{f"w{w}": (lambda w=w: run_ingest(w)) for w in args.workers}}
        best: dict[str, float] = {}
        for _ in range(args.repeats):
            for name, fn in tasks.items():
                n, t = fn()
                best[name] = max(best.get(name, 0.0), n / t)
        base, single = best["decode"], best["single"]
        print(f"{'decode only (cv2, 1 process)':34s} {base:10,.0f} frames/s   1.00x")
        print(f"{'decode+process, 1 thread (no write)':34s} {single:10,.0f} frames/s   {single / base:.2f}x")
        for w in args.workers:
            fps = best[f"w{w}"]
            print(f"{f'ingest --workers {w}':34s} {fps:10,.0f} frames/s   {fps / base:.2f}x of decode-only"
                  + (f", {fps / single:.2f}x of one single-threaded worker" if w > 1 else ""))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
