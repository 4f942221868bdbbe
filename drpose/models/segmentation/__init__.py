"""Bottom-up instance segmentation of RGB-D frames (docs/networks.md, Segmentation;
Panoptic-DeepLab, Cheng et al., CVPR 2020).

A semantic head (background + C categories), an instance-centre heatmap head and a
per-pixel centre-offset head at stride 4; pixels are grouped to the nearest predicted
centre in post-processing.

Modules: :mod:`.config` (presets, post-processing defaults), :mod:`.net` (input encoding,
the network, its output and upsampling), :mod:`.targets` (heatmap/offset targets from label
maps), :mod:`.losses` (hard-pixel CE + centre MSE + offset L1), :mod:`.postprocess`
(grouping into :class:`Detections`, one-frame :func:`detect`), :mod:`.classifier` (the
per-instance category classifier on full-resolution crops and its input encoding).
"""

from .classifier import (
    CLASSIFIER_PRESETS,
    CropClassifier,
    CropClassifierConfig,
    crop_boxes,
    instance_crops,
    paste_masks,
)
from .plane import frame_height, frame_plane, plane_height
from .config import OUTPUT_STRIDE, SEGMENTATION_PRESETS, SegmentationConfig
from .losses import DEFAULT_LOSS_WEIGHTS, hard_pixel_cross_entropy, segmentation_loss
from .net import (
    RGB_MEAN,
    RGB_STD,
    SegmentationNet,
    SegmentationOutput,
    check_frame_inputs,
    normalize_inputs,
    upsample_output,
)
from .postprocess import (
    Detections,
    detect,
    find_centers,
    group_pixels,
    instances_from_output,
    semantic_argmax,
    window_max,
)
from .targets import grid_coordinates, panoptic_targets, sample_labels

__all__ = [
    "CLASSIFIER_PRESETS",
    "CropClassifier",
    "CropClassifierConfig",
    "crop_boxes",
    "frame_height",
    "frame_plane",
    "instance_crops",
    "paste_masks",
    "plane_height",
    "DEFAULT_LOSS_WEIGHTS",
    "OUTPUT_STRIDE",
    "RGB_MEAN",
    "RGB_STD",
    "SEGMENTATION_PRESETS",
    "Detections",
    "SegmentationConfig",
    "SegmentationNet",
    "SegmentationOutput",
    "check_frame_inputs",
    "detect",
    "find_centers",
    "grid_coordinates",
    "group_pixels",
    "hard_pixel_cross_entropy",
    "instances_from_output",
    "normalize_inputs",
    "panoptic_targets",
    "sample_labels",
    "segmentation_loss",
    "semantic_argmax",
    "upsample_output",
    "window_max",
]
