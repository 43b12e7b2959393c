"""PVCNN point/voxel operators against brute-force loop references (the CUDA kernels' logic)."""

import itertools
import math

import pytest
import torch

from pointuv.ops.grouping import ball_query, gather_points, grouping, three_interpolate, three_nn, three_nn_weights
from pointuv.ops.voxel import (
    VoxelGrid,
    avg_voxelize,
    normalize_voxel_coords,
    trilinear_corners,
    trilinear_devoxelize,
    voxel_indices,
)
from tests.tolerances import EPS32, assert_float_close


def _cloud(b=2, n=60, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, n, 3, generator=g) - 0.5


@pytest.mark.numeric
def test_normalization_matches_definition():
    xyz = _cloud()
    r = 8
    nc = normalize_voxel_coords(xyz, r)
    for b in range(2):
        c = xyz[b] - xyz[b].mean(0)
        ref = (c / (2 * c.norm(dim=1).max()) + 0.5) * r
        # a mean over the 60 points, a max of norms, a division and a scaling
        assert_float_close(nc[b], ref.clamp(0, r - 1), terms=60, depth=3, what="normalised coords")
    assert nc.min() >= 0 and nc.max() <= r - 1


@pytest.mark.numeric
def test_avg_voxelize_matches_loop():
    xyz = _cloud()
    r = 4
    feats = torch.randn(2, 5, 60, generator=torch.Generator().manual_seed(1))
    nc = normalize_voxel_coords(xyz, r)
    vi = voxel_indices(nc, r)
    grid = avg_voxelize(feats, vi, r)
    ref = torch.zeros(2, 5, r, r, r)
    cnt = torch.zeros(2, r, r, r)
    for b in range(2):
        for p in range(60):
            x, y, z = (int(round(v)) for v in nc[b, p].tolist())
            ref[b, :, x, y, z] += feats[b, :, p]
            cnt[b, x, y, z] += 1
    ref = ref / cnt.clamp_min(1)[:, None]
    assert_float_close(grid, ref, terms=int(cnt.max()), what="voxel means")  # scatter-add order
    assert (cnt > 0).sum() > 5  # the test exercises several voxels


@pytest.mark.numeric
def test_trilinear_devoxelize_matches_loop():
    r = 5
    g = torch.Generator().manual_seed(2)
    grid = torch.randn(2, 3, r, r, r, generator=g)
    nc = torch.rand(2, 40, 3, generator=g) * (r - 1)
    nc[0, 0] = torch.tensor([r - 1.0, r - 1.0, r - 1.0])  # upper corner of the grid
    nc[0, 1] = torch.tensor([2.0, 0.0, 3.5])  # integer coordinates
    ci, cw = trilinear_corners(nc, r)
    out = trilinear_devoxelize(grid, ci, cw)
    ref = torch.zeros_like(out)
    for b in range(2):
        for p in range(40):
            x, y, z = nc[b, p].tolist()
            x0, y0, z0 = math.floor(x), math.floor(y), math.floor(z)
            acc = torch.zeros(3)
            for dx, dy, dz in itertools.product((0, 1), repeat=3):
                xi, yi, zi = min(x0 + dx, r - 1), min(y0 + dy, r - 1), min(z0 + dz, r - 1)
                w = (
                    (x - x0 if dx else 1 - (x - x0))
                    * (y - y0 if dy else 1 - (y - y0))
                    * (z - z0 if dz else 1 - (z - z0))
                )
                acc += w * grid[b, :, xi, yi, zi]
            ref[b, :, p] = acc
    # 8 corners, each weight a product of 3 fractions; a fraction x - floor(x) keeps the rounding of
    # a coordinate up to r - 1, so its error is up to (r - 1) times its own eps: (r - 1)**2 terms
    assert_float_close(out, ref, terms=8 * (r - 1) ** 2, depth=3, scale=float(grid.abs().max()), what="trilinear")
    assert torch.allclose(out[0, :, 0], grid[0, :, -1, -1, -1])
    assert torch.allclose(cw.sum(1), torch.ones(2, 40))


def test_voxel_round_trip_of_constant_field():
    vg = VoxelGrid.build(_cloud(n=200), 6)
    feats = torch.full((2, 4, 200), 3.0)
    back = vg.devoxelize(vg.voxelize(feats))
    # Points whose 8 corners are all occupied get the constant back exactly.
    occ = (vg.voxelize(torch.ones(2, 1, 200)) > 0).reshape(2, -1)
    full = occ.gather(1, vg.corner_idx.reshape(2, -1)).reshape(2, 8, 200) | (vg.corner_weights == 0)
    ok = full.all(1)
    assert ok.any() and torch.allclose(back[:, 0][ok], torch.full_like(back[:, 0][ok], 3.0))


def test_ball_query_matches_loop():
    pts = _cloud(n=80, seed=3)
    centers = pts[:, :10].clone()
    centers[1, 3] = torch.tensor([5.0, 5.0, 5.0])  # no neighbours at all
    radius, k = 0.3, 6
    idx = ball_query(centers, pts, radius, k)
    r2 = torch.tensor(radius) * torch.tensor(radius)
    for b in range(2):
        for m in range(10):
            hits = []
            for p in range(80):
                d = centers[b, m] - pts[b, p]
                if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] < r2:
                    hits.append(p)
                    if len(hits) == k:
                        break
            ref = (hits + [hits[0]] * (k - len(hits))) if hits else [0] * k
            assert idx[b, m].tolist() == ref, (b, m)
    assert idx[1, 3].tolist() == [0] * k


def test_ball_query_chunking_is_invisible(monkeypatch):
    import pointuv.ops.grouping as grp

    pts = _cloud(n=300, seed=4)
    centers = pts[:, :50]
    full = ball_query(centers, pts, 0.25, 16)
    monkeypatch.setattr(grp, "_CHUNK_ELEMENTS", 700)
    assert torch.equal(grp.ball_query(centers, pts, 0.25, 16), full)
    d2, i = three_nn(pts, centers)
    assert torch.equal(grp.three_nn(pts, centers)[1], i)


def test_ball_query_pads_when_fewer_points_than_slots():
    pts = _cloud(b=1, n=4, seed=5) * 0.01
    idx = ball_query(pts[:, :1], pts, 1.0, 8)
    assert idx.tolist() == [[[0, 1, 2, 3, 0, 0, 0, 0]]]


def test_grouping_and_gather():
    feats = torch.arange(2 * 3 * 7, dtype=torch.float32).view(2, 3, 7)
    idx = torch.tensor([[[0, 6], [3, 3]], [[1, 2], [5, 0]]])
    out = grouping(feats, idx)
    for b, m, j, c in itertools.product(range(2), range(2), range(2), range(3)):
        assert out[b, c, m, j] == feats[b, c, idx[b, m, j]]
    xyz = torch.randn(2, 7, 3)
    sel = torch.tensor([[6, 0], [2, 2]])
    assert torch.equal(gather_points(xyz, sel)[1, 0], xyz[1, 2])


@pytest.mark.numeric
def test_three_nn_and_interpolation_match_loop():
    pts = _cloud(n=50, seed=6)
    centers = _cloud(n=12, seed=7)
    centers[0, 5] = centers[0, 2]  # duplicate centre: the tie goes to the lower index
    d2, idx = three_nn(pts, centers)
    w = three_nn_weights(d2)
    feats = torch.randn(2, 4, 12, generator=torch.Generator().manual_seed(8))
    out = three_interpolate(feats, idx, w)
    want = torch.zeros_like(out)
    for b in range(2):
        for p in range(50):
            best = [(1e40, 0)] * 3
            for m in range(12):
                d = pts[b, p] - centers[b, m]
                dd = float(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
                if dd < best[0][0]:
                    best = [(dd, m), best[0], best[1]]
                elif dd < best[1][0]:
                    best = [best[0], (dd, m), best[1]]
                elif dd < best[2][0]:
                    best = [best[0], best[1], (dd, m)]
            assert idx[b, p].tolist() == [m for _, m in best]
            ws = [1 / min(max(dd, 1e-10), 1e10) for dd, _ in best]
            want[b, :, p] = sum(wi * feats[b, :, m] for wi, (_, m) in zip(ws, best)) / sum(ws)
    # 3 weighted neighbours, each weight an inverse distance normalised by their sum; on the
    # scale of the features summed, not of one point's result
    assert_float_close(out, want, terms=3, depth=3, scale=float(feats.abs().max()), what="three_interpolate")
    # A point sitting on a centre takes that centre's feature (its weight 1e10, the others' <= 1e4).
    d2, idx = three_nn(centers, centers)
    assert_float_close(
        three_interpolate(feats, idx, three_nn_weights(d2))[1], feats[1], terms=3, depth=3, what="on a centre"
    )


def test_three_nn_with_fewer_than_three_centres():
    d2, idx = three_nn(_cloud(b=1, n=5), _cloud(b=1, n=2, seed=9))
    assert idx[0, :, 2].tolist() == [0] * 5
    w = three_nn_weights(d2)
    assert torch.all(w[..., 2] < 1e-8) and torch.allclose(w.sum(-1), torch.ones(1, 5))


def test_voxel_grid_rejects_bad_resolution():
    with pytest.raises(ValueError, match="resolution=0"):
        VoxelGrid.build(_cloud(), 0)


@pytest.mark.parametrize("b,cin,cout,r,k", [(1, 5, 8, 6, 3), (3, 8, 4, 4, 3), (2, 3, 6, 5, 1)])
@pytest.mark.numeric
def test_voxel_conv3d_matches_autograd_conv3d(b, cin, cout, r, k):
    """Forward and all three gradients of the oneDNN-built backward equal torch's conv3d."""
    from pointuv.ops.conv import fast_path_available, voxel_conv3d

    g = torch.Generator().manual_seed(b * 100 + r)
    x = torch.randn(b, cin, r, r, r, generator=g, dtype=torch.float64)
    w = torch.randn(cout, cin, k, k, k, generator=g, dtype=torch.float64)
    bias = torch.randn(cout, generator=g, dtype=torch.float64)
    dy = torch.randn(b, cout, r, r, r, generator=g, dtype=torch.float64)
    ref = [t.clone().requires_grad_() for t in (x, w, bias)]
    torch.nn.functional.conv3d(*ref, padding=k // 2).backward(dy)
    fast = [t.float().requires_grad_() for t in (x, w, bias)]
    assert fast_path_available(fast[0], fast[1], (1, 1, 1), (1, 1, 1), 1, (k // 2,) * 3)
    y = voxel_conv3d(*fast)
    y.backward(dy.float())
    # float32 against float64: the forward sums C_in * k^3 products per output; the input gradient
    # C_out * k^3; the weight and bias gradients sum over all B * r^3 positions
    assert_float_close(
        y.double(), torch.nn.functional.conv3d(x, w, bias, padding=k // 2), terms=cin * k**3, eps=EPS32, what="forward"
    )
    for f, rf, n in zip(fast, ref, (cout * k**3, b * r**3, b * r**3)):
        assert_float_close(f.grad.double(), rf.grad, terms=n, eps=EPS32, what=f"grad {tuple(f.shape)}")
    # deterministic: the same inputs give the same bits
    again = [t.float().requires_grad_() for t in (x, w, bias)]
    voxel_conv3d(*again).backward(dy.float())
    assert all(torch.equal(a.grad, f.grad) for a, f in zip(again, fast))


def test_voxel_conv3d_fast_path_conditions():
    from pointuv.ops.conv import fast_path_available

    x, w = torch.zeros(1, 2, 4, 4, 4), torch.zeros(3, 2, 3, 3, 3)
    assert fast_path_available(x, w, (1, 1, 1), (1, 1, 1), 1, (1, 1, 1))
    assert not fast_path_available(x, w, (2, 2, 2), (1, 1, 1), 1, (1, 1, 1))  # strided
    assert not fast_path_available(x, w, (1, 1, 1), (1, 1, 1), 1, (0, 0, 0))  # not 'same'
    assert not fast_path_available(x.double(), w.double(), (1, 1, 1), (1, 1, 1), 1, (1, 1, 1))
