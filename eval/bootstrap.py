"""Intervals over meshes: recompute FID and KID on subsets of the meshes (with their views).

`bootstrap_fid_kid` gives each metric's interval over groups (meshes; images in folder mode),
recomputed on the same features, never re-extracted. When the real and generated sets have the
same groups (paired evaluation), a replicate keeps or drops each mesh's real and generated rows
together, so the pairing survives; otherwise each set is subsampled on its own.

  * Default, "half-sample": replicate b keeps floor(G / 2) of the G groups, drawn without
    replacement (`half_sample`), and recomputes the metric. No row is ever repeated, so the
    upward bias of FID on resamples with repeated rows never enters. The replicates' spread
    around their own mean, scaled by sqrt(m / (G - m)) (the delete-d jackknife factor, d = G - m;
    1 for even G), is the spread of the full-set estimate; the interval is that spread's
    percentiles placed on the full-set value (`half_sample_interval`), so it always holds the
    estimate. Its coverage, measured on the oracle row over independent camera draws
    (benchmarks/interval_coverage.py), is in docs/calibration.md.
  * "percentile": the percentile bootstrap with replacement (kept for comparison). FID and
    KID on a resample with repeated meshes sit above the full-set value, so this interval can
    exclude its own estimate.

  * FID replicate: `fid_weighted` on the kept (or repeated) rows (exact FID of that multiset).
  * KID replicate: the unbiased MMD^2 of the whole subset (`kid_weighted`, from kernel
    matrices computed once). This is the value the protocol's subset estimator averages to
    (exactly equal when n <= subset_size), without the subset Monte Carlo noise.

Paired differences (`paired_delta_fid_kid`, `paired_delta_mean`): two methods A and B evaluated on
the same meshes under the same cameras are paired. A replicate draws one multiset of meshes and
gives every mesh's real rows, A rows and B rows that mesh's count, then takes
Delta = metric(real, A) - metric(real, B). Most of the sampling noise of the real set and of the
mesh mix is common to both terms and cancels, so the interval of Delta is much narrower than the
two methods' own intervals combined. Replicate b draws `rng.integers(0, M, M)` from
`default_rng(seed)` over the M sorted mesh ids, so the FID / KID and the LPIPS deltas of one
comparison resample the very same meshes. These deltas keep percentile intervals of the paired
bootstrap (their coverage is not measured); the gate's default rule is the sign-flip test below,
which never repeats a mesh.

Sign-flip tests (`sign_flip_fid_kid`, `sign_flip_mean`; `eval.prdc` and `eval.swd` build theirs
on `patterns_for`): swap A's and B's rows of a subset of the meshes. Several tests of one
decision can share their patterns (`SharedPatterns`), which lets `family_p_values` adjust their
p-values together (min-P).

One concept, resampling over meshes: intervals, paired differences and the permutation tests
share the mesh indexing and its checks (`_paired_sets`, `_mesh_index`). It is over 500 lines
because each needs its own exactness rules stated beside the code; splitting the tests off would
leave both halves importing those checks.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from eval.metrics import GramFID, as_float64, fid_weighted, kid_kernels, kid_weighted, polynomial_kernel
from pointuv.errors import InputDataError, SettingError

INTERVAL_METHODS = ("half-sample", "percentile")


@dataclass(frozen=True)
class Interval:
    """An interval over meshes of one metric, and its replicates' summary (unscaled).

    Attributes:
        low, high: the interval at `level`.
        mean, std: of the replicates as the interval uses them (half-sample: recentred on the
            estimate and scaled, so `mean` is the estimate and `std` its standard error;
            percentile bootstrap: the raw replicates).
        n_boot: replicates; level: e.g. 0.95; seed: of the resampling.
    """

    low: float
    high: float
    mean: float
    std: float
    n_boot: int
    level: float
    seed: int

    def scaled(self, factor: float) -> "Interval":
        return Interval(
            self.low * factor,
            self.high * factor,
            self.mean * factor,
            self.std * factor,
            self.n_boot,
            self.level,
            self.seed,
        )

    def to_json(self) -> dict:
        return asdict(self)


def percentile_interval(values: np.ndarray, level: float, seed: int) -> Interval:
    """Interval of replicate values: percentiles at (1 - level) / 2 and (1 + level) / 2."""
    q = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(values, [q, 100.0 - q])
    return Interval(
        float(lo),
        float(hi),
        float(values.mean()),
        float(values.std(ddof=1)) if len(values) > 1 else 0.0,
        int(len(values)),
        float(level),
        int(seed),
    )


def half_sample(rng: np.random.Generator, n_groups: int) -> np.ndarray:
    """One half-sample: (G,) int64 0/1 weights with floor(G / 2) ones, drawn without replacement
    (`rng.permutation`)."""
    w = np.zeros(n_groups, np.int64)
    w[rng.permutation(n_groups)[: n_groups // 2]] = 1
    return w


def half_sample_scale(n_groups: int) -> float:
    """sqrt(m / (G - m)) for m = floor(G / 2): the delete-d jackknife factor (d = G - m) that turns
    the spread of half-sample estimates into the spread of the full-sample estimate (1 for even G)."""
    m = n_groups // 2
    return float(np.sqrt(m / (n_groups - m)))


def half_sample_interval(estimate: float, replicates: np.ndarray, scale: float, level: float, seed: int) -> Interval:
    """Interval around the full-set `estimate` from half-sample replicates.

    The replicates are centred on their own mean and scaled by `scale` (`half_sample_scale`):
    z_b = estimate + scale * (theta_b - mean(theta)); the interval is z's percentiles at
    (1 -+ level) / 2, and `mean`, `std` are z's (so `std` is the standard error of the
    estimate). Centring removes the difference between the metric at G / 2 and at G groups
    (FID and KID on fewer rows sit higher), which is not sampling noise.
    """
    z = estimate + scale * (replicates - replicates.mean())
    iv = percentile_interval(z, level, seed)
    return Interval(iv.low, iv.high, float(estimate), iv.std, iv.n_boot, iv.level, iv.seed)


def _smallest_half(inv: np.ndarray, n_groups: int) -> int:
    """Rows of the smallest possible half-sample (the floor(G / 2) smallest groups)."""
    return int(np.sort(np.bincount(inv, minlength=n_groups))[: n_groups // 2].sum())


def bootstrap_fid_kid(
    real: np.ndarray,
    real_groups,
    fake: np.ndarray,
    fake_groups,
    n_boot: int = 200,
    seed: int = 0,
    level: float = 0.95,
    kid_degree: int = 3,
    kid_coef0: float = 1.0,
    method: str = "half-sample",
) -> tuple[Interval, Interval] | None:
    """Intervals of FID and KID over groups (meshes), around the full-set values.

    Args:
        real: (Nr, D) and fake: (Nf, D) features (float64 used).
        real_groups, fake_groups: (Nr,), (Nf,) group label of each row (mesh id, or file name).
        n_boot: replicates (0 = no interval, returns None).
        seed: resampling seed; level: interval coverage.
        kid_degree, kid_coef0: KID polynomial kernel.
        method: "half-sample" (the default: half of the groups without replacement,
            `half_sample_interval`; coverage measured in docs/calibration.md) or "percentile"
            (the percentile bootstrap with replacement, kept for comparison: repeated rows
            raise FID, so it can exclude its own estimate).

    Returns:
        (fid_interval, kid_interval), KID unscaled (the unbiased MMD^2 of the whole sets,
        `kid_weighted`, per replicate); or None when n_boot == 0 or when a half-sample could
        hold fewer than 2 rows of a set (2 groups of 1 row each).
    """
    if n_boot <= 0:
        return None
    if method not in INTERVAL_METHODS:
        raise SettingError(f"unknown interval method {method!r}; choose from {', '.join(INTERVAL_METHODS)}")
    fr, ff = as_float64(real, "real features"), as_float64(fake, "fake features")
    ids_r, inv_r = np.unique(np.asarray(real_groups).astype(str), return_inverse=True)
    ids_f, inv_f = np.unique(np.asarray(fake_groups).astype(str), return_inverse=True)
    if len(inv_r) != len(fr) or len(inv_f) != len(ff):
        raise InputDataError("one group label per feature row is required")
    if len(ids_r) < 2 or len(ids_f) < 2:
        raise InputDataError(f"intervals over groups need at least 2 groups per set, got {len(ids_r)} and {len(ids_f)}")
    joint = np.array_equal(ids_r, ids_f)
    if method == "half-sample" and min(_smallest_half(inv_r, len(ids_r)), _smallest_half(inv_f, len(ids_f))) < 2:
        return None  # a half-sample could hold a single row: FID needs 2
    k11, k22, k12 = kid_kernels(fr, ff, kid_degree, kid_coef0)
    rng = np.random.default_rng(seed)
    draw = mesh_counts if method == "percentile" else half_sample
    fids, kids = np.empty(n_boot), np.empty(n_boot)
    for b in range(n_boot):
        cr = draw(rng, len(ids_r))
        cf = cr if joint else draw(rng, len(ids_f))
        wr, wf = cr[inv_r], cf[inv_f]
        fids[b] = fid_weighted(fr, wr, ff, wf)
        kids[b] = kid_weighted(k11, wr, k22, wf, k12)
    if method == "percentile":
        return percentile_interval(fids, level, seed), percentile_interval(kids, level, seed)
    # unpaired sets are half-sampled each on its own; their factors differ only for odd counts
    scale = (
        half_sample_scale(len(ids_r))
        if joint
        else float(np.sqrt(0.5 * (half_sample_scale(len(ids_r)) ** 2 + half_sample_scale(len(ids_f)) ** 2)))
    )
    ones_r, ones_f = np.ones(len(fr)), np.ones(len(ff))
    fid = fid_weighted(fr, ones_r, ff, ones_f)
    kid = kid_weighted(k11, ones_r, k22, ones_f, k12)
    return half_sample_interval(fid, fids, scale, level, seed), half_sample_interval(kid, kids, scale, level, seed)


@dataclass(frozen=True)
class Delta:
    """A paired difference A - B with its bootstrap distribution (unscaled).

    Attributes:
        value: A - B on the full sets.
        interval: two-sided percentile interval of the replicates at `interval.level`.
        lower, upper: one-sided bounds at the same level (the (1 - level) and level percentiles):
            with 95 %, the true A - B is below `upper` with 95 % confidence.
    """

    value: float
    interval: Interval
    lower: float
    upper: float

    @classmethod
    def of(cls, value: float, replicates: np.ndarray, level: float, seed: int) -> "Delta":
        lo, hi = np.percentile(replicates, [100.0 * (1.0 - level), 100.0 * level])
        return cls(float(value), percentile_interval(replicates, level, seed), float(lo), float(hi))

    def scaled(self, factor: float) -> "Delta":
        lo, hi = sorted((self.lower * factor, self.upper * factor))
        return Delta(self.value * factor, self.interval.scaled(factor), lo, hi)

    def to_json(self) -> dict:
        return {
            "value": self.value,
            "lower": self.lower,
            "upper": self.upper,
            **{f"ci_{k}": v for k, v in (("low", self.interval.low), ("high", self.interval.high))},
            "bootstrap": self.interval.n_boot,
            "level": self.interval.level,
            "seed": self.interval.seed,
        }


def _mesh_index(groups, ids: np.ndarray, what: str) -> np.ndarray:
    """Row -> position of its mesh in `ids`; every row's mesh must be in `ids` and vice versa."""
    g = np.asarray(groups).astype(str)
    own = np.unique(g)
    if not np.array_equal(own, ids):
        extra, missing = sorted(set(own) - set(ids)), sorted(set(ids) - set(own))
        raise InputDataError(
            f"{what} are not paired with the real set: "
            + (f"meshes not in the real set: {', '.join(extra[:3])}; " if extra else "")
            + (f"real meshes missing: {', '.join(missing[:3])}" if missing else "")
        )
    return np.searchsorted(ids, g)


def mesh_counts(rng: np.random.Generator, n_meshes: int) -> np.ndarray:
    """One bootstrap draw: (M,) int64 count of each mesh in a resample of M meshes with replacement."""
    return np.bincount(rng.integers(0, n_meshes, n_meshes), minlength=n_meshes)


def _paired_sets(real, real_groups, fake_a, fake_b, n: int, what: str, n_name: str):
    """float64 (real, A, B) features and the sorted mesh ids of a paired comparison, checked."""
    if n < 1:
        raise SettingError(f"{what} needs {n_name} >= 1, got {n}")
    fr = as_float64(real, "real features")
    fa, fb = as_float64(fake_a, "features of A"), as_float64(fake_b, "features of B")
    ids = np.unique(np.asarray(real_groups).astype(str))
    if len(ids) < 2:
        raise InputDataError(f"{what} over meshes needs at least 2 meshes, got {len(ids)}")
    return fr, fa, fb, ids


def paired_delta_fid_kid(
    real: np.ndarray,
    real_groups,
    fake_a: np.ndarray,
    a_groups,
    fake_b: np.ndarray,
    b_groups,
    n_boot: int = 1000,
    seed: int = 0,
    level: float = 0.95,
    kid_degree: int = 3,
    kid_coef0: float = 1.0,
) -> tuple[Delta, Delta]:
    """Paired bootstrap of FID(real, A) - FID(real, B) and of KID(real, A) - KID(real, B).

    Args:
        real: (Nr, D) real features; fake_a: (Na, D), fake_b: (Nb, D) generated features of
            methods A and B (any float dtype; float64 used).
        real_groups, a_groups, b_groups: mesh id of each row; the three sets must hold the same
            meshes (a mesh may have several rows: views, samples).
        n_boot: replicates (>= 1); seed: resampling seed; level: interval coverage and the
            one-sided bounds' confidence.
        kid_degree, kid_coef0: KID polynomial kernel.

    Returns:
        (fid_delta, kid_delta). The KID values are the unbiased MMD^2 of the whole sets
        (`kid_weighted`), which equals the protocol's subset KID when N <= the subset size.

    Raises:
        InputDataError (SettingError for n_boot < 1):
            fewer than 2 meshes, n_boot < 1, or sets that do not hold the same meshes.
    """
    fr, fa, fb, ids = _paired_sets(real, real_groups, fake_a, fake_b, n_boot, "a paired bootstrap", "n_boot")
    inv = [
        _mesh_index(g, ids, what)
        for g, what in ((real_groups, "real rows"), (a_groups, "rows of A"), (b_groups, "rows of B"))
    ]
    if [len(i) for i in inv] != [len(fr), len(fa), len(fb)]:
        raise InputDataError("one group label per feature row is required")
    k_rr, k_aa, k_ra = kid_kernels(fr, fa, kid_degree, kid_coef0)
    k_bb = polynomial_kernel(fb, fb, kid_degree, kid_coef0)
    k_rb = polynomial_kernel(fr, fb, kid_degree, kid_coef0)

    def deltas(counts: np.ndarray) -> tuple[float, float]:
        wr, wa, wb = (counts[i] for i in inv)
        fid = fid_weighted(fr, wr, fa, wa) - fid_weighted(fr, wr, fb, wb)
        kid = kid_weighted(k_rr, wr, k_aa, wa, k_ra) - kid_weighted(k_rr, wr, k_bb, wb, k_rb)
        return fid, kid

    value = deltas(np.ones(len(ids), np.int64))
    rng = np.random.default_rng(seed)
    reps = np.array([deltas(mesh_counts(rng, len(ids))) for _ in range(n_boot)])
    return Delta.of(value[0], reps[:, 0], level, seed), Delta.of(value[1], reps[:, 1], level, seed)


@dataclass(frozen=True)
class SignFlip:
    """A sign-flip permutation test of a paired difference A - B over meshes.

    Under the null that A's and B's rows of every mesh are exchangeable, swapping them for any
    subset of meshes leaves the distribution of Delta unchanged; `null` holds Delta for every
    swap pattern (exact, all 2^M) or for `len(null)` random ones (each mesh swapped with
    probability 1/2). `value` is Delta on the observed sets (unscaled).
    """

    value: float
    null: np.ndarray
    exact: bool

    def p_worse(self, margin: float = 0.0) -> float:
        """One-sided p-value of "A - B exceeds `margin`": the share of swap patterns with
        Delta >= value - margin (random patterns: (1 + count) / (1 + n), still valid)."""
        return self._p(self.null >= self.value - margin - self._tol)

    def p_better(self) -> float:
        """One-sided p-value of "A is better than B" (Delta < 0 for a lower-is-better metric):
        the share of swap patterns with Delta <= value."""
        return self._p(self.null <= self.value + self._tol)

    def p_two_sided(self) -> float:
        """Two-sided p-value of "A and B differ": the share of swap patterns with |Delta| >= |value|
        (the null is symmetric: swapping every mesh negates Delta)."""
        return self._p(np.abs(self.null) >= abs(self.value) - self._tol)

    @property
    def _tol(self) -> float:
        return 1e-12 * max(1.0, abs(self.value))

    def _p(self, hit: np.ndarray) -> float:
        hits, n = int(np.count_nonzero(hit)), len(self.null)
        return hits / n if self.exact else (1 + hits) / (1 + n)


def swap_patterns(m: int, n_perm: int, seed: int) -> tuple[np.ndarray, bool]:
    """(P, M) int64 0/1 swap patterns over M meshes and whether they are all 2^M of them:
    every pattern when 2^M <= n_perm (exact), else `n_perm` from `default_rng(seed)`."""
    if m < 63 and 2**m <= n_perm:
        return (np.arange(2**m)[:, None] >> np.arange(m)[None, :]) & 1, True
    return np.random.default_rng(seed).integers(0, 2, (n_perm, m)), False


@dataclass(frozen=True)
class SharedPatterns:
    """One set of swap patterns over a fixed set of meshes, for several tests at once.

    Tests over the same meshes that use the same patterns have their null statistics
    aligned pattern by pattern, which `family_p_values` needs. A test over a subset of the
    meshes uses the subset's columns (`over`): with random patterns each mesh is still
    swapped with probability 1/2 on its own; with all 2^M patterns every pattern of the
    subset occurs equally often, so its test stays exact.

    Attributes:
        ids: (M,) sorted mesh ids.
        flips: (P, M) int64 0/1 swap patterns (`swap_patterns`), columns in `ids` order.
        exact: whether `flips` holds all 2^M patterns.
    """

    ids: tuple[str, ...]
    flips: np.ndarray
    exact: bool

    @classmethod
    def draw(cls, ids, n_perm: int, seed: int) -> "SharedPatterns":
        """`swap_patterns` over the sorted unique `ids`."""
        ids = tuple(sorted({str(i) for i in ids}))
        flips, exact = swap_patterns(len(ids), n_perm, seed)
        return cls(ids, flips, exact)

    def over(self, ids) -> tuple[np.ndarray, bool]:
        """(P, m) patterns of the sorted meshes `ids` (each one of `self.ids`), and `exact`.

        Raises:
            ValueError: a mesh the patterns do not cover.
        """
        want = sorted(str(i) for i in ids)
        col = {k: j for j, k in enumerate(self.ids)}
        missing = [k for k in want if k not in col]
        if missing:
            raise ValueError(f"the shared swap patterns do not cover mesh(es) {', '.join(missing[:3])}")
        return self.flips[:, [col[k] for k in want]], self.exact


def patterns_for(ids, n_perm: int, seed: int, shared: SharedPatterns | None = None) -> tuple[np.ndarray, bool]:
    """(P, m) swap patterns of one test over the sorted meshes `ids`, and whether they are
    exact: its own (`swap_patterns`), or the columns of `shared`."""
    return swap_patterns(len(ids), n_perm, seed) if shared is None else shared.over(ids)


def null_per_pattern(delta, flips: np.ndarray) -> list:
    """[delta(pattern) for each row of `flips`], calling `delta` once per distinct pattern (a
    subset's columns of shared patterns repeat each of its own patterns)."""
    uniq, inv = np.unique(flips, axis=0, return_inverse=True)
    once = [delta(p) for p in uniq]
    return [once[j] for j in inv.reshape(-1)]


@dataclass(frozen=True)
class MarginTest:
    """A one-sided sign-flip test of "A - B exceeds `margin`" on shared patterns.

    Attributes:
        test: the sign-flip test of A - B; its `null` is on `patterns`' rows, in order.
        margin: the practical margin (the statistic's units; 0 when folded into the values).
        patterns: the swap patterns the null was computed on.
    """

    test: SignFlip
    margin: float
    patterns: SharedPatterns

    @property
    def p(self) -> float:
        """The test's own p-value, `test.p_worse(margin)`."""
        return self.test.p_worse(self.margin)


def family_p_values(tests: dict, level_tol: float = 1e-12) -> dict:
    """Family-wise p-values of several one-sided sign-flip tests on shared patterns.

    The single-step min-P adjustment (Westfall & Young 1993): for each pattern b, the smallest
    p-value any test would give if its statistic were its own null value at b; a test's
    adjusted p is the share of patterns whose smallest p is at most the test's own p (random
    patterns: (1 + count) / (1 + P)). Under the hypothesis that A and B are exchangeable on
    every mesh, the chance that any adjusted p falls below alpha is at most alpha, however the
    tests depend on each other; correlated tests (FID and KID, seam jump and part colour) cost
    far less than Bonferroni's 1 / k. A test with a margin (`p_worse(margin)`) is compared
    with the margin-free null, so it stays conservative.

    Args:
        tests: key -> `MarginTest`, all on the same `SharedPatterns` (same meshes, patterns
            and order).

    Returns:
        key -> adjusted p-value (>= the test's own p).

    Raises:
        ValueError: tests on different swap patterns.
    """
    if not tests:
        return {}
    first = next(iter(tests.values())).patterns
    for t in tests.values():
        same = t.patterns is first or (
            t.patterns.ids == first.ids
            and t.patterns.exact == first.exact
            and np.array_equal(t.patterns.flips, first.flips)
        )
        if not same or len(t.test.null) != len(first.flips) or t.test.exact != first.exact:
            raise ValueError("family-wise p-values need tests on the same swap patterns")
    n, exact = len(first.flips), first.exact
    min_q = np.ones(n)
    for t in tests.values():
        null = np.asarray(t.test.null, np.float64)
        tol = 1e-12 * np.maximum(1.0, np.abs(null))
        hits = n - np.searchsorted(np.sort(null), null - tol, side="left")  # patterns with null >= null[b]
        min_q = np.minimum(min_q, hits / n if exact else (1 + hits) / (1 + n))
    out = {}
    for key, t in tests.items():
        p = t.p
        hits = int(np.count_nonzero(min_q <= p + level_tol))
        out[key] = max(p, hits / n if exact else (1 + hits) / (1 + n))
    return out


def _check_same_meshes(values_a: dict, values_b: dict) -> None:
    if set(values_a) != set(values_b):
        diff = sorted(set(values_a) ^ set(values_b))
        raise InputDataError(f"per-mesh scores are not paired: {len(diff)} mesh(es) in only one set (e.g. {diff[0]})")


def sign_flip_fid_kid(
    real: np.ndarray,
    real_groups,
    fake_a: np.ndarray,
    a_groups,
    fake_b: np.ndarray,
    b_groups,
    n_perm: int = 1000,
    seed: int = 0,
    kid_degree: int = 3,
    kid_coef0: float = 1.0,
    patterns: SharedPatterns | None = None,
) -> tuple[SignFlip, SignFlip]:
    """Sign-flip permutation tests of FID(real, A) - FID(real, B) and of the KID difference.

    The real set is kept; each pattern gives every mesh's A rows to B and B's to A where the
    mesh is swapped. With 2^M <= n_perm (M meshes) every pattern is enumerated (an exact test),
    else `n_perm` patterns are drawn from `default_rng(seed)`. No mesh is ever repeated, so the
    bias of FID on resamples with repeated rows (the bootstrap's) does not enter.

    Args: as `paired_delta_fid_kid` (n_perm instead of n_boot); `patterns`: shared patterns
        (`SharedPatterns`) used instead of drawing this test's own (n_perm and seed then unused).

    Raises:
        InputDataError (SettingError for n_perm < 1):
            fewer than 2 meshes, n_perm < 1, or sets that do not hold the same meshes.
    """
    fr, fa, fb, ids = _paired_sets(real, real_groups, fake_a, fake_b, n_perm, "a permutation test", "n_perm")
    ia, ib = _mesh_index(a_groups, ids, "rows of A"), _mesh_index(b_groups, ids, "rows of B")
    fab = np.concatenate([fa, fb])
    k_rr, k_ff, k_rf = kid_kernels(fr, fab, kid_degree, kid_coef0)
    gram = GramFID(fr, fab)  # every pattern reweights the same rows: FID from their inner products
    wr = np.ones(len(fr))

    def delta(flip: np.ndarray) -> tuple[float, float]:
        # A* = A's rows of unswapped meshes + B's rows of swapped ones; B* the rest
        w_a = np.concatenate([1 - flip[ia], flip[ib]]).astype(np.float64)
        w_b = 1.0 - w_a
        fid = gram.fid(w_a) - gram.fid(w_b)
        kid = kid_weighted(k_rr, wr, k_ff, w_a, k_rf) - kid_weighted(k_rr, wr, k_ff, w_b, k_rf)
        return fid, kid

    m = len(ids)
    flips, exact = patterns_for(ids, n_perm, seed, patterns)
    value = delta(np.zeros(m, np.int64))
    null = np.array(null_per_pattern(delta, flips))
    return SignFlip(value[0], null[:, 0], exact), SignFlip(value[1], null[:, 1], exact)


def paired_delta_mean(
    values_a: dict[str, float], values_b: dict[str, float], n_boot: int = 1000, seed: int = 0, level: float = 0.95
) -> Delta:
    """Paired bootstrap of mean_A - mean_B of a per-mesh score (e.g. LPIPS diversity).

    Args:
        values_a, values_b: mesh id -> score, over the same meshes.
        n_boot, seed, level: as `paired_delta_fid_kid` (same meshes and seed: same resamples).

    Raises:
        InputDataError (SettingError for n_boot < 1):
            the two mappings do not cover the same meshes, fewer than 2 meshes, n_boot < 1.
    """
    _check_same_meshes(values_a, values_b)
    if n_boot < 1:
        raise SettingError(f"a paired bootstrap needs n_boot >= 1, got {n_boot}")
    ids = np.array(sorted(values_a))
    if len(ids) < 2:
        raise InputDataError(f"a paired bootstrap over meshes needs at least 2 meshes, got {len(ids)}")
    d = np.array([values_a[i] - values_b[i] for i in ids], np.float64)
    rng = np.random.default_rng(seed)
    reps = np.array([mesh_counts(rng, len(ids)) @ d / len(ids) for _ in range(n_boot)])
    return Delta.of(float(d.mean()), reps, level, seed)


def sign_flip_mean(
    values_a: dict[str, float],
    values_b: dict[str, float],
    n_perm: int = 1000,
    seed: int = 0,
    patterns: SharedPatterns | None = None,
) -> SignFlip:
    """Sign-flip permutation test of mean_A - mean_B of a per-mesh score (e.g. LPIPS diversity).

    Swapping A and B on a mesh negates its difference d_i, so each pattern gives
    mean(s_i * d_i) with s_i = +-1: all 2^M patterns when 2^M <= n_perm (exact), else `n_perm`
    patterns from `default_rng(seed)`, as `sign_flip_fid_kid` (or `patterns`' columns of these meshes).

    Raises:
        InputDataError (SettingError for n_perm < 1):
            the two mappings do not cover the same meshes, fewer than 2 meshes, n_perm < 1.
    """
    _check_same_meshes(values_a, values_b)
    if n_perm < 1:
        raise SettingError(f"a permutation test needs n_perm >= 1, got {n_perm}")
    ids = sorted(values_a)
    m = len(ids)
    if m < 2:
        raise InputDataError(f"a permutation test over meshes needs at least 2 meshes, got {m}")
    d = np.array([values_a[i] - values_b[i] for i in ids], np.float64)
    flips, exact = patterns_for(ids, n_perm, seed, patterns)
    null = ((1 - 2 * flips) * d[None, :]).mean(axis=1)
    return SignFlip(float(d.mean()), null, exact)


def bootstrap_mean(values: np.ndarray, n_boot: int, seed: int = 0, level: float = 0.95) -> Interval | None:
    """Percentile interval of a mean over groups (e.g. per-mesh LPIPS), resampling the values."""
    values = np.asarray(values, np.float64)
    if n_boot <= 0 or len(values) < 2:
        return None
    rng = np.random.default_rng(seed)
    means = np.array([values[rng.integers(0, len(values), len(values))].mean() for _ in range(n_boot)])
    return percentile_interval(means, level, seed)
