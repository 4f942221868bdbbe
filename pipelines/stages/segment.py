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

Then, with ``segment.classifier.enabled`` (default), the per-instance classifier
(docs/networks.md, "Instance classifier"): trained on the ground-truth instances of
``segment.split`` (:class:`~drpose.data.crops.InstanceCropDataset`: full-resolution crops,
box/colour/mask jitter and the depth noise when ``segment.augment``), cross-entropy, validated
on those of ``segment.val_split`` (its ``best.pt`` at the lowest val cross-entropy). Its
training state lives in ``classifier/`` (``last.pt``, ``best.pt``: the training loop's fixed
names, so the two trainings cannot overwrite each other and each resumes after a kill). The
mask-AP report runs after it, so the segmenter it scores names instances with the classifier;
``metrics.json`` gains ``classifier`` (val accuracy, overall and per category, and the
confusion matrix).

A re-run made stale by keys the segmentation net does not depend on (``segment.classifier``,
``segment.score_threshold``) takes the finished net of ``segment.prev`` instead of training it
again (:func:`reusable_network`; ``network.json`` records :func:`network_hash`): its
``last.pt`` / ``best.pt`` and its training records are copied. Likewise the finished classifier
is taken when no key it depends on changed (:func:`reusable_classifier`;
``classifier/classifier.json`` records :func:`classifier_hash`, which leaves out the net's own
keys and the inference keys ``segment.score_threshold``, ``segment.classifier.flip_test`` /
``drop_background``). The report always runs anew. ``--force segment`` retrains both.

Writes ``model.pt`` (kind ``segmentation``, extra ``categories``, ``scale``, ``image_size``) and
``classifier.pt`` (kind ``crop_classifier``, extra ``categories``).
"""
from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.data import default_collate

from drpose.data import FrameDataset
from drpose.data.crops import InstanceCropDataset
from drpose.data.frame_cache import FrameCache
from drpose.data.noise import DepthNoise
from drpose.data.segmentation import SegmentationDataset
from drpose.eval.coco import DetFrame, GtFrame
from drpose.inference import SegmenterSpec
from drpose.models import save_checkpoint
from drpose.models.checkpoint import unwrap_model
from drpose.models.segmentation import (CropClassifier, CropClassifierConfig, SegmentationConfig, SegmentationNet,
                                        panoptic_targets, segmentation_loss)
from drpose.segmenter import CLASSIFIER_FILE, CLASSIFIER_KIND, SEGMENTATION_KIND, Segmenter
from drpose.utils.config import config_hash
from drpose.utils.io import atomic_path, write_json_atomic
from pipelines.config import PipelineConfig, hash_record
from pipelines.curves import LOG_FILE, read_log, split_event
from pipelines.runner import DONE, StageContext, prev_dir, read_marker
from pipelines.scoring import category_lut, frame_ground_truth, score_masks
from pipelines.stages import StageError, category_names, data_dir, evenly_spaced, iterate_batches, model_config, \
    write_stage_json
from pipelines.stages.skeleton import (Checkpoint, Trained, TrainingStage, Validation, finalize_weights, run_training,
                                       validate)
from pipelines.training import TrainResult, barrier, train_loop

__all__ = ["run", "network_config", "classifier_config", "segmenter_spec", "segmentation_terms", "classifier_terms",
           "classifier_report", "train_classifier", "mask_report", "render_preview", "network_hash", "reusable_network",
           "reuse_network", "classifier_hash", "reusable_classifier", "reuse_classifier", "PREVIEW_FRAMES",
           "CLASSIFIER_DIR", "NETWORK_RECORD", "CLASSIFIER_RECORD"]

PREVIEW_FRAMES = 4
CLASSIFIER_DIR = "classifier"  # the classifier's last.pt / best.pt / tb, apart from the net's
NETWORK_RECORD = "network.json"  # {"hash": network_hash, "val": the net's last val}, once the net is trained
# segment keys the segmentation net's weights do not depend on
_NOT_NETWORK = ("classifier", "score_threshold")
_NETWORK_STATE = ("last.pt", "best.pt")
# the net's log records a reuse copies (its resumes too, so its curves read as they did)
_NETWORK_EVENTS = {("", k) for k in ("train", "val", "resume", "nonfinite")}
CLASSIFIER_RECORD = "classifier.json"  # in CLASSIFIER_DIR: {"hash": classifier_hash}, once it is trained
# segment keys that only the segmenter's inference reads: neither network's weights depend on them
_INFERENCE = ("score_threshold",)
# segment keys only the segmentation net's training reads (a key missing here costs a needless
# classifier retraining, never a wrong reuse)
_NETWORK_ONLY = ("train", "model", "scale", "crop", "scale_jitter", "hard_pixel_fraction", "val_max")
_CLASSIFIER_INFERENCE = ("flip_test", "drop_background")
_CLASSIFIER_EVENTS = {("classifier_", k) for k in ("train", "val", "resume", "nonfinite")}


def network_config(cfg: PipelineConfig, source: str = "<config>") -> SegmentationConfig:
    """The segmentation net's config; also checks the classifier's (so that
    :func:`~pipelines.stages.validate_pipeline` finds a bad ``segment.classifier.model`` before
    anything runs)."""
    if cfg.segment.classifier.enabled:
        classifier_config(cfg, source)
    return model_config(SegmentationConfig, cfg.segment.model, "segment.model",
                        {"num_categories": len(category_names(cfg)),
                         "other_class": cfg.segment.distractors == "other"}, source)


def classifier_config(cfg: PipelineConfig, source: str = "<config>") -> CropClassifierConfig:
    """The instance classifier's config: its preset and overrides, with the run's categories
    and ``segment.classifier``'s crop size, margin and background class."""
    sec = cfg.segment.classifier
    return model_config(CropClassifierConfig, sec.model, "segment.classifier.model",
                        {"num_categories": len(category_names(cfg)), "crop_size": sec.crop_size,
                         "margin": sec.margin, "background": sec.background, "mask_head": sec.refine_masks,
                         "frame_channel": sec.frame_channel},
                        source)


def segmenter_spec(cfg: PipelineConfig) -> SegmenterSpec:
    """How the run's segmenter sees frames (the ``segmenter`` entry of ``inference.json``)."""
    cam = cfg.data.camera
    c = cfg.segment.classifier
    return SegmenterSpec(image_size=(cam.height, cam.width), scale=cfg.segment.scale,
                         score_threshold=cfg.segment.score_threshold, flip_test=c.flip_test,
                         drop_background=c.drop_background)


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


def _dataset(ctx: StageContext, split: str, train: bool, frames: FrameCache) -> SegmentationDataset:
    """Training: ``segment.crop`` crops, augmented when ``segment.augment``; validation: whole resized frames."""
    cfg, sec = ctx.cfg, ctx.cfg.segment
    cam = cfg.data.camera
    size = tuple(sec.crop) if train else (round(cam.height * sec.scale), round(cam.width * sec.scale))
    return SegmentationDataset([data_dir(ctx, split)], categories=category_names(cfg), size=size, scale=sec.scale,
                               augment=train and sec.augment, seed=cfg.seed, noise=_noise(cfg), noise_prob=sec.noise_prob,
                               scale_jitter=tuple(sec.scale_jitter), other_objects=sec.distractors == "other",
                               frame_cache=frames)


def _crop_dataset(ctx: StageContext, split: str, train: bool, net_cfg: CropClassifierConfig,
                  frames: FrameCache) -> InstanceCropDataset:
    """Ground-truth instance crops of a split; augmented (border cuts with
    ``segment.classifier.truncate``, box, flip, colour, mask jitter, the data config's depth noise
    with ``segment.noise_prob``) in training when ``segment.augment``; with
    the classifier's background class also distractor and table-blob crops."""
    cfg, sec = ctx.cfg, ctx.cfg.segment
    csec = sec.classifier
    return InstanceCropDataset([data_dir(ctx, split)], category_names(cfg), crop_size=net_cfg.crop_size,
                               margin=net_cfg.margin, augment=train and sec.augment, seed=cfg.seed,
                               min_pixels=sec.classifier.min_pixels, use_height=net_cfg.use_height,
                               depth_scale=net_cfg.depth_scale, height_scale=net_cfg.height_scale,
                               noise=_noise(cfg), noise_prob=sec.noise_prob,
                               cache_mb=csec.cache_mb, background=net_cfg.background,
                               background_fraction=csec.background_fraction, blob_share=csec.blob_share,
                               mask_targets=net_cfg.mask_head, frame_cache=frames,
                               frame_channel=net_cfg.frame_channel, truncate=csec.truncate if train else 0.0)


def classifier_terms(net: nn.Module, batch: dict[str, Tensor], *, mask_weight: float = 1.0) -> dict[str, Tensor]:
    """Cross-entropy and accuracy of a batch of :class:`InstanceCropDataset` samples; with a mask
    head also its binary cross-entropy over the object samples' crops (``mask``; 0 for a batch
    of background samples only, which have no mask to learn). ``loss`` = cross-entropy +
    ``mask_weight`` x mask loss. (No mask IoU here: un-augmented validation crops carry the exact
    mask as input, so the head's quality shows in the stage's mask AP on the proposals instead.)"""
    cfg = unwrap_model(net).config
    logits, mask_logits = net(batch["crop"], with_masks=True) if cfg.mask_head else (net(batch["crop"]), None)
    ce = F.cross_entropy(logits, batch["label"])
    accuracy = (logits.argmax(dim=1) == batch["label"]).float().mean()
    if mask_logits is None:
        return {"loss": ce, "accuracy": accuracy}
    obj = batch["label"] < cfg.num_categories
    if bool(obj.any()):
        mask = F.binary_cross_entropy_with_logits(mask_logits[obj], batch["mask"][obj])
    else:
        mask = mask_logits.sum() * 0.0  # keeps the head in the graph (DDP expects every parameter used)
    return {"loss": ce + mask_weight * mask, "cross_entropy": ce.detach(), "mask": mask.detach(), "accuracy": accuracy}


def _classifier_loss(net: nn.Module, batch: dict[str, Tensor], *, mask_weight: float = 1.0
                     ) -> tuple[Tensor, dict[str, Tensor]]:
    terms = classifier_terms(net, batch, mask_weight=mask_weight)
    return terms.pop("loss"), terms


def classifier_report(model: nn.Module, val: Validation, names: list[str]) -> dict[str, Any]:
    """Accuracy of ``model`` on ``val``'s crops, overall and per category (instances of that
    category named right), and the confusion matrix (rows: true, columns: predicted); with the
    classifier's background class, ``background`` is the last row and column."""
    dev = next(model.parameters()).device
    if unwrap_model(model).config.background:
        names = [*names, "background"]
    confusion = np.zeros((len(names), len(names)), np.int64)
    was = model.training
    model.eval()
    try:
        with torch.no_grad():
            for batch in iterate_batches(val.dataset, val.indices, val.batch_size, dev, val.collate):
                pred = model(batch["crop"]).argmax(dim=1).cpu().numpy()
                np.add.at(confusion, (batch["label"].cpu().numpy(), pred), 1)
    finally:
        model.train(was)
    n = confusion.sum(axis=1)
    return {
        "accuracy": float(np.trace(confusion) / max(confusion.sum(), 1)),
        "instances": int(confusion.sum()),
        "per_category": {c: {"accuracy": float(confusion[i, i] / n[i]) if n[i] else None, "instances": int(n[i])}
                         for i, c in enumerate(names)},
        "confusion": confusion.tolist(),
    }


@dataclass(frozen=True)
class ClassifierData:
    """What the classifier trains and validates on (built before anything trains, so that an
    empty split fails at once)."""

    config: CropClassifierConfig
    train_set: InstanceCropDataset
    val: Optional[Validation]


@dataclass(frozen=True)
class TrainedClassifier:
    model: CropClassifier
    result: TrainResult
    weights: str  # 'best' | 'last'


def classifier_data(ctx: StageContext, frames: FrameCache) -> ClassifierData:
    """The classifier's config, training crops (``segment.split``) and validation (at most
    ``segment.classifier.val_max`` crops of ``segment.val_split``, evenly spaced), reading
    through ``frames`` (the stage's cache, shared with the net's datasets)."""
    cfg, sec = ctx.cfg, ctx.cfg.segment
    csec = sec.classifier
    net_cfg = classifier_config(cfg)
    train_ds = _crop_dataset(ctx, sec.split, True, net_cfg, frames)
    if len(train_ds) == 0:
        raise StageError(f"{ctx.stage}: no classifier training samples (split '{sec.split}' has no instance of "
                         f"{category_names(cfg)} with >= {csec.min_pixels} visible pixels; "
                         "segment.classifier.min_pixels)")
    val = None
    if sec.val_split is not None:
        val_ds = _crop_dataset(ctx, sec.val_split, False, net_cfg, frames)
        idx = evenly_spaced(len(val_ds), csec.val_max)
        terms = partial(classifier_terms, mask_weight=csec.mask_weight)
        val = Validation(val_ds, idx, csec.train.batch_size, terms, collate=default_collate) if idx else None
    return ClassifierData(net_cfg, train_ds, val)


def train_classifier(ctx: StageContext, data: ClassifierData, *, progress: bool = True) -> Optional[TrainedClassifier]:
    """Train the instance classifier as :func:`~pipelines.stages.skeleton.run_training` trains a
    stage's network (steps 1-4, with ``segment.classifier.train``; every rank takes part), its
    training state in ``classifier/``, and write ``classifier.pt`` on rank 0. Returns it on
    rank 0 with its final weights loaded, None on the other ranks."""
    cfg = ctx.cfg
    stage_dir = ctx.stage_dir / CLASSIFIER_DIR
    torch.manual_seed(cfg.seed)  # initial weights, whatever the segmentation net's training drew
    model = CropClassifier(data.config)
    val = data.val
    loss = partial(_classifier_loss, mask_weight=cfg.segment.classifier.mask_weight)
    result = train_loop(model, loss, data.train_set, cfg.segment.classifier.train, stage_dir,
                        collate_fn=default_collate, val_fn=None if val is None else (lambda m: validate(m, val)),
                        device=ctx.device, log=lambda event, **kw: ctx.log(f"classifier_{event}", **kw),
                        seed=cfg.seed, resume=ctx.resume, progress=progress and ctx.is_main)
    if not ctx.is_main:
        return None
    which = finalize_weights(model, stage_dir, val is not None)
    save_checkpoint(ctx.stage_dir / CLASSIFIER_FILE, model, data.config, CLASSIFIER_KIND,
                    extra={"categories": category_names(cfg), "weights": which, "step": result.step})
    write_json_atomic(stage_dir / CLASSIFIER_RECORD, {"hash": classifier_hash(cfg, _data_run(ctx))})
    return TrainedClassifier(model.eval(), result, which)


def network_hash(cfg: PipelineConfig, data_run: Optional[str]) -> str:
    """Hash of what the segmentation net's weights depend on: the ``segment`` section less
    :data:`_NOT_NETWORK` (its options added later left out at their earlier value, as in the
    stage hash: :func:`~pipelines.config.hash_record`), the run seed and ``data_run`` (the data
    stage's DONE ``run_id``)."""
    return _segment_hash(cfg, data_run, _NOT_NETWORK)


def classifier_hash(cfg: PipelineConfig, data_run: Optional[str]) -> str:
    """Hash of what the classifier's weights depend on: the ``segment`` section less
    :data:`_INFERENCE` and :data:`_NETWORK_ONLY`, and ``classifier`` less
    :data:`_CLASSIFIER_INFERENCE` (as :func:`network_hash`, the run seed and ``data_run``). The
    classifier trains on ground-truth crops from its own seed, so the net's keys do not enter."""
    return _segment_hash(cfg, data_run, _INFERENCE + _NETWORK_ONLY, _CLASSIFIER_INFERENCE)


def _segment_hash(cfg: PipelineConfig, data_run: Optional[str], drop: tuple[str, ...],
                  drop_classifier: tuple[str, ...] = ()) -> str:
    """config_hash of the ``segment`` section (:func:`~pipelines.config.hash_record`) less
    ``drop`` and its operational keys (``cache_mb``: no weight depends on them), and
    ``classifier`` less ``drop_classifier``, with the run seed and ``data_run``."""
    drop = (*drop, *type(cfg.segment).OPERATIONAL)
    sec = {k: v for k, v in hash_record(cfg.segment).items() if k not in drop}
    if "classifier" in sec:
        sec["classifier"] = {k: v for k, v in sec["classifier"].items() if k not in drop_classifier}
    return config_hash({"segment": sec, "seed": cfg.seed, "data": data_run})


def _data_run(ctx: StageContext) -> Optional[str]:
    return (read_marker(ctx.inputs["data"] / DONE) or {}).get("run_id")


def reusable_network(ctx: StageContext) -> Optional[Path]:
    """``<run>/segment.prev`` when its segmentation net finished under the same
    :func:`network_hash` and this is a fresh (stale, not forced, not resumed) run; else None.
    Every rank decides alike: it reads only ``segment.prev`` and the data marker."""
    return _reusable(ctx, "", NETWORK_RECORD, network_hash)


def reuse_network(ctx: StageContext, prev: Path) -> Optional[dict]:
    """Copy the finished net's training state (:data:`_NETWORK_STATE`) and its train / val log
    records from ``prev`` into the stage folder (rank 0; every rank waits). Returns the net's
    last val record of ``prev`` (None without one)."""
    record = read_marker(prev / NETWORK_RECORD) or {}
    if ctx.is_main:
        n = _copy_training(prev, ctx.stage_dir, "", _NETWORK_EVENTS)  # before the classifier's records
        ctx.log("reuse_network", source=str(prev), hash=record.get("hash"), records=n)
    barrier()
    return record.get("val")


def _copy_training(prev: Path, stage_dir: Path, sub: str, events: set) -> int:
    """Copy ``prev/sub``'s training state (:data:`_NETWORK_STATE`) to ``stage_dir/sub`` and
    append ``prev``'s log records of ``events`` to the stage's log; returns how many."""
    (stage_dir / sub).mkdir(parents=True, exist_ok=True)
    for f in _NETWORK_STATE:
        if (prev / sub / f).is_file():
            with atomic_path(stage_dir / sub / f) as tmp:  # a kill mid-copy leaves no torn last.pt
                shutil.copy2(prev / sub / f, tmp)
    records, _ = read_log(prev / LOG_FILE)
    lines = [json.dumps(r) for r in records if split_event(r["event"]) in events]
    with open(stage_dir / LOG_FILE, "a") as fh:
        fh.write("".join(line + "\n" for line in lines))
    return len(lines)


def reusable_classifier(ctx: StageContext) -> Optional[Path]:
    """``<run>/segment.prev`` when its classifier finished under this run's
    :func:`classifier_hash` and this is a fresh (stale, not forced, not resumed) run; else None
    (whether or not the net is reused: :func:`reusable_network`)."""
    return _reusable(ctx, CLASSIFIER_DIR, CLASSIFIER_RECORD, classifier_hash)


def _reusable(ctx: StageContext, sub: str, record_name: str, hash_fn) -> Optional[Path]:
    """``segment.prev`` when this is a fresh (not forced, not resumed) run and ``prev/sub`` holds
    a finished training (``last.pt``) whose ``record_name`` has this run's ``hash_fn``; else None."""
    if ctx.forced or ctx.resume:
        return None
    prev = prev_dir(ctx.stage_dir)
    record = read_marker(prev / sub / record_name)
    if record is None or record.get("hash") != hash_fn(ctx.cfg, _data_run(ctx)):
        return None
    return prev if (prev / sub / "last.pt").is_file() else None


def reuse_classifier(ctx: StageContext, prev: Path) -> None:
    """Copy the finished classifier's training state and its log records from ``prev`` (rank 0;
    every rank waits), after the net is trained or reused, so the log keeps the net's records first."""
    if ctx.is_main:
        n = _copy_training(prev, ctx.stage_dir, CLASSIFIER_DIR, _CLASSIFIER_EVENTS)
        ctx.log("reuse_classifier", source=str(prev), records=n)
    barrier()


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
    frames = FrameCache(sec.cache_mb)  # the net's and the classifier's samples read the same frames
    train_ds = _dataset(ctx, sec.split, True, frames)
    terms = partial(segmentation_terms, hard_pixel_fraction=sec.hard_pixel_fraction)
    val = None
    if sec.val_split is not None:
        val_ds = _dataset(ctx, sec.val_split, False, frames)
        idx = evenly_spaced(len(val_ds), sec.val_max)
        val = Validation(val_ds, idx, sec.train.batch_size, terms, collate=default_collate) if idx else None

    clf_data = classifier_data(ctx, frames) if sec.classifier.enabled else None
    seg: dict[str, Any] = {}

    prev = reusable_network(ctx)
    reused_val = reuse_network(ctx, prev) if prev is not None else None
    prev_clf = reusable_classifier(ctx) if clf_data is not None else None

    def report(t: Trained) -> tuple[dict, dict]:
        # the mask AP needs the classifier, which trains next (on every rank): reported below
        last_val = t.result.last_val or reused_val
        seg["trained"], seg["val"] = t, last_val
        write_json_atomic(ctx.stage_dir / NETWORK_RECORD, {"hash": network_hash(cfg, _data_run(ctx)),
                                                           "val": last_val})
        return ({"categories": names, "samples": train_ds.category_counts(), "frames": len(train_ds),
                 "val": last_val},
                {"steps": t.result.step, "weights": t.weights, "frames": len(train_ds),
                 "network_reused": prev is not None, "classifier_reused": prev_clf is not None})

    extra = {"categories": names, "scale": sec.scale, "image_size": list(spec.image_size)}
    # a reused net's last.pt is at its final step: the loop restores it and trains nothing
    net_ctx = replace(ctx, resume=True) if prev is not None else ctx
    summary = run_training(net_ctx, TrainingStage(
        build=lambda: SegmentationNet(net_cfg), train_set=train_ds, losses=terms, val=val,
        report=report, collate=None,
        checkpoints=[Checkpoint("model.pt", SEGMENTATION_KIND, net_cfg, extra)]), progress=progress)
    if prev_clf is not None:  # its last.pt is at its final step: the loop trains nothing
        reuse_classifier(ctx, prev_clf)
    clf_ctx = replace(ctx, resume=True) if prev_clf is not None else ctx
    clf = train_classifier(clf_ctx, clf_data, progress=progress) if clf_data is not None else None
    if not ctx.is_main:
        return {}
    t: Trained = seg["trained"]
    clf_metrics = None
    if clf is not None:
        clf_metrics = {"train": clf.result.summary(), "weights": clf.weights,
                       "samples": clf_data.train_set.category_counts(), "skipped": clf_data.train_set.skipped,
                       "val": None if clf_data.val is None else classifier_report(clf.model, clf_data.val, names)}
        summary["classifier_steps"] = clf.result.step
        if clf_metrics["val"] is not None:
            summary["classifier_accuracy"] = clf_metrics["val"]["accuracy"]
    ap = None
    if sec.val_split is not None:
        segmenter = Segmenter(t.model, names, spec, classifier=None if clf is None else clf.model)
        ap = mask_report(segmenter, data_dir(ctx, sec.val_split), names, ctx.stage_dir, sec.val_max,
                         progress=progress and ctx.is_main)
        summary.update({k: ap[k] for k in ("AP", "AP50", "AP75")})
    # run_training wrote metrics.json without these; the stage is DONE only after this rewrite
    write_stage_json(ctx, "metrics.json", {
        "train": t.result.summary(), "weights": t.weights, "categories": names, "samples": train_ds.category_counts(),
        "frames": len(train_ds), "val": seg["val"], "mask_ap": ap, "classifier": clf_metrics})
    return summary
