"""Which rows a report table shows and how: roles, the measured reference rows (`eval.calibration`)
with their footnotes, the mean-colour flag, the CSV rows of the paired "vs Point-UV" Δ, and the
cell formats and wording every table shares (estimates with intervals, categories in column
order, the sign-flip tests' swap patterns).

A row's role is the one `metrics.json` records (`MethodResult.role`, set for the reference rows),
else the method registry's (`harness.registry`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import pandas as pd

from eval.calibration import FOOTNOTES, REFERENCE_ROWS
from eval.paper import KID_SCALE, VS_METHOD, ordered, paper_category
from eval.schema import Estimate, MetricsFile
from harness.registry import REFERENCES, label_of, role_of


@dataclass
class Table:
    """One report table: a formatted wide frame for reading, a numeric long frame for CSV."""

    name: str  # file stem: table1, table2, ...
    title: str
    wide: pd.DataFrame
    long: pd.DataFrame
    notes: list[str] = field(default_factory=list)


MEAN_COLOUR = "mean-colour"
NOISE = "noise"
# The reference rows every method is tested against ("better than noise / mean colour: p").
SEPARATION_LABEL = {NOISE: "noise", MEAN_COLOUR: "mean colour"}
# A method whose one-sided sign-flip p against the noise row exceeds this is flagged.
ALPHA = 0.05
# VS_METHOD's name in the paired columns' headings and notes: its row label without "(ours)".
VS_LABEL = label_of(VS_METHOD).removesuffix(" (ours)")


def fmt(e: Estimate | None, scale: float = 1.0, digits: int = 2) -> str:
    """'9.88 [8.10, 11.20]' (value and bootstrap interval), '-' when absent."""
    if e is None:
        return "-"
    e = e.scaled(scale)
    if e.ci_low is None or e.ci_high is None:
        return f"{e.value:.{digits}f}"
    return f"{e.value:.{digits}f} [{e.ci_low:.{digits}f}, {e.ci_high:.{digits}f}]"


def fmt_num(x: float | None, digits: int = 2) -> str:
    """A number with `digits` decimals, '-' when absent (the paper's columns)."""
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
    """Whether the paper's numbers for `category` sit beside the measured ones (ShapeNet run, paper category)."""
    return m.dataset.paper_comparable and paper_category(category)


def patterns_text(flips: dict) -> str:
    """'all 64 swap patterns' or '100 random swap patterns' of the tests in `flips` (a
    {key: {key: SignFlip}} mapping); "no tests" when it holds none."""
    t = next((t for d in flips.values() for t in d.values()), None)
    if t is None:
        return "no tests"
    return f"all {len(t.null)} swap patterns" if t.exact else f"{len(t.null)} random swap patterns"


def p_floor_text(flips: dict) -> str:
    """The smallest p-value the tests in `flips` can give, as text ('-' without tests)."""
    t = next((t for d in flips.values() for t in d.values()), None)
    if t is None:
        return "-"
    return f"{1 / len(t.null):.3f}" if t.exact else f"{1 / (1 + len(t.null)):.3f}"


def paper_only_rows() -> list[str]:
    """Rows with the paper's numbers only (no implementation here)."""
    return list(REFERENCES)


def row_role(m: MetricsFile, name: str) -> str:
    """A row's role: the one `metrics.json` records (reference rows), else the registry's."""
    res = m.methods.get(name)
    return (res.role if res is not None and res.role else None) or role_of(name)


def calibration_rows(m: MetricsFile) -> list[str]:
    """The measured reference rows of `m`, in `eval.calibration.REFERENCE_ROWS` order."""
    measured = [k for k in m.methods if row_role(m, k) == "reference"]
    return ordered(measured, REFERENCE_ROWS)


def row_label(m: MetricsFile, name: str, table: str = "comparison") -> str:
    return f"{name} (reference)" if name in m.methods and row_role(m, name) == "reference" else label_of(name, table)


def calibration_notes(m: MetricsFile, rows: list[str]) -> list[str]:
    return [f"{row_label(m, k)}: {FOOTNOTES.get(k, m.methods[k].description)}." for k in rows]


def worse_than_mean_colour(m: MetricsFile, name: str) -> list[str]:
    """Categories where method `name` has a higher FID than the mean-colour reference row."""
    ref, res = m.methods.get(MEAN_COLOUR), m.methods.get(name)
    if ref is None or res is None or row_role(m, name) == "reference":
        return []
    return [c for c, fk in res.categories.items() if c in ref.categories and fk.fid.value > ref.categories[c].fid.value]


def delta_rows(method: str, deltas: dict, fk_of) -> list[dict]:
    """CSV rows of the paired Δ vs Point-UV of one method (FID and KID x 10^2 per category)."""
    out = []
    for (cat, metric), d in deltas.items():
        if metric not in ("fid", "kid"):
            continue
        scale = KID_SCALE if metric == "kid" else 1.0
        d = d.scaled(scale) if d is not None else None
        fk = fk_of(cat)
        out.append(
            {
                "method": method,
                "category": cat,
                "metric": f"delta_{'fid' if metric == 'fid' else 'kid_x1e2'}_vs_{VS_METHOD}",
                "value": d.value if d else None,
                "ci_low": d.interval.low if d else None,
                "ci_high": d.interval.high if d else None,
                "bootstrap": d.interval.n_boot if d else None,
                "n_meshes": fk.n_meshes if fk else None,
                "n_real": fk.n_real if fk else None,
                "n_fake": fk.n_fake if fk else None,
                "paper": None,
            }
        )
    return out
