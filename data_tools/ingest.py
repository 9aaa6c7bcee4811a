"""``data-tools ingest``: recordings in, one passive dataset out, atomically.

Sources are decoded (in parallel with ``workers > 1``: threads of this process, since FFmpeg,
OpenCV, Pillow and hashlib release the GIL while they work) into part files in a hidden temporary
folder beside the output; the parts are then streamed, in source order, into a
:class:`~vision_mscp.data.DatasetWriter`, which moves the finished dataset into place. Any
failure removes the temporaries and leaves an existing dataset untouched.
"""

from __future__ import annotations

import concurrent.futures as cf
import errno
import os
import shutil
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from data_tools.readers import decode_source, discover_sources
from data_tools.sources import BadSourceError, DecodeOptions, Source, SourceResult, frames_per_batch
from vision_mscp.atomic import make_temp_dir_beside
from vision_mscp.data import DatasetWriter, PassiveDataset, open_dataset
from vision_mscp.data.checks import check_replaceable_dataset
from vision_mscp.errors import UserError
from vision_mscp.runtime import available_cpus


@dataclass
class IngestSummary:
    """What an ingest did, for the printed summary and ``--json``."""

    out: str
    files: int = 0
    frames: int = 0
    episodes: int = 0
    total_frames: int = 0
    total_episodes: int = 0
    skipped: list[tuple[str, str]] = field(default_factory=list)
    ignored: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    def lines(self) -> list[str]:
        out = [
            f"ingested {self.files} file(s): {self.frames} frames in {self.episodes} episode(s) "
            f"in {self.seconds:.2f} s ({self.frames_per_second:,.0f} frames/s)",
            f"dataset {self.out}: {self.total_frames} frames, {self.total_episodes} episode(s)",
        ]
        if self.skipped:
            out.append(f"skipped {len(self.skipped)} bad file(s):")
            out += [f"  {p}: {why}" for p, why in self.skipped]
        if self.ignored:
            out.append(f"ignored {len(self.ignored)} unsupported file(s) (first 5):")
            out += [f"  {p}: {why}" for p, why in self.ignored[:5]]
        out += [f"note: {n}" for n in self.notes]
        return out

    def as_dict(self) -> dict:
        return {
            "out": self.out,
            "files": self.files,
            "frames": self.frames,
            "episodes": self.episodes,
            "total_frames": self.total_frames,
            "total_episodes": self.total_episodes,
            "skipped": [{"path": p, "reason": r} for p, r in self.skipped],
            "ignored": [{"path": p, "reason": r} for p, r in self.ignored],
            "notes": self.notes,
            "seconds": round(self.seconds, 3),
            "frames_per_second": round(self.frames_per_second, 1),
        }


def decoder_threads(workers: int, cpus: int) -> int:
    """FFmpeg decoding threads for each of ``workers`` files decoded at once on ``cpus`` cores.

    A worker with a core to itself decodes on one thread and fits frames in the same thread.
    A worker with more cores gets one FFmpeg thread more than its cores: its own thread fits the
    frames (FFmpeg's filter graph, one thread) beside them. On 2 cores a lone worker decodes and
    fits faster with 3 or more FFmpeg threads than with 1 or 2 (``benchmarks/bench_ingest.py
    --thread-sweep``; the figures are in docs/benchmarks.md, "Ingest").
    """
    per_worker = max(1, cpus // max(1, workers))
    return 1 if per_worker == 1 else per_worker + 1


def _file_and_reason(source: Source, exc: BaseException) -> tuple[str, str]:
    """(the file at fault, the reason) of a source's error: a frame of an image folder, not the folder."""
    msg = str(exc)
    for path in (*source.files, source.path):
        if msg.startswith(f"{path}: "):
            return str(path), msg[len(f"{path}: "):]
    return str(source.path), msg


def available_memory() -> int | None:
    """Bytes of memory available to new allocations (Linux's MemAvailable), or None where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def check_memory(size: int, workers: int, available: int | None = None) -> None:
    """Refuse a frame size whose decoding would not fit in memory, before anything is decoded.

    Each worker holds a batch of processed frames (:func:`~data_tools.readers.frames_per_batch`),
    the frame being fitted and the copies made while stacking and writing them: about
    ``batch + 4`` frames of ``size * size * 3`` bytes.
    """
    available = available_memory() if available is None else available
    frame = size * size * 3
    need = workers * (frames_per_batch(size) + 4) * frame
    if available is not None and need > 0.8 * available:
        raise UserError(f"--size {size}: {workers} worker(s) would need about {need / 2**30:.1f} GiB for frames of "
                        f"{size}x{size}, but {available / 2**30:.1f} GiB of memory is available; choose a smaller "
                        "--size or fewer --workers")


def _resolved(path: str | os.PathLike) -> Path:
    return Path(os.path.realpath(path))


def check_output_location(sources: Sequence[str | os.PathLike], out: Path) -> None:
    """Refuse an output that is a file or a link, is a source, holds a source or lies inside one.

    A dataset inside a source folder would be ingested again by the next run over that folder,
    and one that holds a source would be replaced together with it; both are refused before
    anything is read or written.
    """
    if out.is_symlink():
        raise UserError(f"{out}: is a symbolic link; give the folder it points to ({_resolved(out)}) or another --out "
                        "(nothing was touched)")
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file, not a dataset folder; choose another --out (nothing was touched)")
    target = _resolved(out)
    for raw in sources:
        src = _resolved(raw)
        if src == target:
            raise UserError(f"{raw}: is also the output folder --out {out}; give a new folder to --out (nothing was touched)")
        if src in target.parents:
            raise UserError(f"{out}: the output folder is inside the source folder {raw}, so every later ingest of "
                            f"{raw} would read the dataset back in; choose an --out outside it (nothing was touched)")
    check_sources_outside_output(sources, out)


def check_sources_outside_output(paths: Sequence[str | os.PathLike], out: Path) -> None:
    """Refuse any source (a file, a folder, or a link to one) inside the output folder ``out``."""
    target = _resolved(out)
    for raw in paths:
        if target in _resolved(raw).parents:
            raise UserError(f"{raw}: this source is inside the output folder {out}, which the ingest writes; move it "
                            "out or choose another --out (nothing was touched)")


def ingest(
    sources: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    options: DecodeOptions | None = None,
    workers: int = 1,
    overwrite: bool = False,
    append: bool = False,
    skip_bad: bool = False,
    progress: bool = True,
    on_result: Callable[[SourceResult], None] | None = None,
    cpus: int | None = None,
) -> IngestSummary:
    """Ingest recordings into the dataset directory ``out``; returns a summary.

    ``workers`` files are decoded at once, each in a thread of this process, on ``cpus`` cores
    (default: the cores this process may run on; :func:`decoder_threads` shares them out). OpenCV's
    own thread pool is off (``cv2.setNumThreads(1)``) while ingest runs and is restored after.
    Raises :class:`UserError` (one line naming the file) on bad input unless ``skip_bad``.
    """
    t0 = time.perf_counter()
    options = options or DecodeOptions()
    out = Path(out)
    _check_flags(options, append, overwrite)
    check_output_location(sources, out)
    base = _dataset_to_extend(out, options, append, overwrite)
    check_memory(options.size, workers)
    found, summary = _find_sources(sources, out, skip_bad)
    if options.camera is not None and not any(s.kind == "lerobot" for s in found):
        raise UserError(f"--camera {options.camera}: chooses the camera of a LeRobot dataset, but no source is one "
                        "(a LeRobot dataset is given by its root folder, the one holding meta/info.json)")
    parts_dir = make_temp_dir_beside(out.parent / f"{out.name}-parts")
    try:
        jobs = [(s, options, parts_dir / f"{i:06d}.npy") for i, s in enumerate(found)]
        results = _decode_all(jobs, workers, cpus, skip_bad, progress, on_result, summary)
        good = [r for r in results if r is not None]
        if not good:
            raise UserError(f"{out}: every source was bad ({len(summary.skipped)} skipped); nothing was written")
        summary.notes += [n for r in good for n in r.notes] + skipped_key_notes(good)
        _write(out, good, base, overwrite, summary)
    except OSError as exc:
        if exc.errno == errno.ENOSPC:
            raise UserError(f"{out}: no space left on the device; free some space and run again (nothing was written)") from None
        raise
    finally:
        shutil.rmtree(parts_dir, ignore_errors=True)
    summary.files = len(good)
    summary.seconds = time.perf_counter() - t0
    return summary


def skipped_key_notes(results: Sequence[SourceResult]) -> list[str]:
    """One note per npz key (LeRobot column) left out of the sidecar, for each reason: the file (or how many files) and why."""
    by_key: dict[tuple[str, str, str], list[Path]] = {}
    for r in results:
        what = "LeRobot column" if r.source.kind == "lerobot" else "npz key"
        for key, why in r.skipped_keys:
            by_key.setdefault((what, key, why), []).append(r.source.path)
    notes = []
    for (what, key, why), paths in by_key.items():
        where = str(paths[0]) if len(paths) == 1 else f"{len(paths)} files (first {paths[0]})"
        notes.append(f"{what} {key!r} of {where} not kept: {why}")
    return notes


def _check_flags(options: DecodeOptions, append: bool, overwrite: bool) -> None:
    """Refuse a frame size too small to fit, and ``--append`` together with ``--overwrite``."""
    if options.size < 4:
        raise UserError(f"--size {options.size}: frames must be at least 4 pixels wide")
    if append and overwrite:
        raise UserError("--append and --overwrite contradict each other; choose one")


def _dataset_to_extend(out: Path, options: DecodeOptions, append: bool, overwrite: bool) -> PassiveDataset | None:
    """The existing dataset at ``out`` that ``--append`` adds to (None for a new dataset).

    Refuses what is at ``out`` where the flags do not fit it: an existing output without
    ``--append`` or ``--overwrite``, one that ``--overwrite`` may not replace, ``--append`` with
    no dataset there or with frames of another size.
    """
    base: PassiveDataset | None = None
    if out.exists():
        if append:
            base = open_dataset(out)
            if base.frame_shape[0] != options.size:
                raise UserError(
                    f"{out}: existing frames are {base.frame_shape[0]}x{base.frame_shape[0]}; "
                    f"append with --size {base.frame_shape[0]}"
                )
        elif not overwrite:
            raise UserError(f"{out}: already exists; pass --overwrite to replace it or --append to add to it")
        else:
            check_replaceable_dataset(out)
    elif append:
        raise UserError(f"{out}: no dataset to append to; drop --append to create it")
    return base


def _find_sources(sources: Sequence[str | os.PathLike], out: Path, skip_bad: bool) -> tuple[list[Source], IngestSummary]:
    """The recordings to decode, and a summary begun with the files ignored, skipped and repeated.

    With ``skip_bad`` a broken link inside a folder is listed as skipped instead of raising. A
    recording found inside the output folder is refused.
    """
    bad_links: list[tuple[str, str]] = []
    repeats: list[tuple[Path, Path]] = []
    found, ignored = discover_sources(sources, on_bad=(lambda p, why: bad_links.append((str(p), why))) if skip_bad
                                      else None, duplicates=repeats)
    check_sources_outside_output([s.path for s in found] + [f for s in found for f in s.files], out)
    summary = IngestSummary(out=str(out), ignored=[(str(p), r) for p, r in ignored], skipped=bad_links)
    summary.notes += [f"{again}: the same recording as {first}; ingested once" for again, first in repeats]
    return found, summary


_Job = tuple[Source, DecodeOptions, Path]  # a source, how to decode it, its part file


class _Outcomes:
    """Each job's outcome, in job order: its result, or None where it was bad and skipped.

    A progress bar counts the files done, with the frames decoded and files skipped so far.
    """

    def __init__(self, jobs: list[_Job], summary: IngestSummary, skip_bad: bool, progress: bool,
                 on_result: Callable[[SourceResult], None] | None):
        self.jobs = jobs
        self.summary = summary
        self.skip_bad = skip_bad
        self.on_result = on_result
        self.results: list[SourceResult | None] = [None] * len(jobs)
        self.bar = tqdm(total=len(jobs), unit="file", desc="ingest", disable=None if progress else True, dynamic_ncols=True)  # None: only on a terminal
        self.frames_done = 0

    def take(self, i: int, fn: Callable[[], SourceResult]) -> None:
        """Record what ``fn`` (decoding job ``i``) gives: a result, or a bad source skipped with ``skip_bad``."""
        try:
            res = fn()
        except BadSourceError as exc:
            if not self.skip_bad:
                raise
            self.summary.skipped.append(_file_and_reason(self.jobs[i][0], exc))
        else:
            self.results[i] = res
            self.frames_done += res.num_frames
            if self.on_result:
                self.on_result(res)
        self.bar.update(1)
        self.bar.set_postfix(frames=self.frames_done, skipped=len(self.summary.skipped))

    def close(self) -> None:
        """Close the progress bar."""
        self.bar.close()


def _decode_all(jobs: list[_Job], workers: int, cpus: int | None, skip_bad: bool, progress: bool,
                on_result: Callable[[SourceResult], None] | None, summary: IngestSummary) -> list[SourceResult | None]:
    """Decode every job into its part file, ``workers`` at once; the results in job order (None: skipped).

    The cores are shared out between the workers' FFmpeg decoders, and OpenCV's own thread pool
    is off meanwhile.
    """
    outcomes = _Outcomes(jobs, summary, skip_bad, progress, on_result)
    parallel = max(1, min(workers, len(jobs)))
    threads = decoder_threads(parallel, available_cpus() if cpus is None else max(1, cpus))
    cancel = threading.Event()  # set on the first failure: the other threads stop at their next frame

    def decode(job: _Job) -> SourceResult:
        return decode_source(*job, decoder_threads=threads, cancel=cancel)

    cv2_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # OpenCV's own pool (resize) off: the workers already share out the cores
    try:
        _run_jobs(jobs, parallel, decode, outcomes.take, cancel)
    finally:
        cv2.setNumThreads(cv2_threads)
        outcomes.close()
    return outcomes.results


def _run_jobs(jobs: list[_Job], parallel: int, decode: Callable[[_Job], SourceResult],
              take: Callable[[int, Callable[[], SourceResult]], None], cancel: threading.Event) -> None:
    """Run ``decode`` on every job, one after another or ``parallel`` at once in threads, handing each to ``take``.

    On the first failure ``cancel`` is set and the jobs not yet started are cancelled, so the
    other threads stop at their next frame.
    """
    if parallel == 1:
        for i, job in enumerate(jobs):
            take(i, lambda job=job: decode(job))
        return
    with cf.ThreadPoolExecutor(max_workers=parallel, thread_name_prefix="ingest") as pool:
        futures = {pool.submit(decode, job): i for i, job in enumerate(jobs)}
        pending = set(futures)
        try:
            while pending:
                # A timed wait: the kernel may hand Ctrl-C to a worker thread, and an untimed wait in this (the main)
                # thread would then not wake to raise KeyboardInterrupt until a whole file was decoded.
                done, pending = cf.wait(pending, timeout=0.2, return_when=cf.FIRST_COMPLETED)
                for fut in sorted(done, key=futures.__getitem__):
                    take(futures[fut], fut.result)
        except BaseException:
            cancel.set()
            for f in futures:
                f.cancel()
            raise


def _write(out: Path, results: list[SourceResult], base: PassiveDataset | None, overwrite: bool,
           summary: IngestSummary) -> None:
    """Stream the decoded parts, in source order, into the dataset at ``out`` and fill in the summary."""
    # Sidecars survive only where every episode has them (the dataset's sidecars are per frame).
    keys = [set(np.load(r.sidecar_path).files) if r.sidecar_path else set() for r in results]
    if base is not None:
        keys.append(set(base.sidecar_names))
    common = set.intersection(*keys) if keys else set()
    dropped = set.union(*keys) - common if keys else set()
    if dropped:
        summary.notes.append(f"sidecar {', '.join(sorted(dropped))} dropped: not present in every source")
    if common:
        summary.notes.append(f"sidecar {', '.join(sorted(common))} kept as ground truth, apart from the passive frames")
    fps_values = {r.fps for r in results} | ({base.fps} if base is not None else set())
    fps = next(iter(fps_values)) if len(fps_values) == 1 else None
    if len(fps_values) > 1:
        summary.notes.append("sources differ in frame rate: fps is recorded per source, not for the dataset")
    size = int(np.load(results[0].part_path, mmap_mode="r").shape[1])
    extra = {}
    collections = {r.source.truth.parent.parent for r in results if r.source.truth is not None}
    if len(collections) == 1:  # recordings of one data-tools collect run: keep what it was
        from data_tools.collect import load_collection_info

        extra["collect"] = load_collection_info(collections.pop()).get("config", {})
    total = sum(r.num_frames for r in results) + (base.num_frames if base is not None else 0)
    with DatasetWriter(out, size, size, overwrite=overwrite or base is not None, base=base, fps=fps,
                       base_sidecars=sorted(common) if base is not None else None, extra_info=extra,
                       expected_frames=total) as writer:
        start_frames, start_eps = writer.num_frames, writer.num_episodes
        for r in results:
            frames = np.load(r.part_path, mmap_mode="r")
            side = dict(np.load(r.sidecar_path)) if r.sidecar_path else {}
            side = {k: v for k, v in side.items() if k in common}
            provenance = {
                "path": str(r.source.path.resolve()),
                "kind": r.source.kind,
                "sha256": r.sha256,
                "original_size": list(r.original_size) if r.original_size else None,
                "source_fps": r.source_fps,
                "fps": r.fps,
                "decoded_frames": r.decoded_frames,
                **r.provenance,
            }
            pos = 0
            for n in r.episode_lengths:
                writer.add_episode(frames[pos : pos + n], source=provenance,
                                   sidecar={k: v[pos : pos + n] for k, v in side.items()} or None)
                pos += n
        summary.frames = writer.num_frames - start_frames
        summary.episodes = writer.num_episodes - start_eps
        summary.total_frames = writer.num_frames
        summary.total_episodes = writer.num_episodes
