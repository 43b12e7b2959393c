"""Neighbourhood operators of PointNet++ / PVCNN in pure PyTorch: ball query, grouping,
three-nearest-neighbour interpolation.

Exact equivalents of PVD's CUDA kernels `ball_query`, `grouping`,
`three_nearest_neighbors_interpolate`. Squared distances are formed explicitly as
dx*dx + dy*dy + dz*dz (never through `torch.cdist`, whose matmul path rounds differently
and can flip a borderline d^2 < r^2 test), and distance matrices are built in chunks.

Layouts: positions (B, N, 3) float; features (B, C, N); index tensors int64.
"""

from __future__ import annotations

import torch

_CHUNK_ELEMENTS = 1 << 22  # distance-matrix entries per chunk (16 MiB in float32)


def squared_distances(query: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """(B, M, 3), (B, N, 3) -> (B, M, N) squared distances, computed coordinate by coordinate."""
    dx = query[..., 0, None] - ref[..., None, :, 0]
    dy = query[..., 1, None] - ref[..., None, :, 1]
    dz = query[..., 2, None] - ref[..., None, :, 2]
    return dx * dx + dy * dy + dz * dz


def _chunks(b: int, m: int, n: int):
    step = max(1, _CHUNK_ELEMENTS // max(1, b * n))
    for s in range(0, m, step):
        yield s, min(m, s + step)


def gather_points(xyz: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """xyz (B, N, D) at idx (B, M) -> (B, M, D)."""
    return xyz.gather(1, idx[..., None].expand(*idx.shape, xyz.shape[-1]))


def ball_query(centers: torch.Tensor, points: torch.Tensor, radius: float, num_neighbors: int) -> torch.Tensor:
    """The first `num_neighbors` points (in index order) strictly within `radius` of each centre.

    Slots beyond the number of hits repeat the first hit; a centre with no hit gets index 0
    everywhere (the kernel's zero-initialised output). The comparison is d^2 < r^2 with
    r^2 formed in the points' dtype, as in the kernel.

    Args:
        centers: (B, M, 3) float; points: (B, N, 3) float.
    Returns:
        (B, M, K) int64 indices into the N points.
    """
    b, m, _ = centers.shape
    n = points.shape[1]
    r = torch.tensor(radius, dtype=points.dtype, device=points.device)
    r2 = r * r
    k = min(num_neighbors, n)
    order = torch.arange(n, device=points.device)
    out = []
    for s, e in _chunks(b, m, n):
        inside = squared_distances(centers[:, s:e], points) < r2
        # Index where inside, n elsewhere: the k smallest keys are the first k hits in order.
        keys = torch.where(inside, order, n)
        first = torch.topk(keys, k, dim=-1, largest=False, sorted=True).values
        hits = inside.sum(-1, keepdim=True)
        slot = torch.arange(k, device=points.device)
        idx = torch.where(slot < hits, first, first[..., :1])
        out.append(torch.where(hits > 0, idx, torch.zeros_like(idx)))
    idx = torch.cat(out, dim=1)
    if k < num_neighbors:  # fewer points than slots: the kernel pads with the first hit
        idx = torch.cat([idx, idx[..., :1].expand(b, m, num_neighbors - k)], dim=-1)
    return idx


def grouping(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather features of each centre's neighbours.

    Args:
        features: (B, C, N) float; idx: (B, M, K) int64.
    Returns:
        (B, C, M, K), differentiable in `features`.
    """
    b, c, _ = features.shape
    _, m, k = idx.shape
    return features.gather(2, idx.reshape(b, 1, m * k).expand(b, c, m * k)).view(b, c, m, k)


def three_nn(points: torch.Tensor, centers: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Three nearest centres of each point, nearest first; ties go to the lower index.

    Three passes of `argmin` (which returns the first minimum) reproduce the kernel's strict
    `<` insertion order. With fewer than 3 centres the missing slots hold index 0 and
    d^2 = inf (the kernel initialises 1e40; both clamp to 1e10 in the weights).

    Args:
        points: (B, N, 3) float; centers: (B, M, 3) float.
    Returns:
        d2 (B, N, 3) float squared distances, idx (B, N, 3) int64 into the M centres.
    """
    b, n, _ = points.shape
    m = centers.shape[1]
    d_out, i_out = [], []
    for s, e in _chunks(b, n, m):
        d2 = squared_distances(points[:, s:e], centers)
        ds, is_ = [], []
        for _ in range(min(3, m)):
            i = d2.argmin(dim=-1, keepdim=True)
            ds.append(d2.gather(-1, i))
            is_.append(i)
            d2 = d2.scatter(-1, i, float("inf"))
        for _ in range(3 - min(3, m)):
            ds.append(torch.full_like(ds[0], float("inf")))  # the kernel's 1e40, beyond float range
            is_.append(torch.zeros_like(is_[0]))
        d_out.append(torch.cat(ds, -1))
        i_out.append(torch.cat(is_, -1))
    return torch.cat(d_out, 1), torch.cat(i_out, 1)


def three_nn_weights(d2: torch.Tensor) -> torch.Tensor:
    """Normalised inverse-squared-distance weights, d^2 clamped to [1e-10, 1e10]: (B, N, 3)."""
    w = 1.0 / d2.clamp(1e-10, 1e10)
    return w / w.sum(dim=-1, keepdim=True)


def three_interpolate(features: torch.Tensor, idx: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted sum of three centre features per point.

    Args:
        features: (B, C, M) float at the centres; idx, weights: (B, N, 3).
    Returns:
        (B, C, N), differentiable in `features`.
    """
    b, c, _ = features.shape
    n = idx.shape[1]
    w = weights.to(features.dtype)
    out = None
    for j in range(3):
        term = features.gather(2, idx[:, None, :, j].expand(b, c, n)) * w[:, None, :, j]
        out = term if out is None else out + term
    return out
