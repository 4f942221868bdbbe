"""Training targets of the bottom-up segmentation network from label maps (Panoptic-DeepLab §3.2;
docs/networks.md, Segmentation)."""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["panoptic_targets", "grid_coordinates", "sample_labels"]


def grid_coordinates(n: int, stride: int, device=None) -> Tensor:
    """(n,) float32 input-pixel coordinate of the centre of each stride-``stride`` cell:
    i*stride + (stride-1)/2 (pixel centres at integers; the convention of bilinear resizing
    with align_corners=False)."""
    return torch.arange(n, device=device, dtype=torch.float32) * stride + (stride - 1) / 2


def sample_labels(labels: Tensor, stride: int) -> Tensor:
    """(B, H, W) label map -> (B, ceil(H/stride), ceil(W/stride)): the label of the pixel at
    (i*stride + stride//2, j*stride + stride//2) (clamped to the image), nearest to each cell centre."""
    if stride == 1:
        return labels
    h, w = labels.shape[-2:]
    rows = (torch.arange(-(-h // stride), device=labels.device) * stride + stride // 2).clamp(max=h - 1)
    cols = (torch.arange(-(-w // stride), device=labels.device) * stride + stride // 2).clamp(max=w - 1)
    return labels[:, rows][:, :, cols]


def _check_labels(semantic: Tensor, instance: Tensor) -> None:
    for name, t in (("semantic", semantic), ("instance", instance)):
        if not isinstance(t, Tensor):
            raise TypeError(f"{name} must be a (B, H, W) int64 tensor, got {type(t).__name__}")
        if t.dim() != 3:
            raise ValueError(f"{name} must have shape (B, H, W), got {tuple(t.shape)}")
        if t.dtype != torch.int64:
            raise ValueError(f"{name} must be int64, got {t.dtype}")
    if semantic.shape != instance.shape:
        raise ValueError(f"semantic {tuple(semantic.shape)} and instance {tuple(instance.shape)} differ in shape")
    if semantic.numel() == 0:
        raise ValueError(f"empty label maps {tuple(semantic.shape)}")
    if semantic.min() < -1:
        raise ValueError(f"semantic labels must be -1 (ignore), 0 (background) or 1..C, got {int(semantic.min())}")
    if instance.min() < 0:
        raise ValueError(f"instance ids must be 0 (none) or >= 1, got {int(instance.min())}")


def panoptic_targets(
    semantic: Tensor,
    instance: Tensor,
    *,
    stride: int = 1,
    sigma: float,
    small_instance_area: int = 0,
    small_instance_weight: float = 3.0,
) -> dict[str, Tensor]:
    """Semantic, centre-heatmap and offset targets at stride ``stride`` of the label maps.

    Args:
        semantic: (B, H, W) int64; -1 ignore, 0 background (distractors included), 1..C categories.
        instance: (B, H, W) int64; 0 none, k >= 1 an instance id unique within its image. Only
            pixels with semantic > 0 belong to an instance ("things"); ids on background or
            ignored pixels are dropped.
        stride: 1 gives full-resolution targets (what :func:`segmentation_loss` compares with
            the upsampled outputs, as Panoptic-DeepLab does); the network's output stride (4)
            gives targets on its output grid, cell (i, j) taking the labels of the pixel nearest
            its centre (:func:`sample_labels`).
        sigma: Gaussian sigma of the heatmap in input pixels.
        small_instance_area / small_instance_weight: semantic pixels of instances with fewer
            than ``small_instance_area`` full-resolution pixels weigh ``small_instance_weight``
            (Panoptic-DeepLab: 3 below 64x64 px at 1024x2048); 0 turns it off.

    Returns (h = ceil(H / stride), w = ceil(W / stride)), all on the labels' device:
        semantic (B, h, w) int64; semantic_weight (B, h, w) float32, 0 on ignored pixels;
        center (B, 1, h, w) float32, per instance a Gaussian exp(-d^2 / 2 sigma^2) around the
        cell nearest its centre of mass (so it peaks at exactly 1), max over instances;
        center_weight (B, 1, h, w) float32, 0 on ignored pixels;
        offset (B, 2, h, w) float32, (dy, dx) in input pixels from the cell centre to its
        instance's (unrounded) centre of mass, 0 elsewhere; offset_weight (B, 1, h, w) float32,
        1 on instance pixels. Centres of mass are taken over the full-resolution pixels.
    """
    _check_labels(semantic, instance)
    if not isinstance(stride, int) or stride < 1:
        raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0 pixels, got {sigma}")
    b, H, W = semantic.shape
    dev = semantic.device
    sem_s, inst_s = sample_labels(semantic, stride), sample_labels(instance, stride)
    h, w = sem_s.shape[-2:]
    ys, xs = grid_coordinates(h, stride, dev), grid_coordinates(w, stride, dev)

    center = torch.zeros(b, 1, h, w, device=dev)
    offset = torch.zeros(b, 2, h, w, device=dev)
    offset_weight = torch.zeros(b, 1, h, w, device=dev)
    semantic_weight = (sem_s >= 0).float()
    for i in range(b):  # a few instances per image: vectorised over instances and pixels
        thing = (instance[i] > 0) & (semantic[i] > 0)
        if not thing.any():
            continue
        ids, inverse = torch.unique(instance[i][thing], return_inverse=True)
        k = ids.numel()
        py, px = thing.nonzero(as_tuple=True)
        area = torch.bincount(inverse, minlength=k).double()
        cy = (torch.bincount(inverse, weights=py.double(), minlength=k) / area).float()
        cx = (torch.bincount(inverse, weights=px.double(), minlength=k) / area).float()
        # Gaussian on the nearest cell (peak exactly 1 there, so max-pool NMS finds it)
        gy = ys[((cy - (stride - 1) / 2) / stride).round().long().clamp(0, h - 1)]
        gx = xs[((cx - (stride - 1) / 2) / stride).round().long().clamp(0, w - 1)]
        gauss_y = torch.exp(-((ys.view(1, h) - gy.view(k, 1)) ** 2) / (2 * sigma**2))  # separable
        gauss_x = torch.exp(-((xs.view(1, w) - gx.view(k, 1)) ** 2) / (2 * sigma**2))
        center[i, 0] = (gauss_y.view(k, h, 1) * gauss_x.view(k, 1, w)).amax(dim=0)
        # cells whose sampled label is one of this image's instances
        idx = torch.searchsorted(ids, inst_s[i]).clamp(max=k - 1)
        member = (sem_s[i] > 0) & (inst_s[i] > 0) & (ids[idx] == inst_s[i])
        offset[i, 0] = torch.where(member, cy[idx] - ys.view(h, 1), 0.0)
        offset[i, 1] = torch.where(member, cx[idx] - xs.view(1, w), 0.0)
        offset_weight[i, 0] = member.float()
        if small_instance_area > 0:
            small = member & (area[idx] < small_instance_area)
            semantic_weight[i] = torch.where(small, semantic_weight[i] * small_instance_weight, semantic_weight[i])
    return {
        "semantic": sem_s,
        "semantic_weight": semantic_weight,
        "center": center,
        "center_weight": (sem_s >= 0).float().unsqueeze(1),
        "offset": offset,
        "offset_weight": offset_weight,
    }
