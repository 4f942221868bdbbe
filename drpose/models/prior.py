"""Category shape prior: an SPD-style point-cloud autoencoder.

Trained on the NOCS model points of a category with the squared-L2 Chamfer loss; the prior
is the decoded mean latent code of the category's models (SPD's mean embedding). Nothing
here is tied to a category list: any set of models gives a prior.
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple, Sequence

import torch
from pydantic import Field
from torch import Tensor, nn

from drpose.geometry import chamfer_distance
from drpose.utils.errors import torch_load_reason

from .common import PresetConfig, check_points

__all__ = ["ShapePriorConfig", "ShapePriorAE", "PriorOutput", "prior_loss", "category_prior",
           "PriorsFileError", "save_priors", "load_priors"]


class ShapePriorConfig(PresetConfig):
    """Autoencoder sizes. Defaults = ``paper`` (512-d latent, 1024 decoded points)."""

    latent_dim: int = Field(512, ge=1)
    num_points: int = Field(1024, ge=1)
    local_dims: tuple[int, ...] = (64, 128)  # per-point MLP before the first max pool
    global_dims: tuple[int, ...] = (256, 1024)  # per-point MLP on [local, pooled local]
    decoder_dims: tuple[int, ...] = (512, 1024)

    PRESETS = {
        "paper": {},
        "small": {
            "latent_dim": 128,
            "local_dims": (32, 64),
            "global_dims": (128, 256),
            "decoder_dims": (256, 256),
        },
    }


class PriorOutput(NamedTuple):
    latent: Tensor  # (B, latent_dim)
    points: Tensor  # (B, num_points, 3)


def _pointwise(channels: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for cin, cout in zip(channels[:-1], channels[1:]):
        layers += [nn.Conv1d(cin, cout, 1), nn.ReLU()]
    return nn.Sequential(*layers)


class ShapePriorAE(nn.Module):
    """Point autoencoder: (B, P, 3) NOCS points -> latent (B, L) -> (B, num_points, 3).

    Encoder: shared per-point MLP, max pool, second MLP on [point feature, pooled], max pool,
    linear to the latent. Decoder: MLP to num_points * 3. No normalisation layers, so the
    output of a batch of one equals its output inside any batch.
    """

    config_class = ShapePriorConfig

    def __init__(self, config: ShapePriorConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.local = _pointwise([3, *c.local_dims])
        self.glob = _pointwise([2 * c.local_dims[-1], *c.global_dims])
        self.to_latent = nn.Linear(c.global_dims[-1], c.latent_dim)
        dec: list[nn.Module] = []
        cin = c.latent_dim
        for width in c.decoder_dims:
            dec += [nn.Linear(cin, width), nn.ReLU()]
            cin = width
        dec.append(nn.Linear(cin, 3 * c.num_points))
        self.decoder = nn.Sequential(*dec)

    def encode(self, points: Tensor) -> Tensor:
        """(B, P, 3) -> (B, latent_dim)."""
        check_points("points", points)
        h = self.local(points.transpose(1, 2))  # (B, C, P)
        pooled = h.amax(dim=-1, keepdim=True).expand_as(h)
        h = self.glob(torch.cat([h, pooled], dim=1)).amax(dim=-1)
        return self.to_latent(h)

    def decode(self, latent: Tensor) -> Tensor:
        """(B, latent_dim) -> (B, num_points, 3)."""
        if latent.dim() != 2 or latent.shape[1] != self.config.latent_dim:
            raise ValueError(f"latent must be (B, {self.config.latent_dim}), got {tuple(latent.shape)}")
        return self.decoder(latent).view(latent.shape[0], self.config.num_points, 3)

    def forward(self, points: Tensor) -> PriorOutput:
        z = self.encode(points)
        return PriorOutput(z, self.decode(z))


def prior_loss(recon: Tensor, gt: Tensor) -> dict[str, Tensor]:
    """Autoencoder loss: squared-L2 Chamfer (SPD), {'loss', 'chamfer'}; recon (B,K,3), gt (B,P,3)."""
    check_points("gt", gt)
    if recon.shape[0] != gt.shape[0]:
        raise ValueError(f"recon batch {recon.shape[0]} != gt batch {gt.shape[0]}")
    cd = chamfer_distance(recon, gt, variant="l2")
    return {"loss": cd, "chamfer": cd}


@torch.no_grad()
def category_prior(model: ShapePriorAE, points_per_model: Tensor, batch_size: int = 64) -> Tensor:
    """Category prior = decode(mean latent of the category's models).

    Args:
        model: trained autoencoder (run in eval mode; its mode is restored).
        points_per_model: (M, P, 3) NOCS points of the M >= 1 models of one category.
        batch_size: models encoded at once.

    Returns:
        (num_points, 3) prior points.
    """
    check_points("points_per_model", points_per_model)
    was_training = model.training
    model.eval()
    try:
        latents = [model.encode(chunk) for chunk in points_per_model.split(batch_size)]
        mean = torch.cat(latents).mean(dim=0, keepdim=True)
        return model.decode(mean)[0]
    finally:
        model.train(was_training)


class PriorsFileError(ValueError):
    """A priors file is missing, unreadable or malformed; the message names the file."""


def save_priors(path: str | Path, priors: Tensor, categories: Sequence[str]) -> None:
    """Write ``{'categories': [names], 'priors': (C, P, 3) float32}`` atomically (weights_only-loadable)."""
    from drpose.utils.io import torch_save_atomic

    if priors.dim() != 3 or priors.shape[0] != len(categories) or priors.shape[2] != 3:
        raise ValueError(f"priors must be (C={len(categories)}, P, 3), got {tuple(priors.shape)}")
    torch_save_atomic(path, {"categories": list(categories), "priors": priors.detach().float().cpu().contiguous()})


def load_priors(path: str | Path, categories: Sequence[str] | None = None) -> tuple[Tensor, list[str]]:
    """Read a priors file -> (priors (C, P, 3) float32, names), optionally reordered to ``categories``."""
    path = Path(path)
    if not path.is_file():
        raise PriorsFileError(f"{path}: category priors not found (run the prior stage)")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is reported the same way
        raise PriorsFileError(f"{path}: cannot read priors (corrupt or not a torch file): "
                              f"{torch_load_reason(e)}") from None
    if not isinstance(data, dict) or "priors" not in data or "categories" not in data:
        raise PriorsFileError(f"{path}: expected {{'categories': [...], 'priors': (C, P, 3)}}")
    pri, cats = data["priors"], data["categories"]
    if not isinstance(pri, Tensor) or pri.dim() != 3 or pri.shape[-1] != 3:
        raise PriorsFileError(f"{path}: 'priors' must be a (C, P, 3) tensor")
    if not isinstance(cats, (list, tuple)) or len(cats) != pri.shape[0] or not all(isinstance(c, str) for c in cats):
        raise PriorsFileError(f"{path}: 'categories' must list {pri.shape[0]} names, got {cats!r}")
    cats = list(cats)
    if categories is not None:
        missing = [c for c in categories if c not in cats]
        if missing:
            raise PriorsFileError(f"{path}: no prior for categories {missing} (file has {cats})")
        pri, cats = pri[[cats.index(c) for c in categories]], list(categories)
    return pri.float(), cats

