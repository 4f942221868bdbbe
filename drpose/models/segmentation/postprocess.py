"""Grouping of the network's outputs into instances (Panoptic-DeepLab §3.3;
docs/networks.md, Segmentation) and one-frame inference."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..checkpoint import unwrap_model
from .config import SegmentationConfig
from .net import SegmentationOutput, upsample_output

__all__ = [
    "Detections",
    "detect",
    "find_centers",
    "group_pixels",
    "instances_from_output",
    "network_inputs",
    "semantic_argmax",
    "window_max",
]

_DEFAULTS = SegmentationConfig().postprocess_defaults()


@dataclass
class Detections:
    """Instances of one image, sorted by score descending; a pixel is in at most one mask.

    masks: (N, H, W) bool; class_ids: (N,) int64, 1-based categories; scores: (N,) float64 in [0, 1].
    """

    masks: np.ndarray
    class_ids: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return int(self.class_ids.shape[0])

    @classmethod
    def empty(cls, height: int, width: int) -> Detections:
        return cls(np.zeros((0, height, width), bool), np.zeros(0, np.int64), np.zeros(0, np.float64))


def _check_postprocess(center_threshold, nms_kernel, top_k, min_area, score_threshold) -> None:
    if not 0 <= center_threshold < 1:
        raise ValueError(f"center_threshold must be in [0, 1), got {center_threshold}")
    if not isinstance(nms_kernel, int) or nms_kernel < 1 or nms_kernel % 2 == 0:
        raise ValueError(f"nms_kernel must be an odd integer >= 1, got {nms_kernel!r}")
    if not isinstance(top_k, int) or top_k < 1:
        raise ValueError(f"top_k must be an integer >= 1, got {top_k!r}")
    if min_area < 0:
        raise ValueError(f"min_area must be >= 0 pixels, got {min_area}")
    if not 0 <= score_threshold <= 1:
        raise ValueError(f"score_threshold must be in [0, 1], got {score_threshold}")


def window_max(x: Tensor, kernel: int) -> Tensor:
    """Maximum over the kernel x kernel window centred on each pixel of ``x`` (H, W) (outside = -inf).

    Same values as max_pool2d(kernel, stride 1, padding kernel//2), as 2 * (kernel - 1)
    elementwise maxima of shifted views (separable): much cheaper than CPU max-pooling.
    """
    r = kernel // 2
    h, w = x.shape
    if r == 0:
        return x
    xp = F.pad(x[None], (0, 0, r, r), value=float("-inf"))[0]
    rows = xp[0:h]
    for i in range(1, 2 * r + 1):
        rows = torch.maximum(rows, xp[i:i + h])
    rp = F.pad(rows[None], (r, r), value=float("-inf"))[0]
    out = rp[:, 0:w]
    for j in range(1, 2 * r + 1):
        out = torch.maximum(out, rp[:, j:j + w])
    return out


def find_centers(heatmap: Tensor, threshold: float, nms_kernel: int, top_k: int) -> tuple[Tensor, Tensor]:
    """Instance centres: pixels of ``heatmap`` (H, W) that equal the maximum of their
    nms_kernel x nms_kernel window and exceed ``threshold``, the ``top_k`` highest. Ties
    (plateaus) go to the first pixel in raster order.

    Returns (flat pixel indices (K,) int64, heatmap values (K,)), by value descending.
    """
    h, w = heatmap.shape
    # A plateau (e.g. a peak cell upsampled to 2x2 equal pixels) would give one centre per pixel:
    # lower each pixel by < 1e-9 in raster order (float64), so its first pixel alone is the maximum.
    rank = torch.arange(h * w, device=heatmap.device, dtype=torch.float64).view(h, w) / (h * w)
    tied = heatmap.double() - 1e-9 * rank
    index = ((tied == window_max(tied, nms_kernel)) & (heatmap > threshold)).flatten().nonzero().squeeze(1)
    values = heatmap.flatten()[index]
    k = min(top_k, index.numel())
    values, order = values.topk(k)
    return index[order], values


def group_pixels(points: Tensor, centers: Tensor) -> Tensor:
    """Index of the nearest of ``centers`` (K, 2) for each of ``points`` (P, 2) -> (P,) int64
    (ties: the lower index, i.e. the higher-scoring centre)."""
    # argmin |p - c|^2 = argmin (|c|^2 - 2 p.c): one skinny matmul instead of a (P, K, 2)
    # difference; centring on the centres' mean keeps the float32 error far below a pixel^2.
    ref = centers.float().mean(dim=0)
    p, c = points.float() - ref, centers.float() - ref
    return ((c * c).sum(dim=1) - 2 * p @ c.T).argmin(dim=1)


def semantic_argmax(logits: Tensor) -> Tensor:
    """argmax over dim 0 of (K, H, W) -> (H, W) int64, ties to the lower class. A loop over the
    few classes: torch's strided argmax over dim 0 is ~10x slower on CPU."""
    best, label = logits[0], torch.zeros(logits.shape[1:], dtype=torch.long, device=logits.device)
    for c in range(1, logits.shape[0]):
        better = logits[c] > best
        best = torch.where(better, logits[c], best)
        label = torch.where(better, c, label)
    return label


def _instances_one(semantic: Tensor, center: Tensor, offset: Tensor, *, center_threshold: float,
                   nms_kernel: int, top_k: int, min_area: int, score_threshold: float,
                   agnostic: bool = False, other: bool = False) -> Detections:
    """semantic (C+1, H, W) logits (C+2 with ``other``), center (H, W), offset (2, H, W) at
    image resolution -> Detections."""
    k1, H, W = semantic.shape
    n_cat = k1 - 1 - int(other)  # class n_cat + 1 is "other objects" when ``other``
    prob = semantic.float().softmax(dim=0)
    if agnostic:  # foreground = background less likely than not; label = the likeliest category
        label = torch.where(prob[0] < 0.5, semantic_argmax(prob[1:]) + 1, 0).flatten()
    else:
        label = semantic_argmax(prob).flatten()
    peaks, peak_values = find_centers(center.float(), center_threshold, nms_kernel, top_k)
    things = (label > 0).nonzero().squeeze(1)  # every category is a "thing"
    k = peaks.numel()
    if k == 0 or things.numel() == 0:
        return Detections.empty(H, W)
    centers = torch.stack([peaks // W, peaks % W], dim=1).float()
    off = offset.float().flatten(1)[:, things]  # (2, P)
    voted = torch.stack([things // W, things % W], dim=1).float() + off.T  # each pixel's predicted centre
    owner = group_pixels(voted, centers)
    # class = majority semantic label of the instance's pixels
    counts = torch.bincount(owner * k1 + label[things], minlength=k * k1).view(k, k1)
    area = counts.sum(dim=1)
    # agnostic: the likeliest category even where "other" is the majority (the classifier names it)
    class_ids = counts[:, 1:n_cat + 1 if agnostic else k1].argmax(dim=1) + 1
    # score = centre value x mean probability of that class over the mask (Panoptic-DeepLab);
    # agnostic: of any category (1 - background), the class being someone else's business
    if agnostic:
        pixel_prob = 1.0 - prob[0].flatten()[things].double()
    else:
        pixel_prob = prob.flatten(1)[class_ids[owner], things].double()
    mean_prob = torch.bincount(owner, weights=pixel_prob, minlength=k) / area.clamp(min=1).double()
    scores = (peak_values.double().clamp(0, 1) * mean_prob).clamp(0, 1)
    keep = (area > 0) & (area >= min_area) & (scores >= score_threshold) & (class_ids <= n_cat)
    kept = keep.nonzero().squeeze(1)
    kept = kept[torch.argsort(scores[kept], descending=True, stable=True)]
    owner_map = torch.full((H * W,), -1, dtype=torch.long, device=semantic.device)
    owner_map[things] = owner
    masks = owner_map.view(1, H, W) == kept.view(-1, 1, 1)
    return Detections(
        masks=masks.cpu().numpy(),
        class_ids=class_ids[kept].cpu().numpy().astype(np.int64),
        scores=scores[kept].cpu().numpy().astype(np.float64),
    )


@torch.no_grad()
def instances_from_output(
    out: SegmentationOutput,
    image_size: tuple[int, int],
    *,
    center_threshold: float = _DEFAULTS["center_threshold"],
    nms_kernel: int = _DEFAULTS["nms_kernel"],
    top_k: int = _DEFAULTS["top_k"],
    min_area: int = _DEFAULTS["min_area"],
    score_threshold: float = _DEFAULTS["score_threshold"],
    agnostic: bool = False,
    other: bool = False,
) -> list[Detections]:
    """Panoptic-DeepLab's grouping, one :class:`Detections` per batch item at ``image_size`` (H, W).

    1. upsample the outputs bilinearly to ``image_size`` (:func:`upsample_output`; offsets are
       rescaled when the image is not the network input's size);
    2. centres: local maxima of the heatmap in an nms_kernel window above center_threshold,
       at most top_k (:func:`find_centers`);
    3. every pixel whose semantic argmax is a category (not background) joins the centre
       nearest to its position + offset;
    4. class = majority semantic label of its pixels; score = clip(centre value, 0, 1) x mean
       softmax probability of that class over the mask;
    5. masks under ``min_area`` pixels (of ``image_size``) or scores under ``score_threshold``
       are dropped (their pixels stay unassigned).

    ``agnostic`` (for a per-instance classifier that names the instances afterwards): step 3
    takes the pixels whose background probability is under 0.5, and step 4's score uses the
    mean foreground probability (1 - background) instead of that of one class, so an instance
    whose pixels split their votes between categories keeps its score; class_ids are still
    the majority of the per-pixel likeliest categories.

    ``other``: the last semantic class is "other objects" (``SegmentationConfig.other_class``).
    Its pixels are things in step 3, so they form instances of their own; those whose
    majority label is "other" are dropped, unless ``agnostic``: then they are proposals like
    the rest (for a classifier with a background class), named by their likeliest category.

    No centre (or no foreground pixel) gives N = 0 with arrays of the right shapes and dtypes.
    """
    _check_postprocess(center_threshold, nms_kernel, top_k, min_area, score_threshold)
    if not isinstance(out, SegmentationOutput):
        raise TypeError(f"out must be a SegmentationOutput, got {type(out).__name__}")
    b = out.semantic.shape[0]
    if out.semantic.dim() != 4 or out.center.shape != (b, 1, *out.semantic.shape[2:]) or \
            out.offset.shape != (b, 2, *out.semantic.shape[2:]):
        raise ValueError(
            f"inconsistent output shapes: semantic {tuple(out.semantic.shape)}, center {tuple(out.center.shape)},"
            f" offset {tuple(out.offset.shape)} (expected (B,C+1,h,w), (B,1,h,w), (B,2,h,w))"
        )
    up = upsample_output(out, image_size)
    kw = dict(center_threshold=center_threshold, nms_kernel=nms_kernel, top_k=top_k,
              min_area=min_area, score_threshold=score_threshold, agnostic=bool(agnostic), other=bool(other))
    return [_instances_one(up.semantic[i], up.center[i, 0], up.offset[i], **kw) for i in range(b)]


def _as_tensor(name: str, x: Any) -> Tensor:
    if isinstance(x, np.ndarray):
        # torch cannot wrap a read-only array (e.g. np.asarray of a PIL image): copy it then
        return torch.from_numpy(np.ascontiguousarray(x) if x.flags.writeable else x.copy())
    if isinstance(x, Tensor):
        return x.detach()
    raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(x).__name__}")


def _frame_tensors(color: Any, depth: Any, inputs: str) -> tuple[Tensor | None, Tensor | None, tuple[int, int]]:
    """(H,W,3) uint8 colour and (H,W) float metres -> (1,3,H,W) float [0,1], (1,H,W) float32, (H, W)."""
    c = d = None
    if inputs in ("rgbd", "rgb") or color is not None:
        c = _as_tensor("color", color)
        if c.dim() != 3 or c.shape[2] != 3:
            raise ValueError(f"color must have shape (H, W, 3), got {tuple(c.shape)}")
        if c.dtype != torch.uint8:
            raise ValueError(f"color must be uint8 (0..255), got {c.dtype}")
        c = c.permute(2, 0, 1).unsqueeze(0).float() / 255.0
    if inputs in ("rgbd", "depth") or depth is not None:
        d = _as_tensor("depth", depth)
        if d.dim() != 2:
            raise ValueError(f"depth must have shape (H, W), got {tuple(d.shape)}")
        if not d.is_floating_point():
            raise ValueError(f"depth must be float metres, got {d.dtype} (convert millimetres first)")
        d = d.float().unsqueeze(0)
    if c is not None and d is not None and c.shape[2:] != d.shape[1:]:
        raise ValueError(f"color {tuple(c.shape[2:])} and depth {tuple(d.shape[1:])} differ in size")
    size = tuple(c.shape[2:]) if c is not None else tuple(d.shape[1:])
    return c, d, size


def network_inputs(color: Any, depth: Any, scale: float, inputs: str, device: torch.device | str = "cpu"
                   ) -> tuple[Tensor | None, Tensor | None, tuple[int, int]]:
    """One frame as the network sees it: (H, W, 3) uint8 colour and (H, W) metres resized by
    ``scale`` (colour bilinear, antialiased when shrinking; depth nearest, so depths are never
    blended across edges) -> (1, 3, h, w) float [0, 1], (1, h, w) float32 on ``device`` (None for
    an input ``inputs`` does not read) and the frame's (H, W)."""
    c, d, (H, W) = _frame_tensors(color, depth, inputs)
    size = (max(1, round(H * scale)), max(1, round(W * scale)))
    c = None if c is None else c.to(device)
    d = None if d is None else d.to(device)
    if size != (H, W):
        if c is not None:
            c = F.interpolate(c, size=size, mode="bilinear", align_corners=False,
                              antialias=scale < 1).clamp_(0, 1)
        if d is not None:
            d = F.interpolate(d.unsqueeze(1), size=size, mode="nearest-exact").squeeze(1)
    return c, d, (H, W)


def detect(net: nn.Module, color: Any, depth: Any, *, scale: float = 1.0, agnostic: bool = False,
           **postprocess: Any) -> Detections:
    """Instances of one frame at its ORIGINAL resolution.

    color: (H, W, 3) uint8 RGB (numpy or tensor; may be None for inputs='depth');
    depth: (H, W) float metres, 0 = hole (may be None for inputs='rgb').
    The frame is resized by ``scale`` (colour bilinear, antialiased when shrinking; depth
    nearest, so depths are never blended across edges), run through ``net`` in eval mode
    under inference_mode on the net's device (its train/eval mode is restored after), and
    grouped by :func:`instances_from_output` at (H, W). ``postprocess`` overrides the
    defaults in ``net.config`` (center_threshold, nms_kernel, top_k, min_area, score_threshold);
    ``agnostic`` is :func:`instances_from_output`'s.
    """
    model = unwrap_model(net)
    cfg = getattr(model, "config", None)
    if not isinstance(cfg, SegmentationConfig):
        raise TypeError(f"net must be a SegmentationNet (config SegmentationConfig), got {type(model).__name__}")
    kw = cfg.postprocess_defaults()
    unknown = set(postprocess) - set(kw)
    if unknown:
        raise TypeError(f"unknown post-processing argument(s) {sorted(unknown)} (expected {sorted(kw)})")
    kw.update(postprocess)
    if not (isinstance(scale, (int, float)) and np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a finite number > 0, got {scale!r}")
    c, d, (H, W) = network_inputs(color, depth, scale, cfg.inputs, next(model.parameters()).device)
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            out = model(c, d)
            return instances_from_output(out, (H, W), agnostic=agnostic, other=cfg.other_class, **kw)[0]
    finally:
        model.train(was_training)
