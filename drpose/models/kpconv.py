"""KPConv (rigid kernel points, linear influence) and Lepard's KPFCN encoder to a coarse level.

Features live in one flat (N_total, C) tensor per layer, indexed by a
:class:`~drpose.models.neighborhood.Pyramid`. Normalisation is an instance norm (no
affine, biased variance, eps 1e-5) taken either per cloud (``norm="cloud"``: an
instance's result does not depend on its batch-mates) or, as in the reference, over the
whole stacked batch (``norm="stacked"``).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Literal, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .neighborhood import Pyramid

__all__ = [
    "kernel_points",
    "instance_norm",
    "KPConv",
    "kernel_influence",
    "InfluenceCache",
    "UnaryBlock",
    "SimpleBlock",
    "ResnetBottleneckBlock",
    "KPFCN",
]

NormMode = Literal["cloud", "stacked"]


def kernel_points(
    num_points: int = 15, *, shell_radius: float = 0.66, center: bool = True, steps: int = 400
) -> Tensor:
    """Deterministic, well-spread kernel points in the unit ball.

    One point at the origin (if ``center``) and the others on a sphere of radius
    ``shell_radius``, spread by minimising their Coulomb energy from a Fibonacci-sphere
    start with projected gradient steps (no randomness; computed in float64 on the CPU so
    every device gets the same kernel).

    Returns:
        (num_points, 3) float64; scale by the convolution radius before use.
    """
    if not isinstance(num_points, int) or num_points < 1:
        raise ValueError(f"num_points must be a positive int, got {num_points!r}")
    if not 0.0 < shell_radius <= 1.0:
        raise ValueError(f"shell_radius must be in (0, 1], got {shell_radius}")
    return _kernel_points(num_points, float(shell_radius), bool(center), int(steps)).clone()


@lru_cache(maxsize=16)
def _kernel_points(num_points: int, shell_radius: float, center: bool, steps: int) -> Tensor:
    n = num_points - 1 if center else num_points
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / max(n, 1)
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    r = torch.sqrt((1.0 - z * z).clamp(min=0.0))
    x = torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], 1)
    if n > 1:
        eye = torch.eye(n, dtype=torch.float64).bool()
        for t in range(steps):
            d = x[:, None] - x[None]  # (n, n, 3)
            dist = d.norm(dim=-1).masked_fill(eye, 1.0)
            force = (d / dist[..., None] ** 3).masked_fill(eye[..., None], 0.0).sum(1)
            force = force - (force * x).sum(1, keepdim=True) * x  # tangential part
            step = 0.2 / n * (1.0 - t / steps) + 1e-3 / n
            x = x + step * force / force.norm(dim=1).max().clamp(min=1e-12)
            x = x / x.norm(dim=1, keepdim=True)
    pts = x * shell_radius
    if center:
        pts = torch.cat([torch.zeros(1, 3, dtype=torch.float64), pts], 0)
    return pts


def instance_norm(x: Tensor, lengths: Tensor | Sequence[int], mode: NormMode = "cloud", eps: float = 1e-5) -> Tensor:
    """Standardise each channel over the points of a cloud (or of the whole stack).

    Args:
        x: (N, C) stacked features, the rows of each cloud contiguous (a :class:`Pyramid` layer).
        lengths: (B,) rows per cloud, summing to N.
        mode: ``"cloud"`` per cloud; ``"stacked"`` over all rows (the reference's
            InstanceNorm1d on the stacked batch).

    Returns:
        (N, C), zero mean and unit (biased) variance per group and channel.
    """
    if mode == "stacked":
        var, mean = torch.var_mean(x, dim=0, unbiased=False, keepdim=True)
        return (x - mean) * torch.rsqrt(var + eps)
    if mode != "cloud":
        raise ValueError(f"norm mode must be 'cloud' or 'stacked', got {mode!r}")
    sizes = lengths.tolist() if isinstance(lengths, Tensor) else list(lengths)
    if sum(sizes) != x.shape[0]:
        raise ValueError(f"lengths {sizes} do not sum to the {x.shape[0]} rows of x")
    return _CloudNorm.apply(x, sizes, eps)


class _CloudNorm(torch.autograd.Function):
    """Instance norm per contiguous cloud slice, with its closed-form gradient.

    Per-cloud slices give dense reductions (a scatter over cloud ids, ``index_add_``, ran
    single-threaded and was the largest part of a registration step after the neighbour
    search); the closed form dx = r (dy - mean(dy) - y mean(dy y)) replaces autograd's chain
    of about ten small kernels per cloud and norm.
    """

    @staticmethod
    def forward(ctx, x: Tensor, sizes: list[int], eps: float) -> Tensor:
        ys, rs = [], []
        for seg in x.split(sizes):
            if seg.shape[0] == 0:
                ys.append(seg)
                rs.append(seg.new_zeros(1, seg.shape[1]))
                continue
            var, mean = torch.var_mean(seg, dim=0, unbiased=False, keepdim=True)
            r = torch.rsqrt(var + eps)
            ys.append((seg - mean) * r)
            rs.append(r)
        y = torch.cat(ys, 0)
        ctx.save_for_backward(y, torch.cat(rs, 0))
        ctx.sizes = sizes
        return y

    @staticmethod
    def backward(ctx, dy: Tensor) -> tuple[Tensor, None, None]:
        y, r = ctx.saved_tensors
        dy = dy.to(y.dtype)
        parts = []
        for i, (yy, gg) in enumerate(zip(y.split(ctx.sizes), dy.split(ctx.sizes))):
            if yy.shape[0] == 0:
                parts.append(gg)
                continue
            parts.append((gg - gg.mean(0, keepdim=True) - yy * (gg * yy).mean(0, keepdim=True)) * r[i : i + 1])
        return torch.cat(parts, 0), None, None


class KPConv(nn.Module):
    """Rigid kernel point convolution with linear influence and sum aggregation.

    out(q) = (1 / n_q) * sum_k W_k sum_n max(0, 1 - |(p_n - q) - k| / extent) f_n, where
    n_q is the number of real (non-shadow) neighbours of q, at least 1 (Lepard's
    normalisation; Lepard counts neighbours whose feature sum is positive, a proxy for
    non-shadow that also drops real neighbours with negative features).
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        radius: float,
        *,
        num_kernel_points: int = 15,
        shell_radius: float = 0.66,
        extent_ratio: float = 0.8,
    ) -> None:
        super().__init__()
        if radius <= 0 or extent_ratio <= 0:
            raise ValueError(f"radius and extent_ratio must be positive, got {radius}, {extent_ratio}")
        self.in_dim, self.out_dim = in_dim, out_dim
        self.radius = float(radius)
        self.extent = float(extent_ratio * radius)
        kp = kernel_points(num_kernel_points, shell_radius=shell_radius) * radius
        # A buffer, so a checkpoint fixes the kernel and it follows .to(device/dtype).
        self.register_buffer("kernel_points", kp.float())
        self.weights = nn.Parameter(torch.empty(num_kernel_points, in_dim, out_dim))
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))

    def forward(
        self, q_points: Tensor, s_points: Tensor, neighbors: Tensor, x: Tensor, cache: InfluenceCache | None = None
    ) -> Tensor:
        """
        Args:
            q_points: (Nq, 3) query points.
            s_points: (Ns, 3) support points.
            neighbors: (Nq, H) long into supports, shadow index Ns for empty slots.
            x: (Ns, in_dim) support features.
            cache: influences already computed in this forward (:class:`InfluenceCache`);
                the convolutions of one layer share one.

        Returns:
            (Nq, out_dim).
        """
        ns = s_points.shape[0]
        if x.shape != (ns, self.in_dim):
            raise ValueError(f"x must be ({ns}, {self.in_dim}), got {tuple(x.shape)}")
        kp = self.kernel_points.to(s_points.dtype)
        if cache is None:
            infl, count = kernel_influence(q_points, s_points, neighbors, kp, self.extent)
        else:
            infl, count = cache.get(q_points, s_points, neighbors, kp, self.extent)
        nq, h = neighbors.shape
        # index_select: its backward (index_add) is much cheaper than advanced indexing's.
        idx = neighbors.clamp(max=max(ns - 1, 0)).reshape(-1)
        feats = x.index_select(0, idx).view(nq, h, self.in_dim)  # (Nq, H, Cin)
        weighted = infl.to(feats.dtype) @ feats  # (Nq, K, Cin)
        out = weighted.reshape(weighted.shape[0], -1) @ self.weights.reshape(-1, self.out_dim)
        return out / count.to(out.dtype)


def kernel_influence(
    q_points: Tensor, s_points: Tensor, neighbors: Tensor, kernel: Tensor, extent: float
) -> tuple[Tensor, Tensor]:
    """Linear kernel-point influences of each query's neighbours and its real-neighbour count.

    Args:
        q_points: (Nq, 3); s_points: (Ns, 3); neighbors: (Nq, H) long, shadow index Ns.
        kernel: (K, 3) kernel points (already scaled by the radius); extent: influence radius.

    Returns:
        infl: (Nq, K, H) max(0, 1 - |(p_n - q) - k| / extent), 0 on shadow slots.
        count: (Nq, 1) real neighbours per query, at least 1.
    """
    ns = s_points.shape[0]
    nq, h = neighbors.shape
    valid = neighbors < ns  # (Nq, H)
    idx = neighbors.clamp(max=max(ns - 1, 0)).reshape(-1)
    rel = s_points.index_select(0, idx).view(nq, h, 3) - q_points[:, None, :]  # (Nq, H, 3)
    # cdist's direct (not matrix-product) mode: the same |a - b| as broadcasting, without the
    # (Nq, H, K, 3) intermediate that made this the largest part of the encoder's forward.
    dist = torch.cdist(rel.reshape(1, -1, 3), kernel[None].to(rel.dtype),
                       compute_mode="donot_use_mm_for_euclid_dist").view(nq, h, -1)  # (Nq, H, K)
    if dist.requires_grad:  # points with a gradient (the pyramid's never have one)
        infl = (1.0 - dist / extent).clamp(min=0.0) * valid[..., None].to(rel.dtype)
    else:  # the same values in place, without four (Nq, H, K) temporaries
        infl = dist.div_(extent).neg_().add_(1.0).clamp_(min=0.0).masked_fill_(~valid[..., None], 0.0)
    return infl.transpose(1, 2), valid.sum(1, keepdim=True).clamp(min=1)


class InfluenceCache:
    """Kernel influences of one forward pass, keyed by neighbour index and kernel.

    The blocks of a layer convolve over the same neighbours with the same (fixed, untrained)
    kernel points, so their influences are equal; computing them once per layer removes about
    half of the encoder's geometry work. Entries are checked against the kernel's values, so a
    checkpoint whose blocks carry different kernels still gets its own influences.
    """

    def __init__(self) -> None:
        self._entries: list[tuple[Tensor, Tensor, Tensor, float, Tensor, Tensor, Tensor]] = []

    def get(self, q_points: Tensor, s_points: Tensor, neighbors: Tensor, kernel: Tensor,
            extent: float) -> tuple[Tensor, Tensor]:
        """:func:`kernel_influence`, computed on the first call for these very tensors."""
        for nb, q, s, ext, k, infl, count in self._entries:
            if nb is neighbors and q is q_points and s is s_points and ext == extent and torch.equal(k, kernel):
                return infl, count
        infl, count = kernel_influence(q_points, s_points, neighbors, kernel, extent)
        self._entries.append((neighbors, q_points, s_points, float(extent), kernel, infl, count))
        return infl, count


class UnaryBlock(nn.Module):
    """Linear (no bias) -> instance norm -> LeakyReLU (the last one optional)."""

    def __init__(self, in_dim: int, out_dim: int, *, relu: bool = True, slope: float = 0.1, norm: NormMode = "cloud"):
        super().__init__()
        self.mlp = nn.Linear(in_dim, out_dim, bias=False)
        self.relu, self.slope, self.norm = relu, slope, norm

    def forward(self, x: Tensor, lengths: Tensor) -> Tensor:
        x = instance_norm(self.mlp(x), lengths, self.norm)
        return F.leaky_relu(x, self.slope) if self.relu else x


def _max_pool(x: Tensor, neighbors: Tensor) -> Tensor:
    """(Ns, C) features, (Nq, H) indices (shadow = Ns, feature 0) -> (Nq, C) max."""
    padded = torch.cat([x, x.new_zeros(1, x.shape[1])], 0)
    nq, h = neighbors.shape
    return padded.index_select(0, neighbors.reshape(-1)).view(nq, h, -1).max(dim=1).values


class SimpleBlock(nn.Module):
    """KPConv(in -> out/2) -> norm -> LeakyReLU at one layer."""

    def __init__(self, in_dim: int, out_dim: int, layer: int, radius: float, *, slope: float, norm: NormMode, **kp):
        super().__init__()
        self.layer, self.slope, self.norm = layer, slope, norm
        self.out_dim = out_dim // 2
        self.KPConv = KPConv(in_dim, out_dim // 2, radius, **kp)

    def forward(self, x: Tensor, pyr: Pyramid, cache: InfluenceCache | None = None) -> Tensor:
        L = self.layer
        p = pyr.points[L]
        x = self.KPConv(p, p, pyr.neighbors[L], x, cache)
        return F.leaky_relu(instance_norm(x, pyr.lengths[L], self.norm), self.slope)


class ResnetBottleneckBlock(nn.Module):
    """Bottleneck residual block: Unary in->out/4, KPConv out/4->out/4, Unary out/4->out.

    Strided blocks convolve from ``layer`` onto the points of ``layer + 1`` through the
    pooling index; their shortcut is a max over the same neighbours.
    """

    def __init__(
        self, in_dim: int, out_dim: int, layer: int, radius: float, *, strided: bool, slope: float, norm: NormMode, **kp
    ):
        super().__init__()
        self.layer, self.strided, self.slope, self.norm = layer, strided, slope, norm
        self.out_dim = out_dim
        mid = out_dim // 4
        self.unary1 = UnaryBlock(in_dim, mid, slope=slope, norm=norm) if in_dim != mid else None
        self.KPConv = KPConv(mid, mid, radius, **kp)
        self.unary2 = UnaryBlock(mid, out_dim, relu=False, slope=slope, norm=norm)
        self.unary_shortcut = UnaryBlock(in_dim, out_dim, relu=False, slope=slope, norm=norm) if in_dim != out_dim else None

    def forward(self, x: Tensor, pyr: Pyramid, cache: InfluenceCache | None = None) -> Tensor:
        L = self.layer
        out_layer = L + 1 if self.strided else L
        nb = pyr.pools[L] if self.strided else pyr.neighbors[L]
        oc = pyr.lengths[out_layer]
        h = self.unary1(x, pyr.lengths[L]) if self.unary1 is not None else x
        h = self.KPConv(pyr.points[out_layer], pyr.points[L], nb, h, cache)
        h = F.leaky_relu(instance_norm(h, oc, self.norm), self.slope)
        h = self.unary2(h, oc)
        sc = _max_pool(x, nb) if self.strided else x
        if self.unary_shortcut is not None:
            sc = self.unary_shortcut(sc, oc)
        return F.leaky_relu(h + sc, self.slope)


class KPFCN(nn.Module):
    """Lepard's KPFCN, encoder plus the decoder up to the coarse level.

    Layer widths are ``first_dim * 2**L``. Layer 0: simple (in -> first_dim/2), resnetb
    (-> first_dim); each next layer: strided resnetb into it, then two resnetb doubling
    the width. The decoder walks from the last layer up to ``coarse_layer``: nearest
    upsampling, concatenation with the skip saved before that layer's strided block,
    Unary to the skip width. ``coarse_out`` is Linear(width -> out_dim, bias).
    """

    def __init__(
        self,
        *,
        in_dim: int = 1,
        first_dim: int = 256,
        out_dim: int = 528,
        radii: list[float],
        coarse_layer: int = 2,
        num_kernel_points: int = 15,
        shell_radius: float = 0.66,
        extent_ratio: float = 0.8,
        slope: float = 0.1,
        norm: NormMode = "cloud",
    ) -> None:
        super().__init__()
        num_layers = len(radii)
        if not 0 <= coarse_layer < num_layers:
            raise ValueError(f"coarse_layer must be in [0, {num_layers}), got {coarse_layer}")
        if first_dim % 8:
            raise ValueError(f"first_dim must be a multiple of 8, got {first_dim}")
        self.num_layers, self.coarse_layer, self.slope, self.norm = num_layers, coarse_layer, slope, norm
        kp = dict(num_kernel_points=num_kernel_points, shell_radius=shell_radius, extent_ratio=extent_ratio)
        common = dict(slope=slope, norm=norm, **kp)
        width = [first_dim * 2**L for L in range(num_layers)]
        blocks: list[nn.Module] = [
            SimpleBlock(in_dim, first_dim, 0, radii[0], **common),
            ResnetBottleneckBlock(first_dim // 2, width[0], 0, radii[0], strided=False, **common),
        ]
        self.skip_before: list[int] = []  # block indices whose input is saved as a skip
        for L in range(1, num_layers):
            self.skip_before.append(len(blocks))
            blocks.append(ResnetBottleneckBlock(width[L - 1], width[L - 1], L - 1, radii[L - 1], strided=True, **common))
            blocks.append(ResnetBottleneckBlock(width[L - 1], width[L], L, radii[L], strided=False, **common))
            blocks.append(ResnetBottleneckBlock(width[L], width[L], L, radii[L], strided=False, **common))
        self.encoder_blocks = nn.ModuleList(blocks)
        dec, cur = [], width[-1]
        for L in range(num_layers - 2, coarse_layer - 1, -1):
            dec.append(UnaryBlock(cur + width[L], width[L], slope=slope, norm=norm))
            cur = width[L]
        self.decoder_blocks = nn.ModuleList(dec)
        self.coarse_out = nn.Linear(cur, out_dim)
        self.out_dim = out_dim

    def forward(self, x: Tensor, pyr: Pyramid) -> Tensor:
        """
        Args:
            x: (N_0, in_dim) input features of the stacked layer-0 points.
            pyr: pyramid with ``num_layers`` layers and upsampling indices from the coarse layer.

        Returns:
            (N_coarse, out_dim) features of ``pyr.points[coarse_layer]``.
        """
        if pyr.num_layers != self.num_layers:
            raise ValueError(f"pyramid has {pyr.num_layers} layers, the encoder {self.num_layers}")
        skips: list[Tensor] = []
        cache = InfluenceCache()
        for i, block in enumerate(self.encoder_blocks):
            if i in self.skip_before:
                skips.append(x)
            x = block(x, pyr, cache)
        for step, block in enumerate(self.decoder_blocks):
            L = self.num_layers - 2 - step
            up = pyr.upsamples[L]
            if up is None:
                raise ValueError(f"pyramid lacks upsampling indices for layer {L}")
            padded = torch.cat([x, x.new_zeros(1, x.shape[1])], 0)
            # index_select: advanced indexing's backward is not reproducible across threads on CPU
            x = torch.cat([padded.index_select(0, up[:, 0]), skips[L]], 1)
            x = block(x, pyr.lengths[L])
        return self.coarse_out(x)
