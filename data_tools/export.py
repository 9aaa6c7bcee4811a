"""``data-tools export``: leave our format for others (OGBench-compatible .npz)."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np

from vision_mscp.atomic import atomic_output_file
from vision_mscp.data.dataset import open_dataset
from vision_mscp.errors import UserError


def export_npz(path: str | os.PathLike, out: str | os.PathLike, compress: bool = False,
               with_sidecar: bool = False) -> Path:
    """Write ``observations`` uint8 (N,H,W,3) and ``terminals`` (N,) (1 on each episode's last frame).

    With ``with_sidecar`` the ground-truth arrays are added under their own names.
    """
    ds = open_dataset(path)
    out = Path(out)
    if out.suffix != ".npz":
        raise UserError(f"{out}: the output of --format npz must end in .npz")
    terminals = np.zeros(ds.num_frames, dtype=np.uint8)
    terminals[ds.episodes.stops - 1] = 1
    arrays = {"observations": np.asarray(ds.frames), "terminals": terminals}
    if with_sidecar:
        for name in ds.sidecar_names:
            if name in arrays:
                raise UserError(f"{ds.root}: sidecar {name!r} clashes with an export key; rename it")
            arrays[name] = np.asarray(ds.sidecar(name))
    if out.exists() and not out.is_file():
        raise UserError(f"{out}: is a folder, not a file; choose another --out (nothing was touched)")
    try:
        with atomic_output_file(out) as tmp:
            # np.savez appends .npz to names without it; our temporary name already ends in .npz
            (np.savez_compressed if compress else np.savez)(tmp, **arrays)
    except OSError as exc:
        if exc.errno != errno.ENOSPC:
            raise
        raise UserError(f"{out}: no space left on the device; free some space and export again "
                        "(nothing was written)") from None
    return out
