"""Experiments: every method and seed of a paper table, run as parallel, resumable subprocesses.

``vision-mscp experiment configs/experiments/NAME.yaml --seeds 3 --out DIR [--jobs N] [--dry-run] [--report-only]``

An experiment YAML names a passive dataset (collected once, or an existing one), a pretraining
config, an online config and the methods (see ``configs/experiments/table2_cpu.yaml``). Relative
paths in it resolve against the YAML file's own folder. The runner turns it into jobs::

    data                     data-tools collect ... --format dataset --out DIR/data
    pretrain/seed_S          vision-mscp pretrain (Algorithm 3, shared by the methods of seed S)
    online/METHOD/seed_S     vision-mscp online --set online.method=METHOD (Algorithm 2)

Each job is a subprocess (``sys.executable -m ...``): the library never imports ``data_tools``,
and ``--jobs`` of them run side by side with ``OMP_NUM_THREADS = cores // jobs`` each. Seed 0's
chain is scheduled first, so one seed finishes early. Methods that start from the pretrained
agent depend on their seed's pretraining; ``online_only`` does not (it gets the pretraining YAML
merged under the online one, so it learns with the same network, observations and agent keys).

``DIR`` holds ``experiment.yaml`` (a copy of the experiment), ``configs/`` (the copies of the
configs every job uses), ``data/``, ``pretrain/seed_S/``, ``online/METHOD/seed_S/``,
``logs/<job>.log`` (stdout and stderr of each job), ``jobs.json`` (state, times, exit code of every
job) and the report: ``results.md`` (tables shaped like the paper's Tables 2, 3 and 8),
``results.csv`` (one row per method and seed) and ``curves.png`` (success vs env steps, mean and
shaded std over seeds).

``DIR/manifest.json`` records the output folders the runner started jobs in: the only folders it
ever deletes. A ``DIR`` that is neither new, nor empty, nor an experiment (its manifest, or the
``experiment.yaml`` and ``jobs.json`` of an earlier runner) is refused before anything is written.

Resume: running the same command again skips finished jobs, continues a job that left a checkpoint
(``--resume``) and restarts one that left only a partial folder of its own; a partial folder the
runner did not write is refused, and left as it is. A changed experiment (beyond more seeds or more
methods) or a changed config file is refused. Ctrl-C or SIGTERM stops the children,
which finish their step, write a checkpoint there and stay resumable, losing nothing (exit 130 / 143).
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import json
import math
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from tqdm import tqdm

from vision_mscp import __version__
from vision_mscp.agents.presets import method_spec
from vision_mscp.atomic import atomic_output_file, atomic_write_json, atomic_write_text
from vision_mscp.config import METHOD_NAMES, OnlineConfig, deep_merge, read_yaml
from vision_mscp.errors import UserError
from vision_mscp.training.checkpoint import latest_checkpoint

#: The order methods appear in every table and the CSV (the paper's Table 2, then the ablations).
METHOD_ORDER: tuple[str, ...] = (
    "oracle_hiql", "online_only", "hiql", "mscp", "mscp_no_Al", "mscp_no_slow", "mscp_no_scp_tuning",
)
assert set(METHOD_ORDER) == set(METHOD_NAMES), "METHOD_ORDER must list every method preset"

METHOD_LABELS: dict[str, str] = {
    "oracle_hiql": "Oracle (offline HIQL, true actions)",
    "online_only": "Online only (no pretraining)",
    "hiql": "HIQL (passive)",
    "mscp": "MSCP (ours)",
    "mscp_no_Al": "w/o Ã^l",
    "mscp_no_slow": "w/o slow SCP",
    "mscp_no_scp_tuning": "w/o SCP fine-tuning",
}
#: Columns of Table 3 (paper: MSCP | w/o fast SCP | w/o Ã^l | w/o slow SCP); HIQL is "w/o fast SCP".
TABLE3_COLUMNS: tuple[tuple[str, str], ...] = (
    ("mscp", "MSCP (ours)"), ("hiql", "w/o fast SCP (HIQL)"), ("mscp_no_Al", "w/o Ã^l"),
    ("mscp_no_slow", "w/o slow SCP"),
)
TABLE8_COLUMNS: tuple[tuple[str, str], ...] = (
    ("mscp", "w/ SCP fine-tuning"), ("mscp_no_scp_tuning", "w/o SCP fine-tuning"),
)
TABLE2_METHODS: tuple[str, ...] = ("oracle_hiql", "online_only", "hiql", "mscp")
ABLATIONS: tuple[str, ...] = ("mscp_no_Al", "mscp_no_slow")
SPLIT_ORDER: tuple[str, ...] = ("train", "test", "tasks", "random")

EXPERIMENT_FILE = "experiment.yaml"
JOBS_FILE = "jobs.json"
MANIFEST_FILE = "manifest.json"
MANIFEST_TOOL = "vision-mscp experiment"
LOCK_FILE = ".runner.lock"
REPORT_MD, REPORT_CSV, REPORT_PNG = "results.md", "results.csv", "curves.png"
SUMMARY_FILE = "summary.json"  # of pretrain and online runs
PRETRAIN_MODEL = "model.pt"
DATASET_MARKER = "meta/info.json"
EVAL_CURVE_FILE = "eval.csv"
PRETRAIN_EVAL_FILE = "eval_pretrain.json"

_TOP_KEYS = ("name", "dataset", "pretrain", "online", "methods", "method_set")
_DATASET_KEYS = ("collect", "path")
_STAGE_KEYS = ("config", "set")
_RUNNER_OWNED = {"train.seed": "the runner sets it per seed", "online.method": "the runner sets it per method",
                 "data.path": "the runner points it at the experiment's dataset"}


# ----------------------------------------------------------------------------- the experiment file


@dataclass(frozen=True)
class Experiment:
    """A validated experiment YAML: where the data comes from, the two configs and the methods."""

    name: str
    source: Path
    raw: dict[str, Any]
    """The YAML as parsed (what a resumed experiment is compared against)."""
    collect_args: tuple[str, ...] | None
    dataset_path: Path | None
    pretrain_config: Path
    pretrain_set: tuple[str, ...]
    online_config: Path
    online_set: tuple[str, ...]
    methods: tuple[str, ...]
    method_set: dict[str, tuple[str, ...]] = field(default_factory=dict)


def _check_keys(data: Any, allowed: Sequence[str], where: str, source: Path) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise UserError(f"{source}: {where or 'the top level'} must be a mapping with keys {', '.join(allowed)}")
    for key in data:
        if key not in allowed:
            name = f"{where}.{key}" if where else str(key)
            raise UserError(f"{source}: unknown key {name!r}; expected one of {', '.join(allowed)}")
    return data


def _str_list(value: Any, where: str, source: Path) -> tuple[str, ...]:
    if value is None:
        return ()
    if not isinstance(value, list) or any(isinstance(v, (dict, list)) or v is None for v in value):
        raise UserError(f"{source}: {where} must be a list of strings, e.g. [train.steps=100]")
    return tuple(str(v) for v in value)


def _overrides(value: Any, where: str, source: Path) -> tuple[str, ...]:
    items = _str_list(value, where, source)
    for item in items:
        key = item.partition("=")[0].strip()
        if "=" not in item:
            raise UserError(f"{source}: {where}: {item!r} is not KEY=VALUE")
        if key in _RUNNER_OWNED:
            raise UserError(f"{source}: {where}: {key} cannot be set here; {_RUNNER_OWNED[key]}")
    return items


def _stage(data: Any, where: str, source: Path) -> tuple[Path, tuple[str, ...]]:
    data = _check_keys(data, _STAGE_KEYS, where, source)
    if not isinstance(data.get("config"), str) or not data["config"]:
        raise UserError(f"{source}: {where}.config is required (a YAML path, relative to this file)")
    path = (source.parent / data["config"]).resolve()
    if not path.is_file():
        raise UserError(f"{source}: {where}.config {data['config']!r}: no such file ({path})")
    return path, _overrides(data.get("set"), f"{where}.set", source)


def load_experiment(path: str | os.PathLike) -> Experiment:
    """Read and validate an experiment YAML (unknown keys and methods are UserErrors naming them)."""
    source = Path(path).resolve()
    raw = read_yaml(path, "experiment")
    raw = _check_keys(raw, _TOP_KEYS, "", source)
    for key in ("dataset", "pretrain", "online", "methods"):
        if key not in raw:
            raise UserError(f"{source}: {key!r} is required (see configs/experiments/table2_cpu.yaml)")
    name = str(raw.get("name") or source.stem)
    ds = _check_keys(raw["dataset"], _DATASET_KEYS, "dataset", source)
    if ("collect" in ds) == ("path" in ds):
        raise UserError(f"{source}: dataset needs exactly one of collect (data-tools collect arguments) or path")
    collect_args, dataset_path = None, None
    if "collect" in ds:
        collect_args = _str_list(ds["collect"], "dataset.collect", source)
        for flag in ("--out", "--format", "--overwrite"):
            if any(a == flag or a.startswith(flag + "=") for a in collect_args):
                raise UserError(f"{source}: dataset.collect must not give {flag}; the runner adds it")
        if "--env" not in collect_args and not any(a.startswith("--env=") for a in collect_args):
            raise UserError(f"{source}: dataset.collect needs --env ENV_ID")
    else:
        dataset_path = (source.parent / str(ds["path"])).resolve()
    pre_cfg, pre_set = _stage(raw["pretrain"], "pretrain", source)
    on_cfg, on_set = _stage(raw["online"], "online", source)
    methods = _str_list(raw["methods"], "methods", source)
    if not methods:
        raise UserError(f"{source}: methods is empty; list at least one of {', '.join(METHOD_NAMES)}")
    for m in methods:
        if m not in METHOD_NAMES:
            raise UserError(f"{source}: unknown method {m!r}; choose from {', '.join(METHOD_NAMES)}")
    if len(set(methods)) != len(methods):
        raise UserError(f"{source}: methods lists a method twice")
    method_set: dict[str, tuple[str, ...]] = {}
    for m, items in _check_keys(raw.get("method_set") or {}, methods, "method_set", source).items():
        method_set[m] = _overrides(items, f"method_set.{m}", source)
    return Experiment(name=name, source=source, raw=raw, collect_args=collect_args, dataset_path=dataset_path,
                      pretrain_config=pre_cfg, pretrain_set=pre_set, online_config=on_cfg, online_set=on_set,
                      methods=methods, method_set=method_set)


def parse_seeds(text: str) -> list[int]:
    """``"3"`` is seeds 0, 1, 2; ``"0,2"`` (or ``"4,"``) is exactly those seeds."""
    try:
        if "," in text:
            seeds = [int(s) for s in text.split(",") if s.strip()]
        else:
            seeds = list(range(int(text)))
    except ValueError:
        raise UserError(f"--seeds {text}: give a count (3 = seeds 0,1,2) or a list such as 0,2") from None
    if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise UserError(f"--seeds {text}: give a positive count or distinct non-negative seeds")
    return seeds


def first_difference(old: Any, new: Any, prefix: str = "") -> str | None:
    """The dotted key of the first place two parsed YAML documents differ (None when equal)."""
    if isinstance(old, dict) and isinstance(new, dict):
        for key in list(old) + [k for k in new if k not in old]:
            where = f"{prefix}.{key}" if prefix else str(key)
            if key not in old or key not in new:
                return where
            diff = first_difference(old[key], new[key], where)
            if diff is not None:
                return diff
        return None
    return None if old == new else (prefix or "(top level)")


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


# ----------------------------------------------------------------------------- jobs


JobKind = Literal["data", "pretrain", "eval_pretrain", "online"]
JobStatus = Literal["finished", "resumable", "partial", "absent"]


@dataclass(frozen=True)
class Job:
    """One subprocess of the experiment: its command (without ``--resume``), output folder and dependencies."""

    name: str
    kind: JobKind
    out: Path
    command: tuple[str, ...]
    deps: tuple[str, ...] = ()
    method: str | None = None
    seed: int | None = None


def _set_args(items: Iterable[str]) -> list[str]:
    return [x for kv in items for x in ("--set", kv)]


def plan_jobs(exp: Experiment, out: Path, seeds: Sequence[int], python: str = sys.executable) -> list[Job]:
    """Every job of the experiment in scheduling order: the data, then seed by seed its pretraining and methods."""
    out = Path(out).resolve()
    cfg_dir = out / "configs"
    jobs: list[Job] = []
    data_deps: tuple[str, ...] = ()
    if exp.collect_args is not None:
        data = out / "data"
        jobs.append(Job("data", "data", data, (python, "-m", "data_tools", "collect", *exp.collect_args,
                                               "--format", "dataset", "--out", str(data))))
        data_deps = ("data",)
    else:
        assert exp.dataset_path is not None
        data = exp.dataset_path
    needs_pretrain = any(method_spec(m).use_pretrained for m in exp.methods)
    env_id = _online_env_id(exp) if needs_pretrain else ""
    for seed in seeds:
        pre = out / "pretrain" / f"seed_{seed}"
        pre_name = f"pretrain/seed_{seed}"
        if needs_pretrain:
            jobs.append(Job(pre_name, "pretrain", pre, (
                python, "-m", "vision_mscp", "pretrain", "--config", str(cfg_dir / "pretrain.yaml"),
                "--dataset", str(data), "--out", str(pre),
                *_set_args([*exp.pretrain_set, f"train.seed={seed}"])), data_deps, seed=seed))
            # the pretraining's quality against ground truth (RUN/eval_pretrain.json, in the report); no method waits
            jobs.append(Job(f"eval_pretrain/seed_{seed}", "eval_pretrain", pre, (
                python, "-m", "vision_mscp", "eval-pretrain", "--run", str(pre), "--env", env_id,
                "--test-levels", "20"), (pre_name,), seed=seed))
        for m in exp.methods:
            run = out / "online" / m / f"seed_{seed}"
            sets = [*exp.online_set, *exp.method_set.get(m, ()), f"online.method={m}", f"train.seed={seed}"]
            if method_spec(m).use_pretrained:
                cmd = (python, "-m", "vision_mscp", "online", "--config", str(cfg_dir / "online.yaml"),
                       "--pretrained", str(pre), "--out", str(run), *_set_args(sets))
                deps = (pre_name,)
            else:  # online_only: the merged config gives it the same network; the data only fixes the frame size
                cmd = (python, "-m", "vision_mscp", "online", "--config", str(cfg_dir / "online_only.yaml"),
                       "--out", str(run), *_set_args([*exp.pretrain_set, f"data.path={data}", *sets]))
                deps = data_deps
            jobs.append(Job(f"online/{m}/seed_{seed}", "online", run, cmd, deps, method=m, seed=seed))
    return jobs


def _online_env_id(exp: Experiment) -> str:
    """The env the experiment's methods run in (its online YAML's ``online.env_id``)."""
    online = (read_yaml(exp.online_config) or {}).get("online") or {}
    return str(online.get("env_id", OnlineConfig().env_id))


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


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


def _legacy_experiment(out: Path) -> bool:
    """An experiment folder of a runner that kept no manifest: its ``experiment.yaml`` and ``jobs.json``."""
    records = _read_json(out / JOBS_FILE)
    return (out / EXPERIMENT_FILE).is_file() and records is not None and isinstance(records.get("jobs"), dict)


def check_experiment_dir(out: Path) -> None:
    """Refuse an ``--out`` that exists and is neither an empty folder nor an experiment of ours."""
    out = Path(out)
    if not out.exists():
        return
    if not out.is_dir():
        raise UserError(f"{out}: is a file, not an experiment folder; choose another --out (nothing was touched)")
    if read_manifest(out) is not None or _legacy_experiment(out) or not [e for e in out.iterdir() if e.name != LOCK_FILE]:
        return
    raise UserError(f"{out}: not empty and not a vision-mscp experiment folder (no {MANIFEST_FILE}); choose a new "
                    "or empty --out, or the folder of the experiment to resume (nothing was touched)")


def _relative(out: Path, path: Path) -> str | None:
    try:
        return Path(path).resolve().relative_to(Path(out).resolve()).as_posix()
    except ValueError:  # outside the experiment folder (an existing dataset.path)
        return None


def prepare_manifest(out: Path, plan: Sequence[Job]) -> dict[str, Any]:
    """Read ``DIR/manifest.json``, or start it: empty in a new folder; in an experiment folder of a
    runner without a manifest, the output folders of the jobs its ``jobs.json`` says it started."""
    manifest = read_manifest(out)
    if manifest is not None:
        return manifest
    wrote: list[str] = []
    if _legacy_experiment(out):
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
    return Path(out) / "logs" / f"{job.name}.log"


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


def _now() -> str:
    return datetime.now(timezone.utc).astimezone().isoformat(timespec="seconds")


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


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


def _load_records(out: Path) -> dict[str, Any]:
    data = _read_json(out / JOBS_FILE) or {}
    data.setdefault("jobs", {})
    data.setdefault("sessions", [])
    return data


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
    cores = cores or _cores()
    max_parallel = max(1, max_parallel or cores)
    env = job_environment(max(1, cores // max_parallel))
    echo = echo or (lambda s: tqdm.write(s))
    by_name = {j.name: j for j in jobs}
    records = _load_records(out)
    session = {"started": _now(), "ended": None, "seconds": 0.0, "jobs": max_parallel}
    records["sessions"].append(session)
    t_session = time.perf_counter()
    state: dict[str, str] = {}
    for j in jobs:
        state[j.name] = "finished" if job_status(j) == "finished" else "pending"
        rec = records["jobs"].setdefault(j.name, {})
        rec["command"] = shlex.join(j.command)
        rec["log"] = str(log_path(out, j).relative_to(out))
        rec["state"] = state[j.name]

    def save() -> None:
        session["seconds"] = round(time.perf_counter() - t_session, 1)
        session["ended"] = _now()
        records["updated"] = _now()
        atomic_write_json(out / JOBS_FILE, records)

    save()
    already = sum(s == "finished" for s in state.values())
    if already:
        echo(f"{already} of {len(jobs)} jobs already finished (skipped)")
    bar = tqdm(total=len(jobs), initial=already, desc="experiment", unit="job", dynamic_ncols=True,
               disable=None if progress else True)
    running: dict[Future, tuple[Job, float]] = {}

    def launch(pool: ThreadPoolExecutor, job: Job) -> None:
        status = job_status(job)
        argv = list(job.command)
        how = "new"
        if status == "resumable":
            argv.append("--resume")
            how = "resuming from its checkpoint"
        elif status == "partial":
            if not runner_wrote(out, job):
                refuse(job, str(_foreign_partial_error(out, job)))
                return
            shutil.rmtree(job.out)
            how = "restarting (removed a partial folder it wrote)"
        if status != "resumable":
            _record_written(out, job)
        rec = records["jobs"][job.name]
        rec.update(state="running", started=_now(), ended=None, exit_code=None, resumed=status == "resumable")
        rec["attempts"] = int(rec.get("attempts", 0)) + 1
        state[job.name] = "running"
        save()
        echo(f"start   {job.name} ({how}); log {log_path(out, job)}")
        running[pool.submit(runner, job, argv, log_path(out, job), env)] = (job, time.perf_counter())

    def refuse(job: Job, why: str) -> None:
        rec = records["jobs"][job.name]
        rec.update(state="failed", ended=_now(), exit_code=None, refused=why)
        state[job.name] = "failed"
        save()
        bar.update(1)
        echo(f"FAILED  {job.name}: {why}")

    def collect(fut: Future) -> None:
        job, t0 = running.pop(fut)
        seconds = time.perf_counter() - t0
        try:
            rc: int | None = int(fut.result())
            why = ""
        except Exception as exc:  # the runner itself failed (e.g. the command could not start)
            rc, why = None, f" ({type(exc).__name__}: {exc})"
        ok = rc == 0 and job_status(job) == "finished"
        if rc == 0 and not ok:
            why = " (exit 0 but its output is not finished)"
        rec = records["jobs"][job.name]
        rec.update(state="finished" if ok else "failed", ended=_now(), seconds=round(seconds, 1), exit_code=rc)
        rec["total_seconds"] = round(float(rec.get("total_seconds", 0.0)) + seconds, 1)
        state[job.name] = rec["state"]
        save()
        bar.update(1)
        if ok:
            extra = _online_result_text(job) if job.kind == "online" else ""
            echo(f"done    {job.name} in {seconds:.1f} s (exit 0){extra}")
            if on_finished is not None:
                on_finished(job)
        else:
            echo(f"FAILED  {job.name} in {seconds:.1f} s (exit {rc}){why}; log {log_path(out, job)}")

    def mark_skipped() -> None:
        changed = True
        while changed:
            changed = False
            for j in jobs:
                bad = [d for d in j.deps if state.get(d) in ("failed", "skipped")]
                if state[j.name] == "pending" and bad:
                    state[j.name] = "skipped"
                    records["jobs"][j.name].update(state="skipped", exit_code=None, skipped_because=bad[0])
                    echo(f"skip    {j.name}: {bad[0]} {state[bad[0]]}")
                    bar.update(1)
                    changed = True

    prev_term = None
    in_main = threading.current_thread() is threading.main_thread()

    def on_sigterm(signum, frame):
        raise _Terminated()

    if in_main:
        prev_term = signal.signal(signal.SIGTERM, on_sigterm)
    pool = ThreadPoolExecutor(max_workers=max_parallel, thread_name_prefix="job")
    try:
        while True:
            mark_skipped()
            for j in jobs:
                if len(running) >= max_parallel:
                    break
                if state[j.name] == "pending" and all(state.get(d, "finished") == "finished" for d in j.deps
                                                      if d in by_name):
                    launch(pool, j)
            if not running:
                break
            done, _ = wait(list(running), timeout=0.5, return_when=FIRST_COMPLETED)
            for fut in done:
                collect(fut)
        save()
    except (KeyboardInterrupt, _Terminated) as exc:
        sig = signal.SIGINT if isinstance(exc, KeyboardInterrupt) else signal.SIGTERM
        echo(f"stopping {len(running)} running job(s); they stay resumable")
        stop = getattr(runner, "stop_all", None)
        if stop is not None:
            stop(sig)
        for fut, (job, t0) in list(running.items()):
            with contextlib.suppress(Exception):
                fut.result(timeout=60)
            rec = records["jobs"][job.name]
            rec.update(state="interrupted", ended=_now(), seconds=round(time.perf_counter() - t0, 1))
            rec["total_seconds"] = round(float(rec.get("total_seconds", 0.0)) + time.perf_counter() - t0, 1)
            state[job.name] = "interrupted"
        running.clear()
        save()
        raise
    finally:
        pool.shutdown(wait=True)
        bar.close()
        if in_main and prev_term is not None:
            signal.signal(signal.SIGTERM, prev_term)
    return state


# ----------------------------------------------------------------------------- results: pure functions


@dataclass(frozen=True)
class Stat:
    """Mean and sample standard deviation (ddof=1; NaN for one value) of one metric over seeds."""

    mean: float
    std: float
    n: int


@dataclass(frozen=True)
class MethodResult:
    """One method's finished seeds and a :class:`Stat` per metric (``train_success_rate``, ``seconds``, ...)."""

    seeds: tuple[int, ...]
    stats: dict[str, Stat]

    @property
    def n(self) -> int:
        return len(self.seeds)

    def get(self, metric: str) -> Stat | None:
        return self.stats.get(metric)


def mean_std(values: Sequence[float | None]) -> Stat:
    """:class:`Stat` of the finite values among ``values`` (None and NaN are left out; n=0 gives NaN)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if len(v) == 0:
        return Stat(float("nan"), float("nan"), 0)
    return Stat(float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else float("nan"), len(v))


def method_sort_key(method: str) -> tuple[int, str]:
    return (METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER), method)


def _sort_splits(splits: Iterable[str]) -> list[str]:
    return sorted(set(splits), key=lambda s: (SPLIT_ORDER.index(s) if s in SPLIT_ORDER else len(SPLIT_ORDER), s))


def _greedy_splits(keys: Iterable[str]) -> Iterable[str]:
    """``train`` of ``train_success_rate``; a sampled evaluation's ``train_sampled_success_rate`` is no split."""
    return (k[: -len("_success_rate")] for k in keys
            if k.endswith("_success_rate") and not k.endswith("_sampled_success_rate"))


def result_splits(rows: Iterable[dict[str, Any]]) -> list[str]:
    """The evaluation splits in the rows (``train``, ``test``, ``tasks``, ...), in the paper's order."""
    return _sort_splits(_greedy_splits(k for r in rows for k in r))


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def aggregate_results(rows: Iterable[dict[str, Any]]) -> dict[str, MethodResult]:
    """method -> :class:`MethodResult` over the method's rows, methods in :data:`METHOD_ORDER`.

    A row is one finished run: ``method``, ``seed`` and numbers such as ``train_success_rate`` (a fraction),
    ``train_mean_success_length``, ``env_steps``, ``seconds``. A None value (e.g. the mean success length
    of a run without a success) is left out of that metric, so its ``n`` can be below the method's; a seed
    given twice for one method is a ValueError.
    """
    by_method: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by_method.setdefault(r["method"], []).append(r)
    out: dict[str, MethodResult] = {}
    for method in sorted(by_method, key=method_sort_key):
        group = sorted(by_method[method], key=lambda r: r["seed"])
        seeds = tuple(int(r["seed"]) for r in group)
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"{method}: a seed appears twice in {list(seeds)}")
        metrics = [k for k in dict.fromkeys(k for r in group for k in r) if k not in ("method", "seed")]
        stats = {k: mean_std([float(r[k]) if _is_number(r.get(k)) else None for r in group]) for k in metrics
                 if all(r.get(k) is None or _is_number(r.get(k)) for r in group)}
        out[method] = MethodResult(seeds, stats)
    return out


def format_stat(stat: Stat | None, scale: float = 100.0, decimals: int = 1) -> str:
    """``77.7 ± 2.1`` (values times ``scale``); one value has no std: ``77.7``; none: ``–``."""
    if stat is None or stat.n == 0:
        return "–"
    if stat.n == 1 or not math.isfinite(stat.std):
        return f"{scale * stat.mean:.{decimals}f}"
    return f"{scale * stat.mean:.{decimals}f} ± {scale * stat.std:.{decimals}f}"


def _table(header: list[str], body: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(lines)


def paper_table(agg: dict[str, MethodResult], columns: Sequence[tuple[str, str]], name: str,
                splits: Sequence[str]) -> str:
    """Rows ``NAME-TRAIN``, ``NAME-TEST`` (one a split) and ``seeds (n)``; one column a present method, as the paper."""
    cols = [(m, label) for m, label in columns if m in agg]
    body = [[f"{name}-{split.upper()}"] + [format_stat(agg[m].get(f"{split}_success_rate")) for m, _ in cols]
            for split in splits]
    body.append(["seeds (n)"] + [str(agg[m].n) for m, _ in cols])
    return _table(["Task"] + [label for _, label in cols], body)


def markdown_tables(agg: dict[str, MethodResult], name: str, splits: Sequence[str] | None = None) -> str:
    """The paper-shaped tables (success in percent, mean ± std over seeds) and a per-method summary.

    Table 2: oracle_hiql, online_only, hiql, mscp (those present). Table 3 (only with mscp_no_Al or
    mscp_no_slow present): mscp, hiql ("w/o fast SCP", as the paper), mscp_no_Al, mscp_no_slow. Table 8
    (only with mscp_no_scp_tuning present): mscp vs mscp_no_scp_tuning.
    """
    if splits is None:
        splits = _sort_splits(_greedy_splits(k for r in agg.values() for k in r.stats))
    caption = ("Success rate (%) of the final evaluation, mean ± sample standard deviation (ddof=1) over seeds; "
               "n = number of finished seeds")
    if any(r.n == 1 for r in agg.values()):
        caption += "; n=1, no std"
    parts: list[str] = []
    t2 = [(m, METHOD_LABELS[m]) for m in TABLE2_METHODS]
    if any(m in agg for m, _ in t2):
        parts += ["## Table 2: success on the training and held-out levels", "", caption + ".", "",
                  paper_table(agg, t2, name, splits), ""]
    if any(m in agg for m in ABLATIONS):
        parts += ["## Table 3: ablations of multiscale planning", "", caption + ".", "",
                  paper_table(agg, TABLE3_COLUMNS, name, splits), ""]
    if "mscp_no_scp_tuning" in agg:
        parts += ["## Table 8: tuning the SCPs online", "", caption + ".", "",
                  paper_table(agg, TABLE8_COLUMNS, name, splits), ""]
    sampled = [sp for sp in splits if any(r.get(f"{sp}_sampled_success_rate") for r in agg.values())]
    header = (["Method", "n"] + [f"{s} success (%)" for s in splits] + [f"{s} sampled (%)" for s in sampled]
              + [f"{s} mean success length" for s in splits] + ["env steps", "minutes"])
    body = []
    for m, r in agg.items():
        minutes, steps = r.get("seconds"), r.get("env_steps")  # env steps: the mean (a config quantity)
        body.append([f"{METHOD_LABELS.get(m, m)} (`{m}`)", str(r.n)]
                    + [format_stat(r.get(f"{sp}_success_rate")) for sp in splits]
                    + [format_stat(r.get(f"{sp}_sampled_success_rate")) for sp in sampled]
                    + [format_stat(r.get(f"{sp}_mean_success_length"), 1.0) for sp in splits]
                    + [format_stat(steps and Stat(steps.mean, float("nan"), steps.n), 1.0, decimals=0),
                       format_stat(minutes and Stat(minutes.mean / 60, minutes.std / 60, minutes.n), 1.0)])
    parts += ["## All methods", "", caption + "; \"sampled\": the same evaluation with actions sampled at the "
              "exploration temperature instead of greedy; mean success length in steps, over the successful episodes.",
              "", _table(header, body), ""]
    return "\n".join(parts)


CSV_FIELDS_HEAD = ("method", "seed")


def results_csv(rows: Iterable[dict[str, Any]]) -> str:
    """One CSV row per method and seed (methods in :data:`METHOD_ORDER`, then seeds); success as fractions."""
    rows = sorted(rows, key=lambda r: (method_sort_key(r["method"]), r["seed"]))
    splits = result_splits(rows)
    fields = [*CSV_FIELDS_HEAD, *(f"{s}_success_rate" for s in splits),
              *(f"{s}_mean_success_length" for s in splits)]
    fields += [k for k in dict.fromkeys(k for r in rows for k in r) if k not in fields]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})
    return buf.getvalue()


def aggregate_curves(curves: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, std) over seeds at the env steps every seed evaluated at (std ddof=1; 0 for one seed)."""
    if not curves:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    per_seed = []
    for steps, values in curves:
        d = {int(s): float(v) for s, v in zip(steps, values, strict=True) if math.isfinite(float(v))}
        per_seed.append(d)  # a later row at the same step wins (as a resumed eval.csv)
    common = sorted(set.intersection(*(set(d) for d in per_seed)))
    if not common:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    mat = np.array([[d[s] for s in common] for d in per_seed])
    std = mat.std(axis=0, ddof=1) if len(per_seed) > 1 else np.zeros(len(common))
    return np.asarray(common), mat.mean(axis=0), std


def plot_curves(curves: dict[str, dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, int]]], path: Path,
                title: str = "") -> None:
    """One panel a split: each method's mean success (%) vs env steps with a shaded ± std band (PNG)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    splits = _sort_splits(s for c in curves.values() for s in c) or ["train"]
    fig = Figure(figsize=(5.5 * len(splits), 4.0), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(splits), squeeze=False)[0]
    colours = {m: f"C{i}" for i, m in enumerate(METHOD_ORDER)}
    for ax, split in zip(axes, splits, strict=True):
        for method, by_split in sorted(curves.items(), key=lambda kv: method_sort_key(kv[0])):
            if split not in by_split or len(by_split[split][0]) == 0:
                continue
            steps, mean, std, n = by_split[split]
            c = colours.get(method, "k")
            ax.plot(steps, 100 * mean, color=c, label=f"{METHOD_LABELS.get(method, method)} (n={n})", marker=".")
            if n > 1:
                ax.fill_between(steps, 100 * (mean - std), 100 * (mean + std), color=c, alpha=0.2, linewidth=0)
        ax.set_title(f"{split} success" + (f" ({title})" if title else ""))
        ax.set_xlabel("env steps")
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    with atomic_output_file(path) as tmp:
        fig.savefig(tmp, format="png")


# ----------------------------------------------------------------------------- results: from the run folders


def run_row(method: str, seed: int, summary: dict[str, Any]) -> dict[str, Any] | None:
    """The results row of a finished online run's ``summary.json`` (None when it is not finished)."""
    if not summary.get("finished") or not isinstance(summary.get("final_eval"), dict):
        return None
    row: dict[str, Any] = {"method": method, "seed": seed}
    for split, r in summary["final_eval"].items():
        row[f"{split}_success_rate"] = r.get("success_rate")
        row[f"{split}_mean_success_length"] = r.get("mean_success_length")
        row[f"{split}_episodes"] = r.get("num_episodes")
    for split, r in (summary.get("final_eval_sampled") or {}).items():  # the policy as it explores
        row[f"{split}_sampled_success_rate"] = r.get("success_rate")
    for k in ("env_steps", "grad_steps", "seconds"):
        row[k] = summary.get(k)
    return row


def _seed_dirs(folder: Path) -> list[tuple[int, Path]]:
    found = []
    for p in folder.glob("seed_*") if folder.is_dir() else []:
        with contextlib.suppress(ValueError):
            found.append((int(p.name[len("seed_"):]), p))
    return sorted(found)


def collect_rows(out: Path, methods: Sequence[str]) -> list[dict[str, Any]]:
    """Rows of every finished ``online/METHOD/seed_S`` run under ``out`` (methods as given, seeds on disk)."""
    rows = []
    for m in methods:
        for seed, d in _seed_dirs(Path(out) / "online" / m):
            row = run_row(m, seed, _read_json(d / SUMMARY_FILE) or {})
            if row is not None:
                rows.append(row)
    return rows


def read_eval_curve(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """split -> (env steps, success rate) from an online run's ``eval.csv``."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError:
        return {}
    out = {}
    cols = [c for c in (rows[0].keys() if rows else []) if c.endswith("_success_rate")]
    for c in cols:
        pairs = [(float(r["step"]), float(r[c])) for r in rows if r.get(c) not in (None, "") and r.get("step")]
        if pairs:
            s, v = zip(*pairs, strict=True)
            out[c[: -len("_success_rate")]] = (np.asarray(s), np.asarray(v))
    return out


def collect_curves(out: Path, rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, tuple]]:
    """method -> split -> (steps, mean, std, n) over the finished runs in ``rows``."""
    per: dict[str, dict[str, list]] = {}
    for r in rows:
        curve = read_eval_curve(Path(out) / "online" / r["method"] / f"seed_{r['seed']}" / EVAL_CURVE_FILE)
        for split, c in curve.items():
            per.setdefault(r["method"], {}).setdefault(split, []).append(c)
    return {m: {s: (*aggregate_curves(cs), len(cs)) for s, cs in by.items()} for m, by in per.items()}


#: eval-pretrain's ceilings shown beside the tables: (key prefix, column label); ``_train``/``_test`` appended.
CEILING_COLUMNS = (("value_greedy_success", "V-greedy"), ("slow_greedy_success", "slow-SCP-greedy"),
                   ("fast_greedy_success", "fast-SCP-greedy"), ("value_step_accuracy", "V step accuracy"))


def _pretrain_table(out: Path) -> str:
    """One row a seed: the pretraining run, its value Spearman and the ceilings of eval-pretrain (in %)."""
    body, ceilings = [], False
    for seed, d in _seed_dirs(Path(out) / "pretrain"):
        s = _read_json(d / SUMMARY_FILE) or {}
        ev = _read_json(d / PRETRAIN_EVAL_FILE) or {}
        sp = [ev.get(k) for k in ("value_spearman_train", "value_spearman_test", "value_spearman_geodesic")]
        ceil = [ev.get(f"{k}_{split}") for k, _ in CEILING_COLUMNS for split in ("train", "test")]
        ceilings |= any(isinstance(v, (int, float)) for v in ceil)
        body.append([str(seed), "yes" if s.get("finished") else "no", str(s.get("steps", "–")),
                     f"{s['seconds'] / 60:.1f}" if isinstance(s.get("seconds"), (int, float)) else "–",
                     *[f"{v:.3f}" if isinstance(v, (int, float)) else "–" for v in sp],
                     *[f"{100 * v:.0f}" if isinstance(v, (int, float)) else "–" for v in ceil]])
    if not body:
        return ""
    header = ["seed", "finished", "steps", "minutes", "value Spearman train", "value Spearman test",
              "value Spearman geodesic", *(f"{label} {split} (%)" for _, label in CEILING_COLUMNS
                                           for split in ("train", "test"))]
    if not ceilings:
        header, body = header[:7], [row[:7] for row in body]
    return _table(header, body)


#: Method pairs whose success difference the report gives with a 95% interval (the paper's ordering).
ORDERING_PAIRS = (("mscp", "hiql"), ("hiql", "online_only"), ("mscp", "online_only"))


def difference_intervals(rows: Sequence[dict[str, Any]], pairs: Sequence[tuple[str, str]] = ORDERING_PAIRS,
                         splits: Sequence[str] = ("train", "test"), draws: int = 20_000,
                         seed: int = 0) -> list[dict[str, Any]]:
    """The mean success difference of each method pair over their common seeds, with a 95% bootstrap interval.

    Two-level bootstrap over seeds and episodes: a draw resamples the common seeds with replacement, then
    each method's episodes of each drawn seed (a binomial draw of its episodes at its observed rate), and
    takes the difference of the two means. ``lo``/``hi``: the 2.5% and 97.5% quantiles of the draws.
    """
    by = {(r["method"], int(r["seed"])): r for r in rows}
    rng = np.random.default_rng(seed)
    out = []
    for a, b in pairs:
        seeds = sorted({s for m, s in by if m == a} & {s for m, s in by if m == b})
        for split in splits:
            key = f"{split}_success_rate"
            ok = [s for s in seeds if _is_number(by[(a, s)].get(key)) and _is_number(by[(b, s)].get(key))]
            if not ok:
                continue
            p = np.array([[by[(m, s)][key] for s in ok] for m in (a, b)], dtype=np.float64)
            n = np.array([[int(by[(m, s)].get(f"{split}_episodes") or 50) for s in ok] for m in (a, b)])
            pick = rng.integers(0, len(ok), size=(draws, len(ok)))
            sampled = rng.binomial(n[:, pick], p[:, pick]) / n[:, pick]  # (2, draws, seeds)
            diff = sampled[0].mean(axis=1) - sampled[1].mean(axis=1)
            out.append({"a": a, "b": b, "split": split, "seeds": len(ok), "difference": float((p[0] - p[1]).mean()),
                        "lo": float(np.quantile(diff, 0.025)), "hi": float(np.quantile(diff, 0.975))})
    return out


def _differences_text(rows: Sequence[dict[str, Any]], splits: Sequence[str]) -> str:
    found = difference_intervals(rows, splits=splits)
    if not found:
        return ""
    body = []
    for d in found:
        verdict = "higher" if d["lo"] > 0 else "lower" if d["hi"] < 0 else "not separated"
        body.append([f"`{d['a']}` − `{d['b']}`", d["split"], str(d["seeds"]), f"{100 * d['difference']:+.1f}",
                     f"[{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]", verdict])
    return _table(["difference", "split", "seeds", "points", "95% interval", "first method"], body)


def _timing_text(out: Path) -> str:
    rec = _load_records(out)
    jobs = rec["jobs"]
    job_s = sum(float(j.get("total_seconds", 0.0)) for j in jobs.values())
    wall_s = sum(float(s.get("seconds", 0.0)) for s in rec["sessions"])
    if not jobs:
        return ""
    states: dict[str, int] = {}
    for j in jobs.values():
        states[j.get("state", "?")] = states.get(j.get("state", "?"), 0) + 1
    counts = ", ".join(f"{v} {k}" for k, v in sorted(states.items()))
    return (f"Jobs: {counts}. Runner wall time {wall_s / 3600:.2f} h over {len(rec['sessions'])} session(s) "
            f"(jobs parallel: {', '.join(str(s.get('jobs')) for s in rec['sessions'])}); "
            f"sum of job times {job_s / 3600:.2f} h (see {JOBS_FILE}).")


def write_report(exp: Experiment, out: Path, expected: Sequence[Job] = ()) -> list[Path]:
    """Write ``results.md``, ``results.csv`` and ``curves.png`` from the finished runs under ``out``."""
    out = Path(out)
    rows = collect_rows(out, exp.methods)
    splits = result_splits(rows)
    agg = aggregate_results(rows)
    done = {(r["method"], r["seed"]) for r in rows}
    missing = [j for j in expected if j.kind == "online" and (j.method, j.seed) not in done]
    md = [f"# Experiment `{exp.name}`", "",
          f"Written by `vision-mscp experiment {exp.source.name}` on {_now()} from `{out}`. "
          f"Methods: {', '.join(f'`{m}`' for m in exp.methods)}.", ""]
    timing = _timing_text(out)
    if timing:
        md += [timing, ""]
    md.append(markdown_tables(agg, exp.name, splits) if rows else "No online run has finished yet.\n")
    diffs = _differences_text(rows, splits)
    if diffs:
        md += ["## The paper's ordering", "",
               "Success differences in percentage points, mean over the seeds both methods finished, with a 95% "
               "interval from a bootstrap over seeds and evaluation episodes. \"higher\": the interval lies above 0.",
               "", diffs, ""]
    pre = _pretrain_table(out)
    if pre:
        md += ["## Pretraining runs (Algorithm 3, shared by the methods of a seed) and their ceilings", "",
               f"Value Spearman and ceilings from `{PRETRAIN_EVAL_FILE}` (`vision-mscp eval-pretrain`). The ceilings "
               "are success rates of agents that know the maze's one-step dynamics and walk up V, toward the slow "
               "SCP's decoded subgoal, or along the fast SCP's prediction, under the evaluation protocol: what the "
               "pretrained parts allow before any policy is learned.", "", pre, ""]
    if missing:
        rec = _load_records(out)["jobs"]
        md += ["## Not finished", ""]
        md += [f"- `{j.name}`: {rec.get(j.name, {}).get('state', 'pending')}" for j in missing]
        md.append("")
    md += ["Learning curves: `curves.png` (mean over seeds, shaded ± sample std). Per-seed numbers: `results.csv`.", ""]
    atomic_write_text(out / REPORT_MD, "\n".join(md))
    atomic_write_text(out / REPORT_CSV, results_csv(rows))
    plot_curves(collect_curves(out, rows), out / REPORT_PNG, title=exp.name)
    return [out / REPORT_MD, out / REPORT_CSV, out / REPORT_PNG]


# ----------------------------------------------------------------------------- the command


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
) -> int:
    """Run (or resume) every job of ``exp`` for ``seeds`` and write the report; 0 when all finished.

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


def cmd_experiment(args) -> int:
    exp = load_experiment(args.experiment)
    out = Path(args.out).resolve()
    if args.report_only:
        if not out.is_dir() or (read_manifest(out) is None and not _legacy_experiment(out)):
            raise UserError(f"{out}: not a vision-mscp experiment folder (no {MANIFEST_FILE}); --report-only rewrites "
                            "the report of a folder an experiment ran in (nothing was written)")
        seeds = parse_seeds(args.seeds) if args.seeds else _load_records(out).get("seeds", [])
        expected = plan_jobs(exp, out, seeds) if seeds else []
        for p in write_report(exp, out, expected):
            print(p)
        return 0
    if not args.seeds:
        raise UserError("--seeds is required to run an experiment (a count such as 3, or a list such as 0,2)")
    seeds = parse_seeds(args.seeds)
    if args.dry_run:
        check_experiment_dir(out)
        for j in plan_jobs(exp, out, seeds):
            status = job_status(j)
            how = {"finished": "finished, skip", "resumable": "resume", "partial": "restart (partial folder)",
                   "absent": "new"}[status]
            if status == "partial" and not runner_wrote(out, j):
                how = "refused: a folder this experiment did not write"
            deps = f" after {', '.join(j.deps)}" if j.deps else ""
            print(f"{j.name} [{how}]{deps}\n    {shlex.join(j.command)}{' --resume' if status == 'resumable' else ''}")
        return 0
    if args.jobs is not None and args.jobs < 1:
        raise UserError(f"--jobs {args.jobs}: give at least 1")
    try:
        return run_experiment(exp, out, seeds, jobs=args.jobs, progress=not args.quiet)
    except KeyboardInterrupt:
        print("interrupted: finished jobs are kept; run the same command to resume", file=sys.stderr)
        return 130
    except _Terminated:
        print("terminated: finished jobs are kept; run the same command to resume", file=sys.stderr)
        return 143


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "experiment",
        help="run every method and seed of an experiment (parallel, resumable) and tabulate mean ± std",
        description=(
            "Run an experiment YAML (configs/experiments/): collect the dataset once, pretrain once a seed "
            "(Algorithm 3, shared by its methods), run every method online, as many jobs at once as --jobs. "
            "Rerun the same command to resume. Writes DIR/results.md (paper Tables 2, 3, 8 shaped), "
            "results.csv and curves.png."
        ),
    )
    p.add_argument("experiment", metavar="EXPERIMENT_YAML", help="e.g. configs/experiments/table2_cpu.yaml")
    p.add_argument("--out", required=True, metavar="DIR", help="experiment directory (created; reused to resume)")
    p.add_argument("--seeds", metavar="S", help="a count (3 = seeds 0,1,2) or a list such as 0,2")
    p.add_argument("--jobs", type=int, metavar="N",
                   help="subprocesses at once (default: the number of cores); each gets cores // N threads")
    p.add_argument("--dry-run", action="store_true", help="print the jobs and their commands; run nothing")
    p.add_argument("--report-only", action="store_true", help="only rewrite the report from the finished runs")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_experiment)
