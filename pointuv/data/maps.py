"""Coarse and smooth maps: point colours spread into the atlas (docs/data.md, paper sec. 3.2).

- coarse map: every valid texel takes the 1/d^2-weighted mean colour of its k = 3 nearest
  points in 3D (the authors used PyG `knn_interpolate`); zero outside the mask.
- smooth map: the mask's 4-connected regions (`skimage.measure.label(mask, connectivity=1)`),
  every texel replaced by its region's mean colour; zero outside the mask.

NumPy versions use a k-d tree (`scipy.spatial.cKDTree`), so a 512 x 512 atlas against 4096
points costs a fraction of a second; their weights are those of
`pointuv.ops.sampling.knn_interpolate` (1 / clamp(d^2, 1e-16), normalised).

`simulate_coarse_map` is the fine stage's training-time coarse map: FPS on the GT texture's
valid texels followed by interpolation (paper: "we employ FPS on the ground-truth texture
image, followed by interpolation to simulate the coarse texture image"). It uses the prepared
FPS points and their GT colours; the first k points of an FPS run are the FPS of k points, so
any k_points <= K is exact.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree
from skimage.measure import label

from pointuv.errors import SettingError

if TYPE_CHECKING:
    from pointuv.data.shape import PreparedShape


def knn_interpolate_np(values: np.ndarray, ref: np.ndarray, query: np.ndarray, k: int = 3) -> np.ndarray:
    """k-NN inverse-squared-distance interpolation (weights as `ops.sampling.knn_interpolate`).

    Args:
        values: (N, C) float values at the reference points.
        ref: (N, 3) float reference positions.
        query: (M, 3) float query positions.
        k: neighbours (clamped to N).

    Returns:
        (M, C) float32; a query on a reference point returns that point's value.
    """
    values = np.asarray(values, np.float64)
    k = int(min(k, len(ref)))
    if len(query) == 0:
        return np.zeros((0, values.shape[1]), np.float32)
    d, idx = cKDTree(np.asarray(ref, np.float64)).query(np.asarray(query, np.float64), k=k)
    if k == 1:
        d, idx = d[:, None], idx[:, None]
    w = 1.0 / np.maximum(d * d, 1e-16)
    w /= w.sum(axis=1, keepdims=True)
    return np.einsum("mk,mkc->mc", w, values[idx]).astype(np.float32)


def coarse_map(
    point_xyz: np.ndarray, point_colors: np.ndarray, coord: np.ndarray, mask: np.ndarray, k: int = 3
) -> np.ndarray:
    """Point colours spread to every valid texel (k-NN, 1/d^2 weights, in 3D).

    Args:
        point_xyz: (K, 3) float point positions (normalised frame).
        point_colors: (K, C) float colours (any range: [0, 1] or [-1, 1]).
        coord: (R, R, 3) float coordinate map.
        mask: (R, R) bool.
        k: neighbours (paper: 3).

    Returns:
        (R, R, C) float32, zero outside the mask.
    """
    mask = np.asarray(mask, bool)
    c = np.asarray(point_colors).shape[1]
    out = np.zeros(mask.shape + (c,), np.float32)
    out[mask] = knn_interpolate_np(point_colors, point_xyz, np.asarray(coord)[mask], k)
    return out


def region_labels(mask: np.ndarray) -> np.ndarray:
    """(R, R) int64: 0 outside the mask, 1..n for its 4-connected regions (skimage)."""
    return label(np.asarray(mask, bool), connectivity=1).astype(np.int64)


def smooth_map(texture_or_coarse: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Every texel replaced by the mean colour of its 4-connected mask region.

    Args:
        texture_or_coarse: (R, R, C) float (a coarse map or a texture).
        mask: (R, R) bool.

    Returns:
        (R, R, C) float32, constant per region, zero outside the mask.
    """
    lab = region_labels(mask)
    n = int(lab.max())
    x = np.asarray(texture_or_coarse, np.float64)
    flat = lab.ravel()
    counts = np.bincount(flat, minlength=n + 1).astype(np.float64)
    means = (
        np.stack([np.bincount(flat, weights=x[..., ch].ravel(), minlength=n + 1) for ch in range(x.shape[-1])], axis=1)
        / np.maximum(counts, 1.0)[:, None]
    )
    means[0] = 0.0
    return means[lab].astype(np.float32)


def simulate_coarse_map(shape: "PreparedShape", k_points: int | None = None, k: int = 3) -> np.ndarray:
    """Training-time coarse map: the first `k_points` FPS points with their GT colours, interpolated.

    Args:
        shape: a prepared shape (points in FPS order).
        k_points: points to use (default: all K prepared points); must be <= K.
        k: neighbours.

    Returns:
        (R, R, 3) float32 in [0, 1], zero outside the mask.
    """
    n = len(shape.points) if k_points is None else int(k_points)
    if not 1 <= n <= len(shape.points):
        raise SettingError(f"simulate_coarse_map: k_points={n} must be in [1, {len(shape.points)}] (prepared K)")
    return coarse_map(shape.points[:n], shape.point_colors[:n], shape.coord, shape.mask, k)
