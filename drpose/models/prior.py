"""Category shape prior: an SPD-style point-cloud autoencoder.

Trained on the NOCS model points of a category with the squared-L2 Chamfer loss; the prior
is the decoded mean latent code of the category's models (SPD's mean embedding). Nothing
here is tied to a category list: any set of models gives a prior.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from pydantic import Field
from torch import Tensor, nn

from drpose.geometry import chamfer_distance

from .common import PresetConfig, check_points

__all__ = ["ShapePriorConfig", "ShapePriorAE", "PriorOutput", "prior_loss", "category_prior"]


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
