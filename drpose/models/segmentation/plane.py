"""Height above the dominant plane of a depth frame, an input feature of the segmenter
(docs/networks.md, Segmentation).

For a pinhole camera the inverse depth of a plane is affine in the pixel coordinates,
1/z = a u + b v + c, so the table plane of a tabletop frame can be fitted without the
intrinsics, and the fit survives resizing, cropping and flipping the frame (they are affine
maps of (u, v)). RANSAC over random pixel triples finds the plane with the most inliers,
then least squares on its inliers refines it. The feature is z_plane - z along each pixel's
ray: about 0 on the table, positive on what stands on it, negative beyond its edge.
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["fit_inverse_depth_plane", "height_above_plane"]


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
    # where the plane's inverse depth is <= 0 the ray never meets it: treat it as infinitely far
    z_plane = torch.where(inv_plane > 1e-6, 1.0 / inv_plane.clamp_min(1e-6), torch.full_like(depth, torch.inf))
    height = (z_plane - depth).clamp(-limit, limit)
    keep = (depth > 0) & found.view(b, 1, 1)
    return torch.where(keep, height, torch.zeros_like(depth))
