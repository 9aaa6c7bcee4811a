"""Running an experiment: its folder (manifest, lock, config copies), the job states and the scheduler.

:func:`run_jobs` runs the planned jobs as subprocesses (:class:`SubprocessRunner`), ``--jobs`` at once,
in dependency order, resuming or restarting what an earlier run left; :func:`run_experiment` prepares the
folder and calls the report writer it is given (this module never imports the report; see
:mod:`vision_mscp.experiments`).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any

import yaml
from tqdm import tqdm

from vision_mscp import __version__
from vision_mscp.atomic import atomic_write_json, atomic_write_text
from vision_mscp.config import deep_merge
from vision_mscp.config_files import read_yaml
from vision_mscp.errors import UserError
from vision_mscp.experiments.spec import (
    DATASET_MARKER,
    EXPERIMENT_FILE,
    JOBS_FILE,
    LOCK_FILE,
    MANIFEST_FILE,
    MANIFEST_TOOL,
    PRETRAIN_EVAL_FILE,
    PRETRAIN_MODEL,
    REPORT_MD,
    SUMMARY_FILE,
    Experiment,
    Job,
    JobStatus,
    _load_records,
    _now,
    _read_json,
    first_difference,
    plan_jobs,
)
from vision_mscp.runtime import available_cpus, machine_summary
from vision_mscp.training.checkpoint import latest_checkpoint

# ----------------------------------------------------------------------------- the experiment folder


def _lookup(data: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        if not isinstance(data, dict) or part not in data:
            return "(absent)"
        data = data[part]
    return data


def _config_copies(exp: Experiment) -> dict[str, str]:
    """File name under ``DIR/configs/`` -> text, for every config the jobs read."""
    copies = {"pretrain.yaml": exp.pretrain_config.read_text(), "online.yaml": exp.online_config.read_text()}
    if "online_only" in exp.methods:
        merged = deep_merge(read_yaml(exp.pretrain_config) or {}, read_yaml(exp.online_config) or {})
        copies["online_only.yaml"] = (
            f"# {exp.pretrain_config.name} with {exp.online_config.name} on top, written by vision-mscp experiment:\n"
            "# online_only starts without --pretrained, so it gets the pretraining network/agent keys here.\n"
            + yaml.safe_dump(merged, sort_keys=False))
    return copies


def prepare_experiment_dir(exp: Experiment, out: Path) -> None:
    """Store the experiment and its config copies in ``out``, or check they match the stored ones.

    On resume only more seeds (a command-line matter) and more methods are allowed; any other change,
    in the experiment file or in a config file it names, is a UserError naming the first key that differs.
    """
    stored = out / EXPERIMENT_FILE
    copies = _config_copies(exp)
    if stored.exists():
        old = read_yaml(stored) or {}
        old_methods = old.get("methods") if isinstance(old.get("methods"), list) else []
        if not set(old_methods) <= set(exp.methods):
            raise UserError(
                f"{exp.source}: methods differs from the experiment {out} was started with ({old_methods} -> "
                f"{list(exp.methods)}); methods may be added, not removed: run the original experiment or "
                "choose another --out")

        def comparable(d: dict[str, Any]) -> dict[str, Any]:  # methods may grow, with their own overrides
            d = {k: v for k, v in d.items() if k != "methods"}
            d["method_set"] = {k: v for k, v in (d.get("method_set") or {}).items() if k in old_methods}
            return d

        a, b = comparable(old), comparable(exp.raw)
        diff = first_difference(a, b)
        if diff is not None:
            raise UserError(
                f"{exp.source}: {diff} differs from the experiment {out} was started with "
                f"({_lookup(a, diff)!r} -> {_lookup(b, diff)!r}); run the original experiment or choose another --out")
        for name, text in copies.items():
            copy = out / "configs" / name
            if not copy.exists():
                continue
            src = exp.pretrain_config if name == "pretrain.yaml" else exp.online_config
            a, b = read_yaml(copy) or {}, yaml.safe_load(text) or {}
            diff = first_difference(a, b)
            if diff is not None:
                raise UserError(
                    f"{src}: {diff} differs from the copy {out} was started with ({copy}: {_lookup(a, diff)!r} -> "
                    f"{_lookup(b, diff)!r}); restore the file or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(stored, exp.source.read_text())
    for name, text in copies.items():
        if not (out / "configs" / name).exists():
            atomic_write_text(out / "configs" / name, text)


def job_status(job: Job) -> JobStatus:
    """What the job's output folder says: finished, resumable (a checkpoint), partial, or absent."""
    out = job.out
    if job.kind == "eval_pretrain":  # its folder is the pretraining's: never "partial", never deleted
        return "finished" if (out / PRETRAIN_EVAL_FILE).is_file() else "absent"
    if job.kind == "data":
        if (out / DATASET_MARKER).is_file():
            return "finished"
        return "partial" if out.exists() else "absent"
    summary = _read_json(out / SUMMARY_FILE)
    done = bool(summary and summary.get("finished"))
    if done and (job.kind == "online" or (out / PRETRAIN_MODEL).is_file()):
        return "finished"
    if latest_checkpoint(out) is not None:
        return "resumable"
    return "partial" if out.exists() else "absent"


# ----------------------------------------------------------------------------- what the runner wrote


def read_manifest(out: Path) -> dict[str, Any] | None:
    """``DIR/manifest.json`` of an experiment folder (None where there is none or it is not ours)."""
    data = _read_json(Path(out) / MANIFEST_FILE)
    if data is None or data.get("tool") != MANIFEST_TOOL or not isinstance(data.get("wrote"), list):
        return None
    return data


def _manifestless_experiment(out: Path) -> bool:
    """An experiment folder without ``manifest.json``: its ``experiment.yaml`` and ``jobs.json`` say it is one."""
    records = _read_json(out / JOBS_FILE)
    return (out / EXPERIMENT_FILE).is_file() and records is not None and isinstance(records.get("jobs"), dict)


def is_experiment_folder(out: Path) -> bool:
    """Whether ``out`` is a folder an experiment ran in (its manifest, or its experiment.yaml and jobs.json)."""
    return Path(out).is_dir() and (read_manifest(out) is not None or _manifestless_experiment(out))


def check_experiment_dir(out: Path) -> None:
    """Refuse an ``--out`` that exists and is neither an empty folder nor an experiment of ours."""
    out = Path(out)
    if not out.exists():
        return
    if not out.is_dir():
        raise UserError(f"{out}: is a file, not an experiment folder; choose another --out (nothing was touched)")
    if is_experiment_folder(out) or not [e for e in out.iterdir() if e.name != LOCK_FILE]:
        return
    raise UserError(f"{out}: not empty and not a vision-mscp experiment folder (no {MANIFEST_FILE}); choose a new "
                    "or empty --out, or the folder of the experiment to resume (nothing was touched)")


def _relative(out: Path, path: Path) -> str | None:
    try:
        return Path(path).resolve().relative_to(Path(out).resolve()).as_posix()
    except ValueError:  # outside the experiment folder (an existing dataset.path)
        return None


def prepare_manifest(out: Path, plan: Sequence[Job]) -> dict[str, Any]:
    """Read ``DIR/manifest.json``, or start it: empty in a new folder; in an experiment folder without
    a manifest, the output folders of the jobs its ``jobs.json`` says were started."""
    manifest = read_manifest(out)
    if manifest is not None:
        return manifest
    wrote: list[str] = []
    if _manifestless_experiment(out):
        started = {name for name, rec in _load_records(out)["jobs"].items()
                   if isinstance(rec, dict) and int(rec.get("attempts", 0) or 0) > 0}
        wrote = sorted({rel for j in plan if j.name in started and j.kind != "eval_pretrain"
                        and (rel := _relative(out, j.out)) is not None})
    manifest = {"tool": MANIFEST_TOOL, "version": __version__, "created": _now(), "wrote": wrote}
    atomic_write_json(Path(out) / MANIFEST_FILE, manifest)
    return manifest


def runner_wrote(out: Path, job: Job) -> bool:
    """Whether ``DIR/manifest.json`` lists the job's output folder as one the runner started a job in."""
    manifest = read_manifest(out)
    rel = _relative(out, job.out)
    return manifest is not None and rel is not None and rel in manifest["wrote"]


def _record_written(out: Path, job: Job) -> None:
    manifest = read_manifest(out)
    rel = _relative(out, job.out)
    if manifest is None or rel is None or rel in manifest["wrote"]:
        return
    manifest["wrote"] = sorted([*manifest["wrote"], rel])
    atomic_write_json(Path(out) / MANIFEST_FILE, manifest)


def _foreign_partial_error(out: Path, job: Job) -> UserError:
    return UserError(f"{job.out}: exists, but this experiment did not write it (not in {Path(out) / MANIFEST_FILE}), "
                     f"so it is not removed; move it away and run again (nothing was touched)")


def log_path(out: Path, job: Job) -> Path:
    """``DIR/logs/<job>.log``: the job's stdout and stderr."""
    return Path(out) / "logs" / f"{job.name}.log"


# ----------------------------------------------------------------------------- running the jobs


#: A job runner runs one command to its end: (job, argv, log file, environment) -> exit code.
JobRunner = Callable[[Job, list[str], Path, dict[str, str]], int]


class SubprocessRunner:
    """The default :data:`JobRunner`: a child process, stdout and stderr appended to the job's log."""

    def __init__(self) -> None:
        self._procs: dict[str, subprocess.Popen] = {}
        self._lock = threading.Lock()

    def __call__(self, job: Job, argv: list[str], log: Path, env: dict[str, str]) -> int:
        log.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        with open(log, "a") as f:
            f.write(f"\n=== {_now()} {shlex.join(argv)}\n")
            f.flush()
            # its own process group: a terminal's Ctrl-C reaches the runner only, which forwards it once
            # (a second SIGINT would make the child abort without its stop checkpoint)
            proc = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                    process_group=0)
            with self._lock:
                self._procs[job.name] = proc
            try:
                rc = proc.wait()
            finally:
                with self._lock:
                    self._procs.pop(job.name, None)
            f.write(f"=== exit {rc} after {time.perf_counter() - t0:.1f} s\n")
        return rc

    def stop_all(self, sig: int, grace_s: float = 60.0) -> None:
        """Send ``sig`` to every running child; kill the ones still alive after ``grace_s``.

        Pretraining and online runs answer SIGINT/SIGTERM by finishing the step and writing a
        checkpoint (an online one with its replay buffer), so nothing is lost on resume.
        """
        with self._lock:
            procs = list(self._procs.values())
        for p in procs:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(sig)
        deadline = time.monotonic() + grace_s
        for p in procs:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()


class _Terminated(Exception):
    """SIGTERM reached the runner."""


def job_environment(threads: int, base: dict[str, str] | None = None) -> dict[str, str]:
    """The children's environment: ``threads`` OpenMP/MKL threads each (torch reads them at start-up)."""
    env = dict(os.environ if base is None else base)
    env.update({"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "PYTHONUNBUFFERED": "1"})
    return env


def _last_error_line(log: Path) -> str:
    try:
        lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines()[-40:] if ln.strip()]
    except OSError:
        return ""
    lines = [ln for ln in lines if not ln.startswith("===")]
    for ln in reversed(lines):
        if ln.startswith("error:") or "Error" in ln:
            return ln[:200]
    return lines[-1][:200] if lines else ""


def _online_result_text(job: Job) -> str:
    summary = _read_json(job.out / SUMMARY_FILE) or {}
    final = summary.get("final_eval") or {}
    parts = [f"{split} {100 * r['success_rate']:.1f}%" for split, r in final.items()
             if isinstance(r, dict) and isinstance(r.get("success_rate"), (int, float))]
    return ("; success " + ", ".join(parts)) if parts else ""


class _Schedule:
    """The bookkeeping of one :func:`run_jobs` call: job states, ``jobs.json``, the running jobs, the bar."""

    bar: tqdm  # set by open_bar

    def __init__(self, jobs: Sequence[Job], out: Path, runner: JobRunner, env: dict[str, str], max_parallel: int,
                 echo: Callable[[str], None], on_finished: Callable[[Job], None] | None) -> None:
        self.jobs, self.out, self.runner, self.env = jobs, out, runner, env
        self.max_parallel, self.echo, self.on_finished = max_parallel, echo, on_finished
        self.by_name = {j.name: j for j in jobs}
        self.records = _load_records(out)
        # jobs.json keeps one entry a run_jobs call under "sessions": its times, --jobs and the machine
        self.call: dict[str, Any] = {"started": _now(), "ended": None, "seconds": 0.0, "jobs": max_parallel,
                                     "machine": machine_summary()}
        self.records["sessions"].append(self.call)
        self.t_call = time.perf_counter()
        self.state: dict[str, str] = {}
        for j in jobs:
            self.state[j.name] = "finished" if job_status(j) == "finished" else "pending"
            rec = self.records["jobs"].setdefault(j.name, {})
            rec["command"] = shlex.join(j.command)
            rec["log"] = str(log_path(out, j).relative_to(out))
            rec["state"] = self.state[j.name]
        self.running: dict[Future, tuple[Job, float]] = {}

    def save(self) -> None:
        """Write ``jobs.json`` with this call's times."""
        self.call["seconds"] = round(time.perf_counter() - self.t_call, 1)
        self.call["ended"] = _now()
        self.records["updated"] = _now()
        atomic_write_json(self.out / JOBS_FILE, self.records)

    def open_bar(self, progress: bool) -> None:
        """Say how many jobs were finished before, and start the progress bar there."""
        already = sum(s == "finished" for s in self.state.values())
        if already:
            self.echo(f"{already} of {len(self.jobs)} jobs already finished (skipped)")
        self.bar = tqdm(total=len(self.jobs), initial=already, desc="experiment", unit="job", dynamic_ncols=True,
                        disable=None if progress else True)

    def launch(self, pool: ThreadPoolExecutor, job: Job) -> None:
        """Start a job: with ``--resume`` from a checkpoint, after removing a partial folder the runner wrote."""
        out = self.out
        status = job_status(job)
        argv = list(job.command)
        how = "new"
        if status == "resumable":
            argv.append("--resume")
            how = "resuming from its checkpoint"
        elif status == "partial":
            if not runner_wrote(out, job):
                self.refuse(job, str(_foreign_partial_error(out, job)))
                return
            shutil.rmtree(job.out)
            how = "restarting (removed a partial folder it wrote)"
        if status != "resumable":
            _record_written(out, job)
        rec = self.records["jobs"][job.name]
        rec.update(state="running", started=_now(), ended=None, exit_code=None, resumed=status == "resumable")
        rec["attempts"] = int(rec.get("attempts", 0)) + 1
        self.state[job.name] = "running"
        self.save()
        self.echo(f"start   {job.name} ({how}); log {log_path(out, job)}")
        fut = pool.submit(self.runner, job, argv, log_path(out, job), self.env)
        self.running[fut] = (job, time.perf_counter())

    def launch_ready(self, pool: ThreadPoolExecutor) -> None:
        """Start the pending jobs whose dependencies finished, in order, while a slot is free."""
        for j in self.jobs:
            if len(self.running) >= self.max_parallel:
                break
            if self.state[j.name] == "pending" and all(self.state.get(d, "finished") == "finished" for d in j.deps
                                                       if d in self.by_name):
                self.launch(pool, j)

    def refuse(self, job: Job, why: str) -> None:
        """Fail a job without running it."""
        rec = self.records["jobs"][job.name]
        rec.update(state="failed", ended=_now(), exit_code=None, refused=why)
        self.state[job.name] = "failed"
        self.save()
        self.bar.update(1)
        self.echo(f"FAILED  {job.name}: {why}")

    def collect(self, fut: Future) -> None:
        """Record a job that ended: finished (exit 0 and its output finished) or failed."""
        job, t0 = self.running.pop(fut)
        seconds = time.perf_counter() - t0
        try:
            rc: int | None = int(fut.result())
            why = ""
        except Exception as exc:  # the runner itself failed (e.g. the command could not start)
            rc, why = None, f" ({type(exc).__name__}: {exc})"
        ok = rc == 0 and job_status(job) == "finished"
        if rc == 0 and not ok:
            why = " (exit 0 but its output is not finished)"
        rec = self.records["jobs"][job.name]
        rec.update(state="finished" if ok else "failed", ended=_now(), seconds=round(seconds, 1), exit_code=rc)
        rec["total_seconds"] = round(float(rec.get("total_seconds", 0.0)) + seconds, 1)
        self.state[job.name] = rec["state"]
        self.save()
        self.bar.update(1)
        if ok:
            extra = _online_result_text(job) if job.kind == "online" else ""
            self.echo(f"done    {job.name} in {seconds:.1f} s (exit 0){extra}")
            if self.on_finished is not None:
                self.on_finished(job)
        else:
            self.echo(f"FAILED  {job.name} in {seconds:.1f} s (exit {rc}){why}; log {log_path(self.out, job)}")

    def mark_skipped(self) -> None:
        """Skip every pending job with a failed or skipped dependency (transitively)."""
        changed = True
        while changed:
            changed = False
            for j in self.jobs:
                bad = [d for d in j.deps if self.state.get(d) in ("failed", "skipped")]
                if self.state[j.name] == "pending" and bad:
                    self.state[j.name] = "skipped"
                    self.records["jobs"][j.name].update(state="skipped", exit_code=None, skipped_because=bad[0])
                    self.echo(f"skip    {j.name}: {bad[0]} {self.state[bad[0]]}")
                    self.bar.update(1)
                    changed = True

    def run(self, pool: ThreadPoolExecutor) -> None:
        """Start and collect jobs until none is running and none can start."""
        while True:
            self.mark_skipped()
            self.launch_ready(pool)
            if not self.running:
                break
            done, _ = wait(list(self.running), timeout=0.5, return_when=FIRST_COMPLETED)
            for fut in done:
                self.collect(fut)
        self.save()

    def stop(self, sig: int) -> None:
        """Forward ``sig`` to the running children, wait for them and record them as interrupted."""
        self.echo(f"stopping {len(self.running)} running job(s); they stay resumable")
        stop = getattr(self.runner, "stop_all", None)
        if stop is not None:
            stop(sig)
        for fut, (job, t0) in list(self.running.items()):
            with contextlib.suppress(Exception):
                fut.result(timeout=60)
            rec = self.records["jobs"][job.name]
            rec.update(state="interrupted", ended=_now(), seconds=round(time.perf_counter() - t0, 1))
            rec["total_seconds"] = round(float(rec.get("total_seconds", 0.0)) + time.perf_counter() - t0, 1)
            self.state[job.name] = "interrupted"
        self.running.clear()
        self.save()


def _on_sigterm(signum, frame):
    raise _Terminated()


def run_jobs(
    jobs: Sequence[Job],
    out: Path,
    runner: JobRunner | None = None,
    max_parallel: int | None = None,
    cores: int | None = None,
    progress: bool = True,
    on_finished: Callable[[Job], None] | None = None,
    echo: Callable[[str], None] | None = None,
) -> dict[str, str]:
    """Run the jobs in order as their dependencies finish, ``max_parallel`` at a time; returns job -> state.

    States: ``finished`` (now or before), ``failed``, ``skipped`` (a dependency failed) and, after an
    interruption, ``interrupted`` / ``pending``. A finished job is not run again; one with a checkpoint is
    run with ``--resume``; a partial output folder is deleted first where ``DIR/manifest.json`` lists it as
    written by the runner, and the job fails otherwise. ``jobs.json`` records every job.
    Ctrl-C / SIGTERM stop the children and re-raise (KeyboardInterrupt or :class:`_Terminated`).
    """
    out = Path(out)
    runner = runner or SubprocessRunner()
    cores = cores or available_cpus()
    max_parallel = max(1, max_parallel or cores)
    env = job_environment(max(1, cores // max_parallel))
    schedule = _Schedule(jobs, out, runner, env, max_parallel, echo or (lambda s: tqdm.write(s)), on_finished)
    schedule.save()
    schedule.open_bar(progress)
    prev_term = None
    in_main = threading.current_thread() is threading.main_thread()
    if in_main:
        prev_term = signal.signal(signal.SIGTERM, _on_sigterm)
    pool = ThreadPoolExecutor(max_workers=max_parallel, thread_name_prefix="job")
    try:
        schedule.run(pool)
    except (KeyboardInterrupt, _Terminated) as exc:
        schedule.stop(signal.SIGINT if isinstance(exc, KeyboardInterrupt) else signal.SIGTERM)
        raise
    finally:
        pool.shutdown(wait=True)
        schedule.bar.close()
        if in_main and prev_term is not None:
            signal.signal(signal.SIGTERM, prev_term)
    return schedule.state


# ----------------------------------------------------------------------------- the experiment


#: What the report writer gets: (experiment, its folder, the planned jobs); it writes the report files.
ReportWriter = Callable[[Experiment, Path, Sequence[Job]], object]


@contextlib.contextmanager
def _exclusive(out: Path):
    out.mkdir(parents=True, exist_ok=True)
    with open(out / LOCK_FILE, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise UserError(f"{out}: another vision-mscp experiment is running in it; wait for it or stop it") from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def run_experiment(
    exp: Experiment,
    out: str | os.PathLike,
    seeds: Sequence[int],
    jobs: int | None = None,
    runner: JobRunner | None = None,
    cores: int | None = None,
    progress: bool = True,
    *,
    write_report: ReportWriter,
) -> int:
    """Run (or resume) every job of ``exp`` for ``seeds`` and write the report; 0 when all finished.

    ``write_report(exp, out, plan)`` writes the report after each finished online or eval-pretrain job
    and at the end (an exception in it is a warning, never a lost run); :func:`vision_mscp.experiments.run_experiment`
    passes :func:`vision_mscp.experiments.report.write_report`.
    A failed job is named on stderr with its log, one line each, and the result is 1.
    """
    out = Path(out).resolve()
    plan = plan_jobs(exp, out, seeds)
    if exp.dataset_path is not None and not (exp.dataset_path / DATASET_MARKER).is_file():
        raise UserError(f"{exp.source}: dataset.path {exp.dataset_path} is not a dataset (no {DATASET_MARKER})")
    check_experiment_dir(out)
    with _exclusive(out):
        prepare_manifest(out, plan)
        for j in plan:
            if j.kind != "eval_pretrain" and job_status(j) == "partial" and not runner_wrote(out, j):
                raise _foreign_partial_error(out, j)
        prepare_experiment_dir(exp, out)
        records = _load_records(out)
        records["experiment"] = exp.name
        records["seeds"] = sorted(set(records.get("seeds", [])) | set(seeds))
        atomic_write_json(out / JOBS_FILE, records)

        def report(job: Job | None = None) -> None:
            try:
                write_report(exp, out, plan)
            except Exception as exc:  # never lose the runs over a report
                print(f"warning: report not written ({type(exc).__name__}: {exc})", file=sys.stderr)

        state = run_jobs(plan, out, runner=runner, max_parallel=jobs, cores=cores, progress=progress,
                         on_finished=lambda j: report() if j.kind in ("online", "eval_pretrain") else None)
        report()
    bad = [j for j in plan if state[j.name] in ("failed", "skipped")]
    for j in plan:
        if state[j.name] == "failed":
            line = _last_error_line(log_path(out, j))
            print(f"failed: {j.name}; log {log_path(out, j)}" + (f": {line}" if line else ""), file=sys.stderr)
    skipped = [j.name for j in bad if state[j.name] == "skipped"]
    if skipped:
        print(f"skipped (a dependency failed): {', '.join(skipped)}", file=sys.stderr)
    print(f"report: {out / REPORT_MD}")
    return 1 if bad else 0
