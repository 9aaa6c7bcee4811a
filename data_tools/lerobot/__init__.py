"""LeRobot datasets: read v3.0 and v2.1 (``data-tools ingest ROOT``), write v3.0 (``data-tools export --format lerobot``).

The layouts, as LeRobot publishes them (``lerobot/datasets/utils.py``; docs/interchange.md):

* **v3.0**: many episodes per file. ``data/chunk-XXX/file-XXX.parquet`` holds one row per frame
  (``index``, ``episode_index``, ``frame_index``, ``timestamp``, ``task_index``, ``action``,
  ``observation.state``, ...); each camera (a feature of dtype ``video``) is one MP4 per chunk file,
  ``videos/<key>/chunk-XXX/file-XXX.mp4``, episodes one after another; ``meta/episodes/chunk-XXX/
  file-XXX.parquet`` has a row per episode with its ``length`` and, per camera,
  ``videos/<key>/{chunk_index, file_index, from_timestamp, to_timestamp}``: where in which file it
  lies. LeRobot reads frame ``t`` of an episode at ``from_timestamp + timestamp`` seconds.
* **v2.1**: one parquet and one MP4 per camera and episode (``data/chunk-000/episode_000000.parquet``,
  ``videos/chunk-000/<key>/episode_000000.mp4``) and ``meta/episodes.jsonl`` (``length`` of each).

Both have ``meta/info.json`` with ``codebase_version``, ``fps``, ``features`` and the ``data_path`` /
``video_path`` templates. Reading keeps every episode: the frames of one camera (``--camera``,
default the first video feature), cut at ``round(from_timestamp * fps)`` .. ``round(to_timestamp *
fps)`` and checked against the episode's ``length`` and the decoded frames' own timestamps; and
every numeric per-frame column as a sidecar, aligned with the frames. Anything inconsistent is a
one-line :class:`~data_tools.readers.BadSourceError` naming the file and the episode.

The package, by concern: :mod:`~data_tools.lerobot.format` (the layout: versions, file-name
templates, feature schema), :mod:`~data_tools.lerobot.reader` (recognising a root; reading v3.0 and
v2.1: episodes, columns), :mod:`~data_tools.lerobot.decode` (the frames, into a part file of an
ingest) and :mod:`~data_tools.lerobot.writer` (the v3.0 export).
"""

from data_tools.lerobot.decode import decode_lerobot
from data_tools.lerobot.format import (
    BOOKKEEPING_COLUMNS,
    CHUNKS_SIZE,
    DATA_PATH,
    DEFAULT_TASK,
    EPISODES_PATH,
    EXPORT_COLUMNS,
    EXPORT_MARKER,
    IMAGE_KEY,
    INFO_PATH,
    MAX_ROW_VALUES,
    SUPPORTED_VERSIONS,
    VIDEO_PATH,
)
from data_tools.lerobot.reader import (
    Episode,
    LeRobotDataset,
    column_to_numpy,
    enclosing_lerobot_root,
    is_lerobot_root,
    read_lerobot,
    sidecar_name,
)
from data_tools.lerobot.writer import check_export_target, export_lerobot

__all__ = [
    "BOOKKEEPING_COLUMNS",
    "CHUNKS_SIZE",
    "DATA_PATH",
    "DEFAULT_TASK",
    "EPISODES_PATH",
    "EXPORT_COLUMNS",
    "EXPORT_MARKER",
    "IMAGE_KEY",
    "INFO_PATH",
    "MAX_ROW_VALUES",
    "SUPPORTED_VERSIONS",
    "VIDEO_PATH",
    "Episode",
    "LeRobotDataset",
    "check_export_target",
    "column_to_numpy",
    "decode_lerobot",
    "enclosing_lerobot_root",
    "export_lerobot",
    "is_lerobot_root",
    "read_lerobot",
    "sidecar_name",
]
