"""Exact farthest point sampling for large point sets (preparation: K = 4096 of ~200k texels).

Returns exactly the indices of `pointuv.ops.sampling.farthest_point_sample` (start at index 0,
same float32 distance arithmetic, ties to the lowest index), but skips the work that cannot
change anything: points are grouped into spatially coherent blocks (Morton order), and a block
is only revisited when its bounding box is closer to the new sample than its current farthest
point. Late iterations touch a few blocks, so 4096 samples of 200k points take about a second
instead of the reference loop's ~15 s on one core.
"""

from __future__ import annotations

import numpy as np


def _morton_order(xyz: np.ndarray, bits: int = 10) -> np.ndarray:
    lo = xyz.min(axis=0)
    span = np.maximum(xyz.max(axis=0) - lo, 1e-12)
    q = np.clip(((xyz - lo) / span * ((1 << bits) - 1)).astype(np.int64), 0, (1 << bits) - 1)
    code = np.zeros(len(xyz), np.int64)
    for b in range(bits):
        for a in range(3):
            code |= ((q[:, a] >> b) & 1) << (3 * b + a)
    return np.argsort(code, kind="stable")


def farthest_point_sample_np(xyz: np.ndarray, k: int, block_size: int = 512) -> np.ndarray:
    """Iterative farthest point sampling starting at index 0.

    Args:
        xyz: (N, 3) float32 or float64 points (distances are computed in that dtype).
        k: samples, 1 <= k <= N.
        block_size: points per block (speed only; the result does not depend on it).

    Returns:
        (k,) int64 indices into `xyz`, identical to `ops.sampling.farthest_point_sample`.
    """
    xyz = np.asarray(xyz)
    if xyz.dtype not in (np.float32, np.float64):
        xyz = xyz.astype(np.float32)
    n = len(xyz)
    if not 1 <= k <= n:
        raise ValueError(f"farthest_point_sample_np: k={k} must be in [1, {n}]")
    perm = _morton_order(xyz.astype(np.float64))
    pts = xyz[perm]
    px, py, pz = (np.ascontiguousarray(pts[:, a]) for a in range(3))
    starts = np.arange(0, n, block_size)
    lens = np.diff(np.append(starts, n))
    lo = np.minimum.reduceat(pts, starts, axis=0).astype(np.float64)
    hi = np.maximum.reduceat(pts, starts, axis=0).astype(np.float64)
    dist = np.full(n, np.inf, xyz.dtype)
    bmax = np.full(len(starts), np.inf)
    barg = np.minimum.reduceat(perm, starts)
    out = np.empty(k, np.int64)
    cur = 0
    for i in range(k):
        out[i] = cur
        c = xyz[cur]
        c64 = c.astype(np.float64)
        gap = np.maximum(np.maximum(lo - c64, c64 - hi), 0.0)
        # conservative: a block is skipped only if even its bounding box is clearly too far
        aff = np.flatnonzero((gap * gap).sum(axis=1) <= bmax * (1.0 + 1e-5) + 1e-30)
        la = lens[aff]
        offs = np.cumsum(la) - la
        sel = np.repeat(starts[aff] - offs, la) + np.arange(la.sum())
        dx = px[sel] - c[0]
        dy = py[sel] - c[1]
        dz = pz[sel] - c[2]
        d = dx * dx + dy * dy + dz * dz  # same order and dtype as the torch reference
        nd = np.minimum(dist[sel], d)
        dist[sel] = nd
        bm = np.maximum.reduceat(nd, offs)
        bmax[aff] = bm
        cand = np.where(nd == np.repeat(bm, la), perm[sel], n)
        barg[aff] = np.minimum.reduceat(cand, offs)
        cur = int(barg[bmax == bmax.max()].min())
    return out
