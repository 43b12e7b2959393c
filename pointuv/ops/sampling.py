"""Farthest point sampling and k-nearest-neighbour interpolation (pure PyTorch).

Exact equivalents of PVD's CUDA `furthest_point_sampling` and PyG's `knn_interpolate`.
"""

from __future__ import annotations

import torch


def farthest_point_sample(xyz: torch.Tensor, k: int) -> torch.Tensor:
    """Iterative farthest point sampling starting at index 0 (PVD's kernel).

    Args:
        xyz: (N, 3) or (B, N, 3) float points.
        k: number of samples, 1 <= k <= N.

    Returns:
        (k,) or (B, k) int64 indices; ties resolved to the lowest index.
    """
    squeeze = xyz.dim() == 2
    pts = xyz[None] if squeeze else xyz
    b, n, _ = pts.shape
    if not 1 <= k <= n:
        raise ValueError(f"farthest_point_sample: k={k} must be in [1, {n}]")
    idx = torch.zeros(b, k, dtype=torch.long, device=pts.device)
    dist = torch.full((b, n), float("inf"), dtype=pts.dtype, device=pts.device)
    cur = torch.zeros(b, dtype=torch.long, device=pts.device)
    ar = torch.arange(b, device=pts.device)
    for i in range(k):
        idx[:, i] = cur
        d = ((pts - pts[ar, cur][:, None]) ** 2).sum(-1)
        dist = torch.minimum(dist, d)
        cur = dist.argmax(dim=1)
    return idx[0] if squeeze else idx


def knn_indices(query: torch.Tensor, ref: torch.Tensor, k: int, chunk: int = 8192) -> tuple[torch.Tensor, torch.Tensor]:
    """k nearest reference points for each query point (exact, squared distances).

    Args:
        query: (M, 3) float; ref: (N, 3) float; k <= N.

    Returns:
        (d2 (M, k) float, idx (M, k) int64), nearest first.
    """
    out_d, out_i = [], []
    for s in range(0, query.shape[0], chunk):
        q = query[s : s + chunk]
        d2 = ((q[:, None, :] - ref[None, :, :]) ** 2).sum(-1)  # explicit: cdist's matmul path is inexact
        d, i = torch.topk(d2, k, dim=1, largest=False, sorted=True)
        out_d.append(d)
        out_i.append(i)
    return torch.cat(out_d), torch.cat(out_i)


def knn_interpolate(
    values: torch.Tensor, ref: torch.Tensor, query: torch.Tensor, k: int = 3, chunk: int = 8192
) -> torch.Tensor:
    """Inverse-squared-distance weighted k-NN interpolation (PyG `knn_interpolate`).

    Args:
        values: (N, C) float values at the reference points.
        ref: (N, 3) float reference positions.
        query: (M, 3) float query positions.
        k: neighbours (paper: 3).

    Returns:
        (M, C) values; weights 1 / clamp(d^2, 1e-16), so a query on a reference point
        returns that point's value (to float precision).
    """
    k = min(k, ref.shape[0])
    d2, idx = knn_indices(query, ref, k, chunk)
    w = 1.0 / d2.clamp_min(1e-16)
    w = w / w.sum(dim=1, keepdim=True)
    return (values[idx] * w[..., None]).sum(dim=1)
