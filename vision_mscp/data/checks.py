"""Checks on a dataset folder: everything wrong with it (``data-tools check``), and whether it may be replaced."""

from __future__ import annotations

import json
import os
from pathlib import Path

from vision_mscp.data.dataset import open_dataset
from vision_mscp.data.layout import INFO_FILE, dataset_file_names, read_info, sha256_file, written_by_us
from vision_mscp.errors import DatasetError, UserError


def verify_dataset(path: str | os.PathLike, checksums: bool = True) -> list[str]:
    """Every problem found in a dataset, one line each (empty when it is sound).

    Checks what :func:`open_dataset` checks, then each listed file's size and sha256.
    """
    root = Path(path)
    problems: list[str] = []
    try:
        ds = open_dataset(root, checksums=False)
        info = ds.info
    except DatasetError as exc:
        problems.append(str(exc))
        try:
            info = read_info(root)
        except DatasetError:
            return problems
    for rel, meta in info.get("files", {}).items():
        fp = root / rel
        if any(p.startswith(f"{fp}:") for p in problems):
            continue  # already reported by the structural checks
        if not fp.exists():
            problems.append(f"{fp}: missing")
            continue
        size = fp.stat().st_size
        if size != meta.get("bytes"):
            problems.append(f"{fp}: size {size} bytes, expected {meta.get('bytes')}")
            continue
        if checksums and sha256_file(fp) != meta.get("sha256"):
            problems.append(f"{fp}: sha256 mismatch (contents changed or corrupted)")
    return problems


def check_replaceable_dataset(path: str | os.PathLike, flag: str = "--overwrite") -> None:
    """Raise a :class:`UserError` unless replacing ``path`` would delete only a dataset of ours.

    ``path`` must be a real folder (not a link, not a file) whose ``meta/info.json`` was written by
    :class:`DatasetWriter`, holding nothing but that dataset's own files; anything else would be
    lost by a replacement, so it is refused before anything is touched.
    """
    root = Path(path)
    if root.is_symlink():
        raise UserError(f"{root}: is a symbolic link; {flag} replaces only a dataset folder: give the folder itself "
                        f"({os.path.realpath(root)}) or another path (nothing was touched)")
    if not root.is_dir():
        raise UserError(f"{root}: is a file, not a dataset folder; choose another output path (nothing was touched)")
    if not written_by_us(root):
        raise UserError(f"{root}: not a vision-mscp dataset (no {INFO_FILE} written by data-tools); {flag} replaces "
                        "only a dataset: move the folder away or choose another output path (nothing was touched)")
    ours = dataset_file_names(json.loads((root / INFO_FILE).read_text()))
    folders = {str(Path(n).parent) for n in ours} - {"."}
    for dirpath, dirnames, filenames in os.walk(root):
        rel_dir = Path(dirpath).relative_to(root)
        for name in sorted(dirnames) + sorted(filenames):
            rel = (rel_dir / name).as_posix()
            is_dir = name in dirnames and not (Path(dirpath) / name).is_symlink()
            if (rel in folders) if is_dir else (rel in ours):
                continue
            if not is_dir and name.startswith(".tmp-") and any(  # a killed atomic write of one of our files
                    name.startswith(f".tmp-{Path(n).name}.") and str(Path(n).parent) == str(rel_dir) for n in ours):
                continue
            raise UserError(f"{root / rel}: is not part of the dataset {root}, and {flag} would delete it; move it "
                            "out of the dataset folder first (nothing was touched)")
