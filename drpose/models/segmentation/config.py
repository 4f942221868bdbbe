"""Sizes, input encoding and post-processing defaults of the segmentation network
(docs/networks.md, Segmentation; Panoptic-DeepLab, Cheng et al., CVPR 2020)."""
from __future__ import annotations

from typing import Any, ClassVar, Literal

from pydantic import Field, model_validator

from ..common import NormKind, PresetConfig

__all__ = ["SEGMENTATION_PRESETS", "SegmentationConfig", "OUTPUT_STRIDE"]

# The decoder always fuses the stride-8 and stride-4 encoder features (Panoptic-DeepLab §3.1),
# so the heads run at stride 4 whatever the encoder depth.
OUTPUT_STRIDE = 4

SEGMENTATION_PRESETS: dict[str, dict[str, Any]] = {
    # GPU: ResNet-34-like basic-block encoder to stride 32, dual decoder and head widths of
    # Panoptic-DeepLab (ASPP/semantic decoder 256, instance decoder 128, skips 64/32 and 32/16).
    "paper": {"height_channel": True},
    # 2 CPU cores: 320x240 in well under 100 ms. Stride-16 encoder; a narrow second decoder for
    # centre and offset (with one shared decoder their losses held the semantic head at the
    # background prior for hundreds of steps from scratch; docs/status.md).
    "small": dict(
        stem_width=16,
        encoder_widths=(24, 48, 96),
        encoder_depths=(1, 1, 2),
        aspp_rates=(2, 4, 6),
        aspp_width=64,
        decoder_width=64,
        skip_widths=(32, 16),
        dual_decoder=True,
        instance_decoder_width=32,
        instance_skip_widths=(16, 8),
        head_width=32,
        instance_head_width=32,
        center_sigma=4.0,
        height_channel=True,
    ),
}


class SegmentationConfig(PresetConfig):
    """Bottom-up instance segmentation network; the field defaults are the ``paper`` preset,
    ``preset('small')`` runs on a 2-core CPU. Pixel quantities are in pixels of the network
    input except ``min_area`` (pixels of the image handed to post-processing)."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = SEGMENTATION_PRESETS

    num_categories: int = Field(6, ge=1, description="C object categories; semantic logits have C + 1")
    # objects of no run category (distractors) as a semantic class of their own, C + 1: trained as
    # things, so they become proposals for a classifier with a background class to reject
    # (docs/networks.md, "Other objects"); semantic logits then have C + 2. Off by default, so
    # that checkpoints saved before it existed load unchanged.
    other_class: bool = False
    inputs: Literal["rgbd", "rgb", "depth"] = "rgbd"
    depth_scale: float = Field(0.25, gt=0.0, description="metres per unit of (depth - median depth)")
    # off by default so that checkpoints saved before the channel existed load unchanged
    height_channel: bool = Field(False, description="add the height above the frame's dominant plane (depth inputs)")
    height_scale: float = Field(0.05, gt=0.0, description="metres per unit of the height channel")
    norm: NormKind = "group"
    # encoder: a stride-2 stem, then one stage per entry at strides 4, 8, 16, ...
    stem_width: int = Field(64, ge=1)
    encoder_widths: tuple[int, ...] = (64, 128, 256, 512)
    encoder_depths: tuple[int, ...] = (3, 4, 6, 3)
    # ASPP on the deepest stage; Panoptic-DeepLab's (6, 12, 18) are for stride 16, halved for 32
    aspp_rates: tuple[int, ...] = (3, 6, 9)
    aspp_width: int = Field(256, ge=1)
    # decoder(s) at strides 8 and 4, fused with 1x1 projections of those encoder stages
    decoder_width: int = Field(256, ge=1)
    skip_widths: tuple[int, int] = (64, 32)
    dual_decoder: bool = True
    instance_decoder_width: int = Field(128, ge=1, description="instance decoder (dual_decoder only)")
    instance_skip_widths: tuple[int, int] = (32, 16)
    # heads: 5x5 depthwise-separable conv then 1x1
    head_width: int = Field(256, ge=1, description="semantic head")
    instance_head_width: int = Field(32, ge=1, description="centre and offset heads")
    # training target
    center_sigma: float = Field(8.0, gt=0.0, description="Gaussian sigma of the centre heatmap, input pixels")
    # post-processing defaults
    center_threshold: float = Field(0.1, gt=0.0, lt=1.0)
    nms_kernel: int = Field(7, ge=1)
    top_k: int = Field(32, ge=1)
    min_area: int = Field(32, ge=0)
    score_threshold: float = Field(0.05, ge=0.0, le=1.0)

    @model_validator(mode="after")
    def _check(self) -> SegmentationConfig:
        if len(self.encoder_widths) < 3:
            raise ValueError(
                f"encoder_widths needs at least 3 stages (strides 4, 8, 16), got {len(self.encoder_widths)}"
            )
        if len(self.encoder_depths) != len(self.encoder_widths):
            raise ValueError(
                f"encoder_depths has {len(self.encoder_depths)} entries, encoder_widths {len(self.encoder_widths)}"
            )
        for name in ("encoder_widths", "skip_widths", "instance_skip_widths"):
            if min(getattr(self, name)) < 1:
                raise ValueError(f"{name} must all be >= 1, got {getattr(self, name)}")
        if min(self.encoder_depths) < 1:
            raise ValueError(f"encoder_depths must all be >= 1, got {self.encoder_depths}")
        if not self.aspp_rates or min(self.aspp_rates) < 1:
            raise ValueError(f"aspp_rates must be a non-empty list of dilations >= 1, got {self.aspp_rates}")
        if self.nms_kernel % 2 == 0:
            raise ValueError(f"nms_kernel must be odd (a centred window), got {self.nms_kernel}")
        return self

    @property
    def output_stride(self) -> int:
        """Stride of the heads' outputs relative to the network input (4)."""
        return OUTPUT_STRIDE

    @property
    def input_multiple(self) -> int:
        """The encoder's deepest stride; inputs are padded to a multiple of it inside forward."""
        return 2 ** (len(self.encoder_widths) + 1)

    @property
    def semantic_classes(self) -> int:
        """Semantic logits: background, the C categories and, with ``other_class``, other objects."""
        return self.num_categories + 1 + int(self.other_class)

    @property
    def in_channels(self) -> int:
        """rgbd: RGB + relative depth + hole (+ height) = 5 (6); rgb: 3; depth: 2 (3)."""
        extra = int(self.height_channel and self.inputs != "rgb")
        return {"rgbd": 5, "rgb": 3, "depth": 2}[self.inputs] + extra

    def postprocess_defaults(self) -> dict[str, Any]:
        """Keyword arguments of :func:`instances_from_output` from this config."""
        return dict(
            center_threshold=self.center_threshold,
            nms_kernel=self.nms_kernel,
            top_k=self.top_k,
            min_area=self.min_area,
            score_threshold=self.score_threshold,
        )
