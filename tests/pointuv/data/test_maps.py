"""Coarse and smooth maps (docs/data.md): k-NN spreading, 4-connected region means."""

import numpy as np
import pytest
import torch

from pointuv.data.maps import coarse_map, knn_interpolate_np, region_labels, simulate_coarse_map, smooth_map
from pointuv.data.shape import PreparedShape
from pointuv.ops.sampling import knn_interpolate


def _maps(r=24, seed=0):
    rng = np.random.default_rng(seed)
    mask = np.zeros((r, r), bool)
    mask[2:10, 3:20] = True
    mask[13:22, 5:9] = True
    mask[14:20, 12:22] = True
    coord = np.zeros((r, r, 3), np.float32)
    coord[mask] = rng.uniform(-0.5, 0.5, (mask.sum(), 3))
    return coord, mask


def test_knn_interpolate_np_matches_the_torch_op():
    rng = np.random.default_rng(1)
    ref, q, val = rng.random((300, 3)), rng.random((500, 3)), rng.random((300, 4))
    want = knn_interpolate(torch.from_numpy(val), torch.from_numpy(ref), torch.from_numpy(q), 3).numpy()
    np.testing.assert_allclose(knn_interpolate_np(val, ref, q, 3), want, rtol=1e-5, atol=1e-6)


def test_coarse_map_brute_force_and_zero_outside():
    coord, mask = _maps()
    rng = np.random.default_rng(2)
    pts, cols = rng.uniform(-0.5, 0.5, (40, 3)), rng.random((40, 3))
    cm = coarse_map(pts, cols, coord, mask)
    assert (cm[~mask] == 0).all()
    for i, j in zip(*np.nonzero(mask)):
        d2 = ((pts - coord[i, j]) ** 2).sum(1)
        nn = np.argsort(d2)[:3]
        w = 1 / d2[nn]
        np.testing.assert_allclose(cm[i, j], (w[:, None] * cols[nn]).sum(0) / w.sum(), rtol=1e-5, atol=1e-6)


def test_coarse_map_is_exact_at_the_sample_points():
    coord, mask = _maps()
    idx = np.random.default_rng(3).choice(mask.sum(), 30, replace=False)
    pts = coord[mask][idx]
    cols = np.random.default_rng(4).random((30, 3)).astype(np.float32)
    cm = coarse_map(pts, cols, coord, mask)
    np.testing.assert_allclose(cm[mask][idx], cols, atol=1e-6)


def test_smooth_map_is_the_region_mean_with_4_connectivity():
    mask = np.zeros((6, 6), bool)
    mask[0:2, 0:2] = True
    mask[2:4, 2:4] = True  # touches the first block only diagonally: a separate region
    mask[5, :] = True
    x = np.arange(36 * 2, dtype=np.float32).reshape(6, 6, 2)
    sm = smooth_map(x, mask)
    lab = region_labels(mask)
    assert lab.max() == 3
    for r in range(1, 4):
        np.testing.assert_allclose(sm[lab == r], np.broadcast_to(x[lab == r].mean(0), sm[lab == r].shape), rtol=1e-6)
    assert (sm[~mask] == 0).all()


def test_coarse_map_is_the_torch_knn_op_on_the_valid_texels():
    """The k-d tree path gives the weights of `pointuv.ops.sampling.knn_interpolate` (reference)."""
    coord, mask = _maps()
    rng = np.random.default_rng(5)
    pts, cols = rng.uniform(-0.5, 0.5, (50, 3)).astype(np.float32), rng.random((50, 3)).astype(np.float32)
    cm = coarse_map(pts, cols, coord, mask)
    want = knn_interpolate(torch.from_numpy(cols), torch.from_numpy(pts), torch.from_numpy(coord[mask]), 3).numpy()
    np.testing.assert_allclose(cm[mask], want, rtol=1e-4, atol=1e-5)
    assert (cm[~mask] == 0).all()


def _shape(coord, mask, k=20):
    rng = np.random.default_rng(6)
    idx = rng.choice(mask.sum(), k, replace=False)
    tex = np.zeros(coord.shape, np.float32)
    tex[mask] = rng.random((mask.sum(), 3))
    texel = np.argwhere(mask)[idx]
    return PreparedShape(
        "s",
        coord,
        np.zeros_like(coord),
        mask,
        tex,
        coord[mask][idx],
        np.zeros((k, 3), np.float32),
        tex[mask][idx],
        texel,
        np.zeros((3, 3), np.float32),
        np.zeros((1, 3), np.int64),
        np.zeros((3, 2), np.float32),
    )


def test_simulate_coarse_map_uses_the_fps_prefix():
    coord, mask = _maps()
    shape = _shape(coord, mask)
    full = simulate_coarse_map(shape)
    np.testing.assert_allclose(full[shape.point_texels[:, 0], shape.point_texels[:, 1]], shape.point_colors, atol=1e-6)
    np.testing.assert_array_equal(
        simulate_coarse_map(shape, 8), coarse_map(shape.points[:8], shape.point_colors[:8], coord, mask)
    )
    with pytest.raises(ValueError, match=r"k_points=21 must be in \[1, 20\]"):
        simulate_coarse_map(shape, 21)
