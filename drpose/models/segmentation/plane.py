"""Height above the dominant plane of a depth frame, an input feature of the segmenter
(docs/networks.md, Segmentation).

For a pinhole camera the inverse depth of a plane is affine in the pixel coordinates,
1/z = a u + b v + c, so the table plane of a tabletop frame can be fitted without the
intrinsics, and the fit survives resizing, cropping and flipping the frame (they are affine
maps of (u, v)). RANSAC over random pixel triples finds the plane with the most inliers,
then least squares on its inliers refines it. The feature is z_plane - z along each pixel's
ray: about 0 on the table, positive on what stands on it, negative beyond its edge.

:func:`height_above_plane` fits and evaluates a batch of (network-sized) frames;
:func:`frame_plane` / :func:`plane_height` / :func:`frame_height` fit a full-resolution frame on
every 4th pixel and evaluate it on any window of it (the instance classifier's crops).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["fit_inverse_depth_plane", "height_above_plane", "frame_plane", "plane_height", "frame_height"]


def _pixel_grid(h: int, w: int, like: Tensor) -> Tensor:
    """(H*W, 3) rows [u, v, 1] with u, v pixel centres scaled to [-0.5, 0.5] (for conditioning)."""
    v, u = torch.meshgrid(
        (torch.arange(h, dtype=like.dtype, device=like.device) + 0.5) / h - 0.5,
        (torch.arange(w, dtype=like.dtype, device=like.device) + 0.5) / w - 0.5,
        indexing="ij",
    )
    return torch.stack([u.flatten(), v.flatten(), torch.ones(h * w, dtype=like.dtype, device=like.device)], 1)


def _weighted_lstsq(G: Tensor, y: Tensor, wt: Tensor) -> Tensor:
    """Solve min sum wt (G x - y)^2 per batch: G (P,3), y (B,P), wt (B,P) -> (B,3)."""
    A = torch.einsum("bp,pi,pj->bij", wt, G, G) + 1e-9 * torch.eye(3, dtype=G.dtype, device=G.device)
    rhs = torch.einsum("bp,pi,bp->bi", wt, G, y)
    return torch.linalg.solve(A, rhs)


@torch.no_grad()
def fit_inverse_depth_plane(depth: Tensor, hypotheses: int = 64, inlier_rel: float = 0.01,
                            score_pixels: int = 1024, seed: int = 0) -> tuple[Tensor, Tensor]:
    """Dominant plane of each frame, as inverse depth affine in the pixel grid of :func:`_pixel_grid`.

    Args:
        depth: (B, H, W) float metres, 0 = hole.
        hypotheses: RANSAC triples per frame.
        inlier_rel: a pixel is an inlier when |1/z - plane| < inlier_rel / z (a relative depth
            error of about ``inlier_rel``).
        score_pixels: valid pixels (drawn with replacement) on which hypotheses are counted.
        seed: seeds the draws (a fixed seed: the feature is a function of the frame).

    Returns:
        coeffs (B, 3) [a, b, c] of 1/z = a u + b v + c; found (B,) bool, False where a frame has
        fewer than 3 valid pixels or no hypothesis with 3 inliers (coeffs are then 0).
    """
    b, h, w = depth.shape
    G = _pixel_grid(h, w, depth)  # (P, 3)
    z = depth.flatten(1)  # (B, P)
    valid = z > 0
    inv = torch.where(valid, 1.0 / z.clamp_min(1e-6), torch.zeros_like(z))
    coeffs = depth.new_zeros(b, 3)
    found = valid.sum(1) >= 3
    if not bool(found.any()):
        return coeffs, found
    gen = torch.Generator(device="cpu").manual_seed(seed)
    weights = valid[found].to(depth.dtype).cpu()
    draws = torch.multinomial(weights, 3 * hypotheses + score_pixels, replacement=True, generator=gen)
    draws = draws.to(depth.device)
    pick, probe = draws[:, : 3 * hypotheses].view(-1, hypotheses, 3), draws[:, 3 * hypotheses:]
    y = torch.gather(inv[found], 1, pick.flatten(1)).view(-1, hypotheses, 3)
    sol, info = torch.linalg.solve_ex(G[pick], y)  # (B', K, 3); info != 0 for collinear triples
    # score every hypothesis on a random subset of valid pixels: a frame's worth costs K x P
    y_probe = torch.gather(inv[found], 1, probe)  # (B', S)
    pred = torch.einsum("bki,bsi->bks", sol, G[probe])  # (B', K, S)
    count = ((pred - y_probe.unsqueeze(1)).abs() < inlier_rel * y_probe.unsqueeze(1)).sum(-1)
    best = count.masked_fill(info != 0, -1).argmax(1)  # (B',)
    fit = sol[torch.arange(len(best)), best]
    def inliers(fit: Tensor) -> Tensor:  # (B', P) 0/1 over every pixel
        resid = (torch.einsum("bi,pi->bp", fit, G) - inv[found]).abs()
        return ((resid < inlier_rel * inv[found]) & valid[found]).to(depth.dtype)

    for _ in range(2):  # refit on all of the plane's inliers, twice
        fit = _weighted_lstsq(G, inv[found], inliers(fit))
    ok = inliers(fit).sum(1) >= 3
    coeffs[found] = torch.where(ok.unsqueeze(1), fit, torch.zeros_like(fit))
    found = found.clone()
    found[found.clone()] = ok
    return coeffs, found


@torch.no_grad()
def height_above_plane(depth: Tensor, limit: float = 0.5, **fit_kwargs) -> Tensor:
    """z_plane - z per pixel (metres, clipped to [-limit, limit]), 0 at holes and in frames
    without a plane; the plane by :func:`fit_inverse_depth_plane` (``fit_kwargs``).

    depth: (B, H, W) float metres, 0 = hole. Returns (B, H, W) in depth's dtype.
    """
    b, h, w = depth.shape
    coeffs, found = fit_inverse_depth_plane(depth, **fit_kwargs)
    inv_plane = torch.einsum("bi,pi->bp", coeffs, _pixel_grid(h, w, depth)).view(b, h, w)
    height = _height_below(inv_plane, depth, limit)
    return torch.where(found.view(b, 1, 1), height, torch.zeros_like(depth))


def _height_below(inv_plane: Tensor, depth: Tensor, limit: float) -> Tensor:
    """z_plane - z clipped to [-limit, limit], 0 at holes; inv_plane and depth of one shape.
    Where the plane's inverse depth is <= 0 the ray never meets it: infinitely far."""
    z_plane = torch.where(inv_plane > 1e-6, 1.0 / inv_plane.clamp_min(1e-6), math.inf)
    height = (z_plane - depth).clamp(-limit, limit)
    return torch.where(depth > 0, height, torch.zeros_like(depth))


@torch.no_grad()
def frame_plane(depth: Tensor, stride: int = 4) -> tuple[Tensor, bool]:
    """The dominant plane of a full-resolution frame, fitted on every ``stride``-th pixel.

    The fit is :func:`fit_inverse_depth_plane` (the segmentation net's own) on
    depth[s//2::s, s//2::s]: a 640x480 frame costs a 160x120 fit (3 ms instead of 36 ms on one
    thread; on the `small` val frames the heights differ from the full fit's by < 0.4 mm).

    Args:
        depth: (H, W) float metres, 0 = hole.

    Returns:
        coeffs (3,) float64 [A, B, C] of the inverse depth 1/z = A x + B y + C in pixel
        coordinates of the full frame (x column, y row, pixel centres at integers); found
        (False: no plane; coeffs are 0).
    """
    if depth.dim() != 2:
        raise ValueError(f"depth must have shape (H, W), got {tuple(depth.shape)}")
    s, o = int(stride), int(stride) // 2
    sub = depth[o::s, o::s].float()
    h, w = sub.shape
    if h == 0 or w == 0:
        return torch.zeros(3, dtype=torch.float64), False
    coeffs, found = fit_inverse_depth_plane(sub[None])
    a, b, c = coeffs[0].double().cpu().tolist()
    # the fit's coordinates: u' = (j + 0.5) / w - 0.5 for subsampled column j = (x - o) / s
    A, B = a / (s * w), b / (s * h)
    C = c + a * ((0.5 - o / s) / w - 0.5) + b * ((0.5 - o / s) / h - 0.5)
    return torch.tensor([A, B, C], dtype=torch.float64), bool(found[0])


def plane_height(depth: Tensor, coeffs: Tensor, found: bool, origin: tuple[int, int] = (0, 0),
                 limit: float = 0.5) -> Tensor:
    """z_plane - z per pixel of ``depth`` (h, w), a window of a frame whose top-left pixel is
    frame pixel ``origin`` (row, column), for the plane ``coeffs`` of :func:`frame_plane`.
    Clipped to [-limit, limit] metres, 0 at holes and without a plane (as
    :func:`height_above_plane`). Returns (h, w) in depth's dtype."""
    h, w = depth.shape
    if not found:
        return torch.zeros_like(depth)
    A, B, C = (float(v) for v in coeffs)
    # the row and column terms in float64 (C is large next to a pixel's step), their sum in
    # depth's dtype: one (h, w) pass instead of three
    y = (torch.arange(h, dtype=torch.float64, device=depth.device) + origin[0]) * B + C
    x = (torch.arange(w, dtype=torch.float64, device=depth.device) + origin[1]) * A
    inv = y.to(depth.dtype).view(-1, 1) + x.to(depth.dtype).view(1, -1)
    return _height_below(inv, depth, limit)


def frame_height(depth: Tensor, stride: int = 4) -> Tensor:
    """(H, W) height above the dominant plane of a full-resolution frame (H, W) (metres,
    :func:`plane_height` of :func:`frame_plane`)."""
    coeffs, found = frame_plane(depth, stride)
    return plane_height(depth, coeffs, found)
