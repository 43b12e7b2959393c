"""How a report table is laid out for a reader: the paper's columns first, the best row marked,
everything else in a details table; and the HTML page's table of contents.

A table's wide frame (`harness.report.Table.wide`) holds every column the report computes.
`split_columns` keeps the paper's columns (method, FID / KID x 10^2 per category, the paper's
own numbers, LPIPS, sampling time) in the compact table and moves the rest (N, paired
differences, p-values, flags, any diagnostic column) to a details table keyed by the same first
column, so a column added to a table lands in the details without touching this module. A
table without the paper's columns (Table 1b, the diagnostics) keeps its values in the compact
table and moves their paired tests ("... vs Point-UV") to the details.

`mark_best` adds a "best" column: the method with the lowest FID (Tables 1-2; highest LPIPS in
Table 3) on the table's main category, among the methods (reference rows are never ranked), and
every method whose FID is not distinguishable from it: two-sided sign-flip p >= `ALPHA` against
the best over the same meshes (`harness.paired.sign_flips_vs`). Without kept feature rows no
tie can be tested and the column says so.
"""

from __future__ import annotations

import html
import re
from dataclasses import replace
from pathlib import Path

import pandas as pd

from eval.schema import MetricsFile
from harness.paired import sign_flips_vs
from harness.report_rows import ALPHA, row_label, row_role

# the paper's columns (Tables 1-3, the sweep, the speed table); everything else is a detail
PAPER_COLUMN = re.compile(
    r"^(method|best|t_c|FID|KID x1e2|LPIPS|preference|.+ FID|.+ KID x1e2|.+ \(paper\)|s / mesh.*)$"
)
TABLE_KIND = {"table1": "comparison", "table2": "ablation", "table3": "comparison"}
BEST, TIED = "best", "tied"


def split_columns(df: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame | None]:
    """(compact table, details table or None): the paper's columns, and the first column with
    every other column."""
    if df.empty:
        return df, None
    key = df.columns[0]
    compact = [c for c in df.columns if PAPER_COLUMN.match(str(c))]
    if not [c for c in compact if c != key]:  # no paper column (Table 1b): its values stay, their tests go
        compact = [c for c in df.columns if " vs " not in str(c)]
    rest = [c for c in df.columns if c not in compact]
    if key not in compact:
        compact.insert(0, key)
    return df[compact], (df[[key] + rest] if rest else None)


def _keys_by_label(m: MetricsFile, long: pd.DataFrame, kind: str) -> dict[str, str]:
    keys = list(dict.fromkeys(long["method"])) if "method" in long else []
    return {row_label(m, k, kind): k for k in keys}


def best_key(
    m: MetricsFile, long: pd.DataFrame, category: str, metric: str = "fid", higher: bool = False
) -> str | None:
    """The method (not a reference row) with the best value of `metric` on `category`."""
    if long.empty or "metric" not in long:
        return None
    rows = long[(long.metric == metric) & long.value.notna()]
    if "category" in rows:
        rows = rows[rows.category == category]
    rows = rows[[row_role(m, k) != "reference" and k in m.methods for k in rows.method]]
    if rows.empty:
        return None
    return str(rows.loc[rows.value.idxmax() if higher else rows.value.idxmin()].method)


def best_tests(metrics_path: Path, m: MetricsFile, best: str | None, category: str) -> dict | None:
    """method -> SignFlip of FID(method) - FID(best) on `category`, from the run's kept rows;
    None when the run keeps none (no tie can be tested)."""
    if best is None:
        return None
    found = sign_flips_vs(metrics_path, m, [best], category)
    return found.get(best)


def mark_best(t, m: MetricsFile, category: str, tests: dict | None, metric: str = "fid", higher: bool = False):
    """`t` (a `harness.report.Table`) with a "best" column after the first and its note."""
    kind = TABLE_KIND.get(t.name)
    if kind is None or t.wide.empty:
        return t
    best = best_key(m, t.long, category, metric, higher)
    if best is None:
        return t
    keys = _keys_by_label(m, t.long, kind)
    cells = []
    for label in t.wide.iloc[:, 0]:
        k = keys.get(label)
        test = (tests or {}).get(k) if k is not None else None
        if k == best:
            cells.append(BEST)
        elif k is not None and row_role(m, k) != "reference" and test is not None and test.p_two_sided() >= ALPHA:
            cells.append(f"{TIED} (p {test.p_two_sided():.2f})")
        else:
            cells.append("")
    wide = t.wide.copy()
    wide.insert(1, "best", cells)
    what = "highest LPIPS diversity" if higher else f"lowest FID on {category}"
    if tests is None or metric != "fid":
        note = f"best: the {what} among the methods (reference rows are not ranked); ties are not tested here."
    else:
        note = (
            f"best: the {what} among the methods (reference rows are not ranked); tied: a method whose FID "
            f"the paired sign-flip test cannot tell from the best's (two-sided p >= {ALPHA:g}, same meshes)."
        )
    return replace(t, wide=wide, notes=[note] + list(t.notes))


# --------------------------------------------------------------------------- HTML


def html_toc(entries: list[tuple[str, str]]) -> str:
    """A table of contents: (anchor id, title) -> links to the page's sections."""
    e = html.escape
    return (
        '<nav class="toc"><b>Contents</b><ul>'
        + "".join(f'<li><a href="#{e(a)}">{e(title)}</a></li>' for a, title in entries)
        + "</ul></nav>\n"
    )


def html_table(frame: pd.DataFrame, notes: list[str], to_html) -> str:
    """A table's compact frame, then its details table and notes as expandable sections."""
    e = html.escape
    compact, details = split_columns(frame)
    out = [to_html(compact)]
    if details is not None:
        out.append(
            f"<details><summary>Details ({len(details.columns) - 1} more columns)</summary>\n"
            + to_html(details)
            + "</details>\n"
        )
    if notes:
        out.append(
            f"<details><summary>Notes ({len(notes)})</summary>\n"
            + "".join(f'<p class="note">{e(n)}</p>\n' for n in notes)
            + "</details>\n"
        )
    return "".join(out)
