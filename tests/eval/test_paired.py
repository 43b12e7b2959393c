"""Paired bootstrap of A - B (FID, KID, mean per-mesh scores) against an explicit resample loop."""

import numpy as np
import pytest

from eval.bootstrap import paired_delta_fid_kid, paired_delta_mean
from tests.eval.test_metrics import _fid_sqrtm, _mmd2_brute  # the independent references (scipy sqrtm, pair loops)


def _paired_sets(meshes=7, views=3, samples=2, d=5, seed=0):
    """Real rows (views per mesh) and two methods' rows (samples x views per mesh), shuffled."""
    rng = np.random.default_rng(seed)
    ids = np.array([f"m{i:02d}" for i in range(meshes)])
    centre = rng.normal(size=(meshes, d))  # a per-mesh effect shared by all sets: the pairing
    real_g = np.repeat(ids, views)
    fake_g = np.repeat(ids, views * samples)
    real = centre[np.searchsorted(ids, real_g)] + rng.normal(size=(len(real_g), d))
    a = centre[np.searchsorted(ids, fake_g)] + rng.normal(size=(len(fake_g), d)) + 0.3
    b = centre[np.searchsorted(ids, fake_g)] * 0.8 + rng.normal(size=(len(fake_g), d)) + 0.6
    pr, pf = rng.permutation(len(real_g)), rng.permutation(len(fake_g))
    pb = rng.permutation(len(fake_g))
    return real[pr], real_g[pr], a[pf], fake_g[pf], b[pb], fake_g[pb]


def test_paired_delta_matches_an_explicit_resample_loop():
    real, rg, a, ag, b, bg = _paired_sets()
    n_boot, seed = 25, 4
    fid_d, kid_d = paired_delta_fid_kid(real, rg, a, ag, b, bg, n_boot=n_boot, seed=seed, level=0.9)

    ids = np.unique(rg)
    rows = lambda g, picked: np.concatenate([np.flatnonzero(g == ids[m]) for m in picked])  # noqa: E731
    rng = np.random.default_rng(seed)
    ref_fid, ref_kid = [], []
    for _ in range(n_boot):
        picked = rng.integers(0, len(ids), len(ids))  # the same meshes for real, A and B
        r, x, y = real[rows(rg, picked)], a[rows(ag, picked)], b[rows(bg, picked)]
        ref_fid.append(_fid_sqrtm(r, x) - _fid_sqrtm(r, y))
        ref_kid.append(_mmd2_brute(r, x) - _mmd2_brute(r, y))
    for got, ref in ((fid_d, ref_fid), (kid_d, ref_kid)):
        ref = np.array(ref)
        lo, hi = np.percentile(ref, [5, 95])
        assert got.interval.low == pytest.approx(lo, rel=1e-7, abs=1e-9)
        assert got.interval.high == pytest.approx(hi, rel=1e-7, abs=1e-9)
        assert got.interval.mean == pytest.approx(ref.mean(), rel=1e-7, abs=1e-9)
        assert got.lower == pytest.approx(np.percentile(ref, 10), rel=1e-7, abs=1e-9)
        assert got.upper == pytest.approx(np.percentile(ref, 90), rel=1e-7, abs=1e-9)
        assert got.interval.n_boot == n_boot and got.interval.seed == seed
    assert fid_d.value == pytest.approx(_fid_sqrtm(real, a) - _fid_sqrtm(real, b), rel=1e-8)
    assert kid_d.value == pytest.approx(_mmd2_brute(real, a) - _mmd2_brute(real, b), rel=1e-8)


def test_paired_delta_of_a_method_with_itself_is_exactly_zero_and_order_free():
    real, rg, a, ag, b, bg = _paired_sets(seed=1)
    fid_d, kid_d = paired_delta_fid_kid(real, rg, a, ag, a, ag, n_boot=20, seed=0)
    for d in (fid_d, kid_d):
        assert d.value == 0.0 and d.lower == 0.0 and d.upper == 0.0 and d.interval.std == 0.0
    one = paired_delta_fid_kid(real, rg, a, ag, b, bg, n_boot=20, seed=3)
    p = np.random.default_rng(9).permutation(len(a))
    other = paired_delta_fid_kid(real[::-1], rg[::-1], a[p], ag[p], b, bg, n_boot=20, seed=3)
    for x, y in zip(one, other):
        assert x.value == pytest.approx(y.value, rel=1e-9)
        assert x.upper == pytest.approx(y.upper, rel=1e-9) and x.lower == pytest.approx(y.lower, rel=1e-9)
    swapped = paired_delta_fid_kid(real, rg, b, bg, a, ag, n_boot=20, seed=3)
    assert swapped[0].value == pytest.approx(-one[0].value) and swapped[0].upper == pytest.approx(-one[0].lower)


def test_pairing_narrows_the_interval():
    """A shared per-mesh effect cancels in A - B: the paired interval is narrower than the
    difference of the two methods' own bootstrap spreads would suggest."""
    from eval.bootstrap import bootstrap_fid_kid

    real, rg, a, ag, b, bg = _paired_sets(meshes=12, seed=2)
    fid_d, _ = paired_delta_fid_kid(real, rg, a, ag, b, bg, n_boot=200, seed=0)
    fa, _ = bootstrap_fid_kid(real, rg, a, ag, n_boot=200, seed=0)
    fb, _ = bootstrap_fid_kid(real, rg, b, bg, n_boot=200, seed=0)
    assert fid_d.interval.std < np.hypot(fa.std, fb.std)


def test_paired_mean_delta_matches_a_loop_and_uses_the_same_meshes():
    rng = np.random.default_rng(0)
    ids = [f"s{i}" for i in range(9)]
    va = {i: float(rng.uniform()) for i in ids}
    vb = {i: float(rng.uniform()) for i in reversed(ids)}
    d = paired_delta_mean(va, vb, n_boot=40, seed=5)
    r = np.random.default_rng(5)
    ref = []
    for _ in range(40):
        picked = r.integers(0, len(ids), len(ids))
        ref.append(np.mean([va[sorted(ids)[m]] for m in picked]) - np.mean([vb[sorted(ids)[m]] for m in picked]))
    assert d.value == pytest.approx(np.mean(list(va.values())) - np.mean(list(vb.values())))
    assert d.interval.low == pytest.approx(np.percentile(ref, 2.5)) and d.upper == pytest.approx(np.percentile(ref, 95))


def test_paired_bootstrap_refuses_unpaired_sets():
    real, rg, a, ag, b, bg = _paired_sets(seed=3)
    with pytest.raises(ValueError, match="rows of B are not paired with the real set: meshes not in the real set: zz"):
        paired_delta_fid_kid(real, rg, a, ag, b, np.where(bg == "m00", "zz", bg), n_boot=5)
    with pytest.raises(ValueError, match="rows of A are not paired.*real meshes missing: m03"):
        keep = ag != "m03"
        paired_delta_fid_kid(real, rg, a[keep], ag[keep], b, bg, n_boot=5)
    with pytest.raises(ValueError, match="at least 2 meshes"):
        one = rg == "m00"
        paired_delta_fid_kid(real[one], rg[one], a[ag == "m00"], ag[ag == "m00"], b[bg == "m00"], bg[bg == "m00"])
    with pytest.raises(ValueError, match="n_boot >= 1"):
        paired_delta_fid_kid(real, rg, a, ag, b, bg, n_boot=0)
    with pytest.raises(ValueError, match=r"not paired: 1 mesh\(es\) in only one set \(e.g. x\)"):
        paired_delta_mean({"x": 1.0, "y": 2.0}, {"y": 1.0}, n_boot=5)


# --------------------------------------------------------------------------- sign-flip permutation test


def _brute_sign_flip(real, fa, fb, ga, gb, ids):
    """Every swap pattern by hand: rows physically exchanged, FID recomputed from scratch."""
    import itertools

    from eval.metrics import fid_from_features

    out = []
    for flip in itertools.product((0, 1), repeat=len(ids)):
        sw = dict(zip(ids, flip))
        a = np.concatenate([fb[gb == i] if sw[i] else fa[ga == i] for i in ids])
        b = np.concatenate([fa[ga == i] if sw[i] else fb[gb == i] for i in ids])
        out.append(fid_from_features(real, a) - fid_from_features(real, b))
    return np.array(out)


def test_sign_flip_matches_brute_force_and_is_exact():
    from eval.bootstrap import sign_flip_fid_kid

    rng = np.random.default_rng(5)
    ids = [f"m{i}" for i in range(4)]
    g = np.repeat(ids, 3)
    real, fa, fb = rng.normal(size=(12, 6)), rng.normal(size=(12, 6)) + 0.3, rng.normal(size=(12, 6))
    fid, kid = sign_flip_fid_kid(real, g, fa, g, fb, g, n_perm=64)
    assert fid.exact and len(fid.null) == 16
    np.testing.assert_allclose(
        np.sort(fid.null), np.sort(_brute_sign_flip(real, fa, fb, g, g, ids)), rtol=1e-9, atol=1e-9
    )
    assert fid.null[0] == pytest.approx(fid.value, abs=1e-12)  # the identity pattern
    # swapping every mesh negates Delta, so the null is symmetric about 0
    np.testing.assert_allclose(np.sort(fid.null), np.sort(-fid.null), atol=1e-9)
    # identical sets: every pattern gives 0, p = 1 at margin 0; an unreachable margin gives p = 1, a negative one 0
    same, _ = sign_flip_fid_kid(real, g, fa, g, fa, g, n_perm=64)
    assert np.all(np.abs(same.null) < 1e-9) and same.p_worse(0.0) == 1.0
    assert fid.p_worse(0.0) >= 1 / 16 and fid.p_worse(1e9) == 1.0 and fid.p_worse(-1e9) == 0.0
    # random patterns when 2^M > n_perm: (1 + hits) / (1 + n), seeded
    r1, _ = sign_flip_fid_kid(real, g, fa, g, fb, g, n_perm=8, seed=3)
    r2, _ = sign_flip_fid_kid(real, g, fa, g, fb, g, n_perm=8, seed=3)
    assert not r1.exact and np.array_equal(r1.null, r2.null) and r1.p_worse(-1e9) == pytest.approx(1 / 9)
    with pytest.raises(ValueError, match="n_perm >= 1"):
        sign_flip_fid_kid(real, g, fa, g, fb, g, n_perm=0)


def test_sign_flip_p_better_and_two_sided_count_the_brute_force_null():
    from eval.bootstrap import sign_flip_fid_kid

    rng = np.random.default_rng(11)
    ids = [f"m{i}" for i in range(5)]
    g = np.repeat(ids, 2)
    real = rng.normal(size=(10, 4))
    good, bad = real + 0.05 * rng.normal(size=(10, 4)), rng.normal(size=(10, 4)) + 1.5
    fid, _ = sign_flip_fid_kid(real, g, good, g, bad, g, n_perm=32)
    brute = _brute_sign_flip(real, good, bad, g, g, ids)
    assert fid.value < 0
    assert fid.p_better() == pytest.approx(np.mean(brute <= fid.value + 1e-9))
    assert fid.p_two_sided() == pytest.approx(np.mean(np.abs(brute) >= abs(fid.value) - 1e-9))
    # a clear separation reaches the smallest p the 2^5 patterns allow: one-sided 1/32, two-sided 2/32
    assert fid.p_better() == pytest.approx(1 / 32) and fid.p_two_sided() == pytest.approx(2 / 32)
    rev, _ = sign_flip_fid_kid(real, g, bad, g, good, g, n_perm=32)  # B better than A: p(A better) = 1
    assert rev.p_better() == 1.0 and rev.p_two_sided() == fid.p_two_sided()
    same, _ = sign_flip_fid_kid(real, g, good, g, good, g, n_perm=32)
    assert same.p_better() == 1.0 and same.p_two_sided() == 1.0


def test_sign_flip_mean_matches_brute_force():
    import itertools

    from eval.bootstrap import sign_flip_mean

    rng = np.random.default_rng(2)
    ids = [f"m{i}" for i in range(6)]
    a = {i: float(v) for i, v in zip(ids, rng.normal(0.3, 0.1, 6))}
    b = {i: float(v) for i, v in zip(ids, rng.normal(0.0, 0.1, 6))}
    t = sign_flip_mean(a, b, n_perm=64)
    d = np.array([a[i] - b[i] for i in sorted(ids)])
    brute = np.array([np.mean(np.array(s) * d) for s in itertools.product((1, -1), repeat=6)])
    assert t.exact and t.value == pytest.approx(d.mean())
    np.testing.assert_allclose(np.sort(t.null), np.sort(brute), atol=1e-15)
    assert t.p_two_sided() == pytest.approx(np.mean(np.abs(brute) >= abs(d.mean()) - 1e-12))
    r = sign_flip_mean(a, b, n_perm=10, seed=1)
    assert not r.exact and len(r.null) == 10 and np.array_equal(r.null, sign_flip_mean(a, b, n_perm=10, seed=1).null)
    with pytest.raises(ValueError, match="not paired"):
        sign_flip_mean(a, {"x": 0.0}, n_perm=8)
