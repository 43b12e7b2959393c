"""FID / KID math on synthetic float64 features: properties, independent references, torch-fidelity,
and the bootstrap over meshes."""

import numpy as np
import pytest
import scipy.linalg
import torch
from torch_fidelity.metric_fid import fid_features_to_statistics, fid_statistics_to_metric
from torch_fidelity.metric_kid import kid_features_to_metric

from eval.bootstrap import bootstrap_fid_kid, bootstrap_mean
from eval.metrics import (
    fid_from_features,
    fid_from_statistics,
    fid_statistics,
    fid_weighted,
    kid_from_features,
    kid_kernels,
    kid_weighted,
    mmd2_unbiased,
    polynomial_kernel,
    trace_sqrt_product,
)


def _features(n, d, seed, shift=0.0, scale=1.0):
    rng = np.random.default_rng(seed)
    mix = rng.normal(size=(d, d)) / np.sqrt(d)
    return (rng.normal(size=(n, d)) @ mix) * scale + shift


def _fid_sqrtm(f1, f2):
    """Reference: the TTUR / clean-fid formula with scipy's sqrtm, in float64."""
    mu1, mu2 = f1.mean(0), f2.mean(0)
    s1, s2 = np.cov(f1, rowvar=False), np.cov(f2, rowvar=False)
    covmean = scipy.linalg.sqrtm(s1 @ s2)
    covmean = np.real(covmean)
    return float(((mu1 - mu2) ** 2).sum() + np.trace(s1) + np.trace(s2) - 2 * np.trace(covmean))


def _mmd2_brute(x, y):
    """Unbiased MMD^2 by explicit loops over pairs (cubic kernel, gamma = 1 / d)."""
    d = x.shape[1]
    k = lambda a, b: (a @ b / d + 1.0) ** 3  # noqa: E731
    m, n = len(x), len(y)
    kxx = sum(k(x[i], x[j]) for i in range(m) for j in range(m) if i != j) / (m * (m - 1))
    kyy = sum(k(y[i], y[j]) for i in range(n) for j in range(n) if i != j) / (n * (n - 1))
    kxy = sum(k(x[i], y[j]) for i in range(m) for j in range(n)) / (m * n)
    return kxx + kyy - 2 * kxy


# --------------------------------------------------------------------------- FID


def test_fid_of_a_set_with_itself_is_zero():
    f = _features(300, 32, 0)
    assert abs(fid_from_features(f, f)) < 1e-9 * np.trace(np.cov(f, rowvar=False))
    g = _features(20, 64, 1)  # low-rank path (n < d)
    assert abs(fid_from_features(g, g)) < 1e-9 * np.trace(np.cov(g, rowvar=False))


@pytest.mark.parametrize("n1,n2,d", [(400, 300, 32), (40, 30, 64), (200, 50, 48)])
def test_fid_equals_scipy_sqrtm_reference(n1, n2, d):
    f1, f2 = _features(n1, d, 2), _features(n2, d, 3, shift=0.3, scale=1.4)
    ref = _fid_sqrtm(f1, f2)
    assert fid_from_features(f1, f2) == pytest.approx(ref, rel=1e-7)
    st1, st2 = fid_statistics(f1), fid_statistics(f2)
    assert fid_from_statistics(st1.mu, st1.sigma, st2.mu, st2.sigma) == pytest.approx(ref, rel=1e-7)


def test_fid_agrees_with_torch_fidelity():
    f1, f2 = _features(250, 32, 4), _features(200, 32, 5, shift=0.2)
    s1 = fid_features_to_statistics(torch.from_numpy(f1))
    s2 = fid_features_to_statistics(torch.from_numpy(f2))
    theirs = fid_statistics_to_metric(s1, s2, verbose=False)["frechet_inception_distance"]
    assert fid_from_features(f1, f2) == pytest.approx(theirs, rel=1e-9)


def test_fid_golden_gaussian_values():
    # diagonal covariances: tr sqrt(S1 S2) = sum sqrt(a_i b_i)
    a, b = np.array([1.0, 4.0, 9.0]), np.array([4.0, 1.0, 1.0])
    assert trace_sqrt_product(np.diag(a), np.diag(b)) == pytest.approx(2.0 + 2.0 + 3.0, rel=1e-12)
    fid = fid_from_statistics(np.zeros(3), np.diag(a), np.ones(3), np.diag(b))
    assert fid == pytest.approx(3.0 + 14.0 + 6.0 - 2 * 7.0, rel=1e-12)


def test_fid_mean_shift_adds_squared_norm_and_is_order_free():
    f1, f2 = _features(100, 16, 6), _features(120, 16, 7)
    c = np.linspace(-1, 1, 16)
    base = fid_from_features(f1, f2)
    dmu = f1.mean(0) - f2.mean(0)
    assert fid_from_features(f1, f2 + c) - base == pytest.approx((dmu - c) @ (dmu - c) - dmu @ dmu, rel=1e-8)
    assert fid_from_features(f1 - f1.mean(0), f2 - f2.mean(0) + c) == pytest.approx(
        fid_from_features(f1 - f1.mean(0), f2 - f2.mean(0)) + c @ c, rel=1e-9
    )
    perm = np.random.default_rng(0).permutation(len(f2))
    assert fid_from_features(f1, f2[perm]) == pytest.approx(base, rel=1e-12)
    assert fid_from_features(torch.from_numpy(f1).float(), f2) == pytest.approx(
        fid_from_features(f1.astype(np.float32), f2), rel=1e-12
    )


@pytest.mark.parametrize("n,d", [(30, 64), (120, 16)])
def test_weighted_fid_equals_fid_of_repeated_rows(n, d):
    f1, f2 = _features(n, d, 8), _features(n + 5, d, 9, shift=0.1)
    rng = np.random.default_rng(1)
    w1, w2 = rng.integers(0, 3, n), rng.integers(0, 3, n + 5)
    ref = fid_from_features(np.repeat(f1, w1, axis=0), np.repeat(f2, w2, axis=0))
    assert fid_weighted(f1, w1, f2, w2) == pytest.approx(ref, rel=1e-8)


@pytest.mark.parametrize("n,d", [(30, 2048), (40, 64), (120, 16)])
def test_gram_fid_equals_the_fid_of_the_repeated_rows(n, d):
    """`GramFID` (inner products, centred once) against the direct FID of the repeated rows.
    Both are float64 sums of n * d products of features of size ~1; the direct path's
    eigendecomposition (d < n) adds sqrt(eps)-level error on tiny eigenvalues, so 1e-8
    relative holds for either order of error, and the zero-weight rows must drop out."""
    from eval.metrics import GramFID

    f1, f2 = _features(n, d, 8), _features(n + 5, d, 9, shift=0.1)
    rng = np.random.default_rng(2)
    gram = GramFID(f1, f2)
    for _ in range(3):
        w = rng.integers(0, 3, n + 5)
        ref = fid_from_features(f1, np.repeat(f2, w, axis=0))
        assert gram.fid(w) == pytest.approx(ref, rel=1e-8)
    with pytest.raises(ValueError, match="at least 2"):
        gram.fid(np.eye(n + 5)[0])


def test_fid_rejects_bad_input():
    with pytest.raises(ValueError, match="feature dimensions differ"):
        fid_from_features(np.zeros((5, 3)), np.zeros((5, 4)))
    with pytest.raises(ValueError, match="at least 2"):
        fid_from_features(np.zeros((1, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="NaN"):
        fid_from_features(np.full((5, 3), np.nan), np.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"\(N, D\)"):
        fid_from_features(np.zeros(5), np.zeros((5, 3)))


# --------------------------------------------------------------------------- KID


def test_kid_with_full_subsets_is_the_closed_form_unbiased_mmd():
    # n1 = n2 = 9 <= subset_size: every subset is a permutation of the whole set
    f1, f2 = _features(9, 6, 10), _features(9, 6, 11, shift=0.5)
    closed = _mmd2_brute(f1, f2)
    for seed in (0, 1, 7):
        k = kid_from_features(f1, f2, subsets=5, subset_size=1000, seed=seed)
        assert k.subset_size == 9
        assert k.mean == pytest.approx(closed, rel=1e-10)
        assert k.std == pytest.approx(0.0, abs=1e-12)
    assert mmd2_unbiased(*kid_kernels(f1, f2)) == pytest.approx(closed, rel=1e-12)


def test_kid_equals_an_independent_subset_loop():
    f1, f2 = _features(40, 8, 12), _features(35, 8, 13, shift=0.2)
    m, subsets, seed = 10, 7, 3
    rng = np.random.RandomState(seed)
    vals = []
    for _ in range(subsets):
        a = f1[rng.choice(40, m, replace=False)]
        b = f2[rng.choice(35, m, replace=False)]
        vals.append(_mmd2_brute(a, b))
    k = kid_from_features(f1, f2, subsets=subsets, subset_size=m, seed=seed)
    assert k.mean == pytest.approx(np.mean(vals), rel=1e-10)
    assert k.std == pytest.approx(np.std(vals), rel=1e-8)
    assert (k.subsets, k.subset_size, k.seed) == (subsets, m, seed)


def test_kid_agrees_with_torch_fidelity_for_the_same_seed():
    f1, f2 = _features(60, 16, 14), _features(50, 16, 15, shift=0.1)
    theirs = kid_features_to_metric(
        torch.from_numpy(f1),
        torch.from_numpy(f2),
        kid_subsets=20,
        kid_subset_size=25,
        rng_seed=5,
        verbose=False,
        kid_kernel="poly",
        kid_kernel_poly_degree=3,
        kid_kernel_poly_gamma=None,
        kid_kernel_poly_coef0=1,
    )
    ours = kid_from_features(f1, f2, subsets=20, subset_size=25, seed=5)
    assert ours.mean == pytest.approx(theirs["kernel_inception_distance_mean"], rel=1e-10)
    assert ours.std == pytest.approx(theirs["kernel_inception_distance_std"], rel=1e-8)


def test_kid_is_never_clamped():
    f = _features(20, 8, 16)
    # identical sets: the cross term keeps k(x, x), the within terms drop it, so MMD^2 < 0
    assert kid_from_features(f, f, subsets=3).mean < 0


def test_polynomial_kernel_golden_value():
    x, y = np.array([[1.0, 2.0]]), np.array([[3.0, -1.0]])
    assert polynomial_kernel(x, y)[0, 0] == pytest.approx((1.0 / 2.0 + 1.0) ** 3)


def test_kid_rejects_bad_input():
    with pytest.raises(ValueError, match="at least 2"):
        kid_from_features(np.zeros((1, 4)), np.zeros((5, 4)))
    with pytest.raises(ValueError, match="feature dimensions differ"):
        kid_from_features(np.zeros((5, 4)), np.zeros((5, 3)))


# --------------------------------------------------------------------------- bootstrap


def test_weighted_kid_equals_unbiased_mmd_of_repeated_rows():
    f1, f2 = _features(10, 5, 17), _features(8, 5, 18)
    w1, w2 = np.array([1, 0, 2, 1, 3, 0, 1, 1, 2, 1]), np.array([2, 1, 0, 1, 1, 3, 1, 0])
    k11, k22, k12 = kid_kernels(f1, f2)
    ref = mmd2_unbiased(*kid_kernels(np.repeat(f1, w1, 0), np.repeat(f2, w2, 0)))
    assert kid_weighted(k11, w1, k22, w2, k12) == pytest.approx(ref, rel=1e-10)


def _paired_sets(meshes=12, views=4, d=16):
    real = _features(meshes * views, d, 19)
    fake = _features(meshes * views, d, 20, shift=0.2)
    groups = np.repeat([f"m{i:02d}" for i in range(meshes)], views)
    return real, fake, groups


def test_bootstrap_is_seeded_and_brackets_the_estimate():
    real, fake, groups = _paired_sets()
    fid_iv, kid_iv = bootstrap_fid_kid(real, groups, fake, groups, n_boot=50, seed=3)
    again = bootstrap_fid_kid(real, groups, fake, groups, n_boot=50, seed=3)
    other = bootstrap_fid_kid(real, groups, fake, groups, n_boot=50, seed=4)
    assert (fid_iv, kid_iv) == again
    assert fid_iv != other[0]
    assert fid_iv.low < fid_iv.high and kid_iv.low < kid_iv.high
    assert fid_iv.low <= fid_from_features(real, fake) <= fid_iv.high
    assert (fid_iv.n_boot, fid_iv.level, fid_iv.seed) == (50, 0.95, 3)


def test_bootstrap_resamples_meshes_with_their_views_and_ignores_row_order():
    real, fake, groups = _paired_sets()
    a = bootstrap_fid_kid(real, groups, fake, groups, n_boot=20, seed=0)
    perm = np.random.default_rng(5).permutation(len(real))
    b = bootstrap_fid_kid(real[perm], groups[perm], fake[perm], groups[perm], n_boot=20, seed=0)
    assert a[0].low == pytest.approx(b[0].low, rel=1e-9) and a[1].high == pytest.approx(b[1].high, rel=1e-9)


def test_percentile_replicate_is_the_metric_of_the_resampled_meshes():
    real, fake, groups = _paired_sets(meshes=5, views=2, d=8)
    iv, _ = bootstrap_fid_kid(real, groups, fake, groups, n_boot=1, seed=11, method="percentile")
    ids = np.unique(groups)
    pick = ids[np.random.default_rng(11).integers(0, len(ids), len(ids))]
    rows = np.concatenate([np.flatnonzero(groups == g) for g in pick])
    assert iv.mean == pytest.approx(fid_from_features(real[rows], fake[rows]), rel=1e-8)


def test_bootstrap_resamples_jointly_only_sets_of_the_same_groups(monkeypatch):
    """Real and generated sets are resampled with one draw only when they hold the same group ids;
    two sets with as many groups but other ids are drawn independently. Seen through the weights
    each replicate's FID is computed with (whatever interval is made of the replicates)."""
    from eval import bootstrap

    calls = []
    fid_weighted = bootstrap.fid_weighted

    def spy(fr, wr, ff, wf):
        calls.append((np.asarray(wr).copy(), np.asarray(wf).copy()))
        return fid_weighted(fr, wr, ff, wf)

    monkeypatch.setattr(bootstrap, "fid_weighted", spy)
    real, fake, groups = _paired_sets(meshes=5, views=2, d=6)
    renamed = np.char.replace(groups.astype(str), "m", "n")  # 5 groups, other ids, same row layout
    for fake_groups, joint in ((groups, True), (renamed, False)):
        calls.clear()
        bootstrap_fid_kid(real, groups, fake, fake_groups, n_boot=40, seed=2)
        # rows are laid out alike in both sets: equal weights mean the i-th group of each drawn as often
        same = [np.array_equal(wr, wf) for wr, wf in calls]
        assert len(calls) >= 40
        if joint:
            assert all(same)
        else:
            assert sum(same) < len(same) / 2, f"{sum(same)} of {len(same)} replicates drew both sets alike"


def test_half_sample_interval_is_the_scaled_spread_of_half_sets_around_the_estimate():
    real, fake, groups = _paired_sets(meshes=7, views=2, d=8)
    fid_iv, kid_iv = bootstrap_fid_kid(real, groups, fake, groups, n_boot=30, seed=2)
    ids, rng = np.unique(groups), np.random.default_rng(2)
    reps = []
    for _ in range(30):
        pick = ids[rng.permutation(len(ids))[:3]]  # floor(7 / 2) meshes, no repeats
        rows = np.isin(groups, pick)
        reps.append(fid_from_features(real[rows], fake[rows]))
    reps, est = np.array(reps), fid_from_features(real, fake)
    z = est + np.sqrt(3 / 4) * (reps - reps.mean())  # delete-d jackknife factor, d = 4
    # the same FIDs through the weighted low-rank path and the direct one (~1e-12 relative)
    assert (fid_iv.low, fid_iv.high) == pytest.approx(tuple(np.percentile(z, [2.5, 97.5])), rel=1e-9)
    assert fid_iv.mean == est and fid_iv.std == pytest.approx(z.std(ddof=1), rel=1e-9)
    assert kid_iv.low <= kid_from_features(real, fake, subset_size=1000).mean <= kid_iv.high


def test_half_sample_interval_holds_its_estimate_where_the_percentile_bootstrap_does_not():
    # two draws of one distribution at N << D: FID on resamples with repeated rows sits far
    # above the estimate, so the percentile interval excludes it; the half-sample one is
    # centred on it
    real, fake = _features(48, 64, 30), _features(48, 64, 31)
    groups = np.repeat([f"m{i:02d}" for i in range(12)], 4)
    est = fid_from_features(real, fake)
    pct, _ = bootstrap_fid_kid(real, groups, fake, groups, n_boot=100, seed=0, method="percentile")
    half, _ = bootstrap_fid_kid(real, groups, fake, groups, n_boot=100, seed=0)
    assert pct.low > est
    assert half.low < est < half.high and half.mean == est


def test_half_sample_needs_two_rows_per_half():
    real, fake, groups = _paired_sets(meshes=3, views=1, d=8)
    assert bootstrap_fid_kid(real, groups, fake, groups, n_boot=5) is None  # a half is 1 mesh of 1 view
    assert bootstrap_fid_kid(real, groups, fake, groups, n_boot=5, method="percentile") is not None
    with pytest.raises(ValueError, match="unknown interval method 'bca'"):
        bootstrap_fid_kid(real, groups, fake, groups, n_boot=5, method="bca")


def test_bootstrap_off_and_errors():
    real, fake, groups = _paired_sets()
    assert bootstrap_fid_kid(real, groups, fake, groups, n_boot=0) is None
    with pytest.raises(ValueError, match="at least 2 groups"):
        bootstrap_fid_kid(real, np.zeros(len(real)), fake, groups, n_boot=5)
    with pytest.raises(ValueError, match="one group label per feature row"):
        bootstrap_fid_kid(real, groups[:-1], fake, groups, n_boot=5)
    assert bootstrap_mean(np.array([1.0]), 10) is None
    iv = bootstrap_mean(np.array([0.1, 0.2, 0.3, 0.4]), 100, seed=1)
    assert 0.1 <= iv.low <= 0.25 <= iv.high <= 0.4


def test_negative_kid_is_explained_where_it_is_printed():
    """The unbiased MMD^2 of a set against itself is below 0 (the diagonal k(x, x) terms are in
    the cross term only): the summary says why and how to read it; a positive KID has no note."""
    from eval.feature_sets import NEGATIVE_KID_NOTE, FeatureSet, compute_metrics
    from eval.protocol import get_protocol

    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 16)).astype(np.float32)

    def fs(a, tag):
        return FeatureSet(
            a,
            np.asarray([f"{tag}{i}" for i in range(len(a))]),
            np.zeros(len(a), np.int64),
            np.zeros(len(a), np.int64),
        )

    same = compute_metrics(fs(x, "r"), fs(x, "f"), get_protocol(), bootstrap=0)
    assert same.kid.mean < 0 and f"note: {NEGATIVE_KID_NOTE}" in same.summary()
    far = compute_metrics(fs(x, "r"), fs(x + 3.0, "f"), get_protocol(), bootstrap=0)
    assert far.kid.mean > 0 and NEGATIVE_KID_NOTE not in far.summary()
    assert same.weights_sha1 == get_protocol().weights_sha1  # the default: the protocol's checksum


def test_unpaired_half_samples_draw_each_set_over_its_own_groups():
    """6 real meshes, 4 generated ones (other ids): each replicate keeps half of each set's own
    meshes, drawn one set after the other, against an explicit loop with scipy's FID."""
    from eval.bootstrap import bootstrap_fid_kid, half_sample, half_sample_interval, half_sample_scale

    rng = np.random.default_rng(3)
    d = 4
    rg, fg = np.repeat([f"r{i}" for i in range(6)], 3), np.repeat([f"f{i}" for i in range(4)], 4)
    real, fake = rng.normal(size=(len(rg), d)), rng.normal(size=(len(fg), d)) + 0.4
    n_boot, seed, level = 30, 5, 0.9
    fid_i, _ = bootstrap_fid_kid(real, rg, fake, fg, n_boot=n_boot, seed=seed, level=level)

    ids_r, ids_f = np.unique(rg), np.unique(fg)
    draw = np.random.default_rng(seed)
    reps = []
    for _ in range(n_boot):
        keep_r = ids_r[half_sample(draw, len(ids_r)) == 1]
        keep_f = ids_f[half_sample(draw, len(ids_f)) == 1]
        reps.append(_fid_sqrtm(real[np.isin(rg, keep_r)], fake[np.isin(fg, keep_f)]))
    scale = float(np.sqrt(0.5 * (half_sample_scale(6) ** 2 + half_sample_scale(4) ** 2)))
    ref = half_sample_interval(_fid_sqrtm(real, fake), np.array(reps), scale, level, seed)
    assert (fid_i.low, fid_i.high) == pytest.approx((ref.low, ref.high), rel=1e-6)
