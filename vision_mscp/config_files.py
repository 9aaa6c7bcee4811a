"""Finding and reading config files: the configs that ship in the package, found by name, and YAML
read with one-line errors. (The config schema itself is :mod:`vision_mscp.config`.)"""

from __future__ import annotations

import importlib.resources
import os
from pathlib import Path
from typing import Any

import yaml

from vision_mscp.errors import UserError

# The packaged configs' folders: configs for pretrain/online, experiments/ for vision-mscp experiment.
_PACKAGED_SUBDIR = {"config": "", "experiment": "experiments"}


def packaged_configs_dir() -> Path:
    """The folder of the configs that ship in the package (``vision_mscp/configs``)."""
    return Path(str(importlib.resources.files("vision_mscp") / "configs"))


def packaged_config_names(what: str = "config") -> list[str]:
    """The names ``--config NAME`` accepts ("config"), or those of the packaged experiments ("experiment")."""
    folder = packaged_configs_dir() / _PACKAGED_SUBDIR.get(what, "")
    return sorted(p.stem for p in folder.glob("*.yaml"))


def resolve_config_path(path: str | os.PathLike, what: str = "config") -> Path:
    """``path`` when it is a file; else a packaged config found by name, or a one-line UserError.

    A value that is not an existing file and has no path separator is a packaged name, with or without
    ``.yaml``: ``procgen_maze_cpu`` is ``vision_mscp/configs/procgen_maze_cpu.yaml``; for an experiment
    (``what="experiment"``) ``table2_cpu`` is ``vision_mscp/configs/experiments/table2_cpu.yaml``.
    ``experiments/table2_cpu`` also finds that file when no such path exists here. Any other value is
    returned as it is (reading it reports a missing file).
    """
    given = Path(path)
    if given.is_file():
        return given
    text = os.fspath(path)
    stem = text[: -len(".yaml")] if text.endswith(".yaml") else text
    root = packaged_configs_dir()
    if not any(sep and sep in text for sep in ("/", os.sep, os.altsep)):
        candidate = root / _PACKAGED_SUBDIR.get(what, "") / f"{stem}.yaml"
        if stem and candidate.is_file():
            return candidate
        names = ", ".join(packaged_config_names(what))
        raise UserError(f"{text}: no such {what} file, nor a packaged {what} of that name "
                        f"(packaged: {names}); give a path or one of these names")
    parts = Path(stem).parts
    if len(parts) == 2 and parts[0] == _PACKAGED_SUBDIR["experiment"] and not given.exists():
        candidate = root / parts[0] / f"{parts[1]}.yaml"
        if candidate.is_file():
            return candidate
    return given


def read_yaml(path: str | os.PathLike, what: str = "config") -> Any:
    """The parsed YAML of a file; a missing, unreadable or malformed file is a one-line UserError.

    A config (``what="config"``) may be a packaged name (:func:`resolve_config_path`):
    ``read_yaml("procgen_maze_cpu")``. Other files (an experiment: its relative paths resolve against
    its folder) are paths; their readers call :func:`resolve_config_path` first to accept names.
    """
    path = resolve_config_path(path) if what == "config" else Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise UserError(f"{path}: {what} file not found; check the path") from None
    except OSError as e:
        raise UserError(f"{path}: cannot read the {what} ({e.strerror}); check permissions") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise UserError(f"{path}: invalid YAML{where}; fix the syntax") from None
