"""eval.swd: Laplacian pyramid, patches and sliced Wasserstein against direct NumPy / SciPy references."""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter
from scipy.stats import wasserstein_distance

from eval.swd import (
    PATCH,
    SlicedProjector,
    SWDInputError,
    binned_swd,
    default_levels,
    laplacian_pyramid,
    patch_descriptors,
    patch_positions,
    random_directions,
    sign_flip_swd,
    swd,
    wasserstein_1d,
)


def _renders(seed: int, views: int = 2, size: int = 64, shift=(0.0, 0.0, 0.0)):
    """(V, 3, S, S) float32 renders in [0, 1]: a disc of striped, noisy colour on a white background,
    and the disc as the coverage mask."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:size, :size] / size
    out = np.ones((views, 3, size, size), np.float32)
    cov = np.zeros((views, size, size), bool)
    for v in range(views):
        cx, cy, r = 0.5 + 0.1 * rng.uniform(-1, 1), 0.5 + 0.1 * rng.uniform(-1, 1), 0.3
        disc = (xx - cx) ** 2 + (yy - cy) ** 2 < r * r
        freq = rng.uniform(6, 12)
        base = rng.uniform(0.25, 0.55, 3)
        stripes = 0.2 * (np.sin(2 * np.pi * freq * (xx + 0.3 * yy)) > 0)
        noise = 0.05 * rng.standard_normal((3, size, size))
        tex = np.clip(base[:, None, None] + stripes[None] + noise + np.asarray(shift)[:, None, None], 0, 1)
        out[v][:, disc] = tex[:, disc]
        cov[v] = disc
    return out, cov


def _set(seeds, **kw):
    descs = {}
    for s in seeds:
        img, cov = _renders(s, **kw.get("render", {}))
        if "blur" in kw:
            img = np.where(cov[:, None], gaussian_filter(img, (0, 0, kw["blur"], kw["blur"])), img)
        descs[f"mesh{s:02d}"] = patch_descriptors(img, f"mesh{s:02d}", covered=cov, patches_per_level=64)
    return descs


# ----------------------------------------------------------------------------- references


def _conv_reflect(x, k2d):
    """Plain NumPy 2-d convolution (symmetric kernel) with reflect ('mirror') padding."""
    r = k2d.shape[0] // 2
    p = np.pad(x, [(0, 0)] * (x.ndim - 2) + [(r, r), (r, r)], mode="reflect")
    out = np.zeros_like(x, dtype=np.float64)
    h, w = x.shape[-2:]
    for dy in range(k2d.shape[0]):
        for dx in range(k2d.shape[1]):
            out += k2d[dy, dx] * p[..., dy : dy + h, dx : dx + w]
    return out


_K = np.outer([1, 4, 6, 4, 1], [1, 4, 6, 4, 1]) / 256.0


def _pyramid_reference(img, levels):
    g = [np.asarray(img, np.float64)]
    for _ in range(1, levels):
        g.append(_conv_reflect(g[-1], _K)[..., ::2, ::2])
    lap = []
    for i in range(levels - 1):
        up = np.zeros_like(g[i])
        up[..., ::2, ::2] = g[i + 1]
        lap.append(g[i] - _conv_reflect(up, 4 * _K))
    return lap + [g[-1]]


def _swd_reference(real, fake, projections, seed):
    """Direct SWD: standardise per channel by the real set, project, scipy's 1-d Wasserstein per direction."""
    levels = len(next(iter(real.values())))
    dirs = np.random.default_rng(seed).standard_normal((3 * PATCH * PATCH, projections))
    dirs /= np.sqrt((dirs**2).sum(axis=0))
    out = []
    for lev in range(levels):
        r = np.concatenate([real[k][lev] for k in real]).astype(np.float64)
        f = np.concatenate([fake[k][lev] for k in fake]).astype(np.float64)
        mu = r.reshape(-1, 3, PATCH * PATCH).mean(axis=(0, 2))[None, :, None]
        sd = r.reshape(-1, 3, PATCH * PATCH).std(axis=(0, 2))[None, :, None]
        pr = ((r.reshape(-1, 3, PATCH * PATCH) - mu) / sd).reshape(len(r), -1) @ dirs
        pf = ((f.reshape(-1, 3, PATCH * PATCH) - mu) / sd).reshape(len(f), -1) @ dirs
        out.append(np.mean([wasserstein_distance(pr[:, j], pf[:, j]) for j in range(projections)]))
    return np.array(out)


# ----------------------------------------------------------------------------- pyramid and patches


def test_laplacian_pyramid_matches_a_direct_convolution():
    img = np.random.default_rng(0).random((2, 3, 32, 32))
    ours, ref = laplacian_pyramid(img, 3), _pyramid_reference(img, 3)
    assert [a.shape for a in ours] == [(2, 3, 32, 32), (2, 3, 16, 16), (2, 3, 8, 8)]
    for a, b in zip(ours, ref):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13)  # float64, values O(1)
    # a constant image has empty band-pass levels and itself as the residual
    flat = laplacian_pyramid(np.full((1, 1, 16, 16), 0.3), 2)
    assert np.abs(flat[0]).max() < 1e-15 and np.allclose(flat[1], 0.3)


def test_default_levels_follow_progan():
    assert [default_levels(s) for s in (16, 64, 128, 512, 1024)] == [1, 3, 4, 6, 7]


def test_patch_descriptors_are_the_pyramid_windows_at_seeded_positions():
    img, cov = _renders(3)
    descs = patch_descriptors(img, "chair/3", covered=cov, levels=3, patches_per_level=20)
    ref = _pyramid_reference(img, 3)
    masks = [cov, None, None]
    masks[1] = cov.reshape(2, 32, 2, 32, 2).any(axis=(2, 4))
    masks[2] = masks[1].reshape(2, 16, 2, 16, 2).any(axis=(2, 4))
    assert [d.shape for d in descs] == [(40, 147)] * 3 and all(d.dtype == np.float32 for d in descs)
    for lev in range(3):
        for v in range(2):
            pos = patch_positions("chair/3", v, lev, masks[lev][v], 20)
            for j, (y, x) in enumerate(pos):
                assert masks[lev][v][y : y + PATCH, x : x + PATCH].any()  # never a background-only window
                want = ref[lev][v, :, y : y + PATCH, x : x + PATCH].reshape(-1)
                np.testing.assert_allclose(descs[lev][v * 20 + j], want, rtol=0, atol=1e-6)  # float32 storage


def test_window_candidates_are_the_windows_holding_a_covered_pixel():
    """Every 7 x 7 top-left corner whose window holds a covered pixel, in raster order (loops)."""
    from eval.swd import _window_candidates

    rng = np.random.default_rng(5)
    for shape, density in [((7, 7), 0.05), ((9, 12), 0.02), ((20, 17), 0.01), ((16, 16), 0.0), ((10, 8), 1.0)]:
        mask = rng.random(shape) < density
        h, w = shape
        want = [
            y * (w - PATCH + 1) + x
            for y in range(h - PATCH + 1)
            for x in range(w - PATCH + 1)
            if mask[y : y + PATCH, x : x + PATCH].any()
        ]
        assert _window_candidates(mask[None])[0].tolist() == want, shape
    masks = rng.random((3, 11, 13)) < 0.03  # a stack of views: each view's own windows
    assert [c.tolist() for c in _window_candidates(masks)] == [_window_candidates(m[None])[0].tolist() for m in masks]


def test_a_views_descriptors_do_not_depend_on_the_other_views_or_the_thread_count():
    """The views' pyramids run side by side in threads and their windows are gathered together:
    each view's descriptors are those it has alone (same bytes), with 1 or 2 threads."""
    import torch

    img, cov = _renders(7, views=3)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = patch_descriptors(img, "m", covered=cov, levels=3, patches_per_level=12)
        torch.set_num_threads(2)
        two = patch_descriptors(img, "m", covered=cov, levels=3, patches_per_level=12)
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(one, two):
        assert np.array_equal(a, b)
    # view 2 alone: its positions are seeded by view index, so pass it as view 2 of a stack
    # whose first two views are another render (same coverage)
    other, _ = _renders(8, views=3)
    mixed = np.concatenate([other[:2], img[2:]])
    for a, b in zip(one, patch_descriptors(mixed, "m", covered=cov, levels=3, patches_per_level=12)):
        assert np.array_equal(a[24:], b[24:]) and not np.array_equal(a[:24], b[:24])


def test_patch_positions_are_seeded_by_mesh_view_level():
    mask = np.ones((32, 32), bool)
    a = patch_positions("m", 0, 1, mask, 50)
    assert np.array_equal(a, patch_positions("m", 0, 1, mask, 50))
    assert not np.array_equal(a, patch_positions("m", 1, 1, mask, 50))
    assert not np.array_equal(a, patch_positions("n", 0, 1, mask, 50))
    assert a.min() >= 0 and a.max() <= 32 - PATCH


def test_default_coverage_is_the_non_background_pixels():
    img, cov = _renders(5)
    a = patch_descriptors(img, "m", covered=cov, levels=2, patches_per_level=16)
    b = patch_descriptors(img, "m", levels=2, patches_per_level=16)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)


def test_patch_descriptor_errors():
    img, cov = _renders(1)
    with pytest.raises(SWDInputError, match="must be .V, 3, H, W."):
        patch_descriptors(img[:, :2], "m")
    with pytest.raises(SWDInputError, match="cannot be halved"):
        patch_descriptors(img[..., :62, :62], "m", levels=3)
    with pytest.raises(SWDInputError, match="smaller than the 7 x 7"):
        patch_descriptors(img, "m", levels=5)
    with pytest.raises(SWDInputError, match="view 1: no covered pixel"):
        cov2 = cov.copy()
        cov2[1] = False
        patch_descriptors(img, "m", covered=cov2, levels=2)
    with pytest.raises(SWDInputError, match="NaN"):
        patch_descriptors(np.full_like(img, np.nan), "m")


# ----------------------------------------------------------------------------- distances


def test_wasserstein_1d_matches_scipy_for_any_sizes():
    rng = np.random.default_rng(1)
    for n, m in ((7, 7), (5, 12), (30, 18), (1, 4)):
        a, b = np.sort(rng.normal(size=(3, n)), axis=1), np.sort(rng.normal(0.5, 2, size=(3, m)), axis=1)
        want = [wasserstein_distance(a[j], b[j]) for j in range(3)]
        np.testing.assert_allclose(wasserstein_1d(a, b), want, rtol=1e-12, atol=1e-14)


def test_random_directions_are_unit_and_seeded():
    d = random_directions(147, 16, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=0), 1.0, rtol=1e-14)
    assert np.array_equal(d, random_directions(147, 16, 3)) and not np.array_equal(d, random_directions(147, 16, 4))


def test_swd_matches_a_direct_numpy_implementation():
    real, fake = _set([1, 2, 3]), _set([4, 5], blur=1.0)
    got = swd(real, fake, projections=24, seed=7)
    want = _swd_reference(real, fake, 24, 7)
    # the projections are float32 sums of 147 standardised terms (|x| ~ 1): each carries an
    # error of about sqrt(147) * 2^-24 ~ 1e-6 of its magnitude, so the mean of |differences| of
    # O(1) values moves by ~1e-6 of the distance at most; 1e-5 leaves a tenfold margin
    np.testing.assert_allclose(got.per_level, want, rtol=1e-5)
    assert got.mean == pytest.approx(want.mean(), rel=1e-5)
    assert (got.n_real, got.n_fake) == (3 * 2 * 64, 2 * 2 * 64)


def test_swd_properties():
    real = _set([1, 2, 3, 4])
    same = swd(real, real, projections=32)
    assert same.mean == 0.0 and all(v == 0.0 for v in same.per_level)
    other = swd(real, _set([5, 6, 7, 8]), projections=32)  # an independent draw of the same family
    blur = [swd(real, _set([1, 2, 3, 4], blur=b), projections=32) for b in (0.7, 1.5)]
    shift = [swd(real, _set([1, 2, 3, 4], render={"shift": (c, -c, 0.0)}), projections=32) for c in (0.1, 0.2)]
    assert 0 < blur[0].mean < blur[1].mean and 0 < shift[0].mean < shift[1].mean
    assert blur[1].per_level[0] > 3 * other.per_level[0]  # blur shows in the finest band
    assert shift[1].per_level[-1] > other.per_level[-1]  # a colour shift in the low-pass residual
    assert shift[1].per_level[0] < 0.2 * shift[1].per_level[-1]
    # determinism and independence of listing order
    a = swd(real, _set([5, 6]), projections=32, seed=3)
    b = swd(dict(reversed(list(real.items()))), dict(reversed(list(_set([5, 6]).items()))), projections=32, seed=3)
    assert a == b
    assert swd(real, _set([5, 6]), projections=32, seed=4) != a
    # a mesh's descriptors do not depend on which other meshes are evaluated
    assert all(np.array_equal(x, y) for x, y in zip(_set([5, 6])["mesh05"], _set([5])["mesh05"]))


def test_projector_merge_equals_a_fresh_computation():
    real, a = _set([1, 2]), _set([3, 4, 5])
    proj = SlicedProjector(real, 16, 0)
    pr, pa = proj.project(real), proj.project(a)
    got = proj.distance(proj.merged(pr, sorted(pr)), proj.merged(pa, sorted(pa)))
    assert got == swd(real, a, projections=16, seed=0)
    # a set's pooled projections (one sort) are its meshes' merged ones, value for value
    for x, y in zip(proj.pooled(a), proj.merged(pa, sorted(pa))):
        assert np.array_equal(x, y)
    assert proj.distance(proj.pooled(real), proj.pooled(a)) == got


def test_binned_swd_approaches_the_exact_swd():
    real, blur = _set([1, 2, 3, 4]), _set([1, 2, 3, 4], blur=1.0)
    exact = swd(real, blur, projections=32).mean
    errs = [abs(binned_swd(real, [blur], projections=32, bins=b)[0] - exact) / exact for b in (16, 64, 256)]
    assert errs[2] < errs[0] and errs[2] < 0.02
    assert binned_swd(real, [real], projections=32) == [0.0]


def test_sign_flip_swd():
    real = _set([1, 2, 3, 4])
    good, bad = _set([5, 6, 7, 8]), _set([5, 6, 7, 8], blur=1.5)
    good = {k: v for k, v in good.items()}
    t = sign_flip_swd(real, bad, good, n_perm=64, projections=16)
    assert t.exact and len(t.null) == 16
    assert t.null[0] == t.value and t.null[-1] == pytest.approx(-t.value, abs=1e-12)  # all swapped: negated
    assert t.value > 0 and t.p_worse() == pytest.approx(1 / 16)
    same = sign_flip_swd(real, good, good, n_perm=64, projections=16)
    assert same.value == 0.0 and np.all(same.null == 0.0)
    # the observed statistic is the binned SWD difference, from the same edges
    ba, bb = binned_swd(real, [bad, good], projections=16)
    assert t.value == pytest.approx(ba - bb, rel=1e-9)
    # the null by brute force: each pattern's sets built and measured afresh
    ids = sorted(good)
    for k in (1, 6, 11):
        flip = (k >> np.arange(len(ids))) & 1
        a = {i: (good if s else bad)[i] for i, s in zip(ids, flip)}
        b = {i: (bad if s else good)[i] for i, s in zip(ids, flip)}
        # edges: the pooled extremes of real, A and B, as in the test
        x, y = binned_swd(real, [a, b, bad, good], projections=16)[:2]
        assert t.null[k] == pytest.approx(x - y, rel=1e-9, abs=1e-12)
    with pytest.raises(SWDInputError, match="not paired"):
        sign_flip_swd(real, good, {k: v for k, v in list(good.items())[:3]})
    with pytest.raises(SWDInputError, match="at least 2 meshes"):
        one = dict(list(good.items())[:1])
        sign_flip_swd(real, one, one)


def _tied(real, other, keep):
    """A generated set on `real`'s meshes that shares every `keep`-th patch with `real` (the same
    descriptor, as where two renders agree) and takes the others from `other`'s meshes in turn."""
    out = {}
    for k, j in zip(sorted(real), sorted(other)):
        levels = []
        for r, o in zip(real[k], other[j]):
            x = o.copy()
            x[::keep] = r[::keep]
            levels.append(x)
        out[k] = levels
    return out


def test_exact_projections_are_a_function_of_each_descriptor_alone(monkeypatch):
    """Each descriptor's projections are the same bits in any batch, order, chunking and BLAS
    thread count, and identical descriptors project identically; against a float64 product
    they are within the bound the two integer grids and the final rounding give."""
    from threadpoolctl import threadpool_limits

    import eval.swd as swd_mod
    from eval.swd import _integer_directions, exact_projections

    rng = np.random.default_rng(3)
    z = (rng.standard_normal((700, 147)) * rng.uniform(0.01, 30, (700, 1))).astype(np.float32)
    z[1::5] = z[0]  # repeated descriptors
    z[7] = 0.0
    d = random_directions(147, 40, 1)
    w, scale = _integer_directions(d)
    full = exact_projections(z, w, scale)
    assert full.dtype == np.float32 and full.shape == (40, 700)
    perm = rng.permutation(len(z))
    assert np.array_equal(exact_projections(z[perm], w, scale), full[:, perm])
    for i in (0, 6, 7, 699):
        assert np.array_equal(exact_projections(z[i : i + 1], w, scale), full[:, i : i + 1])
    assert (full[:, 1::5] == full[:, :1]).all() and not full[:, 7].any()
    for threads in (1, 2):
        with threadpool_limits(threads):
            assert np.array_equal(exact_projections(z, w, scale), full)
    monkeypatch.setattr(swd_mod, "_ROWS_PER_PRODUCT", 7)
    assert np.array_equal(exact_projections(z, w, scale), full)
    # the error bound: entries of a row on the grid 2^(e - 24) (2^e <= 2 max|z|, rounding <= half
    # a step), directions on 2^(k - 28) (2^k <= 2 max L1), then one float32 rounding
    z64 = z.astype(np.float64)
    step_z = 2.0 ** (np.frexp(np.abs(z64).max(axis=1))[1] - 24)
    step_d = 2.0 ** (np.ceil(np.log2(np.abs(d).sum(axis=0).max())) - 27)
    want = d.T @ z64.T
    bound = 0.5 * step_z[None, :] * np.abs(d).sum(axis=0)[:, None] + 0.5 * step_d * np.abs(z64).sum(axis=1)[None, :]
    bound += 2.0**-24 * np.abs(want) + 1e-300
    assert (np.abs(full - want) <= bound).all()
    # within float32 precision of the projection's terms: the same accuracy as a float32 product
    assert np.abs(full - want).max() <= 2.0**-22 * (np.abs(d.T) @ np.abs(z64.T)).max()


def test_paired_delta_does_not_depend_on_patch_order_sharding_or_threads():
    """Generated sets that share many patches with the real set (exact ties with the CDF edges):
    the paired test's value and null are the same bits when each mesh's patches are reordered,
    the meshes are listed in another order, the sets are projected a mesh at a time (as ranks
    would hold them) or together, and with 1 or 2 BLAS threads; so is `binned_swd`."""
    from threadpoolctl import threadpool_limits

    from eval.swd import sign_flip_swd_projected

    real = _set([1, 2, 3, 4])
    a = _tied(real, _set([1, 2, 3, 4], blur=1.0), keep=2)
    b = _tied(real, _set([5, 6, 7, 8]), keep=3)
    t = sign_flip_swd(real, a, b, n_perm=64, projections=16)
    rng = np.random.default_rng(0)

    def reordered(s):
        out = {}
        for k in reversed(sorted(s)):
            order = rng.permutation(len(s[k][0]))
            out[k] = [x[order] for x in s[k]]
        return out

    same = [sign_flip_swd(real, reordered(a), reordered(b), n_perm=64, projections=16)]
    proj = SlicedProjector(real, 16, exact=True)
    one_at_a_time = [{k: proj.project({k: s[k]})[k] for k in s} for s in (a, b)]
    same.append(sign_flip_swd_projected(proj, *one_at_a_time, n_perm=64))
    for threads in (1, 2):
        with threadpool_limits(threads):
            same.append(sign_flip_swd(real, a, b, n_perm=64, projections=16))
    for u in same:
        assert u.value == t.value and np.array_equal(u.null, t.null) and u.exact == t.exact
    assert binned_swd(real, [reordered(a)], projections=16) == binned_swd(real, [a], projections=16)
    with pytest.raises(SWDInputError, match="exact=True"):
        sign_flip_swd_projected(SlicedProjector(real, 16), *one_at_a_time)


def test_binned_edges_are_the_nearest_rank_order_statistics():
    """10 real projections, 4 bins: the quantile edges are the order statistics at ranks
    round(linspace(0, 9, 5)) = 0, 2, 4, 7, 9 (numpy rounds 4.5 to even), between the pooled extremes."""
    from eval.swd import _binned_edges

    real = np.arange(10.0)[None] * 2.0
    other = np.array([[-3.0, 25.0]])
    assert _binned_edges(real, [other], 4).tolist() == [[-3.0, 0.0, 4.0, 8.0, 14.0, 18.0, 25.0]]
