"""Table 1 of several runs side by side, one column pair per protocol (`pointuv compare` on runs
under different protocols; runs under one protocol get the paired comparison of `harness.paired`).

Each run is a bench run folder or its metrics.json. The typical use puts the same checkpoints
measured under the authors' evaluation (`eval.protocol=authors-v1`) and under ours
(`pointuv-v1`) beside each other and beside the paper's numbers (README, "Regenerate Table 1
from the authors' release"). The runs must have measured the same test shapes (equal test ids
and dataset checksum): numbers over other shapes are refused, not shown together. A column is
headed by its run's protocol label; the protocol checksums are listed under the table.

`pointuv compare` (`harness.cli.compare`) picks between the two: runs under one protocol get
the paired table of `harness.paired`, runs under two protocols this one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import pandas as pd

from eval.paper import KID_SCALE, TABLE1_ORDER, load_published, ordered
from eval.schema import MetricsFile
from harness.paired import CompareError
from harness.registry import label_of, role_of
from harness.report import fmt, paper_comparable


def _category(m: MetricsFile) -> str:
    return m.dataset.categories[0] if len(m.dataset.categories) == 1 else "all"


def compare_table1(runs: Sequence[MetricsFile], names: Sequence[str]) -> tuple[pd.DataFrame, list[str]]:
    """Table 1 rows (comparison methods) with FID and KID x 10^2 of every run.

    Args:
        runs: metrics files of the same test shapes; names: what each came from (for errors).

    Returns:
        (the table: "method", then "FID <label>", "KID x 10^2 <label>" per run, then the paper's
        "FID (paper)", "KID x 10^2 (paper)" when the data is the paper's; the notes under it).

    Raises:
        CompareError: fewer than two runs, other test shapes, two runs under one protocol label.
    """
    if len(runs) < 2:
        raise CompareError("compare needs at least two runs (e.g. one under authors-v1, one under pointuv-v1)")
    first = runs[0]
    for m, name in zip(runs[1:], names[1:]):
        if m.dataset.test_ids != first.dataset.test_ids or m.dataset.checksum != first.dataset.checksum:
            raise CompareError(
                f"{name}: measured other test shapes than {names[0]} (dataset checksum "
                f"{m.dataset.checksum} vs {first.dataset.checksum}); their numbers cannot share a table"
            )
    labels = [m.protocol.name for m in runs]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise CompareError(_same_label_message(runs, names, dup[0]))
    cat = _category(first)
    published = load_published()["table1"].get(cat, {}) if paper_comparable(first, cat) else None
    measured = {k for m in runs for k in m.methods if role_of(k) == "comparison"}
    rows = []
    for k in ordered(sorted(measured), TABLE1_ORDER):
        row = {"method": label_of(k)}
        for m, label in zip(runs, labels):
            fk = m.methods[k].categories.get(cat) if k in m.methods else None
            row[f"FID {label}"] = fmt(fk.fid) if fk else "-"
            row[f"KID x 10^2 {label}"] = fmt(fk.kid, KID_SCALE) if fk else "-"
        if published is not None:
            p = published.get(k)
            row["FID (paper)"] = f"{p['fid']:.2f}" if p else "-"
            row["KID x 10^2 (paper)"] = f"{p['kid']:.2f}" if p else "-"
        rows.append(row)
    n = sum(len(v) for v in first.dataset.test_ids.values())
    notes = [
        f"category {cat}, {n} test meshes (dataset checksum {first.dataset.checksum}); FID and KID x 10^2 "
        "with 95 % bootstrap intervals over meshes; lower is better."
    ]
    notes += [
        f"{label}: protocol checksum {m.protocol.checksum}, from {name}" for m, label, name in zip(runs, labels, names)
    ]
    if published is None:
        notes.append("Not the paper's data (or not one paper category): no published column.")
    return pd.DataFrame(rows), notes


TABLE_TITLES = ("Table 1: comparison with existing works, side by side per protocol", "Paired comparison")


def is_table_file(path: str | Path) -> bool:
    """True if `path` is a Markdown table `pointuv compare --out` wrote (its first line is one of
    its titles); a CSV carries no mark, so an existing one is replaced only with --overwrite."""
    try:
        with open(path, "rb") as f:
            first = f.readline(256).decode("utf-8", "replace").rstrip("\n")
    except OSError:
        return False
    return Path(path).suffix == ".md" and first in TABLE_TITLES


def _same_label_message(runs: Sequence[MetricsFile], names: Sequence[str], label: str) -> str:
    """Why two runs under one protocol label cannot be two columns: the same protocol (then they
    are paired: compare them paired) or, with other checksums, what their protocols differ in."""
    both = [(m, n) for m, n in zip(runs, names) if m.protocol.name == label]
    (a, na), (b, nb) = both[0], both[1]
    if a.protocol.checksum == b.protocol.checksum:
        return (
            f"runs {na} and {nb} share protocol {label} (checksum {a.protocol.checksum}); side by side "
            "needs different protocols (runs under one protocol compare paired)"
        )
    sa, sb = a.protocol.spec or {}, b.protocol.spec or {}
    fields = [
        f"{k} {sa.get(k, '-')!r} vs {sb.get(k, '-')!r}" for k in sorted(set(sa) | set(sb)) if sa.get(k) != sb.get(k)
    ]
    return (
        f"runs {na} and {nb} both name protocol {label} but their protocols differ (checksum "
        f"{a.protocol.checksum} vs {b.protocol.checksum}"
        + (f": {'; '.join(fields)}" if fields else ": the same recorded fields, so one file's protocol was edited")
        + "); one label cannot head two columns: re-measure one of them under its protocol's own name"
    )


def to_markdown(
    table: pd.DataFrame,
    notes: Sequence[str],
    title: str = "Table 1: comparison with existing works, side by side per protocol",
) -> str:
    cols = list(table.columns)
    lines = ["| " + " | ".join(cols) + " |", "| " + " | ".join("---" for _ in cols) + " |"]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in table.itertuples(index=False)]
    return "\n".join([title, "", *lines, "", *[f"- {n}" for n in notes]]) + "\n"
