"""Stage ``segment``: train the instance segmenter on the rendered frames (docs/networks.md, "Segmentation").

Depends on ``data`` only, so it can train beside ``prior``. Training samples are whole frames
of ``segment.split`` (:class:`~drpose.data.segmentation.SegmentationDataset`): colour, depth,
the run categories' semantic labels and instance ids, resized by ``segment.scale`` and cropped
to ``segment.crop``, augmented (flips, colour jitter, ``segment.scale_jitter``, the data
config's depth-noise model with probability ``segment.noise_prob``). Loss: Panoptic-DeepLab's
cross-entropy over the hardest ``segment.hard_pixel_fraction`` of the pixels + centre-heatmap
MSE + offset L1 against full-resolution targets
(:func:`~drpose.models.segmentation.panoptic_targets`, ``segmentation_loss``). Validation
(``best.pt``): the same loss on whole, un-augmented ``segment.val_split`` frames.

Report: COCO mask AP / AP50 / AP75 (overall and per category, pycocotools) of the final
weights on at most ``segment.val_max`` validation frames at their full resolution, through
the same :class:`~drpose.segmenter.Segmenter` that ``evaluate`` and ``predict`` use; the
scored files are ``val_gt_instances.json`` and ``val_detections.json``; ``val_preview.png``
shows ground truth beside the detections for a few frames.

Writes ``model.pt`` (kind ``segmentation``, extra ``categories``, ``scale``, ``image_size``).
"""
from __future__ import annotations

from functools import partial
from typing import Any

import numpy as np
from torch import Tensor
from torch.utils.data import default_collate

from drpose.data import FrameDataset
from drpose.data.noise import DepthNoise
from drpose.data.segmentation import SegmentationDataset
from drpose.eval.coco import DetFrame, GtFrame
from drpose.inference import SegmenterSpec
from drpose.models.checkpoint import unwrap_model
from drpose.models.segmentation import SegmentationConfig, SegmentationNet, panoptic_targets, segmentation_loss
from drpose.segmenter import SEGMENTATION_KIND, Segmenter
from pipelines.config import PipelineConfig
from pipelines.runner import StageContext
from pipelines.scoring import category_lut, frame_ground_truth, score_masks
from pipelines.stages import category_names, data_dir, evenly_spaced, model_config, write_stage_json
from pipelines.stages.skeleton import Checkpoint, Trained, TrainingStage, Validation, run_training

__all__ = ["run", "network_config", "segmenter_spec", "segmentation_terms", "mask_report", "render_preview",
           "PREVIEW_FRAMES"]

PREVIEW_FRAMES = 4


def network_config(cfg: PipelineConfig, source: str = "<config>") -> SegmentationConfig:
    return model_config(SegmentationConfig, cfg.segment.model, "segment.model",
                        {"num_categories": len(category_names(cfg))}, source)


def segmenter_spec(cfg: PipelineConfig) -> SegmenterSpec:
    """How the run's segmenter sees frames (the ``segmenter`` entry of ``inference.json``)."""
    cam = cfg.data.camera
    return SegmenterSpec(image_size=(cam.height, cam.width), scale=cfg.segment.scale,
                         score_threshold=cfg.segment.score_threshold)


def segmentation_terms(net: SegmentationNet, batch: dict[str, Tensor], *,
                       hard_pixel_fraction: float = 0.2) -> dict[str, Tensor]:
    """Loss terms of a batch of :class:`SegmentationDataset` samples (targets at full resolution)."""
    targets = panoptic_targets(batch["semantic"], batch["instance"], stride=1,
                               sigma=unwrap_model(net).config.center_sigma)
    return segmentation_loss(net(batch["color"], batch["depth"]), targets, hard_pixel_fraction=hard_pixel_fraction)


def _noise(cfg: PipelineConfig) -> DepthNoise:
    n = cfg.data.noise
    return DepthNoise(sigma_base=n.sigma_base, sigma_quadratic=n.sigma_quadratic, edge_dropout=n.edge_dropout,
                      holes=n.holes, hole_radius=tuple(n.hole_radius))


def _dataset(ctx: StageContext, split: str, train: bool) -> SegmentationDataset:
    """Training: ``segment.crop`` crops, augmented when ``segment.augment``; validation: whole resized frames."""
    cfg, sec = ctx.cfg, ctx.cfg.segment
    cam = cfg.data.camera
    size = tuple(sec.crop) if train else (round(cam.height * sec.scale), round(cam.width * sec.scale))
    return SegmentationDataset([data_dir(ctx, split)], categories=category_names(cfg), size=size, scale=sec.scale,
                               augment=train and sec.augment, seed=cfg.seed, noise=_noise(cfg), noise_prob=sec.noise_prob,
                               scale_jitter=tuple(sec.scale_jitter))


def render_preview(frames: list[tuple[np.ndarray, GtFrame, DetFrame]], names: list[str]) -> np.ndarray:
    """Ground truth (left) beside detections (right) for each (colour, gt, detections) frame."""
    from drpose.viz import draw_masks, instance_colors, montage

    tiles, titles = [], []
    for color, gt, det in frames:
        n = max(len(gt.category_ids), len(det.category_ids), 1)
        colors = instance_colors(n)
        tiles.append(draw_masks(color, gt.masks, colors, [names[c - 1] for c in gt.category_ids]))
        tiles.append(draw_masks(color, det.masks, colors,
                                [f"{names[c - 1]} {s:.2f}" for c, s in zip(det.category_ids, det.scores)]))
        titles += [f"frame {gt.image_id}: ground truth", f"frame {gt.image_id}: detected"]
    return montage(tiles, cols=2, titles=titles)


def mask_report(segmenter: Segmenter, split_dir, names: list[str], out_dir, max_frames: int,
                progress: bool = True) -> dict[str, Any]:
    """COCO mask AP of ``segmenter`` on at most ``max_frames`` evenly spaced frames of a split;
    writes the scored COCO files and ``val_preview.png`` into ``out_dir``."""
    from PIL import Image
    from tqdm import tqdm

    from drpose.utils.io import atomic_path

    ds = FrameDataset(split_dir, load_color=True)
    try:
        lut = category_lut(ds.categories, names)
        gts, dets, preview = [], [], []
        idx = evenly_spaced(len(ds), max_frames)
        for i in tqdm(idx, desc="segment val", unit="frame", disable=not progress, dynamic_ncols=True):
            fr = ds[i]
            gt = frame_ground_truth(fr["frame_index"], fr, lut)
            d = segmenter(fr["color"].numpy(), fr["depth"].numpy())
            det = DetFrame(image_id=gt.image_id, masks=d.masks, category_ids=d.class_ids, scores=d.scores)
            gts.append(gt)
            dets.append(det)
            if len(preview) < PREVIEW_FRAMES:
                preview.append((fr["color"].numpy(), gt, det))
    finally:
        ds.close()
    ap = score_masks(gts, dets, names, out_dir, prefix="val_")
    if preview:
        with atomic_path(out_dir / "val_preview.png", suffix=".png") as tmp:
            Image.fromarray(render_preview(preview, names)).save(tmp, format="PNG")
        ap["preview"] = "val_preview.png"
    return ap


def run(ctx: StageContext, *, progress: bool = True) -> dict[str, Any]:
    cfg, sec = ctx.cfg, ctx.cfg.segment
    names = category_names(cfg)
    net_cfg = network_config(cfg)
    spec = segmenter_spec(cfg)
    train_ds = _dataset(ctx, sec.split, True)
    terms = partial(segmentation_terms, hard_pixel_fraction=sec.hard_pixel_fraction)
    val = None
    if sec.val_split is not None:
        val_ds = _dataset(ctx, sec.val_split, False)
        idx = evenly_spaced(len(val_ds), sec.val_max)
        val = Validation(val_ds, idx, sec.train.batch_size, terms, collate=default_collate) if idx else None

    def report(t: Trained) -> tuple[dict, dict]:
        ap = None
        if sec.val_split is not None:
            seg = Segmenter(t.model, names, spec)
            ap = mask_report(seg, data_dir(ctx, sec.val_split), names, ctx.stage_dir, sec.val_max,
                             progress=progress and ctx.is_main)
        return ({"categories": names, "samples": train_ds.category_counts(), "frames": len(train_ds),
                 "val": t.result.last_val, "mask_ap": ap},
                {"steps": t.result.step, "weights": t.weights, "frames": len(train_ds),
                 **({k: ap[k] for k in ("AP", "AP50", "AP75")} if ap else {})})

    extra = {"categories": names, "scale": sec.scale, "image_size": list(spec.image_size)}
    return run_training(ctx, TrainingStage(
        build=lambda: SegmentationNet(net_cfg), train_set=train_ds, losses=terms, val=val,
        report=report, collate=None,
        checkpoints=[Checkpoint("model.pt", SEGMENTATION_KIND, net_cfg, extra)]), progress=progress)

