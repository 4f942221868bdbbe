"""Datasets over drpose-shards directories (docs/shard-format.md)."""

from .shards import (
    DatasetIndex,
    FrameDataset,
    InstanceDataset,
    ShardFormatError,
    ShardInfo,
    backproject_pixels,
    collate_instances,
    normalize_observed,
    read_dataset,
    resample_indices,
)

__all__ = [
    "DatasetIndex",
    "FrameDataset",
    "InstanceDataset",
    "ShardFormatError",
    "ShardInfo",
    "backproject_pixels",
    "collate_instances",
    "normalize_observed",
    "read_dataset",
    "resample_indices",
]
