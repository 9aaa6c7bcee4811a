"""Checkpoints that resume exactly: model, optimisers, every RNG, the step, written atomically.

Checkpoints and model files hold tensors and plain data only (numbers, strings, lists, tuples
and dicts; RNG states as :func:`rng_state` writes them), and are read with
``torch.load(weights_only=True)``: a file with any other Python object in it is refused, never run.

A checkpoint is one ``torch.save`` file, ``RUN/checkpoints/step_00001000.pt``, written to a
temporary name and renamed; ``RUN/checkpoints/latest`` names the newest. The last ``keep``
checkpoints are kept. Loading checks that the file is complete and says plainly when not.
"""

from __future__ import annotations

import errno
import json
import os
import pickle
import random
import re
import shutil
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vision_mscp.atomic import atomic_output_file, atomic_write_text
from vision_mscp.config import RunConfig, config_to_dict, load_config
from vision_mscp.errors import UserError

CHECKPOINT_DIR = "checkpoints"
_NAME = re.compile(r"^step_(\d{8,})\.pt$")


_ARRAY_KEY = "__ndarray__"
_PLAIN_SCALARS = (bool, int, float, str, bytes, type(None))


def encode_arrays(obj: Any) -> Any:
    """``obj`` with every NumPy array turned into ``{"__ndarray__": values, "dtype": "<u4"}`` (plain data).

    For RNG states (an MT19937 key is a uint32 array); :func:`decode_arrays` gives the arrays back, bit for bit.
    """
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            raise TypeError(f"only numeric arrays are stored as plain data, got dtype {obj.dtype}")
        return {_ARRAY_KEY: obj.tolist(), "dtype": obj.dtype.str, "shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: encode_arrays(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(encode_arrays(v) for v in obj)
    return obj


def decode_arrays(obj: Any) -> Any:
    """Inverse of :func:`encode_arrays`."""
    if isinstance(obj, dict):
        if _ARRAY_KEY in obj:
            return np.asarray(obj[_ARRAY_KEY], dtype=np.dtype(obj["dtype"])).reshape(obj["shape"])
        return {k: decode_arrays(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(decode_arrays(v) for v in obj)
    return obj


def plain_data(obj: Any, where: str = "checkpoint") -> Any:
    """``obj`` as tensors and plain containers only (what ``torch.load(weights_only=True)`` reads back).

    NumPy scalars become Python numbers and NumPy arrays tensors; any other object is a TypeError
    naming where it sits, so nothing that would need pickle (and could run code) is ever saved.
    """
    if isinstance(obj, (torch.Tensor, *_PLAIN_SCALARS)):
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            raise TypeError(f"{where}: a {obj.dtype} array cannot be stored as plain data")
        return torch.from_numpy(np.ascontiguousarray(obj).copy())
    if isinstance(obj, dict):
        return {k: plain_data(v, f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(plain_data(v, f"{where}[{i}]") for i, v in enumerate(obj))
    raise TypeError(f"{where}: a {type(obj).__module__}.{type(obj).__qualname__} is not plain data; "
                    "checkpoints hold only tensors, numbers, strings and lists, tuples and dicts of them")


def rng_state(numpy_generators: dict[str, np.random.Generator] | None = None) -> dict[str, Any]:
    """Every random state a run depends on, as plain data: python, numpy global, torch CPU (and CUDA),
    named generators (their bit generators' states, arrays as :func:`encode_arrays` writes them)."""
    state = {
        "python": random.getstate(),  # (version, tuple of ints, float or None)
        "numpy_global": encode_arrays(np.random.get_state(legacy=False)),  # noqa: NPY002 - third-party code may use it
        "torch_cpu": torch.get_rng_state(),
        "generators": {k: encode_arrays(g.bit_generator.state) for k, g in (numpy_generators or {}).items()},
    }
    if torch.cuda.is_available():
        state["torch_cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any], numpy_generators: dict[str, np.random.Generator] | None = None) -> None:
    """Restore what :func:`rng_state` captured."""
    version, internal, gauss = state["python"]
    random.setstate((int(version), tuple(int(x) for x in internal), gauss))
    np.random.set_state(decode_arrays(state["numpy_global"]))  # noqa: NPY002
    torch.set_rng_state(state["torch_cpu"])
    if "torch_cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["torch_cuda"])
    for name, gen in (numpy_generators or {}).items():
        if name in state["generators"]:
            gen.bit_generator.state = decode_arrays(state["generators"][name])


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


def save_torch_file(blob: dict[str, Any], path: str | os.PathLike) -> None:
    """``torch.save`` ``blob`` to ``path`` atomically; a full disk is an ``OSError(ENOSPC)`` naming ``path``.

    (PyTorch's archive writer reports a failed write as a RuntimeError; the previous file stays.)
    """
    path = Path(path)
    try:
        with atomic_output_file(path) as tmp:
            torch.save(blob, tmp)
    except RuntimeError as exc:
        if "write" not in str(exc).lower():
            raise
        free = shutil.disk_usage(path.parent).free
        raise OSError(errno.ENOSPC if free < (64 << 20) else errno.EIO,
                      f"could not be written ({_first_sentence(exc)})", str(path)) from None


def save_checkpoint(run_dir: str | os.PathLike, step: int, state: dict[str, Any], keep: int = 3) -> Path:
    """Write ``state`` (plus the step) atomically; prune to the newest ``keep`` checkpoints."""
    path = checkpoint_path(run_dir, step)
    save_torch_file(plain_data({"step": int(step), **state}), path)
    atomic_write_text(path.parent / "latest", path.name + "\n")
    for _, old in list_checkpoints(run_dir)[:-keep] if keep > 0 else []:
        old.unlink(missing_ok=True)
    return path


def _numpy_array_globals() -> list[Any]:
    """What a pickled NumPy array needs (checkpoints of earlier versions held RNG states as arrays):
    array data only; the elements of an object array would still go through the restricted loader."""
    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # NumPy 1.x
        from numpy.core.multiarray import _reconstruct  # type: ignore[no-redef]
    numeric_dtypes = {type(np.dtype(code)) for code in np.typecodes["AllInteger"] + np.typecodes["AllFloat"] + "?"}
    return [_reconstruct, np.ndarray, np.dtype, *sorted(numeric_dtypes, key=str)]


_ZIP_MAGIC = b"PK\x03\x04"
_UNSUPPORTED_GLOBAL = re.compile(r"Unsupported global: GLOBAL ([\w.]+)")


def _first_sentence(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text.split(". ")[0][:160]


def load_weights(module: torch.nn.Module, state: dict[str, Any], source: str | os.PathLike) -> None:
    """``module.load_state_dict(state)``, with a one-line UserError naming ``source`` when the weights do not fit.

    They do not fit when the file was written by a version of this code with other networks, or for another
    config (the config stored beside them builds the networks, so that is a file from elsewhere or edited).
    """
    try:
        module.load_state_dict(state)
    except RuntimeError as e:
        detail = " ".join(str(e).split())
        raise UserError(f"{source}: its weights do not fit the networks that its config builds ({detail[:200]}); "
                        "it was written by another version of vision-mscp or changed since: rerun the command "
                        "that wrote it") from None


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load one checkpoint or model file: tensors and plain data only (``weights_only=True``).

    A file holding any other Python object is refused without running it, and a file that is
    empty, truncated, not a ``torch.save`` archive or unreadable gets a one-line :class:`UserError`.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except FileNotFoundError:
        raise UserError(f"{path}: checkpoint not found") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot be read ({_first_sentence(exc)})") from None
    if head != _ZIP_MAGIC:
        what = "empty" if not head else "not a file written by torch.save (no zip archive header)"
        raise UserError(f"{path}: {what}; it is not a vision-mscp checkpoint or model: use one written by vision-mscp, "
                        "or delete it to resume from the checkpoint before")
    try:
        with zipfile.ZipFile(path) as z:
            z.infolist()
    except (zipfile.BadZipFile, OSError) as exc:
        raise UserError(f"{path}: truncated or damaged ({_first_sentence(exc)}); delete it to resume from the "
                        "checkpoint before, or write it again") from None
    try:
        with torch.serialization.safe_globals(_numpy_array_globals()):
            blob = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        found = _UNSUPPORTED_GLOBAL.search(str(exc))
        if found:
            raise UserError(f"{path}: holds a Python object ({found.group(1)}) besides tensors and plain data; it was "
                            "not loaded, since loading it could run code: use a file written by vision-mscp") from None
        raise UserError(f"{path}: unreadable checkpoint ({_first_sentence(exc)}); delete it to resume from the one "
                        "before") from None
    except (RuntimeError, EOFError, OSError, ValueError, KeyError, IndexError, TypeError, AttributeError) as exc:
        raise UserError(f"{path}: unreadable checkpoint ({_first_sentence(exc)}); delete it to resume from the one "
                        "before") from None
    if not isinstance(blob, dict):
        raise UserError(f"{path}: holds a {type(blob).__name__}, not a vision-mscp checkpoint (a dict); use a file "
                        "written by vision-mscp")
    return blob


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


#: dotted config keys that change a run's speed, not the run: any resume may change them
SPEED_ONLY_KEYS = ("train.threads",)


def check_run_dir(cfg: RunConfig, run_dir: Path, resume: bool, may_change: str,
                  config_file: str = "config.yaml") -> None:
    """Refuse a run directory that does not fit the request, with a one-line UserError.

    ``resume``: RUN must hold ``config_file``, equal to ``cfg`` except for the dotted key ``may_change``
    (e.g. "train.steps", which may grow) and :data:`SPEED_ONLY_KEYS`. A new run: RUN must not already hold a
    config or a checkpoint.
    """
    saved = run_dir / config_file
    if run_dir.exists() and not run_dir.is_dir():
        raise UserError(f"{run_dir}: is a file, not a run directory; choose another --out (nothing was touched)")
    if resume:
        if not saved.exists():
            raise UserError(f"{run_dir}: nothing to resume (no {config_file}); drop --resume to start a new run")
        a, b = config_to_dict(load_config(saved)), config_to_dict(cfg)
        free = (may_change, *SPEED_ONLY_KEYS)
        for section, key in (k.split(".") for k in free):  # may change on resume; anything else would change the run
            a[section].pop(key, None), b[section].pop(key, None)
        if a != b:
            diffs = [f"{sec}.{k}" for sec in a for k in a[sec] if a[sec].get(k) != b.get(sec, {}).get(k)]
            raise UserError(f"{saved}: the resumed run was made with different settings ({', '.join(diffs[:5])}); "
                            f"resume with the same config (only {' and '.join(free)} may change)")
        return
    if run_dir.exists() and (saved.exists() or latest_checkpoint(run_dir) is not None):
        raise UserError(f"{run_dir}: already holds a run; pass --resume to continue it or choose another --out")
