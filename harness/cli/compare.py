"""`pointuv compare RUN_A RUN_B`: runs under one protocol get the paired A - B table of
`harness.paired`; runs under two protocols their Table 1 side by side (`harness.side_by_side`).
Exit 2 with the reason when the runs cannot be compared."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from eval.schema import load_metrics
from harness import paired
from harness.cli.options import FORMATTER, count
from harness.paired import CompareError
from harness.side_by_side import compare_table1, is_table_file, to_markdown
from pointuv.io import atomic_write_text
from pointuv.outdir import OutputDirError, writable_file


def add_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "compare",
        formatter_class=FORMATTER,
        help="paired A - B of FID / KID / LPIPS and the diagnostics between two runs on the same protocol and meshes",
        description=paired.__doc__.split("\n\n")[0],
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
    p.add_argument(
        "--bootstrap",
        type=count,
        default=None,
        help="paired resamples; None = run A's gate.resamples (the regression gate's: the same interval)",
    )
    p.add_argument("--seed", type=count, default=None, help="resampling seed; None = run A's bootstrap seed")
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
    if args.out is not None:
        try:
            writable_file(args.out, is_table_file, overwrite=args.overwrite, flag="--out")
        except OutputDirError as e:
            print(f"pointuv compare: error: {e}", file=sys.stderr)
            return 2
    if _protocols_differ(args.run_a, args.run_b):
        return _side_by_side(args)
    try:
        res = paired.compare_runs(args.run_a, args.run_b, pairs, args.bootstrap, args.seed)
    except (CompareError, FileNotFoundError, ValueError) as e:
        print(f"pointuv compare: error: {e}", file=sys.stderr)
        return 2
    head = [
        f"paired A - B: A = {res.a}, B = {res.b}; protocol {res.protocol}",
        "A - B is what `pointuv regress --baseline B --candidate A` prints as candidate - baseline, from the "
        "same resamples; 'better' says which direction of each row is better",
    ]
    print("\n".join(head))
    print(res.table().to_string(index=False))
    if args.out is not None:
        _write_table(args.out, res.table(), head, "Paired comparison")
    return 0


def _protocols_differ(path_a: Path, path_b: Path) -> bool:
    """True when both files load and their protocols differ: such runs are not paired (their
    cameras or texture rules differ) and are shown side by side instead. A file that does not
    load is left to the paired path, which names the problem."""
    try:
        a, b = load_metrics(paired.metrics_path(path_a)), load_metrics(paired.metrics_path(path_b))
    except (OSError, ValueError):
        return False
    return a.protocol.checksum != b.protocol.checksum


def _side_by_side(args: argparse.Namespace) -> int:
    try:
        runs = [load_metrics(paired.metrics_path(p)) for p in (args.run_a, args.run_b)]
        table, notes = compare_table1(runs, [str(args.run_a), str(args.run_b)])
    except (CompareError, ValueError) as e:
        print(f"pointuv compare: error: {e}", file=sys.stderr)
        return 2
    print(to_markdown(table, notes), end="")
    if args.out is not None:
        _write_table(args.out, table, notes, "Table 1: comparison with existing works, side by side per protocol")
    return 0


def _write_table(path: Path, table, notes: Sequence[str], title: str) -> None:
    text = to_markdown(table, notes, title) if Path(path).suffix == ".md" else table.to_csv(index=False)
    atomic_write_text(path, text)
