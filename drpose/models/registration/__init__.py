"""DR-Pose scaled registration network (docs/networks.md, Registration; paper §III-D).

Per instance the network takes the observed points (source, metres, camera frame) and
the deformed prior (target, NOCS units) and predicts, for every coarse source point, a
soft correspondence A over the coarse target points, its NOCS coordinate
NOCS_i = gamma_i * sum_j A_ij t_j and the per-point scaling factor gamma_i.

Pipeline: multi-scale neighbourhoods (:mod:`drpose.models.neighborhood`) -> shared KPFCN
to the coarse level (:mod:`drpose.models.kpconv`) -> sinusoidal position code added once
-> self then cross attention (:mod:`drpose.models.transformer`) -> scale branch (gamma)
and projected dot-product similarity -> row softmax.

Inputs are padded + lengths as in PyTorch3D: (B, N, 3) clouds with (B,) int64 lengths (None:
all N points real); :func:`pad_clouds` pads a list of (Ni, 3).

Modules: :mod:`.config` (presets, network and loss configs), :mod:`.batch` (padding and
lengths, source normalisation, neighbourhood pyramid), :mod:`.heads` (global features, scale head,
soft assignment), :mod:`.net` (the network and its output), :mod:`.losses` (coarse ground
truth, losses).

Choices that differ from the reference (all documented in docs/networks.md):
- the source is centred at its mean and divided by its bounding-box diagonal before the
  backbone (``source_normalization="center_scale"``), so the same KPConv radii and grids
  mean the same relative neighbourhood on both clouds (NOCS objects have diagonal 1).
  Returned coarse and matched points are metric again;
- instance norm per cloud (``norm="cloud"``) so an instance's result does not depend on
  its batch-mates; ``norm="stacked"`` reproduces the reference;
- KPConv divides by the number of real neighbours.
"""

from .batch import RegistrationBatch, pad_clouds, prepare_registration_batch, target_pyramid
from .config import REGISTRATION_PRESETS, RegistrationConfig, RegistrationLossConfig
from .losses import (
    assignment_entropy,
    coarse_nocs_targets,
    correspondence_loss,
    matching_loss,
    registration_loss,
)
from .net import RegistrationNet, RegistrationOutput

__all__ = [
    "RegistrationConfig",
    "RegistrationLossConfig",
    "RegistrationBatch",
    "RegistrationOutput",
    "RegistrationNet",
    "pad_clouds",
    "prepare_registration_batch",
    "target_pyramid",
    "coarse_nocs_targets",
    "correspondence_loss",
    "matching_loss",
    "assignment_entropy",
    "registration_loss",
    "REGISTRATION_PRESETS",
]
