"""Ingest speed: data-tools ingest against plain OpenCV decoding of the same files, in one run.

    .venv/bin/python benchmarks/bench_ingest.py [--files 8] [--frames 300] [--size 256] [--workers 1 2]

Prints, in frames/s:
- decode only: cv2.VideoCapture.read in a loop, one process, OpenCV's defaults (the base);
- decode only in N processes at once, each on its share of the files with one decoder thread,
  against one such process: what these cores allow, so that a shortfall of ingest can be told
  apart from a machine that does not scale;
- ingest on one core (``ingest(..., workers=1, cpus=1)``: decode and process in one thread, then
  write and sha256): the base of the speed-up with workers, the same work as every run below;
- decode and process in one thread without the write (``decode_source`` in a loop): the base
  this script used before, for comparison with earlier figures;
- ingest --workers N: the whole command (decode, crop, area resize to 64x64, write, sha256);
- where one frame's time goes (one thread): OpenCV's decode with and without its BGR conversion,
  PyAV's decode, ingest's fit in FFmpeg's filter graph, and the cv2 fit (``process_frame``); then the serial
  tail of an ingest (copying the decoded parts into frames.npy and hashing it, after the last file).
Ingest decodes with PyAV (FFmpeg) and fits frames in FFmpeg's filter graph; the base stays plain
OpenCV decoding.
Target: ingest with 1 worker >= 0.8x decode-only; near-linear speed-up with workers
(up to the number of cores).

``--gil-share`` (needs ``pip install py-spy``) also samples one single-threaded decode loop and
prints the share of its busy time that holds the GIL. Workers are threads of one process, so that
share is what limits them on a machine with many cores: n workers keep the GIL busy for about
n times that share.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from synthetic import smooth_frames, write_video  # noqa: E402

import data_tools.ingest as ingest_mod  # noqa: E402
from data_tools.frames import process_frame  # noqa: E402
from data_tools.ingest import ingest  # noqa: E402
from data_tools.readers import decode_source  # noqa: E402
from data_tools.sources import DecodeOptions, Source  # noqa: E402
from vision_mscp.runtime import available_cpus  # noqa: E402


def decode_only(paths: list[Path]) -> int:
    """Frames decoded by plain OpenCV (the baseline)."""
    n = 0
    for p in paths:
        cap = cv2.VideoCapture(str(p), cv2.CAP_FFMPEG)
        while cap.read()[0]:
            n += 1
        cap.release()
    return n


def _decode_one_thread(paths: list[Path]) -> int:
    cv2.setNumThreads(1)
    n = 0
    for p in paths:
        cap = cv2.VideoCapture(str(p), cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
        while cap.read()[0]:
            n += 1
        cap.release()
    return n


def timed(fn) -> float:
    """frames/s of one call of ``fn`` (which returns its frame count)."""
    t0 = time.perf_counter()
    n = fn()
    return n / (time.perf_counter() - t0)


def per_call_us(fn, n: int = 200, rounds: int = 5) -> float:
    """us per call of ``fn``: the best of ``rounds`` rounds of ``n // rounds`` calls (shared cores drift)."""
    fn()
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(max(1, n // rounds)):
            fn()
        best = min(best, (time.perf_counter() - t0) / max(1, n // rounds))
    return best * 1e6


def frame_costs(path: Path, size: int = 64) -> list[tuple[str, float]]:
    """us per frame of each step, one thread: OpenCV's decode (and its BGR conversion), PyAV's
    decode, ingest's fit in FFmpeg's filter graph, and the cv2 fit that other sources get."""

    def opencv(grab_only: bool) -> float:
        cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
        t0, n = time.perf_counter(), 0
        while cap.grab() if grab_only else cap.read()[0]:
            n += 1
        return (time.perf_counter() - t0) / max(1, n) * 1e6

    def pyav(fit: bool) -> float:
        t0 = time.perf_counter()
        n = decode_and_fit([path], 1, size, fit=fit)
        return (time.perf_counter() - t0) / max(1, n) * 1e6

    bgr = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG).read()[1]
    best = {k: min(fn() for _ in range(3)) for k, fn in
            {"cv grab": lambda: opencv(True), "cv read": lambda: opencv(False),
             "av": lambda: pyav(False), "av fit": lambda: pyav(True)}.items()}
    return [
        ("OpenCV: decode (grab)", best["cv grab"]),
        ("OpenCV: decode + BGR conversion (read)", best["cv read"]),
        ("PyAV: decode", best["av"]),
        ("PyAV: decode + ingest's fit (FFmpeg filter graph)", best["av fit"]),
        ("  so the fit alone", best["av fit"] - best["av"]),
        ("process_frame on OpenCV's BGR frame (GIFs, images, arrays; cached)",
         per_call_us(lambda: process_frame(bgr, size, bgr=True))),
    ]


def decode_and_fit(paths: list[Path], threads: int, size: int = 64, fit: bool = True) -> int:
    """Frames decoded by PyAV on ``threads`` FFmpeg threads and (``fit``) fitted as ingest fits them."""
    import av

    from data_tools.frames import VideoFrameFitter

    n = 0
    for p in paths:
        fitter = VideoFrameFitter(size)
        with av.open(str(p)) as container:
            stream = container.streams.video[0]
            stream.codec_context.thread_count = threads
            stream.codec_context.thread_type = "AUTO" if threads > 1 else "SLICE"
            for frame in container.decode(stream):
                if fit:
                    fitter(frame)
                n += 1
    return n


_DECODE_LOOP = """
import sys, time
from pathlib import Path
import cv2
from data_tools.sources import DecodeOptions, Source
from data_tools.readers import decode_source
cv2.setNumThreads(1)
paths, tmp, seconds = [Path(p) for p in sys.argv[3:]], Path(sys.argv[1]), float(sys.argv[2])
print("ready", flush=True)
t0 = time.time()
while time.time() - t0 < seconds:
    for i, p in enumerate(paths):
        decode_source(Source("video", p), DecodeOptions(size=64), tmp / f"gil{i}.npy", decoder_threads=1)
"""


def gil_share(paths: list[Path], tmp: Path, seconds: float = 5.0) -> tuple[float, dict[str, float]]:
    """Share of py-spy samples of a busy single-threaded decode loop that hold the GIL, and how
    that share splits over the functions ``decode_source`` calls."""
    counts, where = [], {}
    for gil in (False, True):
        proc = subprocess.Popen([sys.executable, "-c", _DECODE_LOOP, str(tmp), str(seconds + 3), *map(str, paths)],
                                stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "ready"
            time.sleep(0.5)
            raw = tmp / f"spy-{gil}.txt"
            subprocess.run(["py-spy", "record", "-p", str(proc.pid), "-d", str(int(seconds)), "-r", "200", "-f", "raw",
                            "--nonblocking", "-o", str(raw), *(["--gil"] if gil else [])],
                           check=True, capture_output=True)
            total = 0
            for line in raw.read_text().splitlines():
                if not line.strip():
                    continue
                stack, n = line.rsplit(" ", 1)
                total += int(n)
                frames = [f.split(" ")[0] for f in stack.split(";")]
                callee = frames[frames.index("decode_source") + 1] if "decode_source" in frames[:-1] else "other"
                where[callee] = where.get(callee, 0) + int(n) * gil
            counts.append(total)
        finally:
            proc.kill()
            proc.wait()
    return counts[1] / max(1, counts[0]), {k: v / max(1, counts[1]) for k, v in where.items() if v}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--files", type=int, default=8)
    ap.add_argument("--frames", type=int, default=300, help="frames per video")
    ap.add_argument("--size", type=int, default=256, help="source video side in pixels")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=3, help="rounds; each measurement keeps its best")
    ap.add_argument("--thread-sweep", type=int, nargs="*", metavar="T",
                    help="also time decode + fit in one worker on T FFmpeg threads (default 1 2 3 4 5)")
    ap.add_argument("--gil-share", action="store_true", help="also measure the GIL share of decoding (needs py-spy)")
    args = ap.parse_args()
    if args.gil_share and shutil.which("py-spy") is None:
        sys.exit("bench_ingest.py: --gil-share needs py-spy on PATH; run: .venv/bin/pip install py-spy")

    tmp = Path(tempfile.mkdtemp(prefix="bench-ingest-"))
    parallel = sorted({w for w in args.workers if w > 1})
    pools = {w: mp.get_context("forkserver").Pool(w) for w in parallel}  # started before any timing
    try:
        print(f"machine: {available_cpus()} cores; {args.files} mp4 files x {args.frames} frames at {args.size}x{args.size}")
        clip = smooth_frames(args.frames, args.size, args.size)
        paths = [write_video(tmp / f"v{i:02d}.mp4", np.roll(clip, i * 7, axis=2), fps=30) for i in range(args.files)]
        decode_only(paths[:1])  # warm the page cache and codec
        for w, pool in pools.items():
            pool.map(_decode_one_thread, [paths[:1]] * w)  # and the pools' imports

        def run_ingest(w: int, cpus: int | None = None) -> int:
            out = tmp / f"ds-{w}-{cpus}"
            shutil.rmtree(out, ignore_errors=True)
            return ingest(paths, out, DecodeOptions(size=64), workers=w, progress=False, cpus=cpus).frames

        def decode_and_process() -> int:
            cv2.setNumThreads(1)
            return sum(decode_source(Source("video", p), DecodeOptions(size=64), tmp / f"part{i}.npy",
                                     decoder_threads=1).num_frames for i, p in enumerate(paths))

        # the measurements take turns, round after round, and each keeps its best round: the speed of
        # shared cores drifts over seconds, and a drift then reaches every measurement alike
        tasks = {"decode": lambda: decode_only(paths), "decode 1t": lambda: _decode_one_thread(paths),
                 "one core": lambda: run_ingest(1, cpus=1), "no write": decode_and_process}
        for w, pool in pools.items():
            tasks[f"decode x{w}"] = lambda w=w, pool=pool: sum(pool.map(_decode_one_thread, [paths[i::w] for i in range(w)]))
        for w in args.workers:
            tasks[f"w{w}"] = lambda w=w: run_ingest(w)
        sweep = (args.thread_sweep or [1, 2, 3, 4, 5]) if args.thread_sweep is not None else []
        for t in sweep:
            tasks[f"t{t}"] = lambda t=t: decode_and_fit(paths, t)
        best: dict[str, float] = {}
        for _ in range(args.repeats):
            for name, fn in tasks.items():
                best[name] = max(best.get(name, 0.0), timed(fn))
        base, one_core = best["decode"], best["one core"]
        print(f"{'decode only, 1 process, 1 decoder thread':40s} {best['decode 1t']:10,.0f} frames/s   {best['decode 1t'] / base:.2f}x")
        print(f"{'decode only (cv2, 1 process)':40s} {base:10,.0f} frames/s   1.00x")
        for w in parallel:
            fps = best[f"decode x{w}"]
            print(f"{f'decode only, {w} processes at once':40s} {fps:10,.0f} frames/s   {fps / base:.2f}x"
                  f" ({fps / best['decode 1t']:.2f}x of one process with one decoder thread)")
        print(f"{'ingest on one core (1 thread)':40s} {one_core:10,.0f} frames/s   {one_core / base:.2f}x")
        print(f"{'decode+process in 1 thread, no write':40s} {best['no write']:10,.0f} frames/s   {best['no write'] / base:.2f}x")
        for w in args.workers:
            fps = best[f"w{w}"]
            print(f"{f'ingest --workers {w}':40s} {fps:10,.0f} frames/s   {fps / base:.2f}x of decode-only"
                  + (f", {fps / one_core:.2f}x of ingest on one core ({fps / best['no write']:.2f}x of the no-write loop)"
                     if w > 1 else ""))
        for t in sweep:
            print(f"{f'decode + fit, one worker, {t} FFmpeg thread(s)':40s} {best[f't{t}']:10,.0f} frames/s   "
                  f"{best[f't{t}'] / base:.2f}x of decode-only")
        cv2.setNumThreads(1)
        print(f"one {args.size}x{args.size} frame, one thread, in a loop over one file:")
        for name, us in frame_costs(paths[0]):
            print(f"  {name:62s} {us:6.0f} us")
        tail, real_write = [], ingest_mod._write

        def timed_write(*a, **k):
            t0 = time.perf_counter()
            try:
                return real_write(*a, **k)
            finally:
                tail.append(time.perf_counter() - t0)

        ingest_mod._write = timed_write
        t0 = time.perf_counter()
        run_ingest(max(args.workers))
        total = time.perf_counter() - t0
        ingest_mod._write = real_write
        print(f"serial tail of one ingest --workers {max(args.workers)} (parts -> frames.npy, sha256, fsync): "
              f"{tail[0]:.2f} s of {total:.2f} s")
        if args.gil_share:
            share, where = gil_share(paths, tmp)
            print(f"GIL held in {share:.1%} of a decoding thread's busy samples (py-spy): about "
                  f"{1 / max(share, 1e-9):.0f} worker threads would keep it busy all the time, a ceiling on their speed-up")
            print("  of which: " + ", ".join(f"{k} {v:.0%}" for k, v in sorted(where.items(), key=lambda kv: -kv[1])))
    finally:
        for pool in pools.values():
            pool.terminate()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
