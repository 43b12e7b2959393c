"""Reports: the paper's tables and figures, rebuilt from a run's `metrics.json` alone.

`build_report(run_dir, out_dir)` writes, for Tables 1-3, the t_c sweep and sampling speed,
Markdown / CSV / LaTeX files (pandas); the figures as PNG (`harness.report_figures`); a
`report.md` and one self-contained `index.html` (images embedded as base64) with all of them;
and a copy of `metrics.json` (the regression gate's baseline). Every table states the
protocol name + checksum and N; on ShapeNet with a paper category the paper's published
numbers (`configs/paper/published.yaml`) sit beside the measured ones, otherwise every
output says the numbers are not comparable. Nothing is recomputed here except the paired
"vs Point-UV" differences of Tables 1 and 2 (`harness.compare.deltas_vs`, from the per-mesh feature
rows the run keeps; the report copies those files beside its copy of `metrics.json`, so a
report folder can be compared and gated like the run).

Reference rows (`eval.calibration`: oracle, retrieval, mean colour, noise; role "reference" in
`metrics.json`) close Tables 1-3, each with a footnote saying what it means, and are drawn as
horizontal lines in the t_c figure; they are never ranked with the methods. A method with a
higher FID than the mean-colour row is flagged.

Which table a method sits in and its row label come from the method registry (its role and
label, `harness.registry`); the paper's row orders, categories and KID scale from
`eval.paper`. A method this code has never heard of still lands in the right table.

The page is walked once (`report_sections`: tables, figures, notes, skipped items, times); the
Markdown (`report.md`) and HTML (`index.html`) writers each render that one list.

CLI: `pointuv report RUN_DIR [--out DIR]`.

The module is one concept (tables from one metrics.json, and their writers) and is longer than
the others because every table's paired columns (Δ and sign-flip p) are assembled here, next to
the cells they fill; the statistics themselves live in `eval.bootstrap` / `harness.compare`.
"""

from __future__ import annotations

import base64
import html
import io
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from eval.bootstrap import paired_delta_mean, sign_flip_mean
from eval.paper import (
    KID_SCALE,
    NOT_MEASURABLE,
    PAPER_T_C,
    TABLE1_ORDER,
    TABLE2_ORDER,
    TABLE3_ORDER,
    load_published,
    ordered,
    paper_category,
)
from eval.schema import METRICS_FILE, Estimate, MetricsFile, load_metrics
from harness import report_figures as rf
from harness import report_layout as lay
from harness.compare import CompareError, deltas_vs, fmt_delta, fmt_p, sign_flips_vs
from harness.registry import in_ablation_table, label_of
from harness.report_diagnostics import diagnostics_table, set_metric_flips
from harness.report_rows import (
    ALPHA,
    MEAN_COLOUR,
    NOISE,
    SEPARATION_LABEL,
    VS_METHOD,
    Table,
    calibration_notes,
    calibration_rows,
    delta_rows,
    paper_only_rows,
    row_label,
    row_role,
    worse_than_mean_colour,
)
from pointuv.io import atomic_write_text
from pointuv.outdir import claim_output_dir, head_holds

# --------------------------------------------------------------------------- formatting


def fmt(e: Estimate | None, scale: float = 1.0, digits: int = 2) -> str:
    """'9.88 [8.10, 11.20]' (value and bootstrap interval), '-' when absent."""
    if e is None:
        return "-"
    e = e.scaled(scale)
    if e.ci_low is None or e.ci_high is None:
        return f"{e.value:.{digits}f}"
    return f"{e.value:.{digits}f} [{e.ci_low:.{digits}f}, {e.ci_high:.{digits}f}]"


def _num(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def categories_of(m: MetricsFile) -> list[str]:
    """Categories in the order tables show them: the dataset's, then "all" if measured."""
    seen = {c for r in m.methods.values() for c in r.categories}
    cats = [c for c in m.dataset.categories if c in seen]
    cats += sorted(c for c in seen if c not in cats and c != "all")
    if "all" in seen and len(cats) != 1:
        cats.append("all")
    return cats


def paper_comparable(m: MetricsFile, category: str) -> bool:
    return m.dataset.paper_comparable and paper_category(category)


# --------------------------------------------------------------------------- tables


def _fid_kid_table(
    m: MetricsFile,
    published: dict[str, Any],
    methods: list[str],
    table: str,
    paper_key: str,
    name: str,
    title: str,
    deltas: dict | None = None,
    flips: dict | None = None,
) -> Table:
    cats = categories_of(m)
    main_cat = cats[-1] if cats else "all"  # "all", or the one category
    calib = calibration_rows(m)
    flips = flips or {}
    separation = [ref for ref in (NOISE, MEAN_COLOUR) if ref in flips]
    methods = [k for k in methods if k not in calib] + calib
    wide_rows, long_rows = [], []
    for k in methods:
        res = m.methods.get(k)
        row: dict[str, str] = {"method": row_label(m, k, table)}
        for c in cats:
            fk = res.categories.get(c) if res else None
            paper = published[paper_key].get(c, {}).get(k) if paper_comparable(m, c) else None
            row[f"{c} FID"] = fmt(fk.fid) if fk else ("not implemented" if row_role(m, k) == "reference" else "-")
            row[f"{c} KID x1e2"] = fmt(fk.kid, KID_SCALE) if fk else "-"
            if paper_comparable(m, c):
                row[f"{c} FID (paper)"] = _num(paper["fid"]) if paper else "-"
                row[f"{c} KID x1e2 (paper)"] = _num(paper["kid"]) if paper else "-"
            row[f"{c} N"] = f"{fk.n_meshes} meshes / {fk.n_fake} img" if fk else "-"
            for metric, scale in (("fid", 1.0), ("kid", KID_SCALE)):
                est = getattr(fk, metric) if fk else None
                if est is None and paper is None:
                    continue
                est = est.scaled(scale) if est else None
                long_rows.append(
                    {
                        "method": k,
                        "category": c,
                        "metric": metric if metric == "fid" else "kid_x1e2",
                        "value": est.value if est else None,
                        "ci_low": est.ci_low if est else None,
                        "ci_high": est.ci_high if est else None,
                        "bootstrap": est.bootstrap if est else None,
                        "n_meshes": fk.n_meshes if fk else None,
                        "n_real": fk.n_real if fk else None,
                        "n_fake": fk.n_fake if fk else None,
                        "paper": paper[metric] if paper else None,
                    }
                )
        if deltas is not None:
            d = deltas.get(k, {})
            cell = "(itself)" if k == VS_METHOD else fmt_delta(d.get((main_cat, "fid")), digits=2)
            test = flips.get(VS_METHOD, {}).get(k)
            row[f"vs Point-UV: {main_cat} Δ FID [95% CI], p"] = (
                cell if test is None else f"{cell}, {fmt_p(test.p_two_sided())}"
            )
            if test is not None:
                long_rows.append(
                    {
                        "method": k,
                        "category": main_cat,
                        "metric": f"p_fid_vs_{VS_METHOD}",
                        "value": test.p_two_sided(),
                        "permutations": len(test.null),
                        "exact": test.exact,
                    }
                )
            long_rows += delta_rows(k, d, fk_of=lambda c, r=res: r.categories.get(c) if r else None)
        if separation:
            ps = [flips[ref].get(k) for ref in separation]
            row[f"better than {' / '.join(SEPARATION_LABEL[r] for r in separation)}: p"] = " / ".join(
                "-" if t is None else f"{t.p_better():.3f}" for t in ps
            )
            long_rows += [
                {
                    "method": k,
                    "category": main_cat,
                    "metric": f"p_better_than_{ref}",
                    "value": t.p_better(),
                    "permutations": len(t.null),
                    "exact": t.exact,
                }
                for ref, t in zip(separation, ps)
                if t is not None
            ]
        if calib:
            worse = worse_than_mean_colour(m, k)
            flag = [f"worse than mean colour ({', '.join(worse)})"] if worse else []
            noise = flips.get(NOISE, {}).get(k)
            if noise is not None and row_role(m, k) != "reference" and noise.p_better() > ALPHA:
                flag.append(f"not clearly better than noise (p {noise.p_better():.3f})")
            row["flag"] = "; ".join(flag)
        wide_rows.append(row)
    views = m.protocol.spec.get("views", "?")
    notes = [
        "FID and KID x 10^2 with 95 % bootstrap intervals over meshes; lower is better.",
        f"N = test meshes / generated images ({views} protocol views each).",
        "Resampling meshes with replacement repeats some, which raises FID and KID, so at small N the "
        "percentile interval can sit above the point estimate.",
    ]
    refs = [label_of(k) for k in methods if row_role(m, k) == "reference" and k not in calib]
    if refs:
        notes.append(
            f"{', '.join(refs)} {'has' if len(refs) == 1 else 'have'} no implementation here: "
            "a reference row with the paper's numbers only."
        )
    if deltas is not None:
        notes.append(
            f"vs Point-UV: paired difference method - Point-UV on {main_cat} (same meshes, cameras and "
            "resampled meshes for both; `pointuv compare`), with its 95 % paired bootstrap interval; "
            "negative = better than Point-UV. The CSV has Δ FID and Δ KID x 10^2 per category."
        )
        if VS_METHOD in flips:
            notes.append(
                f"p: two-sided p-value of a sign-flip permutation test over meshes (`eval.bootstrap."
                f"sign_flip_fid_kid`: each mesh's two render sets swapped or not; {_patterns(flips)}) of the "
                "FID difference; exact under the null that the two methods are exchangeable per mesh."
            )
    elif VS_METHOD in m.methods:
        notes.append("vs Point-UV: not shown, the run keeps no per-mesh feature rows (features/).")
    if separation:
        notes.append(
            f"better than {' / '.join(SEPARATION_LABEL[r] for r in separation)}: one-sided sign-flip p-value "
            f'of "FID on {main_cat} is lower than the reference row\'s" (same test as above); at most '
            f"{ALPHA:g} = clearly better. The smallest possible p is {_p_floor(flips)}."
        )
    flagged = [row_label(m, k, table) for k in methods if worse_than_mean_colour(m, k)]
    if flagged:
        notes.append(
            f"FLAG: {', '.join(flagged)} {'is' if len(flagged) == 1 else 'are'} worse (higher FID) than "
            "the mean-colour reference row in the categories the flag column names."
        )
    unclear = [
        row_label(m, k, table)
        for k in methods
        if row_role(m, k) != "reference"
        and flips.get(NOISE, {}).get(k) is not None
        and flips[NOISE][k].p_better() > ALPHA
    ]
    if unclear:
        notes.append(
            f"FLAG: {', '.join(unclear)} {'is' if len(unclear) == 1 else 'are'} not clearly better than "
            f"the noise row (sign-flip p > {ALPHA:g})."
        )
    if calib:
        notes.append("Reference rows calibrate the scale and are never ranked with the methods:")
        notes += calibration_notes(m, calib)
    return Table(name, title, pd.DataFrame(wide_rows), pd.DataFrame(long_rows), notes)


def table1(m: MetricsFile, published: dict[str, Any], deltas: dict | None = None, flips: dict | None = None) -> Table:
    """Paper Table 1: FID / KID x 10^2 per category of every comparison method (registry role),
    the paper-only reference rows, then the measured reference rows; "vs Point-UV" Δ when
    `deltas` (`harness.compare.deltas_vs`) is given."""
    measured = [k for k in m.methods if row_role(m, k) == "comparison"]
    methods = ordered(measured + paper_only_rows(), TABLE1_ORDER)
    return _fid_kid_table(
        m,
        published,
        methods,
        "comparison",
        "table1",
        "table1",
        "Table 1: comparison with existing works",
        deltas,
        flips,
    )


def table2(m: MetricsFile, published: dict[str, Any], deltas: dict | None = None, flips: dict | None = None) -> Table:
    """Paper Table 2: every ablation (registry role) and the comparison methods that are one of
    the paper's ablation rows (an `ablation_label`: w/o coarse stage = uv-diffusion, ours), then
    the measured reference rows."""
    measured = [k for k in m.methods if row_role(m, k) != "reference" and in_ablation_table(k)]
    methods = ordered(measured, TABLE2_ORDER)
    return _fid_kid_table(
        m, published, methods, "ablation", "table2", "table2", "Table 2: ablation studies", deltas, flips
    )


def table3(m: MetricsFile, published: dict[str, Any]) -> Table:
    """Paper Table 3: LPIPS diversity per method, with the paired difference to Point-UV (per-mesh
    bootstrap interval and sign-flip p); the user-study column cannot be measured."""
    calib = [k for k in calibration_rows(m) if m.methods[k].lpips is not None]
    with_lpips = [k for k, r in m.methods.items() if r.lpips is not None and k not in calib]
    methods = ordered(with_lpips + paper_only_rows(), TABLE3_ORDER) + calib
    cat = m.dataset.categories[0] if len(m.dataset.categories) == 1 else "all"
    comparable = paper_comparable(m, cat)
    ref = m.methods.get(VS_METHOD)
    ref_lp = ref.lpips if ref is not None and ref.lpips is not None and len(ref.lpips.per_shape) >= 2 else None
    wide_rows, long_rows = [], []
    for k in methods:
        lp = m.methods[k].lpips if k in m.methods else None
        paper = published["table3"].get(cat, {}).get(k) if comparable else None
        row = {
            "method": row_label(m, k),
            "LPIPS": fmt(lp.mean, digits=3) if lp else ("not implemented" if row_role(m, k) == "reference" else "-"),
            "preference": NOT_MEASURABLE,
        }
        if comparable:
            row["LPIPS (paper)"] = _num(paper["lpips"], 3) if paper else "-"
            row["preference (paper)"] = f"{paper['preference']:.1f} %" if paper else "-"
        row["N"] = f"{lp.n_meshes} meshes x {lp.samples} samples x {lp.views} views" if lp else "-"
        if ref_lp is not None:
            d, t = lpips_vs(m, lp, ref_lp) if lp is not None and k != VS_METHOD else (None, None)
            row["vs Point-UV: Δ LPIPS [95% CI], p"] = (
                "(itself)" if k == VS_METHOD else "-" if d is None else f"{fmt_delta(d)}, {fmt_p(t.p_two_sided())}"
            )
            if d is not None:
                long_rows.append(
                    {
                        "method": k,
                        "category": cat,
                        "metric": "delta_lpips_vs_pointuv",
                        "value": d.value,
                        "ci_low": d.interval.low,
                        "ci_high": d.interval.high,
                        "n_meshes": lp.n_meshes,
                        "p_two_sided": t.p_two_sided(),
                        "permutations": len(t.null),
                        "exact": t.exact,
                    }
                )
        wide_rows.append(row)
        if lp or paper:
            long_rows.append(
                {
                    "method": k,
                    "category": cat,
                    "metric": "lpips",
                    "value": lp.mean.value if lp else None,
                    "ci_low": lp.mean.ci_low if lp else None,
                    "ci_high": lp.mean.ci_high if lp else None,
                    "n_meshes": lp.n_meshes if lp else None,
                    "samples": lp.samples if lp else None,
                    "views": lp.views if lp else None,
                    "paper": paper["lpips"] if paper else None,
                    "paper_preference": paper["preference"] if paper else None,
                }
            )
    notes = [
        "LPIPS diversity: mean pairwise LPIPS among the samples of each mesh, same views; higher = more diverse.",
        "The user-study preference column of the paper cannot be measured by a program.",
    ]
    if ref_lp is not None:
        notes.append(
            "vs Point-UV: paired difference of the per-mesh LPIPS (method - Point-UV, same meshes and views) "
            "with its 95 % bootstrap interval over meshes and the two-sided p of a sign-flip permutation "
            "test over meshes (`eval.bootstrap.sign_flip_mean`); negative = less diverse than Point-UV."
        )
    if calib:
        notes += ["Reference rows (never ranked with the methods):"] + calibration_notes(m, calib)
    return Table("table3", f"Table 3: LPIPS diversity ({cat})", pd.DataFrame(wide_rows), pd.DataFrame(long_rows), notes)


def lpips_vs(m: MetricsFile, lp, ref_lp):
    """(paired bootstrap Delta, SignFlip) of per-mesh LPIPS `lp` - `ref_lp`, with the run's
    bootstrap count and seed; (None, None) when the two do not cover the same meshes."""
    if set(lp.per_shape) != set(ref_lp.per_shape) or len(lp.per_shape) < 2:
        return None, None
    n = max(int(m.config.get("eval", {}).get("bootstrap", 1000)), 1)
    return (
        paired_delta_mean(lp.per_shape, ref_lp.per_shape, n, m.seeds.bootstrap),
        sign_flip_mean(lp.per_shape, ref_lp.per_shape, n, m.seeds.bootstrap),
    )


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
            f"and the two-sided p-value of a sign-flip permutation test over meshes ({_patterns({0: flips})})."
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


def speed_table(m: MetricsFile, published: dict[str, Any]) -> Table | None:
    rows = [
        (k, r.sample_seconds_per_mesh)
        for k, r in m.methods.items()
        if r.sample_seconds_per_mesh is not None and row_role(m, k) != "reference"
    ]
    if not rows:
        return None
    claim = published.get("speed", {})
    wide = pd.DataFrame([{"method": label_of(k), "s / mesh (sampling, this machine)": f"{s:.2f}"} for k, s in rows])
    long = pd.DataFrame([{"method": k, "sample_seconds_per_mesh": s} for k, s in rows])
    notes = [
        f"Paper claim: {claim.get('pointuv_seconds_per_mesh', '?')} s per textured mesh (conditional, GPU, "
        f"full scale) vs Text2Mesh ~{claim.get('text2mesh_seconds_per_mesh', '?')} s; measured here at this "
        "run's sizes and step counts, on this machine."
    ]
    return Table("speed", "Sampling time", wide, long, notes)


def all_tables(
    m: MetricsFile,
    published: dict[str, Any],
    deltas: dict | None = None,
    flips: dict | None = None,
    sweep_flips: dict | None = None,
    set_flips: dict | None = None,
) -> list[Table]:
    """Every table; `flips` (`paired_tests`) adds the sign-flip p-values to Tables 1 and 2,
    `sweep_flips` (method -> SignFlip vs the configured t_c) to the sweep table."""

    tables = [
        table1(m, published, deltas, flips),
        table2(m, published, deltas, flips),
        diagnostics_table(m, set_flips),
        table3(m, published),
    ]
    return [t for t in tables if t is not None] + [
        t for t in (sweep_table(m, sweep_flips), speed_table(m, published)) if t is not None
    ]


# --------------------------------------------------------------------------- writers


def to_markdown(df: pd.DataFrame) -> str:
    """GitHub-flavoured Markdown table (pandas' own needs `tabulate`)."""
    cols = [str(c) for c in df.columns]
    esc = lambda s: str(s).replace("|", "\\|")  # noqa: E731
    lines = ["| " + " | ".join(map(esc, cols)) + " |", "| " + " | ".join("---" for _ in cols) + " |"]
    lines += ["| " + " | ".join(esc(v) for v in row) + " |" for row in df.astype(str).itertuples(index=False)]
    return "\n".join(lines)


def _header(m: MetricsFile, t: Table) -> list[str]:
    return m.header_lines() + t.notes


def write_table(t: Table, m: MetricsFile, out_dir: Path) -> list[Path]:
    """`<name>.md`, `<name>.csv` (numeric, long form, '#' comment header), `<name>.tex`."""
    head = _header(m, t)
    compact, details = lay.split_columns(t.wide)
    md = (
        f"### {t.title}\n\n"
        + to_markdown(compact)
        + "\n\n"
        + (f"Details:\n\n{to_markdown(details)}\n\n" if details is not None else "")
        + "".join(f"_{h}_  \n" for h in head)
    )
    csv = "".join(f"# {h}\n" for h in head) + t.long.to_csv(index=False)
    caption = f"{t.title}. " + " ".join(head)
    tex = "".join(f"% {h}\n" for h in head) + compact.to_latex(
        index=False, caption=caption, label=f"tab:{t.name}", escape=True
    )
    return [
        atomic_write_text(out_dir / f"{t.name}.md", md),
        atomic_write_text(out_dir / f"{t.name}.csv", csv),
        atomic_write_text(out_dir / f"{t.name}.tex", tex),
    ]


FIGURES = {
    "methods": ("FID / KID / LPIPS per method, with intervals", lambda m, d: rf.methods_figure(m)),
    "tc_sweep": ("Condition truncation (Fig. 7)", lambda m, d: rf.tc_sweep_figure(m)),
    "lpips_style": ("LPIPS with vs without style guidance (Fig. 8)", lambda m, d: rf.lpips_style_figure(m)),
    "gallery": ("Gallery", rf.gallery_figure),
    "varieties": ("Varieties of texture images (Fig. 6)", rf.varieties_figure),
    "style_clusters": ("Samples across style clusters (Fig. 5)", rf.style_clusters_figure),
    "style_samples": ("Efficacy of style guidance", rf.style_samples_figure),
    "training_curves": ("Training curves (loss per stage vs step)", rf.training_curves_figure),
}


def paired_tests(metrics_path: Path, m: MetricsFile) -> tuple[dict, dict]:
    """The sign-flip tests the tables show (`harness.compare.sign_flips_vs`), from the kept rows.

    Returns:
        (flips, sweep_flips): flips = reference (Point-UV, noise, mean colour) -> method ->
        SignFlip on the tables' main category; sweep_flips = sweep sample set -> SignFlip
        against the point at the paper's t_c, on the sweep's category.
    """
    cats = categories_of(m)
    flips = sign_flips_vs(metrics_path, m, [VS_METHOD, NOISE, MEAN_COLOUR], cats[-1] if cats else "all")
    sw = m.t_c_sweep
    if sw is None:
        return flips, {}
    sets = [sweep_set(sw.method, p.t_c) for p in sw.points]
    ref = sweep_set(sw.method, PAPER_T_C)
    found = sign_flips_vs(metrics_path, m, [ref, sw.method], sw.category, extra_sets=sets, tested=sets)
    ref = ref if ref in found else sw.method
    return flips, found.get(ref, {})


def _patterns(flips: dict) -> str:
    """'all 64 swap patterns' or '100 random swap patterns' of the tests in `flips`."""
    t = next((t for d in flips.values() for t in d.values()), None)
    if t is None:
        return "no tests"
    return f"all {len(t.null)} swap patterns" if t.exact else f"{len(t.null)} random swap patterns"


def _p_floor(flips: dict) -> str:
    t = next((t for d in flips.values() for t in d.values()), None)
    if t is None:
        return "-"
    return f"{1 / len(t.null):.3f}" if t.exact else f"{1 / (1 + len(t.null)):.3f}"


@dataclass
class Report:
    out_dir: Path
    tables: list[Table]
    figures: dict[str, Path]  # name -> PNG
    missing: dict[str, str]  # figure name -> why it is absent
    files: list[Path]


def _is_legacy_report(d: Path) -> bool:
    """A report an earlier version wrote before the ownership marker: its own title inside
    report.md or index.html (`write_markdown`, `write_html`), not merely files of those names."""
    return head_holds(d / "report.md", "# pointuv report: ") or head_holds(d / "index.html", "<title>pointuv report: ")


def build_report(run_dir: str | Path, out_dir: str | Path | None = None, published: str | Path | None = None) -> Report:
    """Write every table and figure of a run (see module docstring). Returns what was written.

    Args:
        run_dir: a run folder holding `metrics.json` (artifact paths are relative to it), or
            the metrics file itself.
        out_dir: where to write; default `<run_dir>/report`.
    """
    src = Path(run_dir)
    m = load_metrics(src)
    metrics_path = src / METRICS_FILE if src.is_dir() else src
    run = metrics_path.parent
    out = claim_output_dir(Path(out_dir) if out_dir else run / "report", "report", legacy=_is_legacy_report)
    pub = load_published(published)
    files: list[Path] = []
    try:
        deltas = deltas_vs(metrics_path, m, VS_METHOD)
        flips, sweep_flips = paired_tests(metrics_path, m) if deltas is not None else ({}, {})
    except CompareError as e:
        raise CompareError(f"report of {metrics_path}: {e}") from None
    tables = ranked_tables(
        metrics_path,
        m,
        all_tables(
            m, pub, deltas, flips, sweep_flips, set_metric_flips(metrics_path, m) if deltas is not None else None
        ),
        deltas is not None,
    )
    for t in tables:
        files += write_table(t, m, out)
    figures: dict[str, Path] = {}
    missing: dict[str, str] = {}
    for name, (_, make) in FIGURES.items():
        try:
            fig = make(m, run)
        except rf.MissingArtifact as e:
            missing[name] = str(e)
            continue
        if fig is None:
            missing[name] = "the run measured nothing this figure shows"
            continue
        figures[name] = rf.save_figure(fig, out / "figures" / f"{name}.png")
        files.append(figures[name])
    sections = report_sections(m, tables, figures, missing)
    files.append(atomic_write_text(out / "report.md", _report_md(m, sections, out)))
    files.append(atomic_write_text(out / "index.html", _report_html(m, sections)))
    if metrics_path.resolve() != (out / METRICS_FILE).resolve():
        from pointuv.io import atomic_path

        with atomic_path(out / METRICS_FILE) as tmp:
            shutil.copyfile(metrics_path, tmp)
        files.append(out / METRICS_FILE)
        files += copy_feature_files(m, run, out)
    return Report(out, tables, figures, missing, files)


def ranked_tables(metrics_path: Path, m: MetricsFile, tables: list[Table], paired: bool) -> list[Table]:
    """Tables 1-2 with their best method (and ties under the paired test, when the run keeps
    feature rows) marked on the main category, Table 3 with its highest LPIPS (`harness.report_layout`)."""
    cats = categories_of(m)
    main = cats[-1] if cats else "all"
    out = []
    for t in tables:
        if t.name in ("table1", "table2"):
            best = lay.best_key(m, t.long, main)
            t = lay.mark_best(t, m, main, lay.best_tests(metrics_path, m, best, main) if paired else None)
        elif t.name == "table3":
            t = lay.mark_best(t, m, main, None, metric="lpips", higher=True)
        out.append(t)
    return out


def copy_feature_files(m: MetricsFile, run: Path, out: Path) -> list[Path]:
    """Copy the feature files `m` records (real set and every row) from `run` to the same relative
    paths under `out`, so the report's copy of metrics.json keeps its paired rows (`pointuv
    compare`, `pointuv regress`). A recorded file missing from the run is skipped (the copy then
    keeps no rows for it, as `harness.compare.kept_rows` reports)."""
    from pointuv.io import atomic_path

    records = [m.real_features] + [r.features for r in m.methods.values()]
    written = []
    for rec in dict.fromkeys(r.file for r in records if r is not None):
        src, dst = run / rec, out / rec
        if not src.is_file() or src.resolve() == dst.resolve():
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(dst) as tmp:
            shutil.copyfile(src, tmp)
        written.append(dst)
    return written


@dataclass
class Section:
    """One section of the report page, as both writers show it.

    kind "table": `frame` is the table's wide frame (`stem` its files); "heading": a title
    only; "figure": `image` is the PNG or None (`missing` says why); "list": `items` are its
    bullet lines; "timings": `frame` is the seconds per stage.
    """

    kind: str
    title: str
    anchor: str = ""
    notes: list[str] = field(default_factory=list)
    frame: pd.DataFrame | None = None
    stem: str = ""
    image: Path | None = None
    missing: str = ""
    items: list[str] = field(default_factory=list)


def report_sections(
    m: MetricsFile, tables: list[Table], figures: dict[str, Path], missing: dict[str, str]
) -> list[Section]:
    """The report's sections in page order: tables, figures, notes, skipped items, time per stage."""
    out = [Section("table", t.title, t.name, list(t.notes), t.wide, t.name) for t in tables]
    out.append(Section("heading", "Figures"))
    out += [
        Section("figure", title, f"fig-{name}", image=figures.get(name), missing=missing.get(name, ""))
        for name, (title, _) in FIGURES.items()
    ]
    if m.notes:
        out.append(Section("list", "Notes", items=list(m.notes)))
    if m.skipped:
        out.append(Section("list", "Skipped items", items=[f"{s.stage}: {s.item}: {s.reason}" for s in m.skipped]))
    if m.timings:
        out.append(
            Section(
                "timings",
                "Time per stage",
                frame=pd.DataFrame([{"stage": k, "seconds": f"{v:.1f}"} for k, v in m.timings.items()]),
            )
        )
    return out


def _report_md(m: MetricsFile, sections: list[Section], out: Path) -> str:
    parts = [f"# pointuv report: {m.run_name}\n", *(f"- {h}" for h in m.header_lines()), ""]
    for sec in sections:
        if sec.kind == "heading":
            parts.append(f"## {sec.title}\n")
        elif sec.kind == "table":
            compact, details = lay.split_columns(sec.frame)
            parts += [f"## {sec.title}\n", to_markdown(compact), ""]
            parts += ["Details:", "", to_markdown(details), ""] if details is not None else []
            parts += [
                *(f"_{n}_  " for n in sec.notes),
                "",
                f"Files: `{sec.stem}.md`, `{sec.stem}.csv`, `{sec.stem}.tex`\n",
            ]
        elif sec.kind == "figure":
            body = (
                f"![{sec.title}]({sec.image.relative_to(out).as_posix()})"
                if sec.image is not None
                else f"_not drawn: {sec.missing}_"
            )
            parts.append(f"### {sec.title}\n\n{body}\n")
        elif sec.kind == "list":
            parts.append(f"## {sec.title}\n\n" + "\n".join(f"- {x}" for x in sec.items) + "\n")
    timings = next((sec for sec in sections if sec.kind == "timings"), None)
    if timings is not None:
        total = pd.DataFrame([{"stage": "total", "seconds": f"{sum(m.timings.values()):.1f}"}])
        frame = pd.concat([timings.frame, total], ignore_index=True)
        parts.append(f"### {timings.title}\n\n" + to_markdown(frame) + "\n")
    else:
        parts.append("")
    return "\n".join(parts) + "\n"


_CSS = """
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1200px;color:#222}
table.metrics{border-collapse:collapse;margin:0.5em 0 1.5em;font-size:13px}
table.metrics th,table.metrics td{border:1px solid #ccc;padding:3px 7px;text-align:left}
table.metrics th{background:#f3f3f3}
.note{color:#555;font-size:12px;margin:0}
.warn{background:#fff3cd;border:1px solid #e0c36a;padding:6px 10px;margin:0.5em 0}
img.figure{max-width:100%;border:1px solid #ddd;margin:0.5em 0 1.5em}
nav.toc{border:1px solid #ddd;padding:4px 12px;margin:1em 0;font-size:13px}
details{margin:0 0 1em}
"""


def _png_data_uri(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode()


def _report_html(m: MetricsFile, sections: list[Section]) -> str:
    e = html.escape
    warn = [h for h in m.header_lines() if "uncalibrated" in h or "comparable" in h]
    body = io.StringIO()
    body.write(f"<h1>pointuv report: {e(m.run_name)}</h1>\n")
    body.write("".join(f'<div class="warn">{e(w)}</div>\n' for w in warn))
    body.write("<ul>" + "".join(f"<li>{e(h)}</li>" for h in m.header_lines() if h not in warn) + "</ul>\n")
    body.write(
        lay.html_toc(
            [
                (sec.anchor, sec.title)
                for sec in sections
                if sec.kind == "table" or (sec.kind == "figure" and sec.image is not None)
            ]
        )
    )
    for sec in sections:
        if sec.kind == "heading":
            body.write(f"<h2>{e(sec.title)}</h2>\n")
        elif sec.kind == "table":
            body.write(f'<h2 id="{sec.anchor}">{e(sec.title)}</h2>\n')
            body.write(
                lay.html_table(
                    sec.frame,
                    sec.notes,
                    lambda df: df.to_html(index=False, classes="metrics", border=0, escape=True) + "\n",
                )
            )
        elif sec.kind == "figure":
            body.write(f'<h3 id="{sec.anchor}">{e(sec.title)}</h3>\n')
            if sec.image is not None:
                body.write(f'<img class="figure" alt="{e(sec.title)}" src="{_png_data_uri(sec.image)}">\n')
            else:
                body.write(f'<p class="note">not drawn: {e(sec.missing)}</p>\n')
        elif sec.kind == "list":
            body.write(f"<h2>{e(sec.title)}</h2><ul>" + "".join(f"<li>{e(x)}</li>" for x in sec.items) + "</ul>\n")
        elif sec.kind == "timings":
            body.write(f"<h2>{sec.title}</h2>\n" + sec.frame.to_html(index=False, classes="metrics", border=0) + "\n")
    return (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>pointuv report: {e(m.run_name)}</title><style>{_CSS}</style></head>\n"
        f"<body>\n{body.getvalue()}</body></html>\n"
    )
