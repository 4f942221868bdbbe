"""How much of an instance's shape a linear map of ten numbers recovers (issue 15, item 2;
docs/status.md, "The deformation head").

    .venv/bin/python benchmarks/bench_deformation_linear.py [--train 150] [--val 40] [--seed 0]
        [--categories bottle,mug,camera,laptop] [--threads 1]

No rendering and no network. Per category: ``--train`` and ``--val`` procedural meshes
(datagen.procedural, disjoint seeds), 2048 surface points each in NOCS; the prior is their
Chamfer barycentre (each prior point moved to the mean of its nearest neighbours in every
training shape, and of the points that have it nearest; 15 rounds from the first shape's
points). The observation is a partial view in the object's frame (the points facing a random
direction from above, 55 % of them), so the frame is the oracle the network does not have.
Features: its extents, the offset of its mean from its box centre and its standard deviation
per axis, and a constant (10 numbers). The deformation of prior point i is W_i f, W fitted in
closed form (ridge 1e-3) to the per-point target NN_GT(p_i) - p_i of each training shape.

Prints, per category, the val CD-L2 (x 1e-3, 1024 points each way, as the deformation stage)
of the prior and of the linear deformation, for the complete and for the partial view. This is
the amount of shape the observation carries for a per-point linear read-out, the bar a learned
deformation head can be held to.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.readme import machine_line  # noqa: E402


def surface_points(category: str, seed: int, n: int = 2048) -> np.ndarray:
    """(n, 3) float32 surface points of procedural mesh (category, seed), NOCS frame."""
    import trimesh

    from datagen.procedural import procedural_mesh

    pts, _ = trimesh.sample.sample_surface(procedural_mesh(category, seed), n, seed=seed)
    return np.asarray(pts, np.float32)


def chamfer_barycentre(shapes: torch.Tensor, n: int = 1024, rounds: int = 15) -> torch.Tensor:
    """shapes (S, M, 3) -> (n, 3): each point the mean of its nearest neighbours in every shape
    and of the shape points that have it as nearest, from the first shape's first n points."""
    p = shapes[0, :n].clone()
    for _ in range(rounds):
        acc, cnt = torch.zeros_like(p), torch.zeros(len(p), 1)
        for s in shapes:
            d = torch.cdist(p, s)
            acc += s[d.argmin(1)]
            k = d.argmin(0)
            acc.index_add_(0, k, s)
            cnt.index_add_(0, k, torch.ones(len(s), 1))
        p = acc / (len(shapes) + cnt)
    return p


def partial_view(points: np.ndarray, rng: np.random.Generator, keep: float = 0.55) -> np.ndarray:
    """The ``keep`` share of (N, 3) points facing a random direction from above, (M, 3)."""
    v = rng.normal(size=3)
    v[1] = abs(v[1]) + 0.3
    d = points @ (v / np.linalg.norm(v))
    return points[d > np.quantile(d, 1.0 - keep)]


def features(points: np.ndarray) -> np.ndarray:
    """(N, 3) -> (10,): extents, mean - box centre, standard deviation per axis, 1."""
    lo, hi = points.min(0), points.max(0)
    return np.concatenate([hi - lo, points.mean(0) - 0.5 * (lo + hi), points.std(0), [1.0]])


def nn_offsets(prior: torch.Tensor, shape: torch.Tensor) -> torch.Tensor:
    """prior (P, 3), shape (M, 3) -> (P, 3): each prior point's offset to its nearest shape point."""
    return shape[torch.cdist(prior, shape).argmin(1)] - prior


def fit_linear(feats: np.ndarray, targets: np.ndarray, ridge: float = 1e-3) -> np.ndarray:
    """feats (S, F), targets (S, T) -> W (F, T) minimising |feats W - targets|^2 + ridge |W|^2."""
    return np.linalg.solve(feats.T @ feats + ridge * np.eye(feats.shape[1]), feats.T @ targets)


def measure(category: str, n_train: int, n_val: int, seed: int) -> dict[str, float]:
    from drpose.geometry import chamfer_distance

    train = torch.from_numpy(np.stack([surface_points(category, seed + s) for s in range(n_train)]))
    val = torch.from_numpy(np.stack([surface_points(category, seed + 10_000 + s) for s in range(n_val)]))
    prior = chamfer_barycentre(train)
    targets = np.stack([nn_offsets(prior, s).reshape(-1).numpy() for s in train])
    gt = val[:, :1024]
    prior_b = prior[None].expand(len(gt), -1, -1)
    out = {"prior": chamfer_distance(prior_b, gt, variant="l2").item() * 1e3}
    for view in ("complete", "partial"):
        rng = np.random.default_rng(seed)
        def feats(shapes: torch.Tensor) -> np.ndarray:
            return np.stack([features(s.numpy() if view == "complete" else partial_view(s.numpy(), rng))
                             for s in shapes])
        w = fit_linear(feats(train), targets)
        deltas = torch.from_numpy((feats(val) @ w).reshape(len(gt), -1, 3)).float()
        out[view] = chamfer_distance(prior_b + deltas, gt, variant="l2").item() * 1e3
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", type=int, default=150)
    ap.add_argument("--val", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--categories", default="bottle,mug,camera,laptop")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(machine_line())
    print(f"{args.train} training and {args.val} val procedural meshes a category; CD-L2 x 1e-3 on val")
    print("| category | prior | linear, complete view | linear, partial view |")
    print("|---|---:|---:|---:|")
    for c in args.categories.split(","):
        r = measure(c, args.train, args.val, args.seed)
        cells = [f"{r['prior']:.3f}"] + [f"{r[v]:.3f} ({100 * (1 - r[v] / r['prior']):+.1f} %)"
                                        for v in ("complete", "partial")]
        print(f"| {c} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
