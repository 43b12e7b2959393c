"""FID and KID on plain feature tensors, in float64.

FID (Heusel et al. 2017): ||mu1 - mu2||^2 + tr(S1) + tr(S2) - 2 tr sqrt(S1 S2), sample covariances
with n - 1. The trace of sqrt(S1 S2) is taken from eigenvalues, never from `scipy.linalg.sqrtm`
(scipy 1.18 removed `disp=`, scipy 1.11-1.12 return large imaginary parts on some FID matrices):
S1 S2 is similar to the symmetric PSD matrix S1^1/2 S2 S1^1/2, so tr sqrt(S1 S2) is the sum of the
square roots of that matrix's (clipped) eigenvalues. When a set has fewer samples than feature
dimensions the same trace is the nuclear norm of A2^T A1 (A = centred features / sqrt(n - 1)),
which is cheaper; both paths are exact and agree to rounding.

KID (Binkowski et al. 2018): unbiased MMD^2 with the cubic polynomial kernel
k(x, y) = (x . y / d + 1)^3, averaged over `subsets` random subsets of size
min(n1, n2, subset_size) drawn without replacement (clean-fid shrinks the size; torch-fidelity
raises instead). The subsets come from `numpy.random.RandomState(seed)`, drawing set 1's indices
then set 2's for each subset, exactly as torch-fidelity's `kid_features_to_metric`, so the two
agree to float rounding for the same seed. KID is never clamped: small negative values mean the
distributions are indistinguishable at this N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pointuv.errors import InputDataError


def as_float64(features: np.ndarray | torch.Tensor, name: str = "features") -> np.ndarray:
    """(N, D) features -> contiguous float64 numpy array (checks shape and finiteness)."""
    if isinstance(features, torch.Tensor):
        features = features.detach().cpu().numpy()
    a = np.ascontiguousarray(features, dtype=np.float64)
    if a.ndim != 2:
        raise InputDataError(f"{name} must be (N, D), got shape {a.shape}")
    if not np.isfinite(a).all():
        raise InputDataError(f"{name} contain NaN or infinite values")
    return a


def _check_pair(f1: np.ndarray, f2: np.ndarray, min_n: int = 2) -> None:
    if f1.shape[1] != f2.shape[1]:
        raise InputDataError(f"feature dimensions differ: {f1.shape[1]} vs {f2.shape[1]}")
    for name, f in (("set 1", f1), ("set 2", f2)):
        if len(f) < min_n:
            raise InputDataError(f"{name} has {len(f)} samples; FID / KID need at least {min_n}")


# --------------------------------------------------------------------------- FID


@dataclass(frozen=True)
class FIDStatistics:
    """Mean (D,) and covariance (D, D) float64 of n features (covariance with n - 1)."""

    mu: np.ndarray
    sigma: np.ndarray
    n: int


def fid_statistics(features: np.ndarray | torch.Tensor) -> FIDStatistics:
    """(N, D) features -> float64 mean and unbiased covariance."""
    f = as_float64(features)
    if len(f) < 2:
        raise InputDataError(f"FID statistics need at least 2 samples, got {len(f)}")
    return FIDStatistics(mu=f.mean(axis=0), sigma=np.cov(f, rowvar=False), n=len(f))


def _sqrt_psd(s: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh((s + s.T) / 2.0)
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def trace_sqrt_product(sigma1: np.ndarray, sigma2: np.ndarray) -> float:
    """tr sqrt(S1 S2) for symmetric PSD S1, S2 (float64), from eigenvalues of S1^1/2 S2 S1^1/2."""
    r = _sqrt_psd(np.asarray(sigma1, np.float64))
    m = r @ np.asarray(sigma2, np.float64) @ r
    ev = np.linalg.eigvalsh((m + m.T) / 2.0)
    return float(np.sqrt(np.clip(ev, 0.0, None)).sum())


def fid_from_statistics(mu1: np.ndarray, sigma1: np.ndarray, mu2: np.ndarray, sigma2: np.ndarray) -> float:
    """Frechet distance between N(mu1, sigma1) and N(mu2, sigma2), float64."""
    mu1, mu2 = np.asarray(mu1, np.float64), np.asarray(mu2, np.float64)
    sigma1, sigma2 = np.asarray(sigma1, np.float64), np.asarray(sigma2, np.float64)
    if mu1.shape != mu2.shape or sigma1.shape != sigma2.shape or sigma1.shape != (len(mu1), len(mu1)):
        raise InputDataError(
            f"statistics shapes disagree: mu {mu1.shape} / {mu2.shape}, sigma {sigma1.shape} / {sigma2.shape}"
        )
    diff = mu1 - mu2
    return float(diff @ diff + np.trace(sigma1) + np.trace(sigma2) - 2.0 * trace_sqrt_product(sigma1, sigma2))


def fid_weighted(f1: np.ndarray, w1: np.ndarray, f2: np.ndarray, w2: np.ndarray) -> float:
    """FID of two multisets given as distinct rows with integer multiplicities.

    Row i of `f` counts `w[i]` times (a bootstrap resample). Equals `fid_from_features` on the
    rows repeated, without repeating them; uses the low-rank path when a set has fewer
    distinct rows than dimensions.

    Args:
        f1, f2: (N, D) float64 features; w1, w2: (N,) non-negative integer counts.
    """
    parts = []
    for f, w in ((f1, w1), (f2, w2)):
        w = np.asarray(w, np.float64)
        keep = w > 0
        f, w = f[keep], w[keep]
        n = w.sum()
        if n < 2:
            raise InputDataError(f"a resampled set has {int(n)} samples; FID needs at least 2")
        mu = (w @ f) / n
        a = (f - mu) * np.sqrt(w / (n - 1.0))[:, None]  # sigma = a^T a
        parts.append((mu, a))
    (mu1, a1), (mu2, a2) = parts
    diff = mu1 - mu2
    d = f1.shape[1]
    if min(len(a1), len(a2)) < d:
        tr_sqrt = float(np.linalg.svd(a2 @ a1.T, compute_uv=False).sum())
    else:
        tr_sqrt = trace_sqrt_product(a1.T @ a1, a2.T @ a2)
    return float(diff @ diff + (a1 * a1).sum() + (a2 * a2).sum() - 2.0 * tr_sqrt)


class GramFID:
    """FID of one fixed set against many reweightings of a second set's rows, from inner products.

    A permutation test recomputes FID(f1, f2 weighted by w) for hundreds of weightings w of the
    same rows. `fid_weighted` centres two (n, D) arrays on every call; here the rows are centred
    once (on f1's mean: FID is unchanged by a common shift) and only their inner products are
    kept, G11 = X1 X1^T, G21 = X2 X1^T and G22 = X2 X2^T. With A_i the weighted centred rows
    (Sigma_i = A_i^T A_i):

        ||mu1 - mu2||^2 = u1.G11.u1 - 2 u2.G21.u1 + u2.G22.u2       (u1 = 1 / n1, u2 = w / n2)
        tr Sigma_i      = (w_i . diag(G_ii) - n_i ||mu_i||^2) / (n_i - 1)
        tr sqrt(Sigma1 Sigma2) = sum of the singular values of A2 A1^T, whose entries are
                          s2_a s1_b (G21_ab - x_a.mu1 - mu2.x_b + mu1.mu2)

    so a call costs O(n^2) on the rows' count, with no D-sized array. Equal to `fid_weighted(f1,
    1, f2, w)` up to float64 rounding of the inner products (tests/eval/test_metrics.py checks 1e-8
    relative against the FID of the repeated rows).

    Args:
        f1: (N1, D) float64 rows of the fixed set (weight 1 each), N1 >= 2.
        f2: (N2, D) float64 rows that `fid` reweights.
    """

    def __init__(self, f1: np.ndarray, f2: np.ndarray):
        f1, f2 = np.asarray(f1, np.float64), np.asarray(f2, np.float64)
        if len(f1) < 2:
            raise InputDataError(f"FID needs at least 2 samples, got {len(f1)}")
        centre = f1.mean(axis=0)
        x1, x2 = f1 - centre, f2 - centre
        g11 = x1 @ x1.T
        self._g21, self._g22 = x2 @ x1.T, x2 @ x2.T
        self._n1 = len(f1)
        self._x2_mu1 = self._g21.sum(axis=1) / self._n1  # (N2,) x_a . mu1
        self._mu1_sq = float(g11.sum()) / self._n1**2
        self._tr1 = (float(np.trace(g11)) - self._n1 * self._mu1_sq) / (self._n1 - 1.0)
        self._diag22 = np.diag(self._g22).copy()

    def fid(self, w: np.ndarray) -> float:
        """FID(f1, f2 with row a counted w[a] times); w: (N2,) non-negative integer counts."""
        w = np.asarray(w, np.float64)
        n2 = w.sum()
        if n2 < 2:
            raise InputDataError(f"a resampled set has {int(n2)} samples; FID needs at least 2")
        n1 = self._n1
        keep = np.flatnonzero(w > 0)
        wk = w[keep]
        mu2_x1 = (wk @ self._g21[keep]) / n2  # (N1,) mu2 . x_b
        mu12 = float(mu2_x1.sum()) / n1
        g22k = self._g22[np.ix_(keep, keep)]
        mu2_sq = float(wk @ g22k @ wk) / n2**2
        tr2 = (float(wk @ self._diag22[keep]) - n2 * mu2_sq) / (n2 - 1.0)
        inner = self._g21[keep] - self._x2_mu1[keep, None] - mu2_x1[None, :] + mu12
        m = inner * np.sqrt(wk / (n2 - 1.0))[:, None] * np.sqrt(1.0 / (n1 - 1.0))
        tr_sqrt = float(np.linalg.svd(m, compute_uv=False).sum())
        return self._mu1_sq - 2.0 * mu12 + mu2_sq + self._tr1 + tr2 - 2.0 * tr_sqrt


def fid_from_features(f1: np.ndarray | torch.Tensor, f2: np.ndarray | torch.Tensor) -> float:
    """FID between two feature sets.

    Args:
        f1, f2: (N1, D), (N2, D) features (any float dtype; computed in float64), N >= 2.
    """
    a, b = as_float64(f1, "features 1"), as_float64(f2, "features 2")
    _check_pair(a, b)
    return fid_weighted(a, np.ones(len(a)), b, np.ones(len(b)))


# --------------------------------------------------------------------------- KID


@dataclass(frozen=True)
class KIDResult:
    """KID (unscaled) over subsets: mean and std of the per-subset unbiased MMD^2."""

    mean: float
    std: float
    subsets: int
    subset_size: int
    seed: int


def polynomial_kernel(x: np.ndarray, y: np.ndarray, degree: int = 3, coef0: float = 1.0) -> np.ndarray:
    """(x y^T / d + coef0) ** degree, float64, d = feature dimension."""
    return (x @ y.T / x.shape[1] + coef0) ** degree


def mmd2_unbiased(k_xx: np.ndarray, k_yy: np.ndarray, k_xy: np.ndarray) -> float:
    """Unbiased MMD^2 from kernel blocks (diagonals of k_xx, k_yy excluded; all of k_xy kept)."""
    m, n = len(k_xx), len(k_yy)
    within_x = (k_xx.sum() - np.trace(k_xx)) / (m * (m - 1))
    within_y = (k_yy.sum() - np.trace(k_yy)) / (n * (n - 1))
    return float(within_x + within_y - 2.0 * k_xy.sum() / (m * n))


def kid_from_kernels(
    k_11: np.ndarray, k_22: np.ndarray, k_12: np.ndarray, subsets: int = 100, subset_size: int = 1000, seed: int = 0
) -> KIDResult:
    """KID from precomputed kernel matrices of the two sets (float64).

    Args:
        k_11: (N1, N1), k_22: (N2, N2), k_12: (N1, N2) kernel values.
        subsets, subset_size: the size used is min(N1, N2, subset_size).
        seed: numpy RandomState seed of the subset draws.
    """
    n1, n2 = len(k_11), len(k_22)
    m = int(min(n1, n2, subset_size))
    if m < 2:
        raise InputDataError(f"KID needs at least 2 samples per set, got {n1} and {n2}")
    rng = np.random.RandomState(seed)
    mmds = np.empty(subsets)
    for s in range(subsets):
        a = rng.choice(n1, m, replace=False)
        b = rng.choice(n2, m, replace=False)
        mmds[s] = mmd2_unbiased(k_11[np.ix_(a, a)], k_22[np.ix_(b, b)], k_12[np.ix_(a, b)])
    return KIDResult(
        mean=float(mmds.mean()), std=float(mmds.std()), subsets=int(subsets), subset_size=m, seed=int(seed)
    )


def kid_kernels(f1: np.ndarray, f2: np.ndarray, degree: int = 3, coef0: float = 1.0):
    """The three kernel blocks (k_11, k_22, k_12) of two float64 feature sets."""
    return (
        polynomial_kernel(f1, f1, degree, coef0),
        polynomial_kernel(f2, f2, degree, coef0),
        polynomial_kernel(f1, f2, degree, coef0),
    )


def kid_from_features(
    f1: np.ndarray | torch.Tensor,
    f2: np.ndarray | torch.Tensor,
    subsets: int = 100,
    subset_size: int = 1000,
    seed: int = 0,
    degree: int = 3,
    coef0: float = 1.0,
) -> KIDResult:
    """KID between two feature sets (set 1 = real by convention).

    Args:
        f1, f2: (N1, D), (N2, D) features (computed in float64), N >= 2.
        subsets: number of subsets; subset_size: at most this many per subset.
        seed: subset draws (numpy RandomState, the same draws as torch-fidelity's `rng_seed`).
        degree, coef0: polynomial kernel; gamma is 1 / D.

    Returns:
        `KIDResult` (unscaled; the paper prints mean x 10^2).
    """
    a, b = as_float64(f1, "features 1"), as_float64(f2, "features 2")
    _check_pair(a, b)
    return kid_from_kernels(*kid_kernels(a, b, degree, coef0), subsets=subsets, subset_size=subset_size, seed=seed)


def kid_weighted(k_11: np.ndarray, w1: np.ndarray, k_22: np.ndarray, w2: np.ndarray, k_12: np.ndarray) -> float:
    """Unbiased MMD^2 of two multisets (rows with integer multiplicities w), from kernel blocks.

    A pair of distinct copies counts as distinct samples (the multiset is a sample); only each
    element's pairing with itself is excluded, as in `mmd2_unbiased` on the repeated rows.
    """
    w1, w2 = np.asarray(w1, np.float64), np.asarray(w2, np.float64)
    n1, n2 = w1.sum(), w2.sum()
    if n1 < 2 or n2 < 2:
        raise InputDataError(f"a resampled set has {int(min(n1, n2))} samples; KID needs at least 2")
    within_1 = (w1 @ k_11 @ w1 - w1 @ np.diag(k_11)) / (n1 * (n1 - 1))
    within_2 = (w2 @ k_22 @ w2 - w2 @ np.diag(k_22)) / (n2 * (n2 - 1))
    return float(within_1 + within_2 - 2.0 * (w1 @ k_12 @ w2) / (n1 * n2))
