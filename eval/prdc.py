"""Precision / recall and density / coverage of generated features against real ones.

Two k-nearest-neighbour views of "is the generated set bad, or collapsed?" on plain float64
feature tensors (Inception pool3 here, any (N, D) features in general):

  * **precision / recall** (Kynkaanniemi et al. 2019, k = 3), exactly as torch-fidelity 0.4.0's
    `prc` computes them (`torch_fidelity.metric_prc`): each sample's ball has the radius of its
    k-th nearest neighbour in its own set (the (k+1)-th smallest distance, itself included);
    precision is the share of generated samples inside some real ball, recall the share of
    real samples inside some generated ball (`<=`).
  * **density / coverage** (Naeem et al. 2020, k = 5), as their reference code: density is the
    mean over generated samples of the number of real balls that hold it, divided by k (1 on
    average for identical distributions, above 1 when samples crowd the real modes); coverage
    is the share of real samples whose ball holds a generated sample (`<`). Only real balls,
    so an outlier in the generated set cannot inflate them.

    result = prdc(real, fake)                         # PRDC(precision, recall, density, coverage)
    tests = sign_flip_prdc(real, real_groups, fake_a, a_groups, fake_b, b_groups, n_perm=1000)
    tests["coverage"].p_two_sided()                   # eval.bootstrap.SignFlip, Delta = A - B

A value is None ("not defined") when a set has too few samples for its k-NN radius (fewer than
k + 1 rows), never NaN. All four are higher-is-better, so a sign-flip "A is worse" is a negative
Delta (`SignFlip.p_better` of the negated question). Distances are Euclidean in float64
(`torch.cdist`, as torch-fidelity), computed once per comparison (`PRDCTable`), so a
permutation test only reselects rows.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from eval.bootstrap import SharedPatterns, SignFlip, null_per_pattern, patterns_for
from eval.metrics import as_float64
from eval.schema import PRDC_BETTER, SetMetric
from pointuv.errors import PointUVError

K_PRC = 3  # Kynkaanniemi et al. 2019, torch-fidelity's prc_neighborhood default
K_DC = 5  # Naeem et al. 2020
METRICS = ("precision", "recall", "density", "coverage")


class PRDCInputError(PointUVError, ValueError):
    """Feature sets precision / recall / density / coverage cannot use."""


@dataclass(frozen=True)
class PRDC:
    """Precision, recall (k = `k_prc`), density, coverage (k = `k_dc`) of one generated set;
    each None when not defined (a set with at most k rows). Density can exceed 1."""

    precision: float | None
    recall: float | None
    density: float | None
    coverage: float | None
    n_real: int
    n_fake: int
    k_prc: int = K_PRC
    k_dc: int = K_DC

    def to_json(self) -> dict:
        return asdict(self)


def _cdist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return torch.cdist(torch.from_numpy(a), torch.from_numpy(b)).numpy()


def knn_radii(d_self: np.ndarray, k: int) -> np.ndarray:
    """(N,) distance of each row to its k-th nearest other row, from the (N, N) distances of a set
    to itself: the (k+1)-th smallest of each row (the row itself is the smallest), as
    `torch.kthvalue(k + 1)` in torch-fidelity. Needs N >= k + 1."""
    return np.partition(d_self, k, axis=1)[:, k]


class PRDCTable:
    """All distances of one comparison, computed once; `of(rows)` scores any subset of the
    generated rows (a permutation test's A* and B*).

    Args:
        real: (Nr, D) real features; fake: (Nf, D) every generated row that any subset may use
            (e.g. A's rows then B's); any float dtype, float64 used.
        k_prc, k_dc: neighbourhoods of precision / recall and of density / coverage.
    """

    def __init__(self, real, fake, k_prc: int = K_PRC, k_dc: int = K_DC):
        self.real, self.fake = as_float64(real, "real features"), as_float64(fake, "generated features")
        if self.real.shape[1] != self.fake.shape[1]:
            raise PRDCInputError(
                f"feature dimensions differ: real {self.real.shape[1]}, generated {self.fake.shape[1]}"
            )
        if k_prc < 1 or k_dc < 1:
            raise PRDCInputError(f"neighbourhood sizes must be >= 1, got k_prc={k_prc}, k_dc={k_dc}")
        self.k_prc, self.k_dc = int(k_prc), int(k_dc)
        nr = len(self.real)
        self.d_rf = _cdist(self.real, self.fake)  # (Nr, Nf)
        self.d_ff = _cdist(self.fake, self.fake)  # (Nf, Nf): the generated radii of any subset
        d_rr = _cdist(self.real, self.real)
        self.r_prc = knn_radii(d_rr, self.k_prc) if nr > self.k_prc else None
        self.r_dc = knn_radii(d_rr, self.k_dc) if nr > self.k_dc else None
        # per generated row: inside some real ball (precision), real balls holding it (density)
        self._in_real_prc = (self.d_rf <= self.r_prc[:, None]).any(axis=0) if self.r_prc is not None else None
        self._dc = self.d_rf < self.r_dc[:, None] if self.r_dc is not None else None  # (Nr, Nf)

    def of(self, rows: np.ndarray | None = None) -> PRDC:
        """PRDC of the generated rows `rows` (int indices into `fake`; None = all)."""
        rows = np.arange(len(self.fake)) if rows is None else np.asarray(rows, np.int64)
        nf, nr = len(rows), len(self.real)
        precision = recall = density = coverage = None
        if nf >= 1 and self._in_real_prc is not None:
            precision = float(self._in_real_prc[rows].mean())
        if nf > self.k_prc:
            r_fake = knn_radii(self.d_ff[np.ix_(rows, rows)], self.k_prc)
            recall = float((self.d_rf[:, rows] <= r_fake[None, :]).any(axis=1).mean())
        if nf >= 1 and self._dc is not None:
            inside = self._dc[:, rows]
            density = float(inside.sum(axis=0).mean() / self.k_dc)
            coverage = float(inside.any(axis=1).mean())
        return PRDC(precision, recall, density, coverage, nr, nf, self.k_prc, self.k_dc)


def prdc(real, fake, *, k_prc: int = K_PRC, k_dc: int = K_DC) -> PRDC:
    """Precision, recall, density and coverage of `fake` against `real`.

    Args:
        real: (Nr, D), fake: (Nf, D) features (numpy or torch, any float dtype; float64 used).
        k_prc: precision / recall neighbourhood (3); k_dc: density / coverage neighbourhood (5).

    Returns:
        `PRDC`; a metric whose radii need more rows than a set has is None.
    """
    return PRDCTable(real, fake, k_prc, k_dc).of()


def _group_index(groups, n: int, what: str) -> np.ndarray:
    g = np.asarray(groups).astype(str)
    if g.shape != (n,):
        raise PRDCInputError(f"{what}: one mesh id per feature row is required ({n} rows, {g.size} ids)")
    return g


def sign_flip_prdc(
    real,
    real_groups,
    fake_a,
    a_groups,
    fake_b,
    b_groups,
    *,
    n_perm: int = 1000,
    seed: int = 0,
    k_prc: int = K_PRC,
    k_dc: int = K_DC,
    patterns: SharedPatterns | None = None,
) -> dict[str, SignFlip | None]:
    """Sign-flip permutation tests of metric(A) - metric(B) over meshes, for each of `METRICS`.

    Each pattern swaps A's and B's rows of a subset of the meshes (all 2^M patterns when
    2^M <= n_perm, else `n_perm` from `default_rng(seed)`, as `eval.bootstrap.sign_flip_fid_kid`, or
    the columns of these meshes of shared `patterns`, `eval.bootstrap.SharedPatterns`);
    the real set and its balls stay fixed.

    Args:
        real: (Nr, D) real features; real_groups: (Nr,) their mesh ids (checked for length only:
            the real set is never swapped).
        fake_a, fake_b: (Na, D), (Nb, D) generated features of A and B; a_groups, b_groups: their
            mesh ids; A and B must hold the same meshes.

    Returns:
        metric -> `SignFlip` (Delta = A - B, higher is better), or None where the metric is not
        defined on the observed sets.

    Raises:
        PRDCInputError: A and B do not hold the same meshes, fewer than 2 meshes, n_perm < 1.
    """
    ra = as_float64(real, "real features")
    fa, fb = as_float64(fake_a, "features of A"), as_float64(fake_b, "features of B")
    _group_index(real_groups, len(ra), "real rows")
    ga, gb = _group_index(a_groups, len(fa), "rows of A"), _group_index(b_groups, len(fb), "rows of B")
    ids = np.unique(ga)
    if not np.array_equal(ids, np.unique(gb)):
        diff = sorted(set(ga) ^ set(gb))
        raise PRDCInputError(f"A and B are not paired: {len(diff)} mesh(es) in only one set (e.g. {diff[0]})")
    if len(ids) < 2:
        raise PRDCInputError(f"a permutation test over meshes needs at least 2 meshes, got {len(ids)}")
    if n_perm < 1:
        raise PRDCInputError(f"a permutation test needs n_perm >= 1, got {n_perm}")
    table = PRDCTable(ra, np.concatenate([fa, fb]), k_prc, k_dc)
    ia, ib = np.searchsorted(ids, ga), np.searchsorted(ids, gb)
    rows_a, rows_b = np.arange(len(fa)), len(fa) + np.arange(len(fb))

    def delta(flip: np.ndarray) -> list[float | None]:
        a = np.concatenate([rows_a[flip[ia] == 0], rows_b[flip[ib] == 1]])
        b = np.concatenate([rows_b[flip[ib] == 0], rows_a[flip[ia] == 1]])
        pa, pb = table.of(a), table.of(b)
        return [
            None if getattr(pa, m) is None or getattr(pb, m) is None else getattr(pa, m) - getattr(pb, m)
            for m in METRICS
        ]

    flips, exact = patterns_for(ids, n_perm, seed, patterns)
    value = delta(np.zeros(len(ids), np.int64))
    null = null_per_pattern(delta, flips)
    out: dict[str, SignFlip | None] = {}
    for j, m in enumerate(METRICS):
        vals = [row[j] for row in null]
        # a swap can leave a set with too few rows (meshes with different row counts): no test then
        out[m] = None if value[j] is None or any(v is None for v in vals) else SignFlip(value[j], np.array(vals), exact)
    return out


def prdc_records(real, fake, ids) -> dict:
    """name -> `eval.schema.SetMetric` of precision, recall, density and coverage of two
    `eval.feature_sets.FeatureSet`s' rows on the meshes `ids` (a None value: too few rows)."""
    keep = np.asarray(list(ids), dtype=str)
    r, f = (fs.features[np.isin(fs.groups.astype(str), keep)] for fs in (real, fake))
    res = prdc(r, f)
    return {k: SetMetric(getattr(res, k), better, len(keep), len(r), len(f)) for k, better in PRDC_BETTER.items()}
