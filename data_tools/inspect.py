"""``data-tools inspect`` and ``data-tools check``: what a dataset holds, and whether it is sound."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from vision_mscp.data import open_dataset, verify_dataset


def describe(path: str | os.PathLike) -> dict[str, Any]:
    """A JSON-ready description: counts, frame size, episode-length distribution, provenance."""
    ds = open_dataset(path)
    lengths = ds.episodes.lengths
    q = np.percentile(lengths, [0, 25, 50, 75, 100]) if len(lengths) else np.zeros(5)
    info = ds.info
    return {
        "path": str(ds.root),
        "schema_version": info["schema_version"],
        "frames": ds.num_frames,
        "episodes": ds.num_episodes,
        "height": ds.frame_shape[0],
        "width": ds.frame_shape[1],
        "channels": ds.frame_shape[2],
        "fps": ds.fps,
        "bytes": int(sum(f["bytes"] for f in info["files"].values())),
        "episode_length": {
            "min": int(q[0]), "p25": float(q[1]), "median": float(q[2]), "p75": float(q[3]), "max": int(q[4]),
            "mean": float(lengths.mean()) if len(lengths) else 0.0,
        },
        "sidecar": info.get("sidecar", {}),
        "sources": info.get("sources", []),
        "writer": info.get("writer", {}),
    }


def _sidecar_text(sidecar: dict[str, Any]) -> str:
    parts = [f"{name} {tuple(meta['shape'])} {meta['dtype']}" for name, meta in sidecar.items()]
    return ", ".join(parts) or "none"


def format_description(d: dict[str, Any], max_sources: int = 10) -> str:
    el = d["episode_length"]
    lines = [
        f"dataset   {d['path']}",
        f"frames    {d['frames']:,} of {d['width']}x{d['height']}x{d['channels']} uint8 ({d['bytes'] / 2**20:,.1f} MiB)",
        f"episodes  {d['episodes']:,}; length min {el['min']}, median {el['median']:g}, mean {el['mean']:.1f}, max {el['max']}",
        f"fps       {d['fps'] if d['fps'] is not None else 'unknown'}",
        f"sidecar   {_sidecar_text(d['sidecar'])}",
        f"written   by {d['writer'].get('tool', '?')} {d['writer'].get('version', '?')} on {d['writer'].get('created', '?')}",
        f"sources   {len(d['sources'])}:",
    ]
    for s in d["sources"][:max_sources]:
        lines.append(
            f"  {s.get('path')}  [{s.get('kind', '?')}] frames {s['frames'][0]}..{s['frames'][1]} "
            f"sha256 {str(s.get('sha256', ''))[:12]}"
        )
    if len(d["sources"]) > max_sources:
        lines.append(f"  ... and {len(d['sources']) - max_sources} more (see --json)")
    return "\n".join(lines)


def check(path: str | os.PathLike) -> list[str]:
    """Problems found (sizes, checksums, structure); empty when the dataset is sound."""
    return verify_dataset(path, checksums=True)
