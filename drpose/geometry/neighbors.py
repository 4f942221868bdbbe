"""Neighbour searches: kNN, ball query, three-NN interpolation, stacked radius neighbours.

Brute force over chunks of queries (bounded memory), pure PyTorch, device-agnostic.
Index searches run without autograd; returned distances are recomputed from the gathered
points so they are exact and differentiable.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .sampling import _check_lengths, _require_float, gather_points, grid_subsample

__all__ = ["knn", "ball_query", "three_nn_interpolate", "radius_neighbors", "pairwise_dist"]

# Elements of one (chunk, N) distance block; bounds temporary memory (~64 MB in float32).
_CHUNK_ELEMS = 1 << 24


def _check_pair(qname: str, query: Tensor, rname: str, ref: Tensor, dim: int | None = None) -> None:
    _require_float(qname, query)
    _require_float(rname, ref)
    if query.dim() != 3 or ref.dim() != 3:
        raise ValueError(
            f"{qname} and {rname} must be (B, M, D) and (B, N, D), got "
            f"{tuple(query.shape)} and {tuple(ref.shape)}"
        )
    if query.shape[0] != ref.shape[0] or query.shape[2] != ref.shape[2]:
        raise ValueError(
            f"{qname} {tuple(query.shape)} and {rname} {tuple(ref.shape)} differ in batch or feature size"
        )
    if dim is not None and query.shape[2] != dim:
        raise ValueError(f"{qname} must have last dimension {dim}, got {query.shape[2]}")
    if query.device != ref.device:
        raise ValueError(f"{qname} is on {query.device} but {rname} is on {ref.device}")


def _chunk_rows(b: int, n: int) -> int:
    return max(1, _CHUNK_ELEMS // max(1, b * n))


def pairwise_dist(a: Tensor, b: Tensor) -> Tensor:
    """Euclidean distances without the matmul shortcut (exact 0 for identical points).

    Args:
        a: (B, M, D); b: (B, N, D).

    Returns:
        (B, M, N) distances. Not chunked: callers bound M.
    """
    return torch.cdist(a, b, p=2.0, compute_mode="donot_use_mm_for_euclid_dist")


def knn(query: Tensor, ref: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """k nearest neighbours by Euclidean distance.

    Args:
        query: (B, M, D).
        ref: (B, N, D).
        k: 1 <= k <= N.

    Returns:
        dist2: (B, M, k) squared distances, ascending (differentiable in query and ref).
        idx: (B, M, k) long indices into N. A point of ``ref`` equal to the query (self when
            query is ref) comes first with distance 0. Note KNN_CUDA's layout is (B, k, M):
            transpose if you need it.
    """
    _check_pair("query", query, "ref", ref)
    b, m, _ = query.shape
    n = ref.shape[1]
    if not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= n:
        raise ValueError(f"k must be an int in [1, N={n}], got {k!r}")
    idx = torch.empty(b, m, k, dtype=torch.long, device=query.device)
    step = _chunk_rows(b, n)
    with torch.no_grad():
        q, r = query.detach(), ref.detach()
        for s in range(0, m, step):
            d = pairwise_dist(q[:, s : s + step], r)
            idx[:, s : s + step] = d.topk(k, dim=-1, largest=False, sorted=True).indices
    nb = gather_points(ref, idx.view(b, m * k), validate=False).view(b, m, k, -1)
    dist2 = (query[:, :, None, :] - nb).square().sum(-1)
    # Re-sort on the recomputed distances so ordering and values agree bit for bit.
    order = dist2.detach().argsort(dim=-1, stable=True)
    return dist2.gather(-1, order), idx.gather(-1, order)


def ball_query(centers: Tensor, points: Tensor, radius: float, nsample: int) -> Tensor:
    """Ball query (SGPA's pointnet2 semantics).

    Args:
        centers: (B, M, 3).
        points: (B, N, 3).
        radius: ball radius r > 0; a point is a hit when d^2 < r^2.
        nsample: number of indices per centre.

    Returns:
        (B, M, nsample) long: the first ``nsample`` hits in ascending index order, padded
        with the first hit. A centre without any hit gets all zeros (the CUDA kernel leaves
        its zero-initialised output untouched), so callers cannot tell "no hit" from
        "point 0": centres sampled from ``points`` always hit themselves.
    """
    _check_pair("centers", centers, "points", points, dim=3)
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a finite positive number, got {radius}")
    if not isinstance(nsample, int) or isinstance(nsample, bool) or nsample < 1:
        raise ValueError(f"nsample must be a positive int, got {nsample!r}")
    b, m, _ = centers.shape
    n = points.shape[1]
    out = torch.zeros(b, m, nsample, dtype=torch.long, device=centers.device)
    if n == 0:
        return out
    kk = min(nsample, n)
    r2 = radius * radius
    ar = torch.arange(n, device=centers.device)
    step = _chunk_rows(b, n)
    with torch.no_grad():
        c, p = centers.detach(), points.detach()
        for s in range(0, m, step):
            hit = pairwise_dist(c[:, s : s + step], p).square() < r2
            # Non-hits get key n, so the kk smallest keys are the first hits in index order.
            key = torch.where(hit, ar, torch.full_like(ar, n))
            first = key.topk(kk, dim=-1, largest=False, sorted=True).values
            if kk < nsample:
                first = torch.cat([first, first.new_full((*first.shape[:2], nsample - kk), n)], -1)
            head = first[..., :1]
            head = torch.where(head == n, torch.zeros_like(head), head)
            out[:, s : s + step] = torch.where(first == n, head.expand_as(first), first)
    return out


def three_nn_interpolate(unknown: Tensor, known: Tensor, feats: Tensor) -> Tensor:
    """Inverse-distance interpolation from the 3 nearest known points (PointNet++ FP).

    Args:
        unknown: (B, n, 3) target positions.
        known: (B, m, 3) source positions, m >= 3.
        feats: (B, C, m) features at ``known``.

    Returns:
        (B, C, n) with weights w_i = 1/(d_i + 1e-8) normalised over the 3 neighbours,
        d_i the Euclidean distance. As in the CUDA op, gradients flow to ``feats`` only
        (the weights are treated as constants).
    """
    _check_pair("unknown", unknown, "known", known, dim=3)
    _require_float("feats", feats)
    b, n, _ = unknown.shape
    m = known.shape[1]
    if m < 3:
        raise ValueError(f"known needs at least 3 points, got {m}")
    if feats.dim() != 3 or feats.shape[0] != b or feats.shape[2] != m:
        raise ValueError(f"feats must be (B={b}, C, m={m}), got {tuple(feats.shape)}")
    with torch.no_grad():
        d2, idx = knn(unknown.detach(), known.detach(), 3)
        w = 1.0 / (d2.sqrt() + 1e-8)
        w = (w / w.sum(-1, keepdim=True)).to(feats.dtype)
    c = feats.shape[1]
    picked = feats.gather(2, idx.view(b, 1, n * 3).expand(b, c, n * 3)).view(b, c, n, 3)
    return (picked * w[:, None]).sum(-1)


def radius_neighbors(
    queries: Tensor,
    supports: Tensor,
    q_lengths: Tensor,
    s_lengths: Tensor,
    radius: float,
    max_neighbors: int,
    *,
    trim: bool = False,
) -> Tensor:
    """KPConv radius neighbours over stacked batches.

    Args:
        queries: (Nq, 3) stacked query clouds.
        supports: (Ns, 3) stacked support clouds.
        q_lengths: (B,) query cloud sizes (sum Nq).
        s_lengths: (B,) support cloud sizes (sum Ns).
        radius: a support is a neighbour when d^2 < r^2 (nanoflann's strict test).
        max_neighbors: neighbours kept per query (the nearest ones).
        trim: if True, return width min(max_neighbors, largest neighbour count), as
            KPConv's ``batch_neighbors`` does; default keeps exactly ``max_neighbors``.

    Returns:
        (Nq, max_neighbors) long indices into the stacked ``supports``, sorted by
        distance, equal distances by index (a stable brute force's order); queries of
        cloud b only see supports of cloud b; empty slots hold the shadow index Ns.
    """
    _require_float("queries", queries)
    _require_float("supports", supports)
    for name, x in (("queries", queries), ("supports", supports)):
        if x.dim() != 2 or x.shape[1] != 3:
            raise ValueError(f"{name} must be (N, 3), got {tuple(x.shape)}")
    if queries.device != supports.device:
        raise ValueError(f"queries on {queries.device} but supports on {supports.device}")
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a finite positive number, got {radius}")
    if not isinstance(max_neighbors, int) or isinstance(max_neighbors, bool) or max_neighbors < 1:
        raise ValueError(f"max_neighbors must be a positive int, got {max_neighbors!r}")
    dev = queries.device
    ql = _check_lengths("q_lengths", q_lengths, queries.shape[0], dev)
    sl = _check_lengths("s_lengths", s_lengths, supports.shape[0], dev)
    if ql.shape != sl.shape:
        raise ValueError(f"q_lengths has {ql.numel()} clouds but s_lengths has {sl.numel()}")
    ns = supports.shape[0]
    with torch.no_grad():
        out = _radius_search_shrunk(queries.detach(), supports.detach(), ql, sl, radius, max_neighbors)
    if trim and out.numel():
        width = int((out < ns).sum(1).max())
        out = out[:, : max(1, min(width, max_neighbors))]
    return out


_OFFSETS = torch.stack(torch.meshgrid(*(torch.arange(-1, 2),) * 3, indexing="ij"), -1).reshape(27, 3)


# Elements of one (queries x candidates) block of the radius search.
_RADIUS_BLOCK_ELEMS = 1 << 23
# (float32 inf bits) << 32: above every in-ball pair's selection key; marks an empty slot
_INF_KEY = 0x7F800000 << 32


# Radius of the first pass of the search, as a fraction of the requested one; clouds whose
# supports fill the first pass's cells with fewer than k / _DENSE_CELL_DIVISOR points on
# average skip it (most of their queries would be searched again).
_FIRST_PASS_RADIUS = 0.7
_DENSE_CELL_DIVISOR = 3.0


def _radius_search_shrunk(queries: Tensor, supports: Tensor, ql: Tensor, sl: Tensor, radius: float, k: int) -> Tensor:
    """The ``k`` nearest supports within ``radius``, searched first within a smaller radius.

    A query with ``k`` hits closer than r' < r has its ``k`` nearest within r among them (every
    other support is at least r' away), so only the queries with fewer hits are searched again
    at the full radius. The first pass runs on the queries of dense clouds only (the raw
    observed points, where ``k`` is far below the points in a ball); there it looks at about
    half of the pairs. The result equals one full search, which equals a stable brute force
    (:func:`_radius_search_grid`): (Nq, k) indices into the stacked supports, shadow Ns.
    """
    ns = supports.shape[0]
    if ns == 0 or queries.shape[0] == 0:
        return _radius_search_grid(queries, supports, ql, sl, radius, k)
    first = radius * _FIRST_PASS_RADIUS
    occupied = grid_subsample(supports, sl, first)[1]  # (C,) occupied cells of edge r' per cloud
    dense = sl >= occupied * (k / _DENSE_CELL_DIVISOR)
    if not bool(dense.any()):
        return _radius_search_grid(queries, supports, ql, sl, radius, k)
    qb = torch.repeat_interleave(torch.arange(ql.numel(), device=ql.device), ql)
    out = torch.full((queries.shape[0], k), ns, dtype=torch.long, device=queries.device)
    rows = dense[qb].nonzero().flatten()
    out[rows] = _radius_search_grid(queries.index_select(0, rows), supports, _counts(qb, rows, ql.numel()),
                                    sl, first, k)
    redo = (out[:, -1] == ns).nonzero().flatten()  # short of k hits, or a sparse cloud's
    if redo.numel():
        out[redo] = _radius_search_grid(queries.index_select(0, redo), supports, _counts(qb, redo, ql.numel()),
                                        sl, radius, k)
    return out


def _counts(cloud: Tensor, rows: Tensor, num_clouds: int) -> Tensor:
    """(N,) cloud id per row, (R,) selected rows (in order) -> (C,) selected rows per cloud."""
    return torch.bincount(cloud.index_select(0, rows), minlength=num_clouds)


def _radius_search_grid(queries: Tensor, supports: Tensor, ql: Tensor, sl: Tensor, radius: float, k: int) -> Tensor:
    """Radius search through a hash grid of cell size ``radius`` (no N x M distance matrix).

    Candidates are the supports in the 27 cells around each query's cell, in the same cloud
    (looked up once per occupied query cell). They are laid out query by query in a padded
    (queries, most candidates of a query) block of d^2 (inf outside the ball), from which the
    ``k`` smallest (distance, support index) pairs are kept: a stable brute force's result,
    ties at the k-th neighbour included. Returns (Nq, k) indices into the stacked supports,
    shadow index Ns.
    """
    dev = queries.device
    nq, ns = queries.shape[0], supports.shape[0]
    out = torch.full((nq, k), ns, dtype=torch.long, device=dev)
    if nq == 0 or ns == 0:
        return out
    qb = torch.repeat_interleave(torch.arange(ql.numel(), device=dev), ql)
    sb = torch.repeat_interleave(torch.arange(sl.numel(), device=dev), sl)
    origin = torch.minimum(queries.min(0).values, supports.min(0).values)
    qc = torch.floor((queries - origin) / radius).long() + 1  # +1: room for the -1 offset
    sc = torch.floor((supports - origin) / radius).long() + 1
    dims = torch.maximum(qc.max(0).values, sc.max(0).values) + 2

    def key(cell: Tensor, cloud: Tensor) -> Tensor:
        return ((cloud * dims[0] + cell[..., 0]) * dims[1] + cell[..., 1]) * dims[2] + cell[..., 2]

    sorted_key, order = torch.sort(key(sc, sb), stable=True)
    # the 27 support ranges around every occupied query cell, then per query
    offsets = _OFFSETS.to(dev)
    cells, inv = torch.unique(key(qc, qb), return_inverse=True)
    rep = torch.empty(cells.numel(), dtype=torch.long, device=dev).scatter_(0, inv, torch.arange(nq, device=dev))
    around = key(qc[rep, None, :] + offsets, qb[rep, None])  # (U, 27)
    lo = torch.searchsorted(sorted_key, around)
    cnt = torch.searchsorted(sorted_key, around, right=True) - lo
    q_lo, q_cnt = lo.index_select(0, inv), cnt.index_select(0, inv)  # (Nq, 27)
    # skip the cells the query's ball cannot reach: per axis, the gap from the query to the
    # neighbouring cell is its offset inside its own cell (cell units); about a quarter of the pairs
    frac = (queries - origin) / radius - (qc - 1).to(queries.dtype)  # (Nq, 3) in [0, 1)
    gap = torch.where(offsets < 0, frac[:, None, :],
                      torch.where(offsets > 0, 1.0 - frac[:, None, :], torch.zeros_like(frac[:, None, :])))
    q_cnt = torch.where(gap.square().sum(-1) < 1.0 + 1e-4, q_cnt, 0)  # slack: never prune on rounding
    n_cand = q_cnt.sum(1)  # (Nq,)
    width = int(n_cand.max())
    if width == 0:
        return out
    r2 = radius * radius
    step = max(1, _RADIUS_BLOCK_ELEMS // width)
    # index_select throughout: faster than advanced indexing for these row gathers on CPU
    sorted_supports = supports.index_select(0, order)  # candidates of a cell are contiguous rows here
    for a in range(0, nq, step):
        b = min(a + step, nq)
        c = q_cnt[a:b].flatten()  # pairs per (query, cell), query-major
        n = n_cand[a:b]  # pairs per query
        # position of every pair in the sorted supports: its cell's range start + its rank in it
        pos = torch.repeat_interleave(q_lo[a:b].flatten() - (torch.cumsum(c, 0) - c), c)
        pos += torch.arange(pos.numel(), device=dev)
        d2 = (sorted_supports.index_select(0, pos) - torch.repeat_interleave(queries[a:b], n, dim=0))
        d2 = d2.square().sum(-1)
        w = int(n.max())
        if w == 0:
            continue
        filled = torch.arange(w, device=dev) < n[:, None]  # row-major fill = query-major pairs
        kk = min(k, w)
        if d2.dtype == torch.float32 and ns < 2**31:
            # Select on one int64 key per pair: the bits of a non-negative float32 order as the
            # float does, so (bits << 32) | support index ranks by distance, then index; the k
            # smallest keys are a stable brute force's k nearest, ties at the k-th included.
            pair_key = (d2.view(torch.int32).to(torch.int64) << 32) | order.index_select(0, pos)
            keys = torch.full((b - a, w), _INF_KEY, dtype=torch.int64, device=dev)
            keys[filled] = torch.where(d2 < r2, pair_key, _INF_KEY)
            top, _ = torch.topk(keys, kk, dim=1, largest=False, sorted=True)
            out[a:b, :kk] = torch.where(top == _INF_KEY, ns, top & 0xFFFFFFFF)
            continue
        # other dtypes: the rows in support order, then a stable sort by distance
        cand = torch.full((b - a, w), ns, dtype=torch.long, device=dev)
        cand[filled] = order.index_select(0, pos)
        dist = torch.full((b - a, w), torch.inf, dtype=d2.dtype, device=dev)
        dist[filled] = torch.where(d2 < r2, d2, torch.inf)
        by_idx = torch.argsort(cand, dim=1, stable=True)
        cand, dist = torch.gather(cand, 1, by_idx), torch.gather(dist, 1, by_idx)
        by_dist = torch.argsort(dist, dim=1, stable=True)[:, :kk]
        best, best_idx = torch.gather(dist, 1, by_dist), torch.gather(cand, 1, by_dist)
        out[a:b, :kk] = torch.where(torch.isinf(best), ns, best_idx)
    return out
