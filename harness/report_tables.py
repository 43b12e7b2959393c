"""The paper's tables as frames, from one run's `metrics.json`: Tables 1 and 2 (FID / KID per
category) and the sampling time here, Table 1b (`harness.report_diagnostics`), Table 3
(`harness.report_lpips`) and the t_c sweep (`harness.report_sweep`) beside; every table in page
order (`all_tables`), the sign-flip tests they show (`paired_tests`) and the best row of each
(`ranked_tables`).

A table is a `Table`: a wide frame of formatted strings for reading (Markdown, LaTeX, HTML) and a
long numeric frame for the CSV, with its notes. Tables 1 and 2 are built by a row builder
(`fid_kid_row`: one wide row per method), a long-row builder (`fid_kid_long_rows`: that method's
CSV rows) and a note builder (`fid_kid_notes`), over one frozen `FidKidView` of what the table
shows of the run. Their paired "vs Point-UV" columns are read from `harness.paired`, not
computed here. The files and the page are written by `harness.report`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from eval.paper import KID_SCALE, PAPER_T_C, TABLE1_ORDER, TABLE2_ORDER, ordered
from eval.schema import MetricsFile
from harness import report_layout as lay
from harness.paired import fmt_delta, fmt_p, sign_flips_vs
from harness.registry import in_ablation_table, label_of
from harness.report_diagnostics import diagnostics_table
from harness.report_lpips import table3
from harness.report_rows import (
    ALPHA,
    MEAN_COLOUR,
    NOISE,
    SEPARATION_LABEL,
    VS_LABEL,
    VS_METHOD,
    Table,
    calibration_notes,
    calibration_rows,
    categories_of,
    delta_rows,
    fmt,
    fmt_num,
    p_floor_text,
    paper_comparable,
    paper_only_rows,
    patterns_text,
    row_label,
    row_role,
    worse_than_mean_colour,
)
from harness.report_sweep import sweep_set, sweep_table

# --------------------------------------------------------------------------- Tables 1 and 2


@dataclass(frozen=True)
class FidKidView:
    """What one FID / KID table (paper Table 1 or 2) shows of a run.

    `methods` are its rows in order, the measured reference rows (`calib`) last; `cats` the
    categories in column order and `main_cat` the one the paired columns test ("all", or the
    only category). `deltas` is method -> {(category, metric): Delta} (`harness.paired.deltas_vs`),
    None when the run keeps no per-mesh feature rows; `flips` is reference -> method ->
    `SignFlip` (`paired_tests`), and `separation` the reference rows among its keys (noise, mean
    colour) every method is tested against.
    """

    m: MetricsFile
    published: dict[str, Any]
    name: str  # file stem, also the table's key in published.yaml: "table1", "table2"
    labels: str  # which registry row labels: "comparison" or "ablation"
    methods: list[str]
    cats: list[str]
    main_cat: str
    calib: list[str]
    deltas: dict | None
    flips: dict
    separation: list[str]

    def paper(self, method: str, category: str) -> dict | None:
        """The paper's {"fid", "kid"} of `method` on `category`; None where not comparable or absent."""
        if not paper_comparable(self.m, category):
            return None
        return self.published[self.name].get(category, {}).get(method)

    def separation_names(self) -> str:
        return " / ".join(SEPARATION_LABEL[r] for r in self.separation)


def fid_kid_view(
    m: MetricsFile,
    published: dict[str, Any],
    methods: list[str],
    name: str,
    labels: str,
    deltas: dict | None = None,
    flips: dict | None = None,
) -> FidKidView:
    """The view of table `name` whose rows are `methods` (the measured reference rows are moved last)."""
    cats = categories_of(m)
    calib = calibration_rows(m)
    flips = flips or {}
    return FidKidView(
        m,
        published,
        name,
        labels,
        methods=[k for k in methods if k not in calib] + calib,
        cats=cats,
        main_cat=cats[-1] if cats else "all",  # "all", or the one category
        calib=calib,
        deltas=deltas,
        flips=flips,
        separation=[ref for ref in (NOISE, MEAN_COLOUR) if ref in flips],
    )


def fid_kid_row(v: FidKidView, k: str) -> dict[str, str]:
    """Row `k` of the wide frame, every cell a string: its label; per category FID and KID x 10^2
    with their intervals, the paper's values where comparable, and N; then, where the run has them,
    the paired Δ FID and p vs Point-UV, the p-values of "better than noise / mean colour", and the flags."""
    m, res = v.m, v.m.methods.get(k)
    row: dict[str, str] = {"method": row_label(m, k, v.labels)}
    for c in v.cats:
        fk = res.categories.get(c) if res else None
        paper = v.paper(k, c)
        row[f"{c} FID"] = fmt(fk.fid) if fk else ("not implemented" if row_role(m, k) == "reference" else "-")
        row[f"{c} KID x1e2"] = fmt(fk.kid, KID_SCALE) if fk else "-"
        if paper_comparable(m, c):
            row[f"{c} FID (paper)"] = fmt_num(paper["fid"]) if paper else "-"
            row[f"{c} KID x1e2 (paper)"] = fmt_num(paper["kid"]) if paper else "-"
        row[f"{c} N"] = f"{fk.n_meshes} meshes / {fk.n_fake} img" if fk else "-"
    if v.deltas is not None:
        d = v.deltas.get(k, {})
        cell = "(itself)" if k == VS_METHOD else fmt_delta(d.get((v.main_cat, "fid")), digits=2)
        test = v.flips.get(VS_METHOD, {}).get(k)
        row[f"vs {VS_LABEL}: {v.main_cat} Δ FID [95% CI], p"] = (
            cell if test is None else f"{cell}, {fmt_p(test.p_two_sided())}"
        )
    if v.separation:
        ps = [v.flips[ref].get(k) for ref in v.separation]
        row[f"better than {v.separation_names()}: p"] = " / ".join(
            "-" if t is None else f"{t.p_better():.3f}" for t in ps
        )
    if v.calib:
        worse = worse_than_mean_colour(m, k)
        flag = [f"worse than mean colour ({', '.join(worse)})"] if worse else []
        noise = v.flips.get(NOISE, {}).get(k)
        if noise is not None and row_role(m, k) != "reference" and noise.p_better() > ALPHA:
            flag.append(f"not clearly better than noise (p {noise.p_better():.3f})")
        row["flag"] = "; ".join(flag)
    return row


def fid_kid_long_rows(v: FidKidView, k: str) -> list[dict]:
    """Row `k`'s CSV rows (numbers, None where absent): per category FID and KID x 10^2 with
    interval, bootstrap count, N and the paper's value; then the two-sided p vs Point-UV, the
    paired Δ per category (`delta_rows`) and the one-sided p-values against noise / mean colour."""
    res = v.m.methods.get(k)
    out = []
    for c in v.cats:
        fk = res.categories.get(c) if res else None
        paper = v.paper(k, c)
        for metric, scale in (("fid", 1.0), ("kid", KID_SCALE)):
            est = getattr(fk, metric) if fk else None
            if est is None and paper is None:
                continue
            est = est.scaled(scale) if est else None
            out.append(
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
    if v.deltas is not None:
        test = v.flips.get(VS_METHOD, {}).get(k)
        if test is not None:
            out.append(
                {
                    "method": k,
                    "category": v.main_cat,
                    "metric": f"p_fid_vs_{VS_METHOD}",
                    "value": test.p_two_sided(),
                    "permutations": len(test.null),
                    "exact": test.exact,
                }
            )
        out += delta_rows(k, v.deltas.get(k, {}), fk_of=lambda c: res.categories.get(c) if res else None)
    out += [
        {
            "method": k,
            "category": v.main_cat,
            "metric": f"p_better_than_{ref}",
            "value": t.p_better(),
            "permutations": len(t.null),
            "exact": t.exact,
        }
        for ref in v.separation
        if (t := v.flips[ref].get(k)) is not None
    ]
    return out


def fid_kid_notes(v: FidKidView) -> list[str]:
    """The table's notes, in order: what the numbers and N are; the paper-only rows; how the paired
    columns are measured and tested; the flagged rows; the reference rows' footnotes."""
    m, flips, main_cat = v.m, v.flips, v.main_cat
    views = m.protocol.spec.get("views", "?")
    notes = [
        "FID and KID x 10^2 with 95 % bootstrap intervals over meshes; lower is better.",
        f"N = test meshes / generated images ({views} protocol views each).",
        "Resampling meshes with replacement repeats some, which raises FID and KID, so at small N the "
        "percentile interval can sit above the point estimate.",
    ]
    refs = [label_of(k) for k in v.methods if row_role(m, k) == "reference" and k not in v.calib]
    if refs:
        notes.append(
            f"{', '.join(refs)} {'has' if len(refs) == 1 else 'have'} no implementation here: "
            "a reference row with the paper's numbers only."
        )
    if v.deltas is not None:
        notes.append(
            f"vs {VS_LABEL}: paired difference method - {VS_LABEL} on {main_cat} (same meshes, cameras and "
            f"resampled meshes for both; `pointuv compare`), with its 95 % paired bootstrap interval; "
            f"negative = better than {VS_LABEL}. The CSV has Δ FID and Δ KID x 10^2 per category."
        )
        if VS_METHOD in flips:
            notes.append(
                f"p: two-sided p-value of a sign-flip permutation test over meshes (`eval.bootstrap."
                f"sign_flip_fid_kid`: each mesh's two render sets swapped or not; {patterns_text(flips)}) of the "
                "FID difference; exact under the null that the two methods are exchangeable per mesh."
            )
    elif VS_METHOD in m.methods:
        notes.append(f"vs {VS_LABEL}: not shown, the run keeps no per-mesh feature rows (features/).")
    if v.separation:
        notes.append(
            f"better than {v.separation_names()}: one-sided sign-flip p-value "
            f'of "FID on {main_cat} is lower than the reference row\'s" (same test as above); at most '
            f"{ALPHA:g} = clearly better. The smallest possible p is {p_floor_text(flips)}."
        )
    flagged = [row_label(m, k, v.labels) for k in v.methods if worse_than_mean_colour(m, k)]
    if flagged:
        notes.append(
            f"FLAG: {', '.join(flagged)} {'is' if len(flagged) == 1 else 'are'} worse (higher FID) than "
            "the mean-colour reference row in the categories the flag column names."
        )
    unclear = [
        row_label(m, k, v.labels)
        for k in v.methods
        if row_role(m, k) != "reference"
        and flips.get(NOISE, {}).get(k) is not None
        and flips[NOISE][k].p_better() > ALPHA
    ]
    if unclear:
        notes.append(
            f"FLAG: {', '.join(unclear)} {'is' if len(unclear) == 1 else 'are'} not clearly better than "
            f"the noise row (sign-flip p > {ALPHA:g})."
        )
    if v.calib:
        notes.append("Reference rows calibrate the scale and are never ranked with the methods:")
        notes += calibration_notes(m, v.calib)
    return notes


def fid_kid_table(v: FidKidView, title: str) -> Table:
    """Table `v.name`: one wide row (`fid_kid_row`) and its CSV rows (`fid_kid_long_rows`) per
    row of `v`, and the notes (`fid_kid_notes`)."""
    wide = pd.DataFrame([fid_kid_row(v, k) for k in v.methods])
    long = pd.DataFrame([r for k in v.methods for r in fid_kid_long_rows(v, k)])
    return Table(v.name, title, wide, long, fid_kid_notes(v))


def table1(m: MetricsFile, published: dict[str, Any], deltas: dict | None = None, flips: dict | None = None) -> Table:
    """Paper Table 1: FID / KID x 10^2 per category of every comparison method (registry role),
    the paper-only reference rows, then the measured reference rows; "vs Point-UV" Δ when
    `deltas` (`harness.paired.deltas_vs`) is given."""
    measured = [k for k in m.methods if row_role(m, k) == "comparison"]
    methods = ordered(measured + paper_only_rows(), TABLE1_ORDER)
    view = fid_kid_view(m, published, methods, "table1", "comparison", deltas, flips)
    return fid_kid_table(view, "Table 1: comparison with existing works")


def table2(m: MetricsFile, published: dict[str, Any], deltas: dict | None = None, flips: dict | None = None) -> Table:
    """Paper Table 2: every ablation (registry role) and the comparison methods that are one of
    the paper's ablation rows (an `ablation_label`: w/o coarse stage = uv-diffusion, ours), then
    the measured reference rows."""
    measured = [k for k in m.methods if row_role(m, k) != "reference" and in_ablation_table(k)]
    view = fid_kid_view(m, published, ordered(measured, TABLE2_ORDER), "table2", "ablation", deltas, flips)
    return fid_kid_table(view, "Table 2: ablation studies")


# --------------------------------------------------------------------------- the sampling time, and every table


def speed_table(m: MetricsFile, published: dict[str, Any]) -> Table | None:
    """Sampling seconds per mesh of every method that records them, beside the paper's speed
    claim; None when no method does."""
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


def paired_tests(metrics_path: Path, m: MetricsFile) -> tuple[dict, dict]:
    """The sign-flip tests the tables show (`harness.paired.sign_flips_vs`), from the kept rows.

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
