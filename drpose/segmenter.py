"""A trained run's segmenter: an RGB-D frame in, instance masks, categories and scores out.

Wraps the ``segment`` stage's network (:class:`drpose.models.segmentation.SegmentationNet`,
docs/networks.md, Segmentation) with the settings it was trained with (the run's
:class:`drpose.inference.SegmenterSpec`): frames are resized by ``scale`` before the network
and the masks come back at the frame's own resolution; detections below ``score_threshold``
are dropped; a pixel belongs to at most one mask.

A frame of another size than the training frames is resized to the training frames' scale
(``scale`` x training width / frame width) with a warning, since the network saw objects at
that pixel size; a frame of another aspect ratio is an error naming both sizes.
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from drpose.inference import SegmenterSpec
from drpose.models import MODEL_REGISTRY
from drpose.models.checkpoint import CheckpointError, build_from_checkpoint
from drpose.models.segmentation import Detections, SegmentationNet, detect

__all__ = ["Segmenter", "SegmenterInputError", "SEGMENTATION_KIND"]

SEGMENTATION_KIND = "segmentation"
_ASPECT_TOLERANCE = 0.02  # relative difference of W/H tolerated as "the same aspect ratio"


class SegmenterInputError(ValueError):
    """A frame the segmenter cannot take (size, dtype, no depth for a depth net); names what is wrong."""


class Segmenter:
    """Instance segmentation of one frame with a trained network.

    Args:
        net: the segmentation network (its config's ``num_categories`` = len(categories)).
        categories: names; class id k (1-based) is ``categories[k-1]``.
        spec: training frame size, resize factor and score threshold.
    """

    def __init__(self, net: SegmentationNet, categories: Sequence[str], spec: SegmenterSpec):
        self.net = net.eval()
        self.categories = [str(c) for c in categories]
        if net.config.num_categories != len(self.categories):
            raise SegmenterInputError(f"the segmentation net has {net.config.num_categories} categories, "
                                      f"the run {len(self.categories)} ({self.categories})")
        self.spec = spec
        self.inputs = net.config.inputs
        self._warned: set[tuple[int, int]] = set()

    @classmethod
    def from_checkpoint(cls, path: str | Path, categories: Sequence[str], spec: SegmenterSpec,
                        device: str | torch.device = "cpu") -> Segmenter:
        """Load ``segment/model.pt``; its recorded categories must be ``categories``."""
        net, ckpt = build_from_checkpoint(path, MODEL_REGISTRY, device, kind=SEGMENTATION_KIND)
        trained = list(ckpt["extra"].get("categories", []))
        if trained != list(categories):
            raise CheckpointError(f"{path}: trained for categories {trained}, but the run's are {list(categories)} "
                                  "(a stale segment stage: re-run it)")
        return cls(net, categories, spec)

    def frame_scale(self, height: int, width: int) -> float:
        """Resize factor for a (height, width) frame: ``spec.scale`` for the training size, else the
        factor that brings it to the training frames' network resolution (warned once per size)."""
        th, tw = self.spec.image_size
        if (height, width) == (th, tw):
            return self.spec.scale
        if abs(width / height - tw / th) > _ASPECT_TOLERANCE * tw / th:
            raise SegmenterInputError(f"frame size {width}x{height} has another aspect ratio than the training "
                                      f"frames ({tw}x{th}); crop or pad it to {tw}:{th} first")
        if (height, width) not in self._warned:
            self._warned.add((height, width))
            warnings.warn(f"frame size {width}x{height} differs from the training frames' {tw}x{th}: resizing it "
                          f"to the training scale", stacklevel=3)
        return self.spec.scale * tw / width

    def __call__(self, color: Any, depth: Any, **postprocess: Any) -> Detections:
        """Instances of one frame: color (H, W, 3) uint8 RGB (None for a depth-only net), depth (H, W)
        float metres, 0 = no depth (None for an RGB-only net). ``postprocess`` overrides the net's
        post-processing defaults; ``score_threshold`` defaults to the spec's."""
        if self.inputs != "rgb":
            if depth is None:
                raise SegmenterInputError(f"the segmenter reads depth (inputs '{self.inputs}'), none was given")
            if not np.any(np.asarray(depth) > 0):
                if self.inputs == "depth":
                    raise SegmenterInputError("depth has no valid pixel (all 0): a depth-only segmenter cannot run")
                # an RGB-D net sees an all-hole frame: its hole channel says so; run on the colour
        if self.inputs != "depth" and color is None:
            raise SegmenterInputError(f"the segmenter reads colour (inputs '{self.inputs}'), none was given")
        shape = np.asarray(depth).shape if depth is not None else np.asarray(color).shape[:2]
        if len(shape) < 2:
            raise SegmenterInputError(f"depth must be (H, W), got shape {tuple(shape)}")
        kw = {"score_threshold": self.spec.score_threshold, **postprocess}
        try:
            return detect(self.net, color, depth, scale=self.frame_scale(int(shape[0]), int(shape[1])), **kw)
        except (TypeError, ValueError) as e:
            if isinstance(e, SegmenterInputError):
                raise
            raise SegmenterInputError(str(e)) from None
