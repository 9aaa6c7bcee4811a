"""The passive dataset on disk and the goal-relabelling sampler that reads it.

The dataset is split by concern: :mod:`~vision_mscp.data.layout` (the on-disk format),
:mod:`~vision_mscp.data.writer` (building one atomically), :mod:`~vision_mscp.data.dataset`
(opening one for reading) and :mod:`~vision_mscp.data.checks` (reporting what is wrong with one).
"""

from vision_mscp.data.checks import verify_dataset
from vision_mscp.data.dataset import EpisodeIndex, PassiveDataset, open_dataset
from vision_mscp.data.layout import SCHEMA_VERSION, sha256_file
from vision_mscp.data.sampler import GoalBatch, GoalSampler
from vision_mscp.data.writer import DatasetWriter, write_dataset

__all__ = [
    "SCHEMA_VERSION",
    "DatasetWriter",
    "EpisodeIndex",
    "GoalBatch",
    "GoalSampler",
    "PassiveDataset",
    "open_dataset",
    "sha256_file",
    "verify_dataset",
    "write_dataset",
]
