"""Datasets over drpose-shards directories (docs/shard-format.md).

Members load on first use: ``datagen`` imports :mod:`drpose.data.format` at start-up, and that
must not pull in torch and h5py through this package.
"""

__all__ = [
    "DatasetIndex",
    "DepthNoise",
    "FrameDataset",
    "InstanceCropDataset",
    "InstanceDataset",
    "ObservedPoints",
    "SegmentationDataset",
    "ShardFormatError",
    "ShardInfo",
    "add_depth_noise",
    "collate_instances",
    "normalize_observed",
    "observed_points",
    "read_dataset",
    "resample_indices",
    "verify_shards",
]
_OBSERVED = {"ObservedPoints", "observed_points", "resample_indices"}
_NOISE = {"DepthNoise", "add_depth_noise"}


def __getattr__(name):
    if name in _OBSERVED:
        from drpose.data import observed

        return getattr(observed, name)
    if name in _NOISE:
        from drpose.data import noise

        return getattr(noise, name)
    if name == "InstanceCropDataset":
        from drpose.data import crops

        return crops.InstanceCropDataset
    if name == "SegmentationDataset":
        from drpose.data import segmentation

        return segmentation.SegmentationDataset
    if name in __all__:
        from drpose.data import shards

        return getattr(shards, name)
    raise AttributeError(f"module 'drpose.data' has no attribute {name!r}")
