"""FPS and k-NN against brute force; the fast preparation FPS against the reference op."""

import numpy as np
import pytest
import torch

from pointuv.data.fps import farthest_point_sample_np
from pointuv.ops.sampling import farthest_point_sample, knn_indices, knn_interpolate


def brute_fps(x: np.ndarray, k: int) -> list[int]:
    chosen = [0]
    for _ in range(k - 1):
        d = np.min([((x - x[c]) ** 2).sum(1) for c in chosen], axis=0)
        chosen.append(int(np.argmax(d)))  # np.argmax: first index on ties
    return chosen


def test_fps_matches_brute_force():
    x = np.random.default_rng(0).random((200, 3))
    assert farthest_point_sample(torch.from_numpy(x), 30).tolist() == brute_fps(x, 30)


def test_fps_batch_equals_per_item_and_ties_go_to_lowest_index():
    x = torch.from_numpy(np.random.default_rng(1).random((3, 100, 3)))
    b = farthest_point_sample(x, 10)
    for i in range(3):
        assert b[i].tolist() == farthest_point_sample(x[i], 10).tolist()
    grid = np.stack(np.meshgrid(*[np.arange(4.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    assert farthest_point_sample(torch.from_numpy(grid), 12).tolist() == brute_fps(grid, 12)
    with pytest.raises(ValueError, match=r"k=0 must be in \[1, 64\]"):
        farthest_point_sample(torch.from_numpy(grid), 0)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("block", [1, 7, 512])
def test_fast_fps_is_index_identical_to_the_reference(dtype, block):
    rng = np.random.default_rng(2)
    t = rng.random((3000, 2))
    surface = np.stack([t[:, 0], t[:, 1], 0.2 * np.sin(6 * t[:, 0])], 1).astype(dtype)
    want = farthest_point_sample(torch.from_numpy(surface), 200).numpy()
    np.testing.assert_array_equal(farthest_point_sample_np(surface, 200, block_size=block), want)


def test_fast_fps_ties_and_prefix_property():
    grid = (np.stack(np.meshgrid(*[np.arange(10)] * 3, indexing="ij"), -1).reshape(-1, 3) / 9).astype(np.float32)
    want = farthest_point_sample(torch.from_numpy(grid), 150).numpy()
    got = farthest_point_sample_np(grid, 150)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(farthest_point_sample_np(grid, 40), got[:40])  # FPS(k) = first k of FPS(K)
    with pytest.raises(ValueError, match=r"k=1001 must be in \[1, 1000\]"):
        farthest_point_sample_np(grid, 1001)


def test_knn_indices_and_interpolate_against_brute_force():
    rng = np.random.default_rng(3)
    ref, q = rng.random((120, 3)), rng.random((50, 3))
    d2, idx = knn_indices(torch.from_numpy(q), torch.from_numpy(ref), 4, chunk=7)
    full = ((q[:, None] - ref[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(idx.numpy(), np.argsort(full, axis=1, kind="stable")[:, :4])
    np.testing.assert_allclose(d2.numpy(), np.sort(full, axis=1)[:, :4], rtol=1e-12)
    vals = rng.random((120, 2))
    out = knn_interpolate(torch.from_numpy(vals), torch.from_numpy(ref), torch.from_numpy(q), 3).numpy()
    nn = np.argsort(full, axis=1)[:, :3]
    w = 1 / np.take_along_axis(full, nn, 1)
    np.testing.assert_allclose(out, (w[..., None] * vals[nn]).sum(1) / w.sum(1, keepdims=True), rtol=1e-10)
    # a query on a reference point returns that point's value
    on = knn_interpolate(torch.from_numpy(vals), torch.from_numpy(ref), torch.from_numpy(ref[:5]), 3).numpy()
    np.testing.assert_allclose(on, vals[:5], atol=1e-9)
