"""Array sources (``.npy`` / ``.npz``): their frames, their per-step ground truth, their pixel values.

:func:`_iter_array` is the frame iterator of :func:`data_tools.readers.decode_source` for an array
file: an ``.npy`` of frames, or an ``.npz`` (OGBench's layout among others) whose frame array is
found by name, cut into episodes by its ``terminals`` and whose other per-step arrays become the
sidecar. Problems are :class:`~data_tools.readers.BadSourceError` s naming the file.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from data_tools.export import PLACEHOLDER_KEY
from data_tools.sources import BadSourceError, SourceMeta

# npz keys read as frames, in order of preference, when there is no OGBench 'observations'.
_FRAME_KEYS = ("observations", "frames", "images", "obs", "pixels")
# npz keys that never become sidecars.
_NOT_SIDECAR = {"observations", "next_observations", "terminals", "frames", "images", "obs", "pixels"}


def _iter_array(path: Path, meta: SourceMeta) -> Iterator[np.ndarray]:
    """The frames of an .npy or .npz file as uint8 (:func:`array_pixel_converter`); an npz's terminals and
    per-step arrays go to ``meta``."""

    try:
        if path.suffix.lower() == ".npy":
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        else:
            with np.load(path, allow_pickle=False) as z:
                keys = list(z.keys())
                key = next((k for k in _FRAME_KEYS if k in keys), None)
                if key is None and len(keys) == 1:
                    key = keys[0]
                if key is None:
                    raise BadSourceError(
                        f"{path}: no frame array found (keys: {', '.join(keys) or 'none'}); "
                        f"name it one of {', '.join(_FRAME_KEYS)}"
                    )
                arr = z[key]
                n = len(arr)
                if "terminals" in keys:
                    meta.terminals = np.asarray(z["terminals"]).reshape(-1)
                    if len(meta.terminals) != n:
                        raise BadSourceError(f"{path}: 'terminals' has {len(meta.terminals)} entries for {n} frames")
                _read_npz_sidecar(z, keys, key, n, path, meta)
    except BadSourceError:
        raise
    except (ValueError, OSError, EOFError) as exc:
        raise BadSourceError(f"{path}: cannot read the array file ({exc}); re-save it with numpy") from None
    except Exception as exc:  # zipfile.BadZipFile and friends
        raise BadSourceError(f"{path}: cannot read the array file ({type(exc).__name__}: {exc}); re-save it with numpy") from None
    if arr.ndim not in (3, 4) or (arr.ndim == 4 and arr.shape[3] not in (1, 3, 4)):
        raise BadSourceError(f"{path}: array shape {arr.shape} is not (N,H,W), (N,H,W,1), (N,H,W,3) or (N,H,W,4)")
    to_pixels = array_pixel_converter(arr, path)
    for i in range(len(arr)):
        yield to_pixels(arr[i])


def _placeholder_flag(z) -> bool:
    """Whether an npz says its ``actions`` are a placeholder (``data-tools export`` of a dataset without actions)."""
    if PLACEHOLDER_KEY not in z.files:
        return False
    flag = z[PLACEHOLDER_KEY]
    return flag.ndim == 0 and flag.dtype.kind in "biu" and bool(flag)


def _read_npz_sidecar(z, keys: list[str], frame_key: str, n: int, path: Path, meta: SourceMeta) -> None:
    """Keep each per-step array of an npz (OGBench's actions, qpos, qvel, ...) as ground truth in ``meta.sidecar``.

    A per-step array is numeric, has one row per frame (first dimension ``n``) and at most 256 values
    a row. Every other key is left out and listed, with the reason, in ``meta.skipped_keys`` (the
    ingest summary notes them); so are placeholder actions (``actions_placeholder`` set by
    ``data-tools export``), which were never taken.
    """

    placeholder = _placeholder_flag(z)
    for k in keys:
        if k == frame_key or k == "terminals":
            continue
        if k == PLACEHOLDER_KEY and placeholder:
            continue
        if k == "actions" and placeholder:
            meta.skipped_keys.append((k, f"a placeholder ('{PLACEHOLDER_KEY}' is set), not actions that were taken"))
            continue
        if k == "next_observations":
            meta.skipped_keys.append((k, "derived from the observations (OGBench's loader rebuilds it)"))
            continue
        if k in _NOT_SIDECAR:
            meta.skipped_keys.append((k, f"frames besides {frame_key!r}, which were ingested"))
            continue
        v = z[k]
        if v.ndim == 0:
            meta.skipped_keys.append((k, "a single value, not one per step"))
        elif len(v) != n:
            meta.skipped_keys.append((k, f"first dimension {len(v)}, not the {n} steps of {frame_key!r}"))
        elif v.dtype.kind not in "biuf":
            meta.skipped_keys.append((k, f"dtype {v.dtype} is not numeric"))
        elif int(np.prod(v.shape[1:])) > 256:
            meta.skipped_keys.append((k, f"{int(np.prod(v.shape[1:]))} values a step, more than the 256 of ground "
                                         "truth (frames?)"))
        else:
            if not re.fullmatch(r"[A-Za-z0-9_]+", k):
                raise BadSourceError(f"{path}: array {k!r} would become ground truth, but its name is not "
                                     "plain (letters, digits, underscores); rename it and save the file again")
            meta.sidecar[k] = np.asarray(v)


def array_pixel_converter(arr: np.ndarray, path: Path) -> Callable[[np.ndarray], np.ndarray]:
    """How every frame of one array source becomes uint8, decided once from the whole array.

    uint8, uint16 (shifted down) and bool frames keep their meaning. Float frames must be finite and lie
    in [0, 1] (scaled by 255) or, where any value exceeds 1, in [0, 255]; other integers in [0, 255].
    Anything else is a :class:`BadSourceError` naming the first frame at fault.
    """

    kind = arr.dtype.kind
    if arr.dtype in (np.uint8, np.uint16, np.bool_) or len(arr) == 0:
        return lambda frame: frame
    if kind not in "iuf":
        raise BadSourceError(f"{path}: pixel type {arr.dtype} is not supported; save the frames as uint8")
    lo, hi = np.inf, -np.inf
    chunk = max(1, (16 << 20) // max(1, arr[0].nbytes))
    for start in range(0, len(arr), chunk):
        block = np.asarray(arr[start : start + chunk])
        if kind == "f":
            finite = np.isfinite(block).reshape(len(block), -1).all(axis=1)
            if not finite.all():
                i = start + int(np.flatnonzero(~finite)[0])
                raise BadSourceError(f"{path}: frame {i}: NaN or infinite pixel values; fix or drop that frame "
                                     "and save the file again")
        per_frame_min = block.reshape(len(block), -1).min(axis=1)
        if kind in "iu" and (per_frame_min < 0).any():
            i = start + int(np.flatnonzero(per_frame_min < 0)[0])
            raise BadSourceError(f"{path}: frame {i}: negative pixel values ({block[i - start].min()}); integer "
                                 "frames must lie in 0-255: rescale them and save the file again")
        lo, hi = min(lo, float(per_frame_min.min())), max(hi, float(block.max()))
    if kind in "iu":
        if hi > 255:
            raise BadSourceError(f"{path}: pixel values reach {hi:g}; {arr.dtype} frames must lie in 0-255 (uint16 "
                                 "frames are 16-bit): rescale them and save the file again")
        return lambda frame: frame.astype(np.uint8)
    if lo < 0 or hi > 255:
        raise BadSourceError(f"{path}: float pixel values span [{lo:g}, {hi:g}]; float frames must lie in [0, 1] or "
                             "[0, 255]: rescale them and save the file again")
    scale = 255.0 if hi <= 1.0 else 1.0  # one scale for the whole recording, never frame by frame
    return lambda frame: np.clip(frame.astype(np.float64) * scale + 0.5, 0, 255).astype(np.uint8)
