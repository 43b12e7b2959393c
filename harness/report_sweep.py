"""The condition-truncation sweep (paper Fig. 7) as a table: FID and KID x 10^2 per t_c, the paired
FID difference to the paper's t_c with its sign-flip p, and the sweep's finding worded from those
p-values (`sweep_claim`). The figure itself is `harness.report_figures.tc_sweep_figure`.
"""

from __future__ import annotations

import pandas as pd

from eval.paper import KID_SCALE, PAPER_T_C
from eval.schema import MetricsFile
from harness.paired import fmt_p
from harness.registry import label_of
from harness.report_rows import ALPHA, Table, calibration_rows, fmt, patterns_text


def sweep_set(method: str, t_c: float) -> str:
    """The sample-set name of a t_c sweep point (`harness.plan`; the configured t_c's point is the
    method's own set, which a caller finds by this name having no rows)."""
    return f"{method}@t_c={t_c:g}"


def sweep_table(m: MetricsFile, flips: dict | None = None) -> Table | None:
    """Paper Fig. 7 as numbers: FID and KID x 10^2 per t_c; with `flips` (sample-set name ->
    `SignFlip` against the paper's t_c point) the paired FID difference and its p-value."""
    sw = m.t_c_sweep
    if sw is None:
        return None
    pts = sorted(sw.points, key=lambda p: p.t_c)
    flips = flips or {}
    test_of = lambda p: flips.get(sweep_set(sw.method, p.t_c), flips.get(sw.method))  # noqa: E731
    paper_point = next((p for p in pts if abs(p.t_c - PAPER_T_C) < 1e-9), None)
    column = f"vs t_c = {PAPER_T_C:g}: Δ FID, p"
    rows = []
    for p in pts:
        row = {
            "t_c": f"{p.t_c:.2f}",
            "FID": fmt(p.fid),
            "KID x1e2": fmt(p.kid, KID_SCALE),
            "N": f"{p.n_meshes} meshes / {p.n_fake} img",
        }
        if flips and paper_point is not None:
            t = None if p is paper_point else test_of(p)
            row[column] = (
                "(itself)" if p is paper_point else ("-" if t is None else f"{t.value:+.2f}, {fmt_p(t.p_two_sided())}")
            )
        rows.append(row)
    wide = pd.DataFrame(rows)
    long = pd.DataFrame(
        [
            {
                "method": sw.method,
                "category": sw.category,
                "t_c": p.t_c,
                "fid": p.fid.value,
                "fid_ci_low": p.fid.ci_low,
                "fid_ci_high": p.fid.ci_high,
                "kid_x1e2": p.kid.value * KID_SCALE,
                "kid_x1e2_ci_low": None if p.kid.ci_low is None else p.kid.ci_low * KID_SCALE,
                "kid_x1e2_ci_high": None if p.kid.ci_high is None else p.kid.ci_high * KID_SCALE,
                "n_meshes": p.n_meshes,
                "n_fake": p.n_fake,
            }
            for p in pts
        ]
    )
    notes = [
        f"{label_of(sw.method)} on {sw.category} (the paper picks t_c = {PAPER_T_C:g}); "
        + sweep_claim(pts, paper_point, test_of if flips else None)
    ]
    if flips and paper_point is not None:
        notes.append(
            f"vs t_c = {PAPER_T_C:g}: FID(point) - FID(t_c = {PAPER_T_C:g}) on the same meshes and cameras, "
            f"and the two-sided p-value of a sign-flip permutation test over meshes ({patterns_text({0: flips})})."
        )
    refs = [
        (k, m.methods[k].categories[sw.category]) for k in calibration_rows(m) if sw.category in m.methods[k].categories
    ]
    if refs:
        notes.append(
            "Reference rows on the same meshes (the figure's horizontal lines): "
            + "; ".join(f"{k} FID {fmt(fk.fid)}" for k, fk in refs)
            + "."
        )
    return Table("tc_sweep", "Condition-truncation sweep (Fig. 7)", wide, long, notes)


def sweep_claim(pts, paper_point, test_of) -> str:
    """The t_c sweep's finding, worded from its p-values: which t_c differ in FID from the
    paper's point at p < ALPHA (two-sided sign-flip test), or that none does; the lowest point
    estimate is named only as such. Without tests (no kept rows) nothing is claimed to differ."""
    best = min(pts, key=lambda p: p.fid.value)
    if test_of is None or paper_point is None:
        return (
            f"lowest FID point estimate at t_c = {best.t_c:.2f}; no paired test (the run keeps no per-mesh "
            "feature rows), so no t_c is shown to differ."
        )
    tests = [(p, test_of(p)) for p in pts if p is not paper_point]
    tests = [(p, t) for p, t in tests if t is not None]
    if not tests:
        return f"lowest FID point estimate at t_c = {best.t_c:.2f}; no paired test of the other points."
    differ = [(p, t) for p, t in tests if t.p_two_sided() < ALPHA]
    if not differ:
        p_min, t_min = min(tests, key=lambda x: x[1].p_two_sided())
        return (
            f"no t_c differs in FID from t_c = {PAPER_T_C:g} at p < {ALPHA:g} (smallest p {t_min.p_two_sided():.3f}, "
            f"t_c = {p_min.t_c:.2f}, Δ FID {t_min.value:+.2f}); the lowest point estimate (t_c = {best.t_c:.2f}) "
            "is within the noise."
        )
    listed = ", ".join(f"t_c = {p.t_c:.2f} (Δ FID {t.value:+.2f}, p {t.p_two_sided():.3f})" for p, t in differ)
    lower = [p for p, t in differ if t.value < 0]
    return f"FID differs from t_c = {PAPER_T_C:g} at p < {ALPHA:g} for {listed}" + (
        f"; lower than at t_c = {PAPER_T_C:g} for t_c = {', '.join(f'{p.t_c:.2f}' for p in lower)}."
        if lower
        else f"; none is lower than at t_c = {PAPER_T_C:g}."
    )
