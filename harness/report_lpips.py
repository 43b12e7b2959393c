"""Paper Table 3 as a frame: LPIPS diversity per method, the paper's user-study and LPIPS
columns where comparable, and the paired difference to Point-UV of the per-mesh LPIPS with its
bootstrap interval and sign-flip p (`lpips_vs`, the one paired statistic the report computes
itself: the bench keeps per-mesh LPIPS, not rows to pair).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import pandas as pd

from eval.bootstrap import paired_delta_mean, sign_flip_mean
from eval.paper import NOT_MEASURABLE, TABLE3_ORDER, ordered
from eval.schema import Lpips, MetricsFile
from harness.paired import fmt_delta, fmt_p
from harness.report_rows import (
    VS_LABEL,
    VS_METHOD,
    Table,
    calibration_notes,
    calibration_rows,
    fmt,
    fmt_num,
    paper_comparable,
    paper_only_rows,
    row_label,
    row_role,
)


@dataclass(frozen=True)
class LpipsView:
    """What Table 3 shows of a run: its rows (`methods`, measured reference rows `calib` last),
    the category `cat` it is measured on, whether the paper's user study (`comparable`) and LPIPS
    (`paper_lpips`: only for the paper's AlexNet-LPIPS) columns sit beside ours, and Point-UV's
    per-mesh LPIPS `ref_lp` every row is paired with (None with fewer than two meshes)."""

    m: MetricsFile
    published: dict[str, Any]
    methods: list[str]
    calib: list[str]
    cat: str
    comparable: bool
    paper_lpips: bool
    ref_lp: Lpips | None

    def lpips(self, k: str) -> Lpips | None:
        return self.m.methods[k].lpips if k in self.m.methods else None

    def paper(self, k: str) -> dict | None:
        """The paper's {"lpips", "preference"} of row `k`; None where not comparable or absent."""
        return self.published["table3"].get(self.cat, {}).get(k) if self.comparable else None

    def test(self, k: str):
        """(paired Delta, SignFlip) of row `k` - Point-UV (`lpips_vs`); (None, None) without one."""
        lp = self.lpips(k)
        if self.ref_lp is None or lp is None or k == VS_METHOD:
            return None, None
        return lpips_vs(self.m, lp, self.ref_lp)


def lpips_view(m: MetricsFile, published: dict[str, Any]) -> LpipsView:
    calib = [k for k in calibration_rows(m) if m.methods[k].lpips is not None]
    with_lpips = [k for k, r in m.methods.items() if r.lpips is not None and k not in calib]
    cat = m.dataset.categories[0] if len(m.dataset.categories) == 1 else "all"
    comparable = paper_comparable(m, cat)
    ref = m.methods.get(VS_METHOD)
    return LpipsView(
        m,
        published,
        methods=ordered(with_lpips + paper_only_rows(), TABLE3_ORDER) + calib,
        calib=calib,
        cat=cat,
        comparable=comparable,
        # the paper's LPIPS numbers sit beside ours only when ours are the paper's network's
        paper_lpips=comparable and m.weights.lpips_trunk == "alexnet",
        ref_lp=ref.lpips if ref is not None and ref.lpips is not None and len(ref.lpips.per_shape) >= 2 else None,
    )


def lpips_row(v: LpipsView, k: str, d, t) -> dict[str, str]:
    """Row `k` of Table 3's wide frame, every cell a string: label, LPIPS with interval, the
    preference columns, N, and the paired Δ LPIPS and p vs Point-UV (`d`, `t` from `v.test`)."""
    lp, paper = v.lpips(k), v.paper(k)
    row = {
        "method": row_label(v.m, k),
        "LPIPS": fmt(lp.mean, digits=3) if lp else ("not implemented" if row_role(v.m, k) == "reference" else "-"),
        "preference": NOT_MEASURABLE,
    }
    if v.paper_lpips:
        row["LPIPS (paper)"] = fmt_num(paper["lpips"], 3) if paper else "-"
    if v.comparable:
        row["preference (paper)"] = f"{paper['preference']:.1f} %" if paper else "-"
    row["N"] = f"{lp.n_meshes} meshes x {lp.samples} samples x {lp.views} views" if lp else "-"
    if v.ref_lp is not None:
        row[f"vs {VS_LABEL}: Δ LPIPS [95% CI], p"] = (
            "(itself)" if k == VS_METHOD else "-" if d is None else f"{fmt_delta(d)}, {fmt_p(t.p_two_sided())}"
        )
    return row


def lpips_long_rows(v: LpipsView, k: str, d, t) -> list[dict]:
    """Row `k`'s CSV rows (numbers, None where absent): its paired Δ LPIPS vs Point-UV with
    interval and p, then its LPIPS with interval, N and the paper's values."""
    lp, paper = v.lpips(k), v.paper(k)
    out = []
    if d is not None:
        out.append(
            {
                "method": k,
                "category": v.cat,
                "metric": f"delta_lpips_vs_{VS_METHOD}",
                "value": d.value,
                "ci_low": d.interval.low,
                "ci_high": d.interval.high,
                "n_meshes": lp.n_meshes,
                "p_two_sided": t.p_two_sided(),
                "permutations": len(t.null),
                "exact": t.exact,
            }
        )
    if lp or paper:
        out.append(
            {
                "method": k,
                "category": v.cat,
                "metric": "lpips",
                "value": lp.mean.value if lp else None,
                "ci_low": lp.mean.ci_low if lp else None,
                "ci_high": lp.mean.ci_high if lp else None,
                "n_meshes": lp.n_meshes if lp else None,
                "samples": lp.samples if lp else None,
                "views": lp.views if lp else None,
                "paper": paper["lpips"] if paper and v.paper_lpips else None,
                "paper_preference": paper["preference"] if paper else None,
            }
        )
    return out


def lpips_notes(v: LpipsView) -> list[str]:
    """Table 3's notes: what LPIPS diversity is, why the user study is absent, a left-out paper
    column, how the paired column is tested, and the reference rows' footnotes."""
    notes = [
        "LPIPS diversity: mean pairwise LPIPS among the samples of each mesh, same views; higher = more diverse.",
        "The user-study preference column of the paper cannot be measured by a program.",
    ]
    if v.comparable and not v.paper_lpips:
        notes.append(
            f"The paper's LPIPS column is left out: these numbers were measured with LPIPS network "
            f'{v.m.weights.lpips_trunk!r}, not the paper\'s AlexNet-LPIPS (docs/protocol.md, "LPIPS").'
        )
    if v.ref_lp is not None:
        notes.append(
            f"vs {VS_LABEL}: paired difference of the per-mesh LPIPS (method - {VS_LABEL}, same meshes and views) "
            "with its 95 % bootstrap interval over meshes and the two-sided p of a sign-flip permutation "
            f"test over meshes (`eval.bootstrap.sign_flip_mean`); negative = less diverse than {VS_LABEL}."
        )
    if v.calib:
        notes += ["Reference rows (never ranked with the methods):"] + calibration_notes(v.m, v.calib)
    return notes


def table3(m: MetricsFile, published: dict[str, Any]) -> Table:
    """Paper Table 3: LPIPS diversity per method, with the paired difference to Point-UV (per-mesh
    bootstrap interval and sign-flip p); the user-study column cannot be measured."""
    v = lpips_view(m, published)
    tests = {k: v.test(k) for k in v.methods}
    wide = pd.DataFrame([lpips_row(v, k, *tests[k]) for k in v.methods])
    long = pd.DataFrame([r for k in v.methods for r in lpips_long_rows(v, k, *tests[k])])
    return Table("table3", f"Table 3: LPIPS diversity ({v.cat})", wide, long, lpips_notes(v))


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
