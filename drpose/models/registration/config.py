"""Sizes of the registration network (presets) and weights of its loss (docs/networks.md)."""

from __future__ import annotations

from typing import Any, ClassVar, Literal

from pydantic import Field, model_validator

from drpose.utils.config import StrictModel

from ..common import PresetConfig
from ..neighborhood import MIN_RADIUS_TO_GRID, layer_grids, layer_radii

__all__ = ["REGISTRATION_PRESETS", "RegistrationConfig", "RegistrationLossConfig"]


REGISTRATION_PRESETS: dict[str, dict[str, Any]] = {
    # Reference sizes: 15 kernel points, r 0.0125 doubling, grids 0.01/0.02/0.04, 30
    # neighbours, 4 layers, coarse layer 2, d 528, 4 heads, LeakyReLU 0.1.
    "paper": {},
    # Trains on 2 CPU cores; bigger radii because its clouds are sparser.
    "small": dict(
        num_layers=3,
        coarse_layer=1,
        first_feats_dim=32,
        max_neighbors=16,
        base_radius=0.05,
        base_grid=0.04,
        d_model=64,
        num_heads=4,
        global_dim=128,
        scale_hidden=[64, 32],
        # ⟨f_s, f_t⟩/d of 64-d features stays near uniform for long; a learnt scale sharpens A.
        learn_temperature=True,
    ),
}


class RegistrationConfig(PresetConfig):
    """Sizes of the registration network; the defaults are the ``paper`` preset (the
    reference network), ``preset('small')`` trains on a 2-core CPU."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = REGISTRATION_PRESETS

    # KPFCN backbone
    num_kernel_points: int = Field(15, ge=1)
    kernel_shell_radius: float = Field(0.66, gt=0.0, le=1.0, description="kernel shell / conv radius")
    kernel_extent: float = Field(0.8, gt=0.0, description="influence extent / conv radius")
    base_radius: float = Field(0.0125, gt=0.0, description="layer-0 conv radius; doubles per layer")
    base_grid: float = Field(0.01, gt=0.0, description="voxel layer 0 -> 1; doubles per layer")
    num_layers: int = Field(4, ge=1)
    coarse_layer: int = Field(2, ge=0)
    max_neighbors: int = Field(30, ge=1)
    first_feats_dim: int = Field(256, ge=8)
    leaky_slope: float = Field(0.1, ge=0.0)
    norm: Literal["cloud", "stacked"] = "cloud"
    # transformer
    d_model: int = Field(528, ge=6)
    num_heads: int = Field(4, ge=1)
    layer_types: list[Literal["self", "cross"]] = Field(default_factory=lambda: ["self", "cross"])
    pe_voxel: float = Field(0.01, gt=0.0)
    pe_origin: tuple[float, float, float] = (-1.7, -1.8, 0.25)
    pe_temperature: float = Field(10000.0, gt=1.0)
    # heads
    global_dim: int = Field(1024, ge=1)
    scale_hidden: list[int] = Field(default_factory=lambda: [512, 256])
    scale_clamp: float = Field(0.4, ge=0.0, lt=0.5, description="|gamma - 1| bound")
    learn_temperature: bool = Field(
        False, description="learn a global logit scale exp(tau), tau starting at 0 (the reference has none)"
    )
    # inputs
    source_normalization: Literal["center_scale", "center", "none"] = "center_scale"
    min_source_points: int = Field(32, ge=1)
    # The observed-point rule's cap (drpose.data.observed): at most this many of an instance's
    # valid pixels form its source cloud, in training and at inference (docs/networks.md).
    max_source_points: int = Field(6000, ge=1)

    @model_validator(mode="after")
    def _check(self) -> RegistrationConfig:
        if self.coarse_layer >= self.num_layers:
            raise ValueError(f"coarse_layer ({self.coarse_layer}) must be < num_layers ({self.num_layers})")
        if self.d_model % self.num_heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by num_heads ({self.num_heads})")
        if self.first_feats_dim % 8:
            raise ValueError(f"first_feats_dim ({self.first_feats_dim}) must be a multiple of 8")
        if self.num_layers > 1 and not self.base_radius > MIN_RADIUS_TO_GRID * self.base_grid:
            raise ValueError(
                f"base_radius ({self.base_radius}) must exceed sqrt(3)/2 * base_grid ({self.base_grid})"
            )
        if self.max_source_points < self.min_source_points:
            raise ValueError(f"max_source_points ({self.max_source_points}) must be >= min_source_points "
                             f"({self.min_source_points})")
        if any(h < 1 for h in self.scale_hidden):
            raise ValueError("scale_hidden sizes must be >= 1")
        return self

    @property
    def radii(self) -> list[float]:
        """Convolution radius per pyramid layer."""
        return layer_radii(self.base_radius, self.num_layers)

    @property
    def grids(self) -> list[float]:
        """Voxel edge per layer transition."""
        return layer_grids(self.base_grid, self.num_layers)


class RegistrationLossConfig(StrictModel):
    """Paper weights: L = w_corr (w0 L_corr0 + w1 L_corr1) + w_entropy L_entropy (+ w_match L_match,
    off in the paper)."""

    corr0_weight: float = Field(0.6, ge=0.0, description="lambda2: NOCS before the scaling factors")
    corr1_weight: float = Field(0.4, ge=0.0, description="lambda3: NOCS after the scaling factors")
    corr_weight: float = Field(1.0, ge=0.0, description="lambda4")
    entropy_weight: float = Field(1e-4, ge=0.0, description="lambda5")
    beta: float = Field(0.1, gt=0.0, description="quadratic/linear switch of the correspondence loss")
    match_weight: float = Field(
        0.0, ge=0.0, description="weight of the matching loss -log A_ij* (j* = target point nearest the GT "
        "NOCS; not in the paper, Lepard-style supervision of A)"
    )
