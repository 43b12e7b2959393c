"""Which rows a report table shows and how: roles, the measured reference rows (`eval.calibration`)
with their footnotes, the mean-colour flag, and the CSV rows of the paired "vs Point-UV" Δ.

A row's role is the one `metrics.json` records (`MethodResult.role`, set for the reference rows),
else the method registry's (`harness.registry`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import pandas as pd

from eval.calibration import FOOTNOTES, REFERENCE_ROWS
from eval.paper import KID_SCALE, VS_METHOD, ordered
from eval.schema import MetricsFile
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
