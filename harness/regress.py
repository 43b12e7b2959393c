"""Regression gate: is a new checkpoint worse than a baseline `metrics.json`?

`pointuv regress --baseline RUN/metrics.json --method NAME --checkpoint CKPT` evaluates the
checkpoint under the baseline's protocol, test shapes, seeds and sampling knobs (or takes an
already measured `--candidate FILE`, e.g. `pointuv evaluate --json` of a method's meshes), prints
the two side by side with their paired difference (`--junit FILE`: also as JUnit XML,
`harness.regress_junit`), and exits

    0  no metric is worse than the baseline beyond its practical margin,
    1  at least one is,
    2  it could not be evaluated (other protocol or schema version, the method missing from
       the baseline, a missing checkpoint or dataset, ...), with the reason.

The decision is paired (docs/regression-gate.md): the candidate's renders use the baseline's
cameras on the baseline's meshes, so Delta = candidate - baseline is paired per mesh. By default
(`--rule sign-flip`) every paired FID / KID row is tested by a sign-flip permutation test over
meshes (`eval.bootstrap.sign_flip_fid_kid`: swap the candidate's and the baseline's rows per
mesh) of "Delta exceeds the row's practical margin" (`gate.margins.fid`, `.kid`
unscaled). The test never repeats a mesh and is exact under the null that the two are
exchangeable; the gate says which rows have too few meshes to ever be flagged. `--rule
bootstrap` decides those rows instead on the one-sided bound of the paired bootstrap over meshes
(the same resampled meshes for the real set, the baseline and the candidate,
`eval.bootstrap.paired_delta_fid_kid`), which at toy N raised false alarms on a quarter of
reseeded identical runs (`benchmarks/gate_power.py`). LPIPS diversity (worse when lower) is
always decided on its paired bootstrap bound: minus the upper bound of Delta against the margin
`gate.margins.lpips`. An identical checkpoint gives Delta = 0 in every pattern and
replicate and passes.

The diagnostics (`eval.diagnostics.DIAGNOSTICS`: seam jump, part colour, detail energy, style
match; docs/diagnostics.md) are per-mesh means like LPIPS and are tested by the sign-flip test
of their per-mesh worsening minus the margin `gate.margins.<name>`
(`eval.bootstrap.sign_flip_mean`, over the meshes where both define the value): "the mean
worsening exceeds the margin". So are the set-level diagnostics: precision, recall, density and
coverage of the Inception features (`eval.prdc`, swaps of the candidate's and the baseline's
rows, margin `gate.margins.prdc`) and the sliced Wasserstein distance of the renders'
patches (`eval.swd`, measured on the candidate's and the baseline's render PNGs,
`harness.swd_sets`, swapping whole meshes' patches, margin `gate.margins.swd`; a baseline
whose renders are gone or changed since its SWD was measured gets the point difference). A
baseline of an older schema version (1: no diagnostics) is refused with the command that
regenerates it (`require_current_schema`): it would silently lack those rows.

All these sign-flip rows share one false-alarm rate. Every test uses the same swap patterns
(`Tolerance.patterns` over the test meshes; a category's row uses its meshes' columns); the
rows form two families, the paper's FID / KID rows and the diagnostics (`FAMILIES`), and each
family gets half of 1 - `gate.level`, spent by the single-step min-P adjustment over its
rows (`family_p`, `eval.bootstrap.family_p_values`). A row is worse when its family-wise p is
below 1 - level. An identical checkpoint then fails any row with probability at most 1 - level
(5 %), however many rows there are and however they depend on each other; the table gives
each row's own p beside its family-wise one.

Without paired rows the gate falls back to point estimates, and says so in its table: a category
with a single test mesh (no resampling possible), or a baseline that keeps no feature rows (a
metrics.json copied without its features/ folder): worse when the point difference
exceeds the margin plus `gate.sigma` half-widths of the baseline's own interval.

Its settings are the `gate:` config section (`pointuv.config.GateConfig`: level, resamples,
sigma, one margin per metric), read whole into `Tolerance`. One flow (`gate`) decides whichever
candidate the request names: a checkpoint is measured by the bench (`measure_checkpoint`,
`harness.bench.Bench.measure_method`), a measured file is read, and both are decided by `decide`.

One concept, the gate's decision (its command line: `harness.cli.regress`); it is over 500 lines
because both decision rules, the unpaired fallback, the diagnostics' rows, their one family-wise
level and both candidate sources (a checkpoint, a measured file) are stated here, row by row; the
JUnit writer lives apart (`harness.regress_junit`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import pandas as pd

from eval.bootstrap import (
    Delta,
    MarginTest,
    SharedPatterns,
    family_p_values,
    paired_delta_mean,
    sign_flip_fid_kid,
    sign_flip_mean,
)
from eval.diagnostics import (
    DIAGNOSTICS,
    GATED_AS,
    GATED_LABEL,
    LABELS,
    PRDC_METRICS,
    SET_METRICS,
    TOY_DIAGNOSTICS,
    gated_values,
    gt_reference,
)
from eval.paper import KID_SCALE
from eval.prdc import sign_flip_prdc
from eval.protocol import protocol_from_config
from eval.schema import SCHEMA_VERSION, Estimate, MethodResult, MetricsFile, load_metrics
from harness.bench import Bench, BenchOptions, MeasuredSet
from harness.dataset_view import BenchData, CategoryDataset, dataset_checksum
from harness.evaluate_record import renders_root
from harness.paired import (
    check_paired,
    check_same_real,
    fmt_delta,
    kept_rows,
    metrics_path,
    paired_deltas,
    subset,
)
from harness.plan import SampleSet, flat_ids
from harness.registry import load_run_config
from harness.report import fmt
from harness.swd_sets import has_renders, renders_digest, set_descriptors, swd_gate_test
from pointuv.config import Config, GateConfig, GateMargins, config_from_mapping, range_problem
from pointuv.errors import PointUVError
from pointuv.io import atomic_write_json
from pointuv.methods.runs import parse_checkpoints
from pointuv.train.checkpoint import CHECKPOINT_FILE, find_checkpoint

# +1: higher is worse; -1: lower is worse -- of the quantity the gate reads (`gated_values`): the
# toy detail energy ratio ("nearer 1") is read as |ln ratio|, lower is better
DIRECTION = {
    "fid": +1,
    "kid": +1,
    "lpips": -1,
    **{k: (-1 if b == "higher" else +1) for k, b in {**DIAGNOSTICS, **SET_METRICS}.items()},
}
GATED_DIAGNOSTICS = (*DIAGNOSTICS, *SET_METRICS)
# the gate's two families of sign-flip rows; the gate's 1 - level is split equally between those present
FAMILIES = {"paper metrics (FID / KID)": ("fid", "kid"), "diagnostics": GATED_DIAGNOSTICS}
DEFAULT_METRICS = ",".join(["fid", "kid", "lpips", *GATED_DIAGNOSTICS])
RULES = ("bootstrap", "sign-flip")


class RegressError(PointUVError, ValueError):
    """The candidate cannot be compared with the baseline (exit code 2)."""


def better_text(metric: str) -> str:
    """Which direction of a gate row's quantity is better, for the tables' "better" column."""
    return "higher" if DIRECTION[metric] < 0 else "lower"


def _record(res: MethodResult, k: str):
    return res.diagnostics.get(k) if k in DIAGNOSTICS else res.set_metrics.get(k)


def _mean_defined(values: dict[str, float | None], ids=None) -> float | None:
    vals = [v for i, v in sorted(values.items()) if v is not None and (ids is None or i in ids)]
    return sum(vals) / len(vals) if vals else None


@dataclass(frozen=True)
class Untested:
    """A requested metric (and category) the gate could not test, and why."""

    category: str
    metric: str
    reason: str

    def line(self) -> str:
        where = "" if self.category == "-" else f"{self.category} "
        return f"{where}{LABELS.get(self.metric, self.metric.upper())}: {self.reason}"


class GateRows(list):
    """The rows of one decision (a list of `GateRow`) and the requested metrics not tested (`untested`)."""

    def __init__(self, rows=(), untested=()):
        super().__init__(rows)
        self.untested: list[Untested] = list(untested)


@dataclass(frozen=True)
class Tolerance:
    """The gate's settings for one decision: the `gate:` config section (`pointuv.config.GateConfig`)
    and the seed of its swap patterns.

    Attributes:
        margins: practical margins, how much worse than the baseline a candidate may truly be,
            per metric in its units (KID unscaled; `margin`).
        level: confidence of the one-sided bound of the paired Delta; 1 - level is the gate's
            family-wise false-alarm rate.
        resamples, seed: paired resamples (sign-flip patterns) over meshes and their seed.
        sigma: unpaired fallback only: baseline half-widths added to the margin.
    """

    margins: GateMargins = dataclasses.field(default_factory=GateMargins)
    level: float = GateConfig.level
    resamples: int = GateConfig.resamples
    seed: int = 0
    sigma: float = GateConfig.sigma

    @classmethod
    def from_config(cls, gate: GateConfig, sigma: float | None = None, seed: int = 0) -> "Tolerance":
        """The tolerance of config section `gate`, `sigma` (when given) overriding `gate.sigma`."""
        return cls(
            dataclasses.replace(gate.margins),
            gate.level,
            gate.resamples,
            int(seed),
            gate.sigma if sigma is None else sigma,
        )

    def with_margins(self, **margins: float) -> "Tolerance":
        """A copy with some margins replaced: `tol.with_margins(fid=0.5, swd=0.0)`."""
        return dataclasses.replace(self, margins=dataclasses.replace(self.margins, **margins))

    @property
    def n_boot(self) -> int:
        """`resamples`, under the name the bootstrap functions give it (`eval.bootstrap`)."""
        return self.resamples

    def margin(self, metric: str) -> float:
        return self.margins.prdc if metric in PRDC_METRICS else getattr(self.margins, metric)

    def patterns(self, ids: Iterable[str]) -> SharedPatterns:
        """The gate's swap patterns over the meshes `ids`: every sign-flip row of one decision
        uses their columns, so `eval.bootstrap.family_p_values` can adjust them together."""
        return SharedPatterns.draw(ids, self.resamples, self.seed)

    def allowed(self, metric: str, baseline: Estimate, paired: bool = True) -> float:
        """What the worse-direction bound (paired) or point difference (unpaired) may reach."""
        return self.margin(metric) + (0.0 if paired else self.sigma * baseline.half_width)


@dataclass(frozen=True)
class GateRow:
    """One (category, metric) decision.

    Attributes:
        delta: paired candidate - baseline with its bootstrap (None: unpaired fallback).
        allowed: the margin (paired) or margin + sigma half-widths (unpaired), metric units.
        level: confidence of the paired bound.
    """

    category: str  # category name, "all", or "-" for LPIPS and the diagnostics
    metric: str  # "fid" | "kid" | "lpips" | a diagnostic (`eval.diagnostics.DIAGNOSTICS`)
    baseline: Estimate
    candidate: Estimate | None  # None: the candidate did not produce it
    allowed: float
    delta: Delta | None = None
    level: float = 0.95
    # sign-flip rows: family-wise p of "worse beyond `allowed`" (`family_p` over every sign-flip
    # row of the decision); None: bootstrap bound or point difference
    p_value: float | None = None
    p_raw: float | None = None  # the row's own sign-flip p, before the family-wise adjustment
    gt: float | None = None  # the GT's own value of the gated quantity over the same meshes (seam jump)

    @property
    def paired(self) -> bool:
        return self.delta is not None

    @property
    def excess(self) -> float:
        """Point estimate of how much worse than the baseline (metric units; <= 0 = not worse)."""
        if self.candidate is None or not math.isfinite(self.candidate.value):
            return math.inf
        if self.delta is not None:
            return DIRECTION[self.metric] * self.delta.value
        return DIRECTION[self.metric] * (self.candidate.value - self.baseline.value)

    @property
    def bound(self) -> float:
        """How much worse the candidate is at least, at `level` confidence: the one-sided bound
        of the worsening (paired: Delta's lower bound for FID / KID, minus its upper bound for
        LPIPS), else the point excess."""
        if self.delta is None or not math.isfinite(self.excess):
            return self.excess
        return self.delta.lower if DIRECTION[self.metric] > 0 else -self.delta.upper

    @property
    def diagnostic(self) -> bool:
        return self.metric in GATED_DIAGNOSTICS

    @property
    def worse(self) -> bool:
        if self.p_value is not None and math.isfinite(self.excess):
            # p < 1 - level, written as a sum: 1 - 0.95 is 0.05000000000000004 in floats, which
            # would make a p of exactly 0.05 worse at level 0.95
            return self.p_value + self.level < 1.0
        return self.bound > self.allowed


def compare(
    baseline: MethodResult,
    candidate: MethodResult,
    tol: Tolerance,
    metrics: Iterable[str] = ("fid", "kid", "lpips"),
    deltas: dict[tuple[str, str], Delta | None] | None = None,
    tests: dict[tuple[str, str], MarginTest] | None = None,
    diagnostics: dict[str, tuple[Delta | None, MarginTest | None]] | None = None,
    required: Iterable[str] = (),
    names: tuple[str, str] = ("the baseline", "the candidate"),
) -> GateRows:
    """One gate row per (category, metric) that both the baseline and the candidate have.

    Args:
        deltas: paired candidate - baseline per (category, metric) (`harness.paired.paired_deltas`);
            a missing or None entry makes that row unpaired.
        tests: the sign-flip rule's tests of the FID / KID rows (`sign_flip_tests`) they cover;
            those rows decide on their family-wise p instead of the bootstrap bound.
        diagnostics: name -> (paired Delta, sign-flip test) of each diagnostic
            (`diagnostic_tests`, `set_metric_tests`, `swd_tests`); a diagnostic both have but this
            lacks, or without a test, is decided on the point difference.
        required: metrics the user asked for by name: one the candidate lacks is an error.
        names: how the two files are named in the reasons (e.g. their paths).

    Every row with a test is decided on its family-wise p (`family_p`: min-P within the FID /
    KID rows and within the diagnostics, Bonferroni over the two; the tests must share one
    `Tolerance.patterns`): worse when p < 1 - level, and the chance that an identical
    checkpoint fails any of these rows is at most 1 - level. A diagnostic is compared as the
    quantity `gated_values` reads of it (the seam jump floored at the GT's, the toy detail
    energy as |ln ratio|).

    A requested metric that one of the two lacks, or that is not defined for this data, gets no
    row: it is listed in the result's `untested` with the reason (absent from the baseline, from
    the candidate, from both, or not defined).

    Raises:
        RegressError: an unknown metric; a `required` metric absent from the candidate; no
            requested metric testable at all.
    """
    metrics = list(metrics)
    unknown = sorted(set(metrics) - set(DIRECTION))
    if unknown:
        raise RegressError(f"unknown metric(s) {', '.join(unknown)}; choose from {', '.join(DIRECTION)}")
    deltas, tests, diagnostics = deltas or {}, tests or {}, diagnostics or {}
    nc = names[1]

    decided, untested = paper_rows(baseline, candidate, tol, metrics, deltas, tests, names)
    for k in (k for k in GATED_DIAGNOSTICS if k in metrics):
        one = diagnostic_row(baseline, candidate, k, tol, diagnostics.get(k, (None, None)), names)
        if isinstance(one, Untested):
            untested.append(one)
        else:
            decided.append(one)
    rows = [r for r, _ in decided]
    row_tests = {j: t for j, (_, t) in enumerate(decided) if t is not None}

    missing = [u for u in untested if u.metric in set(required) and u.reason.startswith(f"absent from {nc}")]
    if missing:
        raise RegressError(
            "--metrics asks for "
            + "; ".join(u.line() for u in missing)
            + ": leave it out of --metrics, or measure it for the candidate"
        )
    if not rows:
        raise RegressError(
            "nothing to test: none of the requested metrics is in both files ("
            + "; ".join(u.line() for u in untested)
            + ")"
        )
    for j, p in family_p(row_tests, {j: r.metric for j, r in enumerate(rows)}).items():
        rows[j] = dataclasses.replace(rows[j], p_value=p, p_raw=row_tests[j].p)
    return GateRows(rows, untested)


# a gate row and the sign-flip test that decides it (None: the bound or the point difference)
Decided = tuple[GateRow, MarginTest | None]


def absent_from(b_has: bool, c_has: bool, names: tuple[str, str]) -> str:
    """Why a row is not tested, when the baseline (`b_has` False), the candidate or both lack it."""
    nb, nc = names
    if not b_has and not c_has:
        return "absent from both files"
    return f"absent from {nb}" if not b_has else f"absent from {nc} (measured in {nb} only)"


def paper_rows(
    baseline: MethodResult,
    candidate: MethodResult,
    tol: Tolerance,
    metrics: list[str],
    deltas: dict[tuple[str, str], Delta | None],
    tests: dict[tuple[str, str], MarginTest],
    names: tuple[str, str],
) -> tuple[list[Decided], list[Untested]]:
    """`compare`'s rows of the paper's metrics: FID then KID per category of the baseline, then
    LPIPS; and the requested ones one of the two lacks."""
    out: list[Decided] = []
    untested: list[Untested] = []

    def row(cat: str, metric: str, b: Estimate, c: Estimate) -> None:
        d = deltas.get((cat, metric))
        out.append(
            (
                GateRow(cat, metric, b, c, tol.allowed(metric, b, paired=d is not None), d, tol.level),
                tests.get((cat, metric)),
            )
        )

    for metric in ("fid", "kid"):
        if metric not in metrics:
            continue
        for cat, fk in baseline.categories.items():
            cand = candidate.categories.get(cat)
            if cand is None:
                untested.append(Untested(cat, metric, absent_from(True, False, names)))
            else:
                row(cat, metric, getattr(fk, metric), getattr(cand, metric))
        for cat in sorted(set(candidate.categories) - set(baseline.categories)):
            untested.append(Untested(cat, metric, absent_from(False, True, names)))
    if "lpips" in metrics:
        if baseline.lpips is not None and candidate.lpips is not None:
            row("-", "lpips", baseline.lpips.mean, candidate.lpips.mean)
        else:
            untested.append(
                Untested(
                    "-",
                    "lpips",
                    absent_from(baseline.lpips is not None, candidate.lpips is not None, names)
                    + " (LPIPS needs >= 2 samples per mesh: bench.lpips_methods, evaluate --lpips)",
                )
            )
    return out, untested


def diagnostic_row(
    baseline: MethodResult,
    candidate: MethodResult,
    k: str,
    tol: Tolerance,
    tested: tuple[Delta | None, MarginTest | None],
    names: tuple[str, str],
) -> Decided | Untested:
    """`compare`'s row of diagnostic `k` (its paired Delta and test `tested`), as the quantity
    `gated_values` reads of it over the meshes both define; or why it is not tested."""
    nb, nc = names
    rb, rc = _record(baseline, k), _record(candidate, k)
    if rb is None or rc is None:
        why = absent_from(rb is not None, rc is not None, names)
        if k in TOY_DIAGNOSTICS and rb is None and rc is None:
            why += " (a toy-set row: defined only on shapes with toy.json)"
        return Untested("-", k, why)
    gt = gt_reference(baseline, candidate, k)
    vb, vc = gated_values(k, rb, gt), gated_values(k, rc, gt)
    if vb is None:  # a set-level metric: its one value
        b_val, c_val, g = rb.value, rc.value, None
    else:
        common = {i for i in vb if vb[i] is not None and vc.get(i) is not None}
        b_val, c_val = _mean_defined(vb, common), _mean_defined(vc, common)
        g = _mean_defined(gt, common) if gt else None
    if b_val is None or c_val is None:
        return Untested(
            "-",
            k,
            "not defined for this data (null in "
            + (f"{nb} and {nc}" if b_val is None and c_val is None else nb if b_val is None else nc)
            + "; docs/diagnostics.md says when)",
        )
    d, t = tested
    return GateRow("-", k, Estimate(b_val), Estimate(c_val), tol.margin(k), d, tol.level, gt=g), t


def explicit_metrics(requested: str) -> list[str]:
    """The metrics a user named in `--metrics` (none when it is the default list): one of these
    the candidate lacks stops the gate instead of being skipped."""
    return [] if requested == DEFAULT_METRICS else [m.strip() for m in requested.split(",") if m.strip()]


def family_of(metric: str) -> str:
    """The name of the `FAMILIES` entry a gated metric belongs to."""
    return next(name for name, metrics in FAMILIES.items() if metric in metrics)


def family_p(tests: dict, metric_of: dict) -> dict:
    """key -> family-wise p of each sign-flip test: min-P adjusted within its family (`FAMILIES`:
    the FID / KID rows, the diagnostics; `eval.bootstrap.family_p_values`), times the number
    of families present (Bonferroni over the families), at most 1. Comparing it with
    1 - level holds the chance that an identical checkpoint fails any row at 1 - level.

    Args:
        tests: key -> `eval.bootstrap.MarginTest`, all on the same swap patterns.
        metric_of: key -> the row's metric name.
    """
    groups: dict[str, dict] = {}
    for k, t in tests.items():
        groups.setdefault(family_of(metric_of[k]), {})[k] = t
    out = {}
    for g in groups.values():
        out.update({k: min(1.0, len(groups) * p) for k, p in family_p_values(g).items()})
    return out


def set_metric_tests(
    real, fake, base_fake, ids: list[str], tol: Tolerance, patterns: SharedPatterns | None = None
) -> dict[str, tuple[None, MarginTest | None]]:
    """name -> (None, sign-flip test of "the candidate is worse beyond the margin") of precision,
    recall, density and coverage (`eval.prdc.sign_flip_prdc`: swap the candidate's and the
    baseline's rows per mesh, the real set fixed) on the meshes `ids`, on `patterns`
    (default `tol.patterns(ids)`); None where a metric is not defined (too few rows)."""

    patterns = patterns or tol.patterns(ids)
    r, c, b = subset(real, ids), subset(fake, ids), subset(base_fake, ids)
    # A = baseline, B = candidate: Delta = baseline - candidate, positive when the candidate is worse
    tests = sign_flip_prdc(r.features, r.groups, b.features, b.groups, c.features, c.groups, patterns=patterns)
    return {
        k: (None, None if tests[k] is None else MarginTest(tests[k], tol.margin(k), patterns)) for k in PRDC_METRICS
    }


def swd_tests(
    real_run: Path,
    cand_run: Path,
    base_run: Path,
    method: str,
    baseline: MethodResult,
    ids: list[str],
    views: int,
    samples: int,
    tol: Tolerance,
    background: float = 1.0,
    patterns: SharedPatterns | None = None,
) -> dict[str, tuple[None, MarginTest | None]]:
    """{"swd": (None, sign-flip test of "the candidate is worse beyond the margin")} from the
    runs' render PNGs (`harness.swd_sets`): the real set of `real_run`, the candidate's and the
    baseline's sets of `method`, on `patterns` (default `tol.patterns(ids)`); the test None (the
    row falls back to the point difference) when a run lacks the renders or the baseline's
    renders are no longer those its SWD was measured on."""

    rec = baseline.set_metrics.get("swd")
    if rec is None or len(ids) < 2:
        return {}
    runs = ((real_run, "real", None), (cand_run, method, samples), (base_run, method, samples))
    if not all(has_renders(r, name, ids, views, n) for r, name, n in runs):
        return {"swd": (None, None)}
    if rec.renders_sha1 is not None and renders_digest(base_run, method, ids, views, samples) != rec.renders_sha1:
        return {"swd": (None, None)}
    real, cand, base = (set_descriptors(r, name, ids, views, n, background) for r, name, n in runs)
    _, test = swd_gate_test(real, cand, base, tol.margin("swd"), patterns or tol.patterns(ids))
    return {"swd": (None, test)}


def diagnostic_tests(
    baseline: MethodResult,
    candidate: MethodResult,
    tol: Tolerance,
    names: Iterable[str] = tuple(DIAGNOSTICS),
    patterns: SharedPatterns | None = None,
) -> dict[str, tuple[Delta | None, MarginTest | None]]:
    """name -> (paired candidate - baseline Delta, sign-flip test of "worse beyond the margin") of
    each diagnostic both define on at least 2 common meshes (meshes where either value is not
    defined are left out), of the quantity the gate reads (`gated_values`), on those meshes'
    columns of `patterns` (default: `tol.patterns` of every mesh the two hold a value for);
    (None, None) otherwise."""

    names = [k for k in names if k in DIAGNOSTICS]
    if patterns is None:
        held = [
            i
            for k in names
            for res in (baseline, candidate)
            if (rec := res.diagnostics.get(k)) is not None
            for i in rec.per_shape
        ]
        patterns = tol.patterns(held)
    out = {}
    for k in names:
        b, c = baseline.diagnostics.get(k), candidate.diagnostics.get(k)
        if b is None or c is None:
            continue
        gt = gt_reference(baseline, candidate, k)
        gb, gc = gated_values(k, b, gt), gated_values(k, c, gt)
        ids = sorted(i for i in set(gb) & set(gc) if gb[i] is not None and gc[i] is not None)
        if len(ids) < 2:
            out[k] = (None, None)
            continue
        vb, vc = {i: gb[i] for i in ids}, {i: gc[i] for i in ids}
        d = paired_delta_mean(vc, vb, tol.resamples, tol.seed, tol.level)
        # the worsening per mesh minus the margin, sign-flipped: exact for "mean worsening <= margin"
        # when the per-mesh worsenings are symmetric about the margin
        sign, m = DIRECTION[k], tol.margin(k)
        excess = {i: sign * (vc[i] - vb[i]) - m for i in ids}
        out[k] = (d, MarginTest(sign_flip_mean(excess, {i: 0.0 for i in ids}, patterns=patterns), 0.0, patterns))
    return out


def decided_by(r: GateRow, scale: float = 1.0, digits: int = 3) -> str:
    """What decided a row's verdict, as the rule reads it: the family-wise p against 1 - level
    (sign-flip rows), the one-sided bound against the margin (paired bootstrap), or the point
    difference against the margin plus the baseline's half-widths (unpaired)."""
    if r.p_value is not None and math.isfinite(r.excess):
        return f"p {r.p_value:.3f} {'<' if r.worse else '>='} {1 - r.level:.2g}"
    bound = "inf" if math.isinf(r.bound) else f"{r.bound * scale:+.{digits}f}"
    what = "bound" if r.paired else "point"
    return f"{what} {bound} {'>' if r.worse else '<='} {r.allowed * scale:.{digits}f}"


def gate_table(rows: list[GateRow]) -> pd.DataFrame:
    """Side-by-side table (KID x 10^2 as in the paper): per row which direction is better, the
    two values (and the GT's where the gate reads one beside it), the paired difference, the
    margin, the p-values, and what decided the verdict beside it."""

    out = []
    has_p = any(x.p_value is not None for x in rows)
    has_gt = any(x.gt is not None for x in rows)
    for r in rows:
        scale, label, digits = (
            (KID_SCALE, "KID x1e2", 3)
            if r.metric == "kid"
            else (1.0, f"{GATED_LABEL.get(r.metric, LABELS[r.metric])} (diagnostic)", 4)
            if r.diagnostic
            else (1.0, r.metric.upper(), 3)
        )
        out.append(
            {
                "category": r.category,
                "metric": label,
                "better": better_text(r.metric),
                "baseline": fmt(r.baseline, scale, digits),
                "candidate": fmt(r.candidate, scale, digits) if r.candidate is not None else "missing",
                **({"GT": "-" if r.gt is None else f"{r.gt * scale:.{digits}f}"} if has_gt else {}),
                "cand - base [95% CI]": (
                    fmt_delta(r.delta, scale, digits)
                    if r.paired
                    else f"{r.candidate.value - r.baseline.value:+.{digits}f} (permutation)"
                    if r.p_value is not None and r.candidate is not None
                    else "unpaired"
                ),
                "margin": f"{r.allowed * scale:.{digits}f}",
                **(
                    {
                        "p (own)": "-" if r.p_raw is None else f"{r.p_raw:.3f}",
                        "p (family-wise)": "-" if r.p_value is None else f"{r.p_value:.3f}",
                    }
                    if has_p
                    else {}
                ),
                "decided by": decided_by(r, scale, digits),
                "verdict": "WORSE" if r.worse else "ok",
            }
        )
    return pd.DataFrame(out)


def check_comparable(baseline: MetricsFile, protocol_name: str, protocol_checksum: str, where: str) -> None:
    """Refuse a baseline measured under another protocol.

    Raises:
        RegressError: naming both protocols.
    """
    b = baseline.protocol
    if (b.name, b.checksum) != (protocol_name, protocol_checksum):
        raise RegressError(
            f"{where}: measured under protocol {b.name} (checksum {b.checksum}), but this evaluation uses "
            f"{protocol_name} (checksum {protocol_checksum}); numbers from different protocols are not comparable"
        )


def require_current_schema(m: MetricsFile, where: str, role: str = "baseline") -> None:
    """Refuse a metrics file of an older schema version than this pointuv writes.

    An older file still reads (`eval.schema.READABLE_VERSIONS`), but it lacks rows the current
    gate decides on (schema 1: every diagnostic), so gating against it would test fewer rows
    than the file's reader expects, without a word. The message gives the command that
    regenerates the file with this version.

    Raises:
        RegressError: naming the file, both versions and the command.
    """
    if m.schema_version == SCHEMA_VERSION:
        return
    folder = Path(where)
    folder = folder if folder.is_dir() else folder.parent
    if m.evaluation is not None:
        mode = m.evaluation.get("mode") or "meshes"
        how = (
            f"`pointuv evaluate --data {m.dataset.root} --{mode} FOLDER --json {where}` (FOLDER: the {mode} it scored)"
        )
    else:
        name = m.run_name or "RUN"
        how = (
            f"`pointuv bench --config CONFIG --out runs/{name} --report {folder}` with the config it was made "
            f"from (run name {name!r}; e.g. configs/{name}.yaml), then commit the folder"
        )
    raise RegressError(
        f"{where}: the {role} is metrics schema version {m.schema_version}, this pointuv writes version "
        f"{SCHEMA_VERSION}; the gate compares files of the current version only (an older file lacks rows "
        f"the gate decides on). Regenerate it with this pointuv: {how}"
    )


def method_entry(baseline: MetricsFile, method: str, where: str) -> MethodResult:
    """The entry of `method` in a metrics file (the baseline's or the candidate's).

    Raises:
        RegressError: no such entry, naming the ones there are (for an evaluation file, how to
            give its scored set the method's name).
    """
    if method not in baseline.methods:
        hint = (
            f"; an evaluation file names its scored set with `pointuv evaluate ... --name {method}`"
            if baseline.evaluation is not None
            else ""
        )
        raise RegressError(
            f"{where}: no entry for method {method!r} (it has: {', '.join(baseline.methods) or 'none'}){hint}"
        )
    return baseline.methods[method]


# --------------------------------------------------------------------------- evaluation


@dataclass
class Verdict:
    """The gate's outcome for one method."""

    method: str
    baseline: str  # where the baseline came from
    protocol: str
    rows: list[GateRow]
    candidate: MethodResult
    tolerance: Tolerance
    untested: list[Untested] = dataclasses.field(default_factory=list)  # default: the rows' own (`GateRows`)

    def __post_init__(self):
        if not self.untested:
            self.untested = list(getattr(self.rows, "untested", []))

    @property
    def failed(self) -> bool:
        return any(r.worse for r in self.rows)

    def _diagnostic_meshes(self, metric: str) -> int | None:
        rec = self.candidate.diagnostics.get(metric) or self.candidate.set_metrics.get(metric)
        return rec.n_meshes if rec is not None else None

    def _meshes(self, category: str) -> int | None:
        fk = self.candidate.categories.get(category)
        return fk.n_meshes if fk is not None else None

    def render(self) -> str:
        worse = [r for r in self.rows if r.worse]
        t = self.tolerance
        unpaired = [f"{r.category} {r.metric}" for r in self.rows if not r.paired and r.p_value is None]
        tested = [r for r in self.rows if r.p_value is not None]
        rule = (
            f"the sign-flip permutation test over meshes ({t.resamples} patterns, seed {t.seed}) gives a "
            f"family-wise p < {1 - t.level:.2g} that candidate - baseline exceeds the margin (min-P within the "
            f"FID / KID rows and within the diagnostics, each family given half: one false-alarm rate for all "
            f"{len(tested)} tested rows)"
            if tested
            else f"the one-sided {t.level:.0%} bound of candidate - baseline (paired bootstrap over meshes, "
            f"{t.resamples} resamples, seed {t.seed}) exceeds the margin"
        )
        head = [
            f"regress {self.method} against {self.baseline}",
            f"protocol {self.protocol}; worse when {rule} "
            f"(FID {t.margin('fid'):g}, KID {t.margin('kid'):g}, LPIPS {t.margin('lpips'):g})",
        ]
        diag = [r for r in self.rows if r.diagnostic]
        if diag:
            head.append(
                f"diagnostics ({len(diag)} rows, docs/diagnostics.md): worse when the sign-flip test over meshes gives "
                f"a family-wise p < {1 - t.level:.3g} (the second family of the rule above) that they are worse "
                "beyond the margin (" + ", ".join(f"{LABELS[r.metric]} {r.allowed:g}" for r in diag) + ")"
            )
        read = [f"{LABELS[r.metric]}: {GATED_AS[r.metric]}" for r in diag if r.metric in GATED_AS]
        if read:
            head.append("read as: " + "; ".join(read))
        if unpaired:
            head.append(
                f"unpaired (point difference against margin + {t.sigma:g} baseline half-widths): " + ", ".join(unpaired)
            )
        if self.untested:
            head.append(
                f"not tested ({len(self.untested)} of the requested rows): "
                + "; ".join(u.line() for u in self.untested)
            )
        # the smallest family-wise p a row over n meshes can reach: its own floor times the families
        families = len({family_of(r.metric) for r in tested})

        def floor(n: int) -> float:
            return min(1.0, max(families, 1) * sign_flip_floor(n, t.resamples))

        blind = [
            f"{r.category} {r.metric} ({n} meshes: p >= {floor(n):.3g})"
            for r in self.rows
            if r.p_value is not None and (n := self._meshes(r.category)) is not None and floor(n) >= 1.0 - t.level
        ]
        if blind:
            head.append(
                "cannot be flagged at this N (the smallest p the swap patterns allow is not below "
                f"{1 - t.level:.2g}): " + ", ".join(blind)
            )
        blind_diag = [
            f"{LABELS[r.metric]} ({n} meshes: p >= {floor(n):.3g})"
            for r in diag
            if r.p_value is not None
            and (n := self._diagnostic_meshes(r.metric)) is not None
            and floor(n) >= 1.0 - r.level
        ]
        if blind_diag:
            head.append(
                f"diagnostics that cannot be flagged at this N (p never below {1 - t.level:.3g}): "
                + ", ".join(blind_diag)
            )
        table = gate_table(self.rows).to_string(index=False)
        tail = (
            f"WORSE: {len(worse)} of {len(self.rows)} metrics beyond tolerance "
            f"({', '.join(f'{r.category} {r.metric}' for r in worse)})"
            if worse
            else f"ok: no metric worse than the baseline beyond tolerance ({len(self.rows)} checked"
            + (f", {len(self.untested)} not tested" if self.untested else "")
            + ")"
        )
        return "\n".join(head + [table, tail])


def resolve_checkpoints(method, values: list[str]) -> dict[str, Path]:
    """--checkpoint values -> {stage: checkpoint file}: a run folder, one file, or STAGE=PATH each."""

    stages = method.stages()
    spec = parse_checkpoints(values)
    if isinstance(spec, dict):
        extra = sorted(set(spec) - set(stages))
        missing = [st for st in stages if st not in spec]
        if extra or missing:
            raise RegressError(
                f"method {method.variant!r} has stages {', '.join(stages)}; "
                + (f"unknown: {', '.join(extra)}; " if extra else "")
                + (f"no checkpoint given for: {', '.join(missing)}" if missing else "")
            )
        paths = {st: Path(p) for st, p in spec.items()}
    else:
        root = Path(spec)
        if root.is_file() or (root / CHECKPOINT_FILE).is_file():
            if len(stages) != 1:
                raise RegressError(
                    f"{root}: one checkpoint given, but method {method.variant!r} has stages "
                    f"{', '.join(stages)}; pass the run folder or STAGE=PATH for each stage"
                )
            paths = {stages[0]: root}
        elif root.is_dir():
            train = root / "train" if (root / "train").is_dir() else root
            paths = {st: find_checkpoint(train, method, st) for st in stages}
        else:
            raise FileNotFoundError(f"{root}: checkpoint not found")
    out = {}
    for st, p in paths.items():
        p = p / CHECKPOINT_FILE if p.is_dir() else p
        if not p.is_file():
            raise FileNotFoundError(f"{p}: checkpoint for stage {st!r} not found")
        out[st] = p.resolve()  # absolute: the bench resolves relative paths against --work
    return out


def measure_checkpoint(
    baseline: MetricsFile,
    method: str,
    checkpoints: list[str],
    cfg,
    work: Path,
    data: Path | None = None,
    metrics: Iterable[str] = ("fid", "kid", "lpips"),
    progress: bool = True,
    where: str = "baseline",
) -> MeasuredSet:
    """Sample, render and measure `method` with the given checkpoints exactly as the baseline was
    measured: same protocol, test shapes, seeds, sampling knobs and bootstrap
    (`harness.bench.Bench.measure_method` under `work`).

    Returns:
        the candidate's `MethodResult` and its real and generated feature rows (the paired gate's).

    Raises:
        RegressError: other protocol, dataset or test shapes than the baseline; the method
            missing from the baseline.
    """
    entry = method_entry(baseline, method, where)
    protocol = protocol_from_config(cfg.eval)
    check_comparable(baseline, protocol.label, protocol.checksum, where)
    if cfg.seed != baseline.seeds.run or cfg.eval.bootstrap_seed != baseline.seeds.bootstrap:
        raise RegressError(
            f"{where}: measured with seed {baseline.seeds.run} / bootstrap seed {baseline.seeds.bootstrap}, "
            f"the config gives {cfg.seed} / {cfg.eval.bootstrap_seed}"
        )
    opts = BenchOptions(out=work, data=data, progress=progress, quiet=not progress)
    category = None if cfg.category in ("", "all") else cfg.category
    root = Path(data) if data is not None else Path(baseline.dataset.root)
    if (root / "manifest.json").is_file():
        bench = Bench(cfg, opts, BenchData(CategoryDataset(root, category), baseline.dataset.kind))
    elif data is None and baseline.dataset.kind == "toy":
        bench = Bench.prepare(cfg, opts)  # the toy set is deterministic: rebuild it under --work
    else:
        raise RegressError(f"{where}: the baseline's dataset {root} is not a prepared dataset here; pass --data")
    test_ids = {c: list(v) for c, v in baseline.dataset.test_ids.items()}
    ids = flat_ids(test_ids)
    missing = [i for i in ids if i not in bench.dataset]
    if missing:
        raise RegressError(
            f"{bench.dataset.root}: lacks {len(missing)} of the baseline's test shapes "
            f"(e.g. {missing[0]}); pass the baseline's dataset with --data"
        )
    checksum = dataset_checksum(bench.dataset, ids)
    if checksum != baseline.dataset.checksum:
        raise RegressError(
            f"{bench.dataset.root}: the test shapes were prepared from other sources or settings "
            f"(checksum {checksum}, baseline {baseline.dataset.checksum}); numbers would not be comparable"
        )
    paths = resolve_checkpoints(bench.method(method), checkpoints)
    want_lpips = "lpips" in metrics and entry.lpips is not None
    samples = max(cfg.bench.samples_per_shape, entry.lpips.samples if want_lpips else 0)
    return bench.measure_method(
        SampleSet(method, method, tuple(sorted(entry.knobs.items())), samples),
        test_ids,
        paths,
        lpips=want_lpips,
        prdc=any(m in SET_METRICS for m in metrics) and bool(entry.set_metrics),
        diagnostics=any(m in DIAGNOSTICS for m in metrics) and bool(entry.diagnostics),
        swd="swd" in metrics and "swd" in entry.set_metrics,
    )


# --------------------------------------------------------------------------- the gate's request


@dataclass(frozen=True)
class GateRequest:
    """What to gate (`pointuv regress`, `harness.cli.regress`): the candidate of `method` is
    either `checkpoint` (run folder, file, or STAGE=PATH each: sampled and measured under
    `work`) or `candidate` (an already measured metrics file), compared with `baseline`."""

    baseline: Path
    method: str
    checkpoint: list[str] | None = None
    candidate: Path | None = None
    config: Path | None = None  # the checkpoint's config; None = the baseline's resolved config
    overrides: tuple[str, ...] = ()  # KEY.PATH=VALUE, applied after the config
    data: Path | None = None  # prepared dataset; None = the baseline's
    work: Path = Path("runs/regress")
    metrics: str = DEFAULT_METRICS  # comma-separated metrics to gate on
    sigma: float | None = None  # overrides gate.sigma (unpaired rows only)
    rule: str = "sign-flip"  # one of RULES: the decision of paired FID / KID rows
    out: Path | None = None  # also write the candidate's metrics here (JSON)
    quiet: bool = False

    def __post_init__(self) -> None:
        problem = None if self.sigma is None else range_problem(float(self.sigma), 0.0, None)
        if problem:  # a NaN sigma would make every unpaired comparison false: a gate that cannot fail
            raise RegressError(f"sigma {self.sigma}: {problem}")


@dataclass(frozen=True)
class Candidate:
    """The measured candidate the gate decides on.

    Attributes:
        result: its metrics-file entry.
        rows: its (real, generated) Inception feature rows (`eval.feature_sets.FeatureSet`);
            None when its file keeps none (its FID / KID rows are then unpaired).
        renders: the run folder whose renders/ hold the real set's and its render PNGs (the SWD test).
        name: how the gate's reasons name it.
    """

    result: MethodResult
    rows: tuple | None
    renders: Path
    name: str


def gate_config(request: GateRequest, baseline: MetricsFile, where: str) -> Config:
    """The config the candidate is measured and gated under: `request.config` (a YAML file, read
    as `pointuv bench` reads it, `harness.registry.load_run_config`) or else the baseline's
    resolved config, with `request.overrides` merged in by the one path every config takes
    (`pointuv.config.config_from_mapping`: `merge_overrides`, then `validate_config`)."""
    if request.config is not None:
        return load_run_config(request.config, list(request.overrides))
    return config_from_mapping(dict(baseline.config), request.overrides, where=f"{where} (config)")


def requested_metrics(text: str) -> list[str]:
    """`--metrics`'s comma-separated names.

    Raises:
        RegressError: a name the gate does not know.
    """
    metrics = [m.strip() for m in text.split(",") if m.strip()]
    unknown = sorted(set(metrics) - set(DIRECTION))
    if unknown:
        raise RegressError(f"--metrics: unknown {', '.join(unknown)}; choose from {', '.join(DIRECTION)}")
    return metrics


def gate(request: GateRequest) -> Verdict:
    """The gate's one flow (`pointuv regress`): the candidate measured (`request.checkpoint`,
    sampled and measured under `request.work`, `measure_checkpoint`) or read (`request.candidate`,
    a metrics file that must be paired with the baseline: same protocol, Inception weights,
    test meshes and prepared files, `harness.paired.check_paired`), then decided by `decide`."""
    where = str(request.baseline)
    baseline = load_metrics(request.baseline)
    require_current_schema(baseline, where)
    method_entry(baseline, request.method, where)
    measured = None
    if request.candidate is not None:
        cwhere = str(request.candidate)
        measured = load_metrics(request.candidate)
        require_current_schema(measured, cwhere, "candidate")
        method_entry(measured, request.method, cwhere)
        check_paired(baseline, measured, where, cwhere)
    cfg = gate_config(request, baseline, where)
    metrics = requested_metrics(request.metrics)
    tol = Tolerance.from_config(cfg.gate, request.sigma, seed=cfg.eval.bootstrap_seed)
    if measured is not None:
        candidate = Candidate(
            measured.methods[request.method],
            kept_rows(request.candidate, measured, request.method),
            # a bench run's renders/ beside its metrics.json, an evaluation file's in FILE.features/
            renders_root(metrics_path(request.candidate), measured),
            str(request.candidate),
        )
    else:
        m = measure_checkpoint(
            baseline,
            request.method,
            request.checkpoint,
            cfg,
            Path(request.work),
            request.data,
            metrics,
            progress=not request.quiet,
            where=where,
        )
        candidate = Candidate(m.result, (m.real, m.fake), Path(request.work), "the candidate")
    rows = decide(request, baseline, candidate, cfg, tol, metrics)
    if request.out is not None:
        atomic_write_json(
            request.out,
            {
                "method": request.method,
                "baseline": where,
                "candidate": dataclasses.asdict(candidate.result),
                "deltas": {f"{r.category} {r.metric}": r.delta.to_json() for r in rows if r.paired},
                "worse": [f"{r.category} {r.metric}" for r in rows if r.worse],
            },
        )
    protocol = f"{baseline.protocol.name} (checksum {baseline.protocol.checksum})"
    return Verdict(request.method, where, protocol, rows, candidate.result, tol)


def decide(
    request: GateRequest, baseline: MetricsFile, candidate: Candidate, cfg: Config, tol: Tolerance, metrics: list[str]
) -> GateRows:
    """The gate's rows for a measured candidate: its kept feature rows give the paired Delta
    (`baseline_deltas`) and, with the baseline's, the sign-flip tests of the FID / KID rows
    (`request.rule` "sign-flip") and of precision ... coverage; its per-mesh diagnostics their
    sign-flip tests; its renders the SWD test; all on one set of swap patterns (`compare`)."""
    method = request.method
    entry = baseline.methods[method]
    ids = flat_ids(baseline.dataset.test_ids)
    patterns = tol.patterns(ids)  # one set of swap patterns for every sign-flip row
    diag = diagnostic_tests(entry, candidate.result, tol, [m for m in metrics if m in DIAGNOSTICS], patterns)
    deltas, tests = {}, None
    if candidate.rows is not None:
        real, fake = candidate.rows
        base_rows = kept_rows(request.baseline, baseline, method)
        deltas = baseline_deltas(request.baseline, baseline, method, candidate.result, real, fake, tol)
        if base_rows is not None and request.rule == "sign-flip":
            tests = sign_flip_tests(
                real, fake, base_rows[1], baseline.dataset.test_ids, tol, baseline.protocol.spec, patterns
            )
        if base_rows is not None and any(m in PRDC_METRICS for m in metrics) and entry.set_metrics:
            diag.update(set_metric_tests(real, fake, base_rows[1], ids, tol, patterns))
    if "swd" in metrics:
        diag.update(
            run_swd_tests(candidate.renders, candidate.renders, request.baseline, baseline, method, cfg, tol, patterns)
        )
    return compare(
        entry,
        candidate.result,
        tol,
        metrics,
        deltas,
        tests,
        diag,
        required=explicit_metrics(request.metrics),
        names=(str(request.baseline), candidate.name),
    )


def run_swd_tests(
    real_run, cand_run, baseline_path, baseline: MetricsFile, method: str, cfg, tol: Tolerance, patterns=None
) -> dict:
    """`swd_tests` for a baseline metrics file and run folders holding the real and the
    candidate's renders (the baseline's renders lie beside its metrics.json)."""

    ids = [i for v in baseline.dataset.test_ids.values() for i in v]
    return swd_tests(
        Path(real_run),
        Path(cand_run),
        renders_root(metrics_path(baseline_path), baseline),  # a bench run's folder, an evaluation's renders
        method,
        baseline.methods[method],
        ids,
        cfg.eval.views,
        cfg.bench.samples_per_shape,
        tol,
        patterns=patterns,
    )


def sign_flip_floor(n_meshes: int, n_perm: int) -> float:
    """The smallest p-value a sign-flip test over `n_meshes` meshes can give: 1 / 2^M when all
    patterns are enumerated (2^M <= n_perm), else 1 / (1 + n_perm)."""
    return 1.0 / 2**n_meshes if n_meshes < 63 and 2**n_meshes <= n_perm else 1.0 / (1 + n_perm)


def sign_flip_tests(
    real,
    fake,
    base_fake,
    test_ids: dict[str, list[str]],
    tol: Tolerance,
    spec: dict | None = None,
    patterns: SharedPatterns | None = None,
) -> dict[tuple[str, str], MarginTest]:
    """(category, metric) -> sign-flip test of "candidate - baseline exceeds the margin"
    (`eval.bootstrap.sign_flip_fid_kid`), per category and "all", on the columns of each
    category's meshes of `patterns` (default `tol.patterns` of every test mesh); categories with
    fewer than 2 meshes are left out (their rows stay on the bootstrap rule)."""

    spec = spec or {}
    cats = dict(test_ids)
    if len(cats) > 1:
        cats["all"] = [i for v in test_ids.values() for i in v]
    patterns = patterns or tol.patterns(i for v in test_ids.values() for i in v)
    out = {}
    for cat, ids in cats.items():
        if len(set(ids)) < 2:
            continue
        r, c, b = subset(real, ids), subset(fake, ids), subset(base_fake, ids)
        tests = sign_flip_fid_kid(
            r.features,
            r.groups,
            c.features,
            c.groups,
            b.features,
            b.groups,
            kid_degree=spec.get("kid_degree", 3),
            kid_coef0=spec.get("kid_coef0", 1.0),
            patterns=patterns,
        )
        for metric, test in zip(("fid", "kid"), tests):
            out[(cat, metric)] = MarginTest(test, tol.margin(metric), patterns)
    return out


def sign_flip_p_values(
    real, fake, base_fake, test_ids: dict[str, list[str]], tol: Tolerance, spec: dict | None = None
) -> dict[tuple[str, str], float]:
    """(category, metric) -> the own p-value of each of `sign_flip_tests` (not family-wise)."""
    return {k: t.p for k, t in sign_flip_tests(real, fake, base_fake, test_ids, tol, spec).items()}


def baseline_deltas(
    path: Path, baseline: MetricsFile, method: str, candidate: MethodResult, real, fake, tol: Tolerance
) -> dict[tuple[str, str], Delta | None]:
    """Paired candidate - baseline per (category, metric) from the baseline run's feature rows.

    LPIPS pairs through the per-mesh values metrics.json records; FID / KID need the baseline
    run's rows (`harness.paired.run_rows`): without them those rows are unpaired.

    Raises:
        CompareError (a ValueError): the baseline's kept rows are not the baseline's, or its real
            renders are not the candidate's.
    """

    entry = baseline.methods[method]
    lp_b = entry.lpips.per_shape if entry.lpips else None
    lp_c = candidate.lpips.per_shape if candidate.lpips else None
    rows = kept_rows(path, baseline, method)
    if rows is None:
        if lp_b and lp_c and len(lp_b) >= 2:
            return {("-", "lpips"): paired_delta_mean(lp_c, lp_b, tol.resamples, tol.seed, tol.level)}
        return {}
    base_real, base_fake = rows
    check_same_real(real, base_real, "the candidate", str(path))
    spec = baseline.protocol.spec
    return paired_deltas(
        real,
        fake,
        base_fake,
        baseline.dataset.test_ids,
        lp_c,
        lp_b,
        tol.resamples,
        tol.seed,
        tol.level,
        spec.get("kid_degree", 3),
        spec.get("kid_coef0", 1.0),
    )
