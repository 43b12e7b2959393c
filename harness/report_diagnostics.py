"""Table 1b: the diagnostics (docs/diagnostics.md) of every row, with paired p-values vs Point-UV.

One column per diagnostic the run measured (mean over the meshes that define it, and the
two-sided sign-flip p of the per-mesh difference to Point-UV over the meshes both define,
`eval.bootstrap.sign_flip_mean`), precision / recall / density / coverage of the Inception
features (`eval.prdc`, p from swapping whole meshes' rows), and the style coverage of the set (total variation distance
of the main-surface colour families to the training shapes', rare-style recall). A value that
is not defined prints as "not defined"; a p-value needs two common meshes.
"""

from __future__ import annotations

from dataclasses import dataclass

import pandas as pd

from eval.bootstrap import sign_flip_mean
from eval.diagnostics import DIAGNOSTICS, EXPLAIN, LABELS, SET_METRICS
from eval.paper import ordered
from eval.prdc import sign_flip_prdc
from eval.schema import BETTER, MetricsFile
from harness.paired import fmt_p, kept_rows, subset
from harness.report_rows import VS_LABEL, VS_METHOD, Table, calibration_rows, row_label, row_role

NOT_DEFINED = "not defined"


def column(name: str) -> str:
    """A diagnostic's column in Table 1b, with which direction is better ("seam jump (lower better)")."""
    return f"{LABELS[name]} ({BETTER[name]} better)"


ROLE_ORDER = ("comparison", "ablation")


def diagnostic_vs(m: MetricsFile, name: str, method: str):
    """Two-sided `SignFlip` of method - Point-UV on diagnostic `name` over the meshes both
    define; None without two such meshes (or without a Point-UV row)."""
    ref, res = m.methods.get(VS_METHOD), m.methods.get(method)
    if ref is None or res is None or name not in ref.diagnostics or name not in res.diagnostics:
        return None
    a, b = res.diagnostics[name].per_shape, ref.diagnostics[name].per_shape
    ids = sorted(i for i in set(a) & set(b) if a[i] is not None and b[i] is not None)
    if len(ids) < 2:
        return None
    n = max(int(m.config.get("eval", {}).get("bootstrap", 1000)), 1)
    return sign_flip_mean({i: a[i] for i in ids}, {i: b[i] for i in ids}, n, m.seeds.bootstrap)


def set_metric_flips(metrics_path, m: MetricsFile) -> dict:
    """method -> {set metric: `SignFlip` of method - Point-UV} (`eval.prdc.sign_flip_prdc` on the
    run's kept feature rows, all test meshes); {} without Point-UV or kept rows."""
    if VS_METHOD not in m.methods or not m.methods[VS_METHOD].set_metrics:
        return {}
    ref = kept_rows(metrics_path, m, VS_METHOD)
    if ref is None:
        return {}
    ids = [i for v in m.dataset.test_ids.values() for i in v]
    if len(ids) < 2:
        return {}
    real, base = subset(ref[0], ids), subset(ref[1], ids)
    n = max(int(m.config.get("eval", {}).get("bootstrap", 1000)), 1)
    out = {}
    for k, res in m.methods.items():
        if k == VS_METHOD or not res.set_metrics or res.features is None:
            continue
        rows = kept_rows(metrics_path, m, k)
        if rows is None:
            continue
        f = subset(rows[1], ids)
        out[k] = sign_flip_prdc(
            real.features,
            real.groups,
            f.features,
            f.groups,
            base.features,
            base.groups,
            n_perm=n,
            seed=m.seeds.bootstrap,
        )
    return out


@dataclass(frozen=True)
class StoredTest:
    """A paired test the bench measured and metrics.json keeps (the SWD row's: its statistic
    minus Point-UV's and the two-sided p, `eval.schema.SetMetric`)."""

    value: float
    p: float

    def p_two_sided(self) -> float:
        return self.p


def _stored_test(sm) -> StoredTest | None:
    if sm is None or sm.delta_vs_pointuv is None or sm.p_vs_pointuv is None:
        return None
    return StoredTest(sm.delta_vs_pointuv, sm.p_vs_pointuv)


def _p(t) -> str:
    return fmt_p(t.p_two_sided())


@dataclass(frozen=True)
class DiagnosticsView:
    """What Table 1b shows of a run: its rows (`methods`, measured reference rows `calib` last),
    the per-mesh diagnostics (`names`) and set-level metrics (`set_names`) any row measured, in
    `eval.diagnostics` order, whether any row has a style record, and the set metrics' paired
    tests (`set_flips`, `set_metric_flips`; {} without kept rows)."""

    m: MetricsFile
    methods: list[str]
    calib: list[str]
    names: list[str]
    set_names: list[str]
    has_style: bool
    set_flips: dict

    def tests(self, k: str) -> dict:
        """metric -> paired test of row `k` - Point-UV (`SignFlip` or `StoredTest`, None without one):
        the per-mesh diagnostics' (`diagnostic_vs`; none for Point-UV itself), the SWD's as the
        bench stored it, the other set metrics' from `set_flips`."""
        out = {name: None if k == VS_METHOD else diagnostic_vs(self.m, name, k) for name in self.names}
        for name in self.set_names:
            sm = self.m.methods[k].set_metrics.get(name)
            out[name] = _stored_test(sm) if name == "swd" else (self.set_flips.get(k) or {}).get(name)
        return out


def diagnostics_view(m: MetricsFile, set_flips: dict | None = None) -> DiagnosticsView:
    names = [k for k in DIAGNOSTICS if any(k in r.diagnostics for r in m.methods.values())]
    set_names = [k for k in SET_METRICS if any(k in r.set_metrics for r in m.methods.values())]
    calib = calibration_rows(m)
    rows_of = [k for k in m.methods if k not in calib]
    return DiagnosticsView(
        m,
        methods=ordered([k for k in rows_of if row_role(m, k) in ROLE_ORDER], [VS_METHOD]) + calib,
        calib=calib,
        names=names,
        set_names=set_names,
        has_style=any(r.style is not None for r in m.methods.values()),
        set_flips=set_flips or {},
    )


def diagnostics_row(v: DiagnosticsView, k: str, tests: dict) -> dict[str, str]:
    """Row `k` of Table 1b's wide frame, every cell a string: per diagnostic its value (N) and,
    beside Point-UV's, the Δ and p vs Point-UV (`tests`, from `v.tests`); per set metric the
    same; the style TV and rare-style recall."""
    m, res = v.m, v.m.methods[k]
    row = {"method": row_label(m, k)}
    for name in v.names:
        d = res.diagnostics.get(name)
        row[column(name)] = NOT_DEFINED if d is None or d.value is None else f"{d.value:.4f} ({d.n_meshes})"
        if VS_METHOD in m.methods and name in m.methods[VS_METHOD].diagnostics:
            t = tests[name]
            row[f"{LABELS[name]} vs {VS_LABEL}: Δ, p"] = (
                "(itself)" if k == VS_METHOD else "-" if t is None else f"{t.value:+.4f}, {_p(t)}"
            )
    for name in v.set_names:
        sm, t = res.set_metrics.get(name), tests[name]
        digits = 4 if name == "swd" else 3
        row[column(name)] = NOT_DEFINED if sm is None or sm.value is None else f"{sm.value:.{digits}f}"
        if v.set_flips or name == "swd":
            row[f"{LABELS[name]} vs {VS_LABEL}: Δ, p"] = (
                "(itself)" if k == VS_METHOD else "-" if t is None else f"{t.value:+.{digits}f}, {_p(t)}"
            )
    if v.has_style:
        st = res.style
        row["style TV (lower better)"] = NOT_DEFINED if st is None else f"{st.tv:.3f}"
        row["rare-style recall (nearer 1 better)"] = (
            NOT_DEFINED if st is None or st.rare_recall is None else f"{st.rare_recall:.2f}"
        )
    return row


def diagnostics_long_rows(v: DiagnosticsView, k: str, tests: dict) -> list[dict]:
    """Row `k`'s CSV rows (numbers, None where absent), one per measured value: each diagnostic and
    set metric with its N, direction and Δ / p vs Point-UV (`tests`); the style TV and rare-style
    recall."""
    res = v.m.methods[k]
    out = []
    for name in v.names:
        d, t = res.diagnostics.get(name), tests[name]
        if d is not None:
            out.append(
                {
                    "method": k,
                    "metric": name,
                    "value": d.value,
                    "n_meshes": d.n_meshes,
                    "samples": d.samples,
                    "better": BETTER[name],
                    "delta_vs_pointuv": t.value if t is not None else None,
                    "p_two_sided_vs_pointuv": t.p_two_sided() if t is not None else None,
                }
            )
    for name in v.set_names:
        sm, t = res.set_metrics.get(name), tests[name]
        if sm is not None:
            out.append(
                {
                    "method": k,
                    "metric": name,
                    "value": sm.value,
                    "n_meshes": sm.n_meshes,
                    "n_real": sm.n_real,
                    "n_fake": sm.n_fake,
                    "better": BETTER[name],
                    "delta_vs_pointuv": t.value if t is not None else None,
                    "p_two_sided_vs_pointuv": t.p_two_sided() if t is not None else None,
                }
            )
    st = res.style if v.has_style else None
    if st is not None:
        out.append({"method": k, "metric": "style_tv", "value": st.tv, "n_meshes": len(st.families), "samples": st.n})
        out.append(
            {
                "method": k,
                "metric": "rare_style_recall",
                "value": st.rare_recall,
                "n_meshes": len(st.families),
                "samples": st.n,
            }
        )
    return out


def diagnostics_notes(v: DiagnosticsView) -> list[str]:
    """Table 1b's notes: what the diagnostics are, one line per column shown, the style columns,
    how the paired columns are tested, and what the oracle row's values are."""
    notes = [
        "Diagnostics beside FID / KID (docs/diagnostics.md): per-mesh means, (N) = meshes that define the value; "
        "they are not the paper's metrics."
    ]
    notes += [f"{LABELS[k]}: {EXPLAIN[k]}." for k in v.names + v.set_names]
    if "seam_jump" in v.names:
        notes.append(
            "seam jump: the GT's own value is the oracle row's; a value below it is no better than the GT "
            "(blur and flat colour lower it: the detail and colour rows show what they lost)."
        )
    if v.has_style:
        notes += [
            "style TV: total variation distance between the colour families of the set's main surfaces and the "
            "training shapes' styles (0 = same distribution); rare-style recall: the share of textures in the rare "
            "families (red, blue, green) over their training share (1 = as often as in training, 0 = never)."
        ]
    if VS_METHOD in v.m.methods:
        notes.append(
            f"vs {VS_LABEL}: method - {VS_LABEL} of the per-mesh values on the meshes both define, with the two-sided "
            "p of a sign-flip permutation test over meshes (`eval.bootstrap.sign_flip_mean`); for precision, "
            "recall, density and coverage the test swaps whole meshes' feature rows (`eval.prdc.sign_flip_prdc`), "
            "for SWD whole meshes' patches (`eval.swd.sign_flip_swd`, on binned CDFs: its Δ is the binned SWD's)."
        )
    if v.calib:
        notes.append("The oracle reference row has the GT textures: its values are the GT's.")
    return notes


def diagnostics_table(m: MetricsFile, set_flips: dict | None = None):
    """Table 1b, or None when no row of the run has diagnostics (e.g. a schema-1 file);
    `set_flips` (`set_metric_flips`) adds the p-values of the set-level metrics."""
    v = diagnostics_view(m, set_flips)
    if not v.names and not v.has_style and not v.set_names:
        return None
    tests = {k: v.tests(k) for k in v.methods}
    return Table(
        "table1b",
        "Table 1b: diagnostics (seams, part colour, detail, style, patch statistics)",
        pd.DataFrame([diagnostics_row(v, k, tests[k]) for k in v.methods]),
        pd.DataFrame([r for k in v.methods for r in diagnostics_long_rows(v, k, tests[k])]),
        diagnostics_notes(v),
    )
