"""The LeRobot layout that both sides share: the versions read, the file-name templates, the feature schema.

See :mod:`data_tools.lerobot` for the v3.0 and v2.1 layouts (``lerobot/datasets/utils.py``;
docs/interchange.md).
"""

from __future__ import annotations

import numpy as np

#: the ``codebase_version`` s that ``data-tools ingest`` reads
SUPPORTED_VERSIONS = ("v3.0", "v2.1")
INFO_PATH = "meta/info.json"
_LEGACY_INFO_PATH = "meta_data/info.json"  # LeRobot v1.x
#: per-frame columns that place a row (never sidecars): LeRobot's DEFAULT_FEATURES
BOOKKEEPING_COLUMNS = ("index", "episode_index", "frame_index", "timestamp", "task_index")
#: values a row of a sidecar may hold (as for .npz ground truth)
MAX_ROW_VALUES = 256
_ROOT_SEARCH_DEPTH = 5  # videos/<key>/chunk-000/file-000.mp4 lies 4 folders below its root

# What export writes (LeRobot v3.0's defaults, lerobot/datasets/utils.py)
IMAGE_KEY = "observation.image"
DEFAULT_TASK = "reach the goal"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
#: the file that marks a folder as written by ``data-tools export --format lerobot`` (and lists its files)
EXPORT_MARKER = "meta/data_tools_export.json"
#: LeRobot feature <- our sidecars, first found wins (``action`` / ``observation_state``: a LeRobot ingest)
EXPORT_COLUMNS = (("action", ("actions", "action")), ("observation.state", ("state", "observation_state")))


def _feature(key: str, arr: np.ndarray) -> dict:
    """LeRobot's description of a per-frame column: dtype, shape ([1] for one value a frame), names."""
    if arr.ndim == 1:
        return {"dtype": str(arr.dtype), "shape": [1], "names": None}
    short = key.rsplit(".", 1)[-1]
    return {"dtype": str(arr.dtype), "shape": [int(arr.shape[1])], "names": [f"{short}_{i}" for i in range(arr.shape[1])]}

