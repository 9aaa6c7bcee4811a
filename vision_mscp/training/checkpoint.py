"""Checkpoints that resume exactly: model, optimisers, every RNG, the step, written atomically.

A checkpoint is one ``torch.save`` file, ``RUN/checkpoints/step_00001000.pt``, written to a
temporary name and renamed; ``RUN/checkpoints/latest`` names the newest. The last ``keep``
checkpoints are kept. Loading checks that the file is complete and says plainly when not.
"""

from __future__ import annotations

import json
import os
import random
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vision_mscp.atomic import atomic_output_file, atomic_write_text
from vision_mscp.config import PretrainConfig, config_to_dict, load_config
from vision_mscp.errors import UserError

CHECKPOINT_DIR = "checkpoints"
_NAME = re.compile(r"^step_(\d{8,})\.pt$")


def rng_state(numpy_generators: dict[str, np.random.Generator] | None = None) -> dict[str, Any]:
    """Every random state a run depends on: python, numpy global, torch CPU (and CUDA), named generators."""
    state = {
        "python": random.getstate(),
        "numpy_global": np.random.get_state(),  # noqa: NPY002 - third-party code may use it
        "torch_cpu": torch.get_rng_state(),
        "generators": {k: g.bit_generator.state for k, g in (numpy_generators or {}).items()},
    }
    if torch.cuda.is_available():
        state["torch_cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any], numpy_generators: dict[str, np.random.Generator] | None = None) -> None:
    """Restore what :func:`rng_state` captured."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy_global"])  # noqa: NPY002
    torch.set_rng_state(state["torch_cpu"])
    if "torch_cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["torch_cuda"])
    for name, gen in (numpy_generators or {}).items():
        if name in state["generators"]:
            gen.bit_generator.state = state["generators"][name]


def checkpoint_path(run_dir: str | os.PathLike, step: int) -> Path:
    return Path(run_dir) / CHECKPOINT_DIR / f"step_{step:08d}.pt"


def list_checkpoints(run_dir: str | os.PathLike) -> list[tuple[int, Path]]:
    """(step, path) of every complete checkpoint in the run, oldest first."""
    d = Path(run_dir) / CHECKPOINT_DIR
    if not d.is_dir():
        return []
    found = []
    for p in d.iterdir():
        m = _NAME.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


def save_checkpoint(run_dir: str | os.PathLike, step: int, state: dict[str, Any], keep: int = 3) -> Path:
    """Write ``state`` (plus the step) atomically; prune to the newest ``keep`` checkpoints."""
    path = checkpoint_path(run_dir, step)
    with atomic_output_file(path) as tmp:
        torch.save({"step": int(step), **state}, tmp)
    atomic_write_text(path.parent / "latest", path.name + "\n")
    for _, old in list_checkpoints(run_dir)[:-keep] if keep > 0 else []:
        old.unlink(missing_ok=True)
    return path


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load one checkpoint file, with a one-line error when it is unreadable."""
    path = Path(path)
    try:
        return torch.load(path, map_location=map_location, weights_only=False)
    except FileNotFoundError:
        raise UserError(f"{path}: checkpoint not found") from None
    except (RuntimeError, EOFError, OSError, ValueError) as exc:
        raise UserError(f"{path}: unreadable checkpoint ({exc}); delete it to resume from the one before") from None


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    """The newest complete checkpoint of a run, or None."""
    found = list_checkpoints(run_dir)
    return found[-1][1] if found else None


def load_final_or_latest(run_dir: str | os.PathLike, final_name: str, kind: str,
                         map_location: str | torch.device = "cpu") -> tuple[Path, dict[str, Any]]:
    """(path, contents) of a run's final model file, else of its latest checkpoint.

    ``kind`` names the run in the error ("pretraining", "online") when it has neither.
    """
    run_dir = Path(run_dir)
    path = run_dir / final_name
    if not path.exists():
        path = latest_checkpoint(run_dir)
        if path is None:
            raise UserError(f"{run_dir}: no {final_name} and no checkpoint; is this a{'n' if kind[0] in 'aeiou' else ''} "
                            f"{kind} run directory?")
    return path, load_checkpoint(path, map_location=map_location)


def finished_run_summary(run_dir: str | os.PathLike, summary_file: str, model_file: str, count_key: str,
                         target: int) -> dict[str, Any] | None:
    """The ``summary_file`` of a run that already finished ``target`` steps (``summary[count_key]``),
    with its ``model_file`` written; None when the run has more to do (or never finished)."""
    run_dir = Path(run_dir)
    try:
        summary = json.loads((run_dir / summary_file).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(summary, dict) or summary.get("finished") is not True or not (run_dir / model_file).is_file():
        return None
    count = summary.get(count_key)
    return summary if isinstance(count, int) and count >= target else None


def check_run_dir(cfg: PretrainConfig, run_dir: Path, resume: bool, may_change: str,
                  config_file: str = "config.yaml") -> None:
    """Refuse a run directory that does not fit the request, with a one-line UserError.

    ``resume``: RUN must hold ``config_file``, equal to ``cfg`` except for the dotted key ``may_change``
    (e.g. "train.steps", which may grow). A new run: RUN must not already hold a config or a checkpoint.
    """
    saved = run_dir / config_file
    if resume:
        if not saved.exists():
            raise UserError(f"{run_dir}: nothing to resume (no {config_file}); drop --resume to start a new run")
        a, b = config_to_dict(load_config(saved)), config_to_dict(cfg)
        section, key = may_change.split(".")
        a[section].pop(key), b[section].pop(key)  # may change on resume; anything else would change the run
        if a != b:
            diffs = [f"{sec}.{k}" for sec in a for k in a[sec] if a[sec].get(k) != b.get(sec, {}).get(k)]
            raise UserError(f"{saved}: the resumed run was made with different settings ({', '.join(diffs[:5])}); "
                            f"resume with the same config (only {may_change} may change)")
        return
    if run_dir.exists() and (saved.exists() or latest_checkpoint(run_dir) is not None):
        raise UserError(f"{run_dir}: already holds a run; pass --resume to continue it or choose another --out")
