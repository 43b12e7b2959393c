"""eval.prdc: precision / recall against torch-fidelity, density / coverage against a brute-force reference."""

import math

import numpy as np
import pytest
import torch
from torch_fidelity.metric_prc import (
    calculate_precision_recall_full,
    prc_features_to_metric,
)

from eval.prdc import PRDCInputError, PRDCTable, prdc, sign_flip_prdc


def _feats(seed, n, d=16, shift=0.0, scale=1.0):
    return np.random.default_rng(seed).normal(shift, scale, (n, d))


def _density_coverage_reference(real, fake, k):
    """Naeem et al. 2020 by brute force: explicit differences, k-th nearest other real sample."""
    d_rr = np.sqrt(((real[:, None, :] - real[None, :, :]) ** 2).sum(-1))
    d_rf = np.sqrt(((real[:, None, :] - fake[None, :, :]) ** 2).sum(-1))
    radius = np.array([np.sort(np.delete(row, i))[k - 1] for i, row in enumerate(d_rr)])
    inside = d_rf < radius[:, None]
    return inside.sum() / (k * len(fake)), inside.any(axis=1).mean()


def test_precision_recall_equal_torch_fidelity():
    real, fake = _feats(0, 40), _feats(1, 30, shift=0.4, scale=0.7)
    got = prdc(real, fake)
    p, r = calculate_precision_recall_full(torch.from_numpy(fake), torch.from_numpy(real), 3)
    tf = prc_features_to_metric(
        torch.from_numpy(fake),
        torch.from_numpy(real),
        prc_neighborhood=3,
        prc_batch_size=10000,
        save_cpu_ram=False,
        verbose=False,
    )
    # the same float64 distance comparisons give the same counts; torch-fidelity averages the
    # 0/1 hits in float32 (relative error <= 2^-24), we in float64
    for ours, theirs, n in ((got.precision, p, 30), (got.recall, r, 40)):
        assert round(ours * n) == round(theirs * n) and ours == pytest.approx(theirs, rel=1e-7)
    assert (tf["precision"], tf["recall"]) == (p, r)
    assert 0 < got.precision < 1 and 0 < got.recall < 1
    # a subset of the generated rows, as a permutation test selects them
    rows = np.arange(0, 30, 2)
    sub = PRDCTable(real, fake).of(rows)
    want = calculate_precision_recall_full(torch.from_numpy(fake[rows]), torch.from_numpy(real), 3)
    assert (sub.precision, sub.recall) == pytest.approx(want, rel=1e-7)


def test_precision_recall_on_inception_sized_features():
    real, fake = _feats(2, 12, d=2048), _feats(3, 9, d=2048, shift=0.05)
    got = prdc(real, fake)
    want = calculate_precision_recall_full(torch.from_numpy(fake), torch.from_numpy(real), 3)
    assert (got.precision, got.recall) == pytest.approx(want, rel=1e-7)  # float32 mean of 0/1 hits


def test_density_coverage_match_brute_force():
    real, fake = _feats(4, 50), _feats(5, 35, shift=0.3)
    got = prdc(real, fake)
    dens, cov = _density_coverage_reference(real, fake, 5)
    # float64 distances by two computations (cdist vs explicit differences, ~1e-15 relative):
    # no sample lies that close to a ball's boundary here, so the counts are equal
    assert got.density == pytest.approx(dens, abs=1e-12) and got.coverage == pytest.approx(cov, abs=1e-12)
    assert 0 < got.density and 0 < got.coverage < 1
    assert (got.n_real, got.n_fake, got.k_prc, got.k_dc) == (50, 35, 3, 5)


def test_identical_sets_and_failure_modes():
    x = _feats(6, 30)
    same = prdc(x, x.copy())
    # each real ball (radius: 5th nearest other) holds itself and its 4 nearer neighbours
    assert (same.precision, same.recall, same.coverage, same.density) == (1.0, 1.0, 1.0, 1.0)
    far = prdc(x, _feats(7, 30, shift=50.0))
    assert (far.precision, far.recall, far.density, far.coverage) == (0.0, 0.0, 0.0, 0.0)
    collapsed = prdc(x, x[:1] + 1e-3 * _feats(8, 30))  # every sample near one real sample
    assert collapsed.precision == 1.0 and collapsed.coverage <= 2 / 30 and collapsed.recall < 0.2
    d0 = np.linalg.norm(x - x[0], axis=1)
    balls_with_x0 = int((d0 < np.sort(np.linalg.norm(x[:, None] - x[None], axis=-1), axis=1)[:, 5]).sum())
    assert collapsed.density == pytest.approx(balls_with_x0 / 5)
    centre = prdc(x, 0.05 * _feats(8, 30))  # crowded where the real balls overlap
    assert centre.density > 1.0 and centre.recall == 0.0  # recall sees the collapse


def test_too_few_samples_is_not_defined_not_nan():
    real, fake = _feats(9, 20), _feats(10, 20)
    few_fake = prdc(real, fake[:3])
    assert few_fake.recall is None  # 3 generated rows: no 3-NN radius
    assert few_fake.precision is not None and few_fake.density is not None and few_fake.coverage is not None
    few_real = prdc(real[:5], fake)  # 5 real rows: 3-NN radii, no 5-NN radii
    assert few_real.precision is not None and few_real.density is None and few_real.coverage is None
    tiny = prdc(real[:1], fake[:1])
    assert (tiny.precision, tiny.recall, tiny.density, tiny.coverage) == (None, None, None, None)
    for v in (few_fake, few_real, tiny):
        assert not any(isinstance(x, float) and math.isnan(x) for x in v.to_json().values())


def test_sign_flip_prdc():
    real = _feats(11, 24)
    ga = np.repeat([f"m{i}" for i in range(4)], 6)
    good, bad = _feats(12, 24), _feats(13, 24, shift=1.5)
    tests = sign_flip_prdc(real, np.repeat([f"m{i}" for i in range(4)], 6), bad, ga, good, ga, n_perm=64)
    full_bad, full_good = prdc(real, bad), prdc(real, good)
    for m in ("precision", "recall", "density", "coverage"):
        t = tests[m]
        assert t.exact and len(t.null) == 16
        assert t.value == pytest.approx(getattr(full_bad, m) - getattr(full_good, m), abs=1e-15)
        assert t.null[-1] == pytest.approx(-t.value, abs=1e-15)  # all meshes swapped
    assert tests["precision"].value < 0 and tests["precision"].p_better() == pytest.approx(1 / 16)
    same = sign_flip_prdc(real, ga, good, ga, good, ga, n_perm=64)
    assert all(s.value == 0.0 and np.all(s.null == 0.0) for s in same.values())
    # 2 generated rows per mesh: a swapped set still has 4 rows, but recall needs 4 rows of
    # radii from 3 others, so it is defined; with 1 row per mesh (2 rows per set) it is not
    g2 = np.array(["m0", "m1"])
    small = sign_flip_prdc(real, np.repeat(["m0", "m1"], 12), good[:2], g2, bad[:2], g2, n_perm=8)
    assert small["recall"] is None and small["precision"] is not None


def test_prdc_errors():
    real = _feats(14, 10)
    g = np.repeat(["a", "b"], 5)
    with pytest.raises(PRDCInputError, match="feature dimensions differ"):
        prdc(real, _feats(15, 10, d=8))
    with pytest.raises(PRDCInputError, match="not paired"):
        sign_flip_prdc(real, g, real, g, real, np.repeat(["a", "c"], 5))
    with pytest.raises(PRDCInputError, match="at least 2 meshes"):
        sign_flip_prdc(real, g, real, np.repeat(["a"], 10), real, np.repeat(["a"], 10))
    with pytest.raises(PRDCInputError, match="one mesh id per feature row"):
        sign_flip_prdc(real, g[:3], real, g, real, g)
    with pytest.raises(ValueError, match="NaN"):
        prdc(np.full((6, 4), np.nan), real[:, :4])
