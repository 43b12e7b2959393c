"""Table 1 of several runs side by side, one column pair per protocol (`pointuv compare` on runs
under different protocols; runs under one protocol get the paired comparison of `harness.compare`).

Each run is a bench run folder or its metrics.json. The typical use puts the same checkpoints
measured under the authors' evaluation (`eval.protocol=authors-v1`) and under ours
(`pointuv-v1`) beside each other and beside the paper's numbers (README, "Regenerate Table 1
from the authors' release"). The runs must have measured the same test shapes (equal test ids
and dataset checksum): numbers over other shapes are refused, not shown together. A column is
headed by its run's protocol label; the protocol checksums are listed under the table.

It also holds the command line of `pointuv compare`, which picks between the two: runs under
one protocol get the paired table of `harness.compare`, runs under two protocols this one.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

import pandas as pd

from eval.paper import KID_SCALE, TABLE1_ORDER, load_published, ordered
from eval.schema import MetricsFile, load_metrics
from harness import compare
from harness.compare import CompareError
from harness.report import fmt, paper_comparable
from pointuv.io import atomic_write_text
from pointuv.methods.registry import label_of, role_of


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
        raise CompareError(
            f"runs {', '.join(n for n, x in zip(names, labels) if x in dup)} share protocol {dup[0]}; "
            "compare runs under different protocols"
        )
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


def to_markdown(
    table: pd.DataFrame,
    notes: Sequence[str],
    title: str = "Table 1: comparison with existing works, side by side per protocol",
) -> str:
    cols = list(table.columns)
    lines = ["| " + " | ".join(cols) + " |", "| " + " | ".join("---" for _ in cols) + " |"]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in table.itertuples(index=False)]
    return "\n".join([title, "", *lines, "", *[f"- {n}" for n in notes]]) + "\n"


# --------------------------------------------------------------------------- CLI


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "compare",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        help="paired A - B of FID / KID / LPIPS between two runs on the same protocol and meshes",
        description=compare.__doc__.split("\n\n")[0],
    )
    p.add_argument("run_a", type=Path, help="run A: its metrics.json or run folder")
    p.add_argument("run_b", type=Path, help="run B: its metrics.json or run folder")
    p.add_argument(
        "--methods",
        action="append",
        default=[],
        metavar="A_NAME,B_NAME",
        help="compare method A_NAME of run A with B_NAME of run B (repeatable); "
        "none = every method both runs have, with itself",
    )
    p.add_argument("--bootstrap", type=int, default=None, help="paired resamples; None = run A's eval.bootstrap")
    p.add_argument("--seed", type=int, default=None, help="resampling seed; None = run A's bootstrap seed")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="also write the table here (Markdown if it ends in .md, else "
        "CSV); an existing file is not replaced without --overwrite",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print the table; exit 2 with the reason when the runs cannot be compared."""
    pairs = None
    if args.methods:
        pairs = []
        for item in args.methods:
            parts = [s.strip() for s in item.split(",")]
            if len(parts) != 2 or not all(parts):
                print(f"pointuv compare: error: --methods {item!r}: expected A_NAME,B_NAME", file=sys.stderr)
                return 2
            pairs.append((parts[0], parts[1]))
    problem = _out_problem(args.out, getattr(args, "overwrite", False))
    if problem:
        print(f"pointuv compare: error: {problem}", file=sys.stderr)
        return 2
    if _protocols_differ(args.run_a, args.run_b):
        return _side_by_side(args)
    try:
        res = compare.compare_runs(args.run_a, args.run_b, pairs, args.bootstrap, args.seed)
    except (CompareError, FileNotFoundError, ValueError) as e:
        print(f"pointuv compare: error: {e}", file=sys.stderr)
        return 2
    print(f"paired A - B: A = {res.a}, B = {res.b}; protocol {res.protocol}")
    print(res.table().to_string(index=False))
    if args.out is not None:
        _write_table(
            args.out,
            res.table(),
            [f"paired A - B: A = {res.a}, B = {res.b}; protocol {res.protocol}"],
            "Paired comparison",
        )
    return 0


def _protocols_differ(path_a: Path, path_b: Path) -> bool:
    """True when both files load and their protocols differ: such runs are not paired (their
    cameras or texture rules differ) and are shown side by side instead. A file that does not
    load is left to the paired path, which names the problem."""
    try:
        a, b = load_metrics(compare.metrics_path(path_a)), load_metrics(compare.metrics_path(path_b))
    except (OSError, ValueError):
        return False
    return a.protocol.checksum != b.protocol.checksum


def _side_by_side(args: argparse.Namespace) -> int:
    try:
        runs = [load_metrics(compare.metrics_path(p)) for p in (args.run_a, args.run_b)]
        table, notes = compare_table1(runs, [str(args.run_a), str(args.run_b)])
    except (CompareError, ValueError) as e:
        print(f"pointuv compare: error: {e}", file=sys.stderr)
        return 2
    print(to_markdown(table, notes), end="")
    if args.out is not None:
        _write_table(args.out, table, notes, "Table 1: comparison with existing works, side by side per protocol")
    return 0


def _out_problem(path: Path | None, overwrite: bool) -> str:
    """Why the table cannot be written to `path` ("" if it can): a user's file is never replaced
    unless --overwrite says so, and a folder or a link never."""
    if path is None or not (path.exists() or path.is_symlink()):
        return ""
    if path.is_symlink() or not path.is_file():
        return f"--out {path}: exists and is not a regular file; give a new file name"
    if not overwrite:
        return f"--out {path}: file exists; not replaced (give a new file name, or --overwrite to replace it)"
    return ""


def _write_table(path: Path, table, notes: Sequence[str], title: str) -> None:
    text = to_markdown(table, notes, title) if Path(path).suffix == ".md" else table.to_csv(index=False)
    atomic_write_text(path, text)
