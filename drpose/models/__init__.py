"""Networks of the DR-Pose pipeline: shape-prior autoencoder, completion (PoinTr variant),
completion-aided deformation, scaled registration, the instance segmenter, and the shared
checkpoint helpers.

``MODEL_REGISTRY`` maps a checkpoint ``kind`` to its network class, for
:func:`build_from_checkpoint`.
"""
from .checkpoint import (
    CheckpointError,
    CheckpointNotFoundError,
    build_from_checkpoint,
    load_checkpoint,
    save_checkpoint,
    unwrap_model,
)
from .common import PresetConfig
from .completion import (
    CompletionConfig,
    CompletionNet,
    CompletionOutput,
    complete_points,
    completion_loss,
)
from .deformation import DeformationConfig, DeformationNet, DeformationOutput, deformation_loss
from .pointnet2 import PointNet2Config, PointNet2MSG
from .points import (
    apply_normalization,
    denormalize_points,
    normalize_points,
    resample_points,
    shuffled_resample_indices,
)
from .prior import PriorOutput, ShapePriorAE, ShapePriorConfig, category_prior, prior_loss
from .registration import (
    RegistrationConfig,
    RegistrationNet,
    RegistrationOutput,
    coarse_nocs_targets,
    pad_clouds,
    prepare_registration_batch,
    registration_loss,
)
from .segmentation import (CropClassifier, CropClassifierConfig, Detections, SegmentationConfig, SegmentationNet,
                           SegmentationOutput, segmentation_loss)

# kind -> network class (built as cls(config), config type in cls.config_class) or
# (config class, factory).
MODEL_REGISTRY: dict[str, object] = {
    "prior": ShapePriorAE,
    "completion": CompletionNet,
    "deformation": DeformationNet,
    "registration": (RegistrationConfig, RegistrationNet),
    "segmentation": SegmentationNet,
    "crop_classifier": CropClassifier,
}

__all__ = [
    "MODEL_REGISTRY",
    "CheckpointError",
    "CheckpointNotFoundError",
    "CompletionConfig",
    "CompletionNet",
    "CompletionOutput",
    "DeformationConfig",
    "DeformationNet",
    "DeformationOutput",
    "PointNet2Config",
    "PointNet2MSG",
    "PresetConfig",
    "PriorOutput",
    "RegistrationConfig",
    "RegistrationNet",
    "RegistrationOutput",
    "CropClassifier",
    "CropClassifierConfig",
    "Detections",
    "SegmentationConfig",
    "SegmentationNet",
    "SegmentationOutput",
    "segmentation_loss",
    "ShapePriorAE",
    "ShapePriorConfig",
    "apply_normalization",
    "build_from_checkpoint",
    "category_prior",
    "complete_points",
    "completion_loss",
    "deformation_loss",
    "denormalize_points",
    "load_checkpoint",
    "normalize_points",
    "prior_loss",
    "pad_clouds",
    "prepare_registration_batch",
    "coarse_nocs_targets",
    "registration_loss",
    "resample_points",
    "save_checkpoint",
    "shuffled_resample_indices",
    "unwrap_model",
]
