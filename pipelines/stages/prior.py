"""Stage ``prior``: the categorical shape priors (SPD's mean embedding).

One :class:`~drpose.models.ShapePriorAE` is trained on the complete NOCS model points of
every training instance of every category (SPD trains one autoencoder over all categories);
each sample is a random ``prior.points`` subset of one model's ``models/<key>/points``. The
prior of a category is the decoded mean latent code of its training models
(:func:`~drpose.models.category_prior`).

Writes ``priors.pt`` = ``{'categories': [names], 'priors': (C, P, 3) float32}`` (run-category
order, ``torch.load(weights_only=True)``), ``model.pt`` (kind ``prior``) and ``metrics.json``
(validation reconstruction CD and each prior's CD to its category's held-out models).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset, default_collate

from drpose.data import ShardFormatError, read_dataset
from drpose.data.observed import resample_indices
from drpose.eval.report import chamfer_table
from drpose.geometry import chamfer_distance
from drpose.models import ShapePriorAE, ShapePriorConfig, category_prior, prior_loss
from drpose.models.prior import save_priors
from pipelines.config import PipelineConfig
from pipelines.runner import StageContext
from pipelines.stages import StageError, category_names, data_dir, evenly_spaced, model_config
from pipelines.stages.skeleton import Checkpoint, Trained, TrainingStage, Validation, run_training

__all__ = ["run", "network_config", "read_model_points", "ModelPointsDataset"]


def network_config(cfg: PipelineConfig, source: str = "<config>") -> ShapePriorConfig:
    """The autoencoder config: preset + overrides, decoding ``prior.points`` points."""
    return model_config(ShapePriorConfig, cfg.prior.model, "prior.model", {"num_points": cfg.prior.points}, source)


def read_model_points(root: Path, categories: list[str]) -> dict[str, list[np.ndarray]]:
    """Complete NOCS points of every model instance in a split, grouped by category name.

    Reads ``models/<key>/points`` (P, 3) of the models the instance tables reference (each
    model once, in order of first appearance). Categories without a model get an empty list.
    """
    index, tables = read_dataset(root)
    names = {int(c["id"]): str(c["name"]) for c in index.categories}
    out: dict[str, list[np.ndarray]] = {c: [] for c in categories}
    seen: set[str] = set()
    for info, table in zip(index.shards, tables):
        keys = [(k, names.get(int(c))) for k, c in zip(table["model"].tolist(), table["category"].tolist()) if c > 0]
        todo = [(k, n) for k, n in dict.fromkeys(keys) if k not in seen and n in out]
        if not todo:
            continue
        with h5py.File(info.path, "r") as f:
            for key, name in todo:
                try:
                    pts = np.asarray(f[f"models/{key}/points"][...], np.float32)
                except OSError as e:  # format 2: the chunk failed its fletcher32 checksum
                    raise ShardFormatError(f"{info.path}: not a valid shard: cannot read 'models/{key}/points' "
                                           f"({e}): the file is damaged; run drpose-data validate on "
                                           f"{info.path.parent} and re-render it") from None
                if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0 or not np.isfinite(pts).all():
                    raise ShardFormatError(f"{info.path}: not a valid shard: 'models/{key}/points' must be a "
                                           f"non-empty finite (P, 3) array, got {pts.shape}")
                out[name].append(pts)
                seen.add(key)
    return out


class ModelPointsDataset(Dataset):
    """A random ``n_points`` subset of one model's complete points per sample.

    Sample ``i`` is model ``i % M``; ``length`` (>= M) repeats the models so that an epoch holds
    at least one full batch. Randomness: ``default_rng([seed, epoch, i])``.
    """

    def __init__(self, clouds: list[np.ndarray], labels: list[int], n_points: int, seed: int = 0,
                 length: int | None = None):
        if not clouds:
            raise ValueError("ModelPointsDataset needs at least one model")
        self.clouds, self.labels = clouds, list(labels)
        self.n_points, self.seed, self.epoch = int(n_points), int(seed), 0
        self.length = max(int(length or 0), len(clouds))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        m = int(i) % len(self.clouds)
        pts = self.clouds[m]
        idx = resample_indices(len(pts), self.n_points, np.random.default_rng([self.seed, self.epoch, int(i)]))
        return {"points": torch.from_numpy(pts[idx]), "category": torch.tensor(self.labels[m], dtype=torch.int64)}


def _flatten(groups: dict[str, list[np.ndarray]], names: list[str]) -> tuple[list[np.ndarray], list[int]]:
    clouds, labels = [], []
    for k, c in enumerate(names):
        clouds += groups.get(c, [])
        labels += [k] * len(groups.get(c, []))
    return clouds, labels


def _stack(clouds: list[np.ndarray], n: int, rng: np.random.Generator) -> Tensor:
    """(M, n, 3) fixed-size subsets of M clouds."""
    return torch.from_numpy(np.stack([c[resample_indices(len(c), n, rng)] for c in clouds]))


def _losses(net: ShapePriorAE, batch: dict[str, Tensor]) -> dict[str, Tensor]:
    pts = batch["points"]
    return prior_loss(net(pts).points, pts)


def _val_terms(net: ShapePriorAE, batch: dict[str, Tensor]) -> dict[str, Tensor]:
    """Per-model reconstruction CD-L2 (B,), which is also the validation loss."""
    pts = batch["points"]
    cd = chamfer_distance(net(pts).points, pts, variant="l2", reduction="none")
    return {"loss": cd, "chamfer": cd}


def _report(t: Trained, stage_dir: Path, names: list[str], train_models: dict[str, list[np.ndarray]],
            val_models: dict[str, list[np.ndarray]], points: int, seed: int) -> tuple[dict, dict]:
    """Decode and write ``priors.pt``; metrics: each prior's CD to its category's held-out models."""
    model = t.model.cpu()
    rng = np.random.default_rng([seed, 7])
    priors = torch.stack([category_prior(model, _stack(train_models[c], points, rng)) for c in names]).float()
    save_priors(stage_dir / "priors.pt", priors, names)

    # How well each category's prior alone fits its held-out models (the deformation's starting point).
    prior_cd: dict[str, Any] | None = None
    if any(val_models.get(c) for c in names):
        vals, ids = [], []
        for k, c in enumerate(names):
            for cloud in val_models.get(c, []):
                gt = torch.from_numpy(cloud[resample_indices(len(cloud), points, rng)])[None]
                vals.append(float(chamfer_distance(priors[k][None], gt, variant="l2")))
                ids.append(k + 1)
        prior_cd = chamfer_table(np.asarray(vals), np.asarray(ids, np.int64), names)
    last_val = t.result.last_val
    metrics = {"models": {c: len(train_models[c]) for c in names}, "val": last_val, "prior_chamfer": prior_cd,
               "prior_extents": {c: (2 * priors[k].abs().amax(0)).tolist() for k, c in enumerate(names)}}
    return metrics, {"categories": names, "models": metrics["models"], "steps": t.result.step, "weights": t.weights,
                     "val_chamfer": (last_val or {}).get("chamfer"),
                     "prior_chamfer_mean": prior_cd["mean"] if prior_cd else None}


def run(ctx: StageContext, *, progress: bool = True) -> dict[str, Any]:
    cfg, sec = ctx.cfg, ctx.cfg.prior
    names = category_names(cfg)
    net_cfg = network_config(cfg)
    train_models = read_model_points(data_dir(ctx, sec.split), names)
    empty = [c for c in names if not train_models[c]]
    if empty:
        raise StageError(f"{data_dir(ctx, sec.split)}: no visible instance of categories {empty}: "
                         "cannot build their priors (render more frames)")
    clouds, labels = _flatten(train_models, names)
    train_ds = ModelPointsDataset(clouds, labels, sec.points, seed=cfg.seed, length=sec.train.batch_size)

    val_models: dict[str, list[np.ndarray]] = {}
    val = None
    if sec.val_split is not None:
        val_models = read_model_points(data_dir(ctx, sec.val_split), names)
        v_clouds, v_labels = _flatten(val_models, names)
        if v_clouds:
            val_ds = ModelPointsDataset(v_clouds, v_labels, sec.points, seed=cfg.seed)
            val = Validation(val_ds, evenly_spaced(len(val_ds), sec.val_max), sec.train.batch_size, _val_terms,
                             collate=default_collate)

    stage = TrainingStage(
        build=lambda: ShapePriorAE(net_cfg), train_set=train_ds, losses=_losses, val=val, collate=None,
        checkpoints=[Checkpoint("model.pt", "prior", net_cfg, {"categories": list(names)})],
        report=lambda t: _report(t, ctx.stage_dir, names, train_models, val_models, sec.points, cfg.seed))
    return run_training(ctx, stage, progress=progress)
