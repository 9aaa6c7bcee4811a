"""The experiment file and what the runner and the report share: constants, file names, the jobs.

:func:`load_experiment` validates an experiment YAML into an :class:`Experiment`; :func:`plan_jobs`
turns it and the seeds into :class:`Job` s in scheduling order. Used by
:mod:`vision_mscp.experiments.runner` and :mod:`vision_mscp.experiments.report`, which never import
each other.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

from vision_mscp.agents.presets import PRESETS, method_spec
from vision_mscp.config import OnlineConfig, parse_override
from vision_mscp.config_files import read_yaml, resolve_config_path
from vision_mscp.errors import UserError

#: A method preset's name in the tables, in the order methods appear in every table and the CSV (the paper's
#: Table 2, then the ablations). The methods themselves are the keys of vision_mscp.agents.presets.PRESETS.
METHOD_LABELS: dict[str, str] = {
    "oracle_hiql": "Oracle (offline HIQL, true actions)",
    "online_only": "Online only (no pretraining)",
    "hiql": "HIQL (passive)",
    "mscp": "MSCP (ours)",
    "mscp_no_Al": "w/o Ã^l",
    "mscp_no_slow": "w/o slow SCP",
    "mscp_no_scp_tuning": "w/o SCP fine-tuning",
    "gcivl": "GCIVL (flat, value-guided; not in the paper)",
}
METHOD_ORDER: tuple[str, ...] = tuple(METHOD_LABELS)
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
    source = resolve_config_path(path, "experiment").resolve()
    raw = read_yaml(source, "experiment")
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
        raise UserError(f"{source}: methods is empty; list at least one of {', '.join(PRESETS)}")
    for m in methods:
        if m not in PRESETS:
            raise UserError(f"{source}: unknown method {m!r}; choose from {', '.join(PRESETS)}")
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
    """The env the experiment's methods run in: ``online.env_id`` of its online ``set``, else of its online YAML."""
    for item in reversed(exp.online_set):
        key, value = parse_override(item)
        if key == "online.env_id":
            return str(value)
    online = (read_yaml(exp.online_config) or {}).get("online") or {}
    return str(online.get("env_id", OnlineConfig().env_id))


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _now() -> str:
    return datetime.now(timezone.utc).astimezone().isoformat(timespec="seconds")


def _load_records(out: Path) -> dict[str, Any]:
    data = _read_json(out / JOBS_FILE) or {}
    data.setdefault("jobs", {})
    data.setdefault("sessions", [])
    return data
