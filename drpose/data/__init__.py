"""Datasets over drpose-shards directories (docs/shard-format.md).

Members load on first use: ``datagen`` imports :mod:`drpose.data.format` at start-up, and that
must not pull in torch and h5py through this package.
"""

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
    "verify_shards",
]


def __getattr__(name):
    if name in __all__:
        from drpose.data import shards

        return getattr(shards, name)
    raise AttributeError(f"module 'drpose.data' has no attribute {name!r}")
