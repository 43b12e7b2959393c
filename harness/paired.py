"""`pointuv compare RUN_A RUN_B`: paired differences A - B of FID, KID, LPIPS and the diagnostics between two runs.

Two runs measured under the same protocol (name + checksum), Inception weights and test meshes
(dataset checksum and test ids) render every mesh's real and generated images from the same
cameras, so their numbers are paired: `eval.bootstrap.paired_delta_fid_kid` resamples the meshes
once per replicate for the real set, A and B together, and `eval.bootstrap.sign_flip_fid_kid`
gives each difference a permutation p-value (swap A's and B's rows per mesh; exact under the
null that the two are exchangeable, with no repeated meshes). Runs that differ in any of these are
refused with the reason, except runs under two different protocols (e.g. `authors-v1` and
`pointuv-v1` on the same checkpoints): those are not paired, and the command prints their
Table 1 side by side instead (`harness.side_by_side`).

The per-mesh feature rows come from each run folder: the `features` record of a method (and
`real_features`) in `metrics.json` when the bench wrote one (its sha1 is checked), else the
bench's own layout `features/<set>.npz` beside `metrics.json`. Either way the rows must reproduce
the FID recorded in `metrics.json` for that method, so a stale or foreign file is refused
instead of compared. LPIPS deltas use the per-mesh values recorded in `metrics.json`.

A - B is what `pointuv regress --baseline RUN_B --candidate RUN_A` calls candidate - baseline, and
both draw the same resamples (`gate_resamples`: `gate.resamples` of run A, its bootstrap
seed), so the two commands print the same interval for the same pair. The diagnostics are
compared as the gate reads them (`eval.diagnostics.gated_values`); every row says which
direction is better.

KID deltas are differences of the whole-set unbiased MMD^2 (the value the protocol's subset
estimator averages to; equal to it when N <= the subset size). KID is printed x 10^2.

The command line sits in `harness.cli.compare`, above both kinds of comparison, since it picks
one of them; this module is the paired statistics the report and the regression gate use. It is
over 500 lines because reading two runs' feature rows (and checking they reproduce the recorded
FID), their paired FID / KID / LPIPS deltas and the diagnostics as the gate reads them are one
concept: the pairing of two measured runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pandas as pd

from eval.api import FeatureSet
from eval.bootstrap import Delta, SignFlip, paired_delta_fid_kid, paired_delta_mean, sign_flip_fid_kid, sign_flip_mean
from eval.diagnostics import DIAGNOSTICS, GATED_LABEL, LABELS, SET_METRICS, gated_values, gt_reference
from eval.metrics import fid_from_features
from eval.paper import KID_SCALE
from eval.schema import METRICS_FILE, FeatureFile, MetricsFile, load_metrics
from pointuv.config import moved_keys
from pointuv.errors import PointUVError
from pointuv.io import sha1_file

FEATURES_DIR = "features"
REAL_SET = "real"


class CompareError(PointUVError, ValueError):
    """Two runs (or a run and a candidate) that cannot be compared pairwise, with the reason."""


def set_file_name(name: str) -> str:
    """The file stem `pointuv bench` gives a render set's features (`features/<stem>.npz`)."""
    return name.replace("/", "_").replace("@", "_at_").replace("=", "-")


def metrics_path(path: str | Path) -> Path:
    p = Path(path)
    return p / METRICS_FILE if p.is_dir() else p


# --------------------------------------------------------------------------- feature rows


def load_rows(metrics_path: str | Path, record: FeatureFile | None, set_name: str):
    """The `eval.api.FeatureSet` of one render set of a run, or None when the run kept none.

    Args:
        metrics_path: the run's metrics.json (relative paths resolve against its folder).
        record: the `features` record of metrics.json (None: the bench layout is tried).
        set_name: "real" or a method / sample-set name.

    Raises:
        CompareError: a recorded file whose sha1 differs from the record.
    """
    folder = Path(metrics_path).parent
    path = folder / (record.file if record else f"{FEATURES_DIR}/{set_file_name(set_name)}.npz")
    if not path.is_file():
        return None
    if record is not None and sha1_file(path) != record.sha1:
        raise CompareError(
            f"{path}: sha1 {sha1_file(path)[:12]} is not the {record.sha1[:12]} {metrics_path} records for {set_name!r}"
        )
    return FeatureSet.load(path)


def subset(fs, ids: Sequence[str]):
    """The rows of meshes `ids` of a FeatureSet."""
    keep = np.isin(fs.groups.astype(str), np.asarray(list(ids), dtype=str))
    return type(fs)(fs.features[keep], fs.groups[keep], fs.views[keep], fs.samples[keep])


def check_rows(mf: MetricsFile, where: str, method: str, real, fake) -> None:
    """Refuse feature rows that do not reproduce the FID `where` records for `method`.

    Raises:
        CompareError: naming the file, the category, the recorded and the recomputed FID.
    """
    cats = mf.methods[method].categories
    cat = "all" if "all" in cats else next(iter(cats))
    ids = [i for c, v in mf.dataset.test_ids.items() for i in v if cat == "all" or c == cat]
    r, f = subset(real, ids), subset(fake, ids)
    recorded = cats[cat].fid.value
    got = fid_from_features(r.features, f.features) if min(r.n_images, f.n_images) >= 2 else math.nan
    if not math.isclose(got, recorded, rel_tol=1e-5, abs_tol=1e-6):
        raise CompareError(
            f"{where}: the feature rows kept for {method!r} give FID {got:.6g} on {cat!r}, "
            f"metrics.json records {recorded:.6g}; they are not this run's rows (rerun `pointuv bench`)"
        )


def kept_rows(path: str | Path, mf: MetricsFile, method: str):
    """(real rows, method rows) of a run checked against its metrics.json, or None when the run
    keeps none (e.g. a report's copy of metrics.json).

    Raises:
        CompareError: no such method, or kept rows that do not match the run.
    """
    where = str(metrics_path(path))
    if method not in mf.methods:
        raise CompareError(f"{where}: no method {method!r} (it has: {', '.join(mf.methods) or 'none'})")
    real = load_rows(where, mf.real_features, REAL_SET)
    fake = load_rows(where, mf.methods[method].features, method)
    if real is None or fake is None:
        return None
    check_rows(mf, where, method, real, fake)
    return real, fake


def run_rows(path: str | Path, mf: MetricsFile, method: str):
    """As `kept_rows`, but a run without rows is an error (CompareError)."""
    rows = kept_rows(path, mf, method)
    if rows is None:
        raise CompareError(
            f"{metrics_path(path)}: keeps no per-mesh feature rows for {method!r} or the real set "
            f"(expected beside it under {FEATURES_DIR}/); compare the run folder, not a report copy"
        )
    return rows


# --------------------------------------------------------------------------- pairing


def check_paired(a: MetricsFile, b: MetricsFile, where_a: str, where_b: str) -> None:
    """Refuse two runs whose renders are not paired.

    Raises:
        CompareError: other protocol, Inception weights, test meshes or prepared test files.
    """
    reasons = []
    if (a.protocol.name, a.protocol.checksum) != (b.protocol.name, b.protocol.checksum):
        reasons.append(
            f"protocols differ: {a.protocol.name} (checksum {a.protocol.checksum}) vs "
            f"{b.protocol.name} (checksum {b.protocol.checksum})"
        )
    if a.weights.inception_sha1 != b.weights.inception_sha1:
        reasons.append(
            f"Inception weights differ: sha1 {a.weights.inception_sha1[:12]} vs {b.weights.inception_sha1[:12]}"
        )
    ids_a = {c: sorted(v) for c, v in a.dataset.test_ids.items()}
    ids_b = {c: sorted(v) for c, v in b.dataset.test_ids.items()}
    if ids_a != ids_b:
        only = sorted(set(i for v in ids_a.values() for i in v) ^ set(i for v in ids_b.values() for i in v))
        reasons.append(
            "test meshes differ"
            + (f" ({len(only)} in only one run, e.g. {only[0]})" if only else " (same meshes, other categories)")
            + "; score both on the same prepared test split (`pointuv evaluate --data DATA ...` with the "
            "baseline's DATA, or `pointuv bench --data` on it), or compare their tables unpaired with "
            "`pointuv report`"
        )
    elif a.dataset.checksum != b.dataset.checksum:
        reasons.append(
            f"the test meshes were prepared differently (dataset checksum {a.dataset.checksum} vs "
            f"{b.dataset.checksum}); score both on the same prepared dataset folder"
        )
    if reasons:
        raise CompareError(f"{where_a} and {where_b} are not paired: " + "; ".join(reasons))


def check_same_real(real_a, real_b, where_a: str, where_b: str) -> None:
    """Paired runs render the same real images; their real features must agree (to float noise)."""
    oa = np.lexsort((real_a.views, real_a.groups.astype(str)))
    ob = np.lexsort((real_b.views, real_b.groups.astype(str)))
    same = (
        len(oa) == len(ob)
        and np.array_equal(real_a.groups[oa].astype(str), real_b.groups[ob].astype(str))
        and np.allclose(real_a.features[oa], real_b.features[ob], rtol=1e-3, atol=1e-3)
    )
    if not same:
        raise CompareError(f"{where_a} and {where_b} are not paired: their real renders' features differ")


def paired_deltas(
    real,
    fake_a,
    fake_b,
    test_ids: dict[str, list[str]],
    lpips_a: dict[str, float] | None,
    lpips_b: dict[str, float] | None,
    n_boot: int,
    seed: int,
    level: float = 0.95,
    kid_degree: int = 3,
    kid_coef0: float = 1.0,
) -> dict[tuple[str, str], Delta | None]:
    """Paired A - B per (category, metric): FID and KID per category (+ "all" for several),
    LPIPS over all test meshes as ("-", "lpips") when both per-mesh maps are given.

    A category with fewer than 2 meshes has no interval: its entry is None.
    """
    cats = dict(test_ids)
    if len(cats) > 1:
        cats["all"] = [i for v in test_ids.values() for i in v]
    out: dict[tuple[str, str], Delta | None] = {}
    for cat, ids in cats.items():
        if len(set(ids)) < 2:
            out[(cat, "fid")] = out[(cat, "kid")] = None
            continue
        r, a, b = subset(real, ids), subset(fake_a, ids), subset(fake_b, ids)
        out[(cat, "fid")], out[(cat, "kid")] = paired_delta_fid_kid(
            r.features, r.groups, a.features, a.groups, b.features, b.groups, n_boot, seed, level, kid_degree, kid_coef0
        )
    if lpips_a is not None and lpips_b is not None:
        out[("-", "lpips")] = paired_delta_mean(lpips_a, lpips_b, n_boot, seed, level) if len(lpips_a) >= 2 else None
    return out


def sign_flips(
    real,
    fake_a,
    fake_b,
    test_ids: dict[str, list[str]],
    n_perm: int,
    seed: int,
    kid_degree: int = 3,
    kid_coef0: float = 1.0,
) -> dict[tuple[str, str], SignFlip]:
    """Sign-flip tests of A - B per (category, metric) for FID and KID, over the same categories
    as `paired_deltas` (+ "all" for several); a category with fewer than 2 meshes has none."""
    cats = dict(test_ids)
    if len(cats) > 1:
        cats["all"] = [i for v in test_ids.values() for i in v]
    out: dict[tuple[str, str], SignFlip] = {}
    for cat, ids in cats.items():
        if len(set(ids)) >= 2:
            r, a, b = subset(real, ids), subset(fake_a, ids), subset(fake_b, ids)
            out[(cat, "fid")], out[(cat, "kid")] = sign_flip_fid_kid(
                r.features, r.groups, a.features, a.groups, b.features, b.groups, n_perm, seed, kid_degree, kid_coef0
            )
    return out


def deltas_vs(
    path: str | Path, mf: MetricsFile, reference: str, level: float = 0.95
) -> dict[str, dict[tuple[str, str], Delta | None]] | None:
    """Paired `method - reference` of every other method of one run (the tables' "vs Point-UV"
    column), with the run's own `eval.bootstrap` resamples and bootstrap seed.

    Returns:
        method -> `paired_deltas` entries (FID, KID per category); None when the run keeps no
        feature rows for the reference or the real set. A method without kept rows is left out.

    Raises:
        CompareError: kept rows that do not reproduce the run's recorded FID.
    """
    if reference not in mf.methods:
        return None
    ref = kept_rows(path, mf, reference)
    if ref is None:
        return None
    real, fb = ref
    n_boot = max(int(mf.config.get("eval", {}).get("bootstrap", 1000)), 1)
    spec = mf.protocol.spec
    out = {}
    for name in mf.methods:
        rows = None if name == reference else kept_rows(path, mf, name)
        if rows is not None:
            out[name] = paired_deltas(
                real,
                rows[1],
                fb,
                mf.dataset.test_ids,
                None,
                None,
                n_boot,
                mf.seeds.bootstrap,
                level,
                spec.get("kid_degree", 3),
                spec.get("kid_coef0", 1.0),
            )
    return out


def sign_flips_vs(
    path: str | Path,
    mf: MetricsFile,
    references: Sequence[str],
    category: str,
    extra_sets: Sequence[str] = (),
    tested: Sequence[str] | None = None,
) -> dict[str, dict[str, SignFlip]]:
    """Sign-flip permutation tests of FID(method) - FID(reference) on one category, for every
    method of one run against each reference that keeps feature rows (the tables' p-values).

    Args:
        references: sets to test against (e.g. "pointuv", "noise", "mean-colour"); one without
            kept rows is left out.
        category: a category of the run, or "all" (every test mesh).
        extra_sets: further sample sets with rows in the bench layout (the t_c sweep's
            "pointuv_at_t_c-0.2", ...), tested too.
        tested: the sets to test against each reference; None = every method and extra set.

    Returns:
        reference -> method -> `SignFlip` of the FID difference; the permutation count is the
        run's `eval.bootstrap` (exact when 2^meshes <= it), the seed its bootstrap seed.

    Raises:
        CompareError: kept rows that do not reproduce the run's recorded FID.
    """
    ids = [i for c, v in mf.dataset.test_ids.items() for i in v if category in ("all", c)]
    if len(set(ids)) < 2:
        return {}
    where = str(metrics_path(path))
    rows: dict[str, Any] = {}
    for name in mf.methods:
        kept = kept_rows(path, mf, name)
        if kept is not None:
            rows[name] = kept
    if not rows:
        return {}
    real = subset(next(iter(rows.values()))[0], ids)
    fakes = {name: subset(fake, ids) for name, (_, fake) in rows.items()}
    for name in extra_sets:
        fs = load_rows(where, None, name)
        if fs is not None:
            fakes[name] = subset(fs, ids)
    n_perm = max(int(mf.config.get("eval", {}).get("bootstrap", 1000)), 1)
    spec = mf.protocol.spec
    out: dict[str, dict[str, SignFlip]] = {}
    for ref in references:
        if ref not in fakes:
            continue
        b = fakes[ref]
        out[ref] = {}
        for name, a in fakes.items():
            if name != ref and (tested is None or name in tested):
                out[ref][name] = sign_flip_fid_kid(
                    real.features,
                    real.groups,
                    a.features,
                    a.groups,
                    b.features,
                    b.groups,
                    n_perm,
                    mf.seeds.bootstrap,
                    spec.get("kid_degree", 3),
                    spec.get("kid_coef0", 1.0),
                )[0]
    return out


def fmt_p(p: float | None) -> str:
    """A p-value with 3 decimals ('p 0.016'); '-' without one."""
    return "-" if p is None else f"p {p:.3f}"


def fmt_delta(d: Delta | None, scale: float = 1.0, digits: int = 3) -> str:
    """'+1.234 [-0.5, +2.9]' (A - B and its two-sided interval); '-' without one."""
    if d is None:
        return "-"
    d = d.scaled(scale)
    return f"{d.value:+.{digits}f} [{d.interval.low:+.{digits}f}, {d.interval.high:+.{digits}f}]"


# --------------------------------------------------------------------------- two runs


@dataclass
class Comparison:
    """Paired A - B of every method pair compared."""

    a: str
    b: str
    protocol: str
    rows: list[dict]

    def table(self) -> pd.DataFrame:
        return pd.DataFrame(self.rows)


def gate_resamples(mf: MetricsFile) -> tuple[int, int]:
    """(resamples, seed) the regression gate uses for a run's pairs (`gate.resamples`, recorded
    as `bench.gate_bootstrap` by earlier versions; `eval.bootstrap_seed`): `pointuv compare` uses
    the same, so the two print the same interval for the same pair."""
    gate = moved_keys(mf.config, "metrics file", warn=False).get("gate", {})
    n = gate.get("resamples", mf.config.get("eval", {}).get("bootstrap", 1000))
    return max(int(n), 1), int(mf.seeds.bootstrap)


def diagnostic_rows(ma: str, mb: str, ra, rb, n_boot: int, seed: int, level: float) -> list[dict]:
    """`compare_runs` rows of the diagnostics two methods' results both hold: the per-mesh
    diagnostics as the gate reads them (`eval.diagnostics.gated_values`) with their paired
    A - B (`eval.bootstrap.paired_delta_mean`) and two-sided sign-flip p over the meshes both
    define; the set-level ones (precision ... coverage, SWD) as their point difference."""
    rows = []
    for k, better in {**DIAGNOSTICS, **SET_METRICS}.items():
        rec_a = ra.diagnostics.get(k) if k in DIAGNOSTICS else ra.set_metrics.get(k)
        rec_b = rb.diagnostics.get(k) if k in DIAGNOSTICS else rb.set_metrics.get(k)
        if rec_a is None or rec_b is None or rec_a.value is None or rec_b.value is None:
            continue
        row = {
            "A": ma,
            "B": mb,
            "category": "-",
            "metric": GATED_LABEL.get(k, LABELS[k]) + " (diagnostic)",
            "better": "higher" if better == "higher" else "lower",
        }
        if k in DIAGNOSTICS:
            gt = gt_reference(ra, rb, k)
            va, vb = gated_values(k, rec_a, gt), gated_values(k, rec_b, gt)
            ids = sorted(i for i in set(va) & set(vb) if va[i] is not None and vb[i] is not None)
            if len(ids) >= 2:
                a, b = {i: va[i] for i in ids}, {i: vb[i] for i in ids}
                d = paired_delta_mean(a, b, n_boot, seed, level)
                test = sign_flip_mean(a, b, n_boot, seed)
                rows.append(
                    {
                        **row,
                        "A - B [95% CI]": fmt_delta(d, 1.0, 4),
                        f"one-sided {level:.0%} bounds": f"[{d.lower:+.4f}, {d.upper:+.4f}]",
                        "n_boot": d.interval.n_boot,
                        "sign-flip p (two-sided)": f"{test.p_two_sided():.4f}",
                    }
                )
                continue
        rows.append(
            {
                **row,
                "A - B [95% CI]": f"{rec_a.value - rec_b.value:+.4f} (point)",
                f"one-sided {level:.0%} bounds": "-",
                "n_boot": 0,
                "sign-flip p (two-sided)": "-",
            }
        )
    return rows


def compare_runs(
    path_a: Path,
    path_b: Path,
    pairs: Sequence[tuple[str, str]] | None = None,
    n_boot: int | None = None,
    seed: int | None = None,
    level: float = 0.95,
) -> Comparison:
    """Paired A - B of FID, KID (x 10^2), LPIPS and the diagnostics for each (method in A, method in B).

    A - B is what `pointuv regress --baseline B --candidate A` prints as candidate - baseline,
    with the same resamples (`gate_resamples`), so the two give the same interval for a pair.

    Args:
        pairs: (method of A, method of B); None = every method both runs have, each with itself.
        n_boot, seed: resamples and seed (None: run A's `gate_resamples`).

    Raises:
        CompareError: unpaired runs, a missing method, or missing / mismatched feature rows.
    """
    wa, wb = str(metrics_path(path_a)), str(metrics_path(path_b))
    a, b = load_metrics(path_a), load_metrics(path_b)
    check_paired(a, b, wa, wb)
    if pairs is None:
        pairs = [(m, m) for m in a.methods if m in b.methods]
        if not pairs:
            raise CompareError(f"{wa} and {wb} have no method in common; name them with --methods A_NAME,B_NAME")
    gate_n, gate_seed = gate_resamples(a)
    n_boot = gate_n if n_boot is None else max(int(n_boot), 1)
    seed = gate_seed if seed is None else int(seed)
    spec = a.protocol.spec
    rows = []
    for ma, mb in pairs:
        real_a, fa = run_rows(wa, a, ma)
        real_b, fb = run_rows(wb, b, mb)
        check_same_real(real_a, real_b, wa, wb)
        la, lb = a.methods[ma].lpips, b.methods[mb].lpips
        deltas = paired_deltas(
            real_a,
            fa,
            fb,
            a.dataset.test_ids,
            la.per_shape if la else None,
            lb.per_shape if lb else None,
            n_boot,
            seed,
            level,
            spec.get("kid_degree", 3),
            spec.get("kid_coef0", 1.0),
        )
        tests = sign_flips(
            real_a, fa, fb, a.dataset.test_ids, n_boot, seed, spec.get("kid_degree", 3), spec.get("kid_coef0", 1.0)
        )
        for (cat, metric), d in deltas.items():
            scale = KID_SCALE if metric == "kid" else 1.0
            test = tests.get((cat, metric))
            rows.append(
                {
                    "A": ma,
                    "B": mb,
                    "category": cat,
                    "metric": "KID x1e2" if metric == "kid" else metric.upper(),
                    "better": "higher" if metric == "lpips" else "lower",
                    "A - B [95% CI]": fmt_delta(d, scale),
                    f"one-sided {level:.0%} bounds": "-"
                    if d is None
                    else f"[{d.lower * scale:+.3f}, {d.upper * scale:+.3f}]",
                    "n_boot": 0 if d is None else d.interval.n_boot,
                    "sign-flip p (two-sided)": "-" if test is None else f"{test.p_two_sided():.4f}",
                }
            )
        rows += diagnostic_rows(ma, mb, a.methods[ma], b.methods[mb], n_boot, seed, level)
    return Comparison(wa, wb, f"{a.protocol.name} (checksum {a.protocol.checksum})", rows)
