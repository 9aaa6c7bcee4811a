"""The passive dataset on disk and the goal-relabelling sampler that reads it."""

from vision_mscp.data.dataset import (
    SCHEMA_VERSION,
    DatasetWriter,
    EpisodeIndex,
    PassiveDataset,
    open_dataset,
    sha256_file,
    verify_dataset,
    write_dataset,
)
from vision_mscp.data.sampler import GoalBatch, GoalSampler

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
