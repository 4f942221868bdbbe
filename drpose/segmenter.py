"""A trained run's segmenter: an RGB-D frame in, instance masks, categories and scores out.

Wraps the ``segment`` stage's network (:class:`drpose.models.segmentation.SegmentationNet`,
docs/networks.md, Segmentation) with the settings it was trained with (the run's
:class:`drpose.inference.SegmenterSpec`): frames are resized by ``scale`` before the network
and the masks come back at the frame's own resolution; detections below ``score_threshold``
are dropped; a pixel belongs to at most one mask.

A frame of another size than the training frames is resized to the training frames' scale
(``scale`` x training width / frame width) with a warning, since the network saw objects at
that pixel size; a frame of another aspect ratio is an error naming both sizes.

With the stage's instance classifier (``classifier.pt`` beside ``model.pt``;
:class:`drpose.models.segmentation.CropClassifier`, docs/networks.md, "Instance classifier")
the network only proposes class-agnostic instances and the classifier names each one from a
crop of the frame at its own resolution (see :meth:`Segmenter.classify`).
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
from drpose.models.segmentation import (CropClassifier, Detections, SegmentationNet, crop_boxes, detect, frame_height,
                                        frame_plane, instance_crops, paste_masks, plane_height)

__all__ = ["Segmenter", "SegmenterInputError", "name_instances", "classify_crops", "disjoint_masks", "erode_masks",
           "drop_table_pixels", "SEGMENTATION_KIND", "CLASSIFIER_KIND", "CLASSIFIER_FILE"]

SEGMENTATION_KIND = "segmentation"
CLASSIFIER_KIND = "crop_classifier"
CLASSIFIER_FILE = "classifier.pt"  # beside the segmentation net's model.pt
_ASPECT_TOLERANCE = 0.02  # relative difference of W/H tolerated as "the same aspect ratio"


def name_instances(prob: np.ndarray, background: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Classes from the instance classifier's softmax ``prob`` (K, C) or, with ``background``,
    (K, C+1) (the last column = background).

    Returns label (K,) int64 0-based = argmax over the C categories; named (K,) bool, False
    where background is the likeliest column (the instance is dropped); p (K,) float64 = the
    label's softmax probability, unrenormalised: with a background class it equals
    P(label | object) x (1 - p_background), so a doubtful object ranks below a sure one.
    """
    prob = np.asarray(prob, dtype=np.float64)
    if prob.ndim != 2 or prob.shape[1] < 1 + int(background):
        raise ValueError(f"prob must have shape (K, C{' + 1' if background else ''}), got {prob.shape}")
    cats = prob[:, :-1] if background else prob
    label = cats.argmax(axis=1).astype(np.int64)
    p = cats[np.arange(len(label)), label]
    named = prob.argmax(axis=1) < cats.shape[1] if background else np.ones(len(label), bool)
    return label, named, p


def classify_crops(classifier: CropClassifier, crops: torch.Tensor, flip: bool = False
                   ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The classifier's softmax (K, C[+1]) float32 and, with a mask head, mask logits (K, S, S) (else
    None) for ``crops`` (K, in_channels, S, S). ``flip``: both averaged with those of the crops
    mirrored left-right (the mirrored mask logits mirrored back), test-time flipping as in
    Mask R-CNN's evaluations; training flips the crops too."""
    def run(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        if classifier.config.mask_head:
            logits, masks = classifier(x, with_masks=True)
        else:
            logits, masks = classifier(x), None
        return logits.float().softmax(dim=1), masks

    prob, masks = run(crops)
    if flip:
        prob2, masks2 = run(crops.flip(-1))
        prob = 0.5 * (prob + prob2)
        masks = None if masks is None else 0.5 * (masks + masks2.flip(-1))
    return prob, masks


def disjoint_masks(prob: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """Masks from per-instance probabilities ``prob`` (K, H, W): each pixel joins the instance of
    highest probability (ties: the lower index) when that probability exceeds ``threshold``.
    Returns (K, H, W) bool, disjoint."""
    prob = np.asarray(prob)
    if prob.ndim != 3:
        raise ValueError(f"prob must have shape (K, H, W), got {prob.shape}")
    if prob.shape[0] == 0:
        return np.zeros(prob.shape, bool)
    best = prob.argmax(axis=0)
    top = np.take_along_axis(prob, best[None], axis=0)[0]
    return (best[None] == np.arange(prob.shape[0])[:, None, None]) & (top > threshold)[None]


def erode_masks(masks: np.ndarray, radius: int, min_pixels: int = 16) -> np.ndarray:
    """Each of ``masks`` (N, H, W) bool eroded by a disc of ``radius`` pixels (OpenCV's elliptic
    (2r+1)^2 element; outside the frame counts as inside the mask, so a mask cut by the border
    keeps its border pixels). A mask that would keep fewer than ``min_pixels`` pixels stays as
    it is. radius 0 returns ``masks``. Returns (N, H, W) bool."""
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 3:
        raise ValueError(f"masks must have shape (N, H, W), got {masks.shape}")
    if radius < 0:
        raise ValueError(f"radius must be >= 0, got {radius}")
    if radius == 0 or masks.shape[0] == 0:
        return masks
    import cv2

    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    out = masks.copy()
    for i, m in enumerate(masks):
        e = cv2.erode(m.astype(np.uint8), kernel, borderType=cv2.BORDER_REPLICATE).astype(bool)
        if int(e.sum()) >= min_pixels:
            out[i] = e
    return out


def drop_table_pixels(masks: np.ndarray, depth: np.ndarray, min_height: float, min_pixels: int = 16) -> np.ndarray:
    """Each of ``masks`` (N, H, W) bool without its pixels lower than ``min_height`` metres above
    the frame's dominant plane (the table, :func:`~drpose.models.segmentation.frame_plane` of
    ``depth`` (H, W) float metres) and without its depth holes. A detected mask's edge lies on
    the table around the object; those points are not the object's. Without a plane, or with
    ``min_height`` 0, only the holes go; a mask that would keep fewer than ``min_pixels`` pixels
    stays as it is. Returns (N, H, W) bool."""
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 3:
        raise ValueError(f"masks must have shape (N, H, W), got {masks.shape}")
    d = np.asarray(depth, dtype=np.float32)
    if d.shape != masks.shape[1:]:
        raise ValueError(f"depth {d.shape} and masks {masks.shape[1:]} differ in size")
    if not min_height >= 0:
        raise ValueError(f"min_height must be >= 0, got {min_height}")
    if masks.shape[0] == 0:
        return masks
    keep = d > 0
    if min_height > 0:
        t = torch.from_numpy(d)
        coeffs, found = frame_plane(t)
        if found:
            keep &= plane_height(t, coeffs, found).numpy() >= min_height
    out = masks & keep[None]
    small = out.sum(axis=(1, 2)) < min_pixels
    out[small] = masks[small]
    return out


class SegmenterInputError(ValueError):
    """A frame the segmenter cannot take (size, dtype, no depth for a depth net); names what is wrong."""


def _check_categories(path: str | Path, ckpt: dict[str, Any], categories: Sequence[str]) -> None:
    trained = list(ckpt["extra"].get("categories", []))
    if trained != list(categories):
        raise CheckpointError(f"{path}: trained for categories {trained}, but the run's are {list(categories)} "
                              "(a stale segment stage: re-run it)")


class Segmenter:
    """Instance segmentation of one frame with a trained network.

    Args:
        net: the segmentation network (its config's ``num_categories`` = len(categories)).
        categories: names; class id k (1-based) is ``categories[k-1]``.
        spec: training frame size, resize factor and score threshold.
        classifier: optional per-instance classifier (``num_categories`` = len(categories));
            with it, every frame needs colour and depth.
    """

    def __init__(self, net: SegmentationNet, categories: Sequence[str], spec: SegmenterSpec,
                 classifier: CropClassifier | None = None):
        self.net = net.eval()
        self.categories = [str(c) for c in categories]
        if net.config.num_categories != len(self.categories):
            raise SegmenterInputError(f"the segmentation net has {net.config.num_categories} categories, "
                                      f"the run {len(self.categories)} ({self.categories})")
        if classifier is not None and classifier.config.num_categories != len(self.categories):
            raise SegmenterInputError(f"the instance classifier has {classifier.config.num_categories} categories, "
                                      f"the run {len(self.categories)} ({self.categories})")
        self.classifier = None if classifier is None else classifier.eval()
        self.spec = spec
        self.inputs = net.config.inputs
        self._warned: set[tuple[int, int]] = set()

    @classmethod
    def from_checkpoint(cls, path: str | Path, categories: Sequence[str], spec: SegmenterSpec,
                        device: str | torch.device = "cpu") -> Segmenter:
        """Load ``segment/model.pt`` and, when it exists, ``classifier.pt`` beside it; the
        recorded categories of each must be ``categories``."""
        net, ckpt = build_from_checkpoint(path, MODEL_REGISTRY, device, kind=SEGMENTATION_KIND)
        _check_categories(path, ckpt, categories)
        classifier = None
        clf_path = Path(path).parent / CLASSIFIER_FILE
        if clf_path.exists():  # runs from before the classifier have none: the net names the instances
            classifier, cckpt = build_from_checkpoint(clf_path, MODEL_REGISTRY, device, kind=CLASSIFIER_KIND)
            _check_categories(clf_path, cckpt, categories)
        return cls(net, categories, spec, classifier)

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
        if self.classifier is not None and (color is None or depth is None):
            raise SegmenterInputError("the segmenter's instance classifier reads colour and depth, "
                                      f"{'colour' if color is None else 'depth'} was not given")
        shape = np.asarray(depth).shape if depth is not None else np.asarray(color).shape[:2]
        if len(shape) < 2:
            raise SegmenterInputError(f"depth must be (H, W), got shape {tuple(shape)}")
        kw = {"score_threshold": self.spec.score_threshold, **postprocess}
        try:
            scale = self.frame_scale(int(shape[0]), int(shape[1]))
            if self.classifier is None:
                return detect(self.net, color, depth, scale=scale, **kw)
            # class-agnostic proposals: their score bounds the final one, so the same threshold
            # drops nothing the classifier could keep
            det = detect(self.net, color, depth, scale=scale, agnostic=True, **kw)
            return self.classify(det, color, depth, score_threshold=kw["score_threshold"])
        except (TypeError, ValueError) as e:
            if isinstance(e, SegmenterInputError):
                raise
            raise SegmenterInputError(str(e)) from None

    def classify(self, det: Detections, color: Any, depth: Any, *, score_threshold: float = 0.0) -> Detections:
        """Name the instances of ``det`` with the classifier (R-CNN's per-region classifier).

        color (H, W, 3) uint8 and depth (H, W) float metres are the frame at the resolution of
        ``det.masks``. Each mask's crop (:func:`instance_crops`, with the classifier's crop size,
        margin and channels) is classified (:func:`name_instances`); class = argmax over the
        categories, score = the detection's score x the classifier's probability of that class
        (both must hold: a well-separated instance and a confident name). A classifier with a
        background class drops the instances it finds likeliest background; for the others the
        probability is the plain softmax one, i.e. P(class | object) x (1 - p_background).
        With ``spec.drop_background`` False those instances are kept too, at that lowered score
        (a low-ranked detection costs AP less than a missed object). With ``spec.flip_test`` the
        classifier's outputs are averaged over each crop and its mirror (:func:`classify_crops`).
        Detections under ``score_threshold`` are dropped, the rest sorted by
        score. Masks stay as proposed, unless the classifier has a mask head: then each mask is
        the head's redrawing of it at crop resolution, pasted back (:func:`paste_masks`) and made
        disjoint (:func:`disjoint_masks`: a pixel joins the instance most sure of it), and an
        instance left with no pixel is dropped. Without a classifier ``det`` is returned.
        """
        if self.classifier is None or len(det) == 0:
            return det
        c = self.classifier.config
        col = torch.from_numpy(np.array(color)).permute(2, 0, 1)  # a copy: the frame may be read-only
        dep = torch.from_numpy(np.array(depth, dtype=np.float32))
        if col.dtype != torch.uint8 or tuple(col.shape[1:]) != tuple(det.masks.shape[1:]) or \
                tuple(dep.shape) != tuple(det.masks.shape[1:]):
            raise SegmenterInputError(f"color {tuple(np.shape(color))} (uint8) and depth {tuple(dep.shape)} must be "
                                      f"the frame of the masks, {tuple(det.masks.shape[1:])}")
        height = frame_height(dep) if c.use_height else None
        crops = instance_crops(col, dep, torch.from_numpy(det.masks), c.crop_size, margin=c.margin, height=height,
                               depth_scale=c.depth_scale, height_scale=c.height_scale, frame=c.frame_channel)
        device = next(self.classifier.parameters()).device
        was = self.classifier.training
        self.classifier.eval()
        try:
            with torch.inference_mode():
                prob, mask_logits = classify_crops(self.classifier, crops.to(device), flip=self.spec.flip_test)
                prob = prob.cpu().double().numpy()
        finally:
            self.classifier.train(was)
        label, named, p = name_instances(prob, c.background)
        if not self.spec.drop_background:
            named = np.ones_like(named)  # p already carries the background probability: 1 - p_bg
        scores = det.scores * p
        keep = np.flatnonzero(named & (scores >= score_threshold))
        masks = det.masks
        if mask_logits is not None and keep.size:
            boxes = crop_boxes(torch.from_numpy(det.masks[keep]), c.margin)
            pasted = paste_masks(mask_logits[torch.from_numpy(keep)].cpu(), boxes, det.masks.shape[1:]).numpy()
            masks = np.zeros_like(det.masks)
            masks[keep] = disjoint_masks(pasted)
            keep = keep[masks[keep].any(axis=(1, 2))]
        keep = keep[np.argsort(-scores[keep], kind="stable")]
        return Detections(masks=masks[keep], class_ids=(label[keep] + 1).astype(np.int64),
                          scores=scores[keep].astype(np.float64))
