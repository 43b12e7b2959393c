"""`pointuv report`: rebuild a run's tables, figures and HTML page (`harness.report.build_report`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from eval.paper import PUBLISHED_FILE
from harness.cli.options import FORMATTER
from harness.report import build_report


def add_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "report",
        help="rebuild a run's tables, figures and HTML page from its metrics.json",
        formatter_class=FORMATTER,
    )
    p.add_argument("run_dir", type=Path, help="run folder holding metrics.json (or the metrics file)")
    p.add_argument("--out", type=Path, default=None, help="output folder; None = RUN_DIR/report")
    p.add_argument("--published", type=Path, default=PUBLISHED_FILE, help="the paper's numbers (YAML)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    rep = build_report(args.run_dir, args.out, args.published)
    print(f"report: {len(rep.tables)} tables, {len(rep.figures)} figures -> {rep.out_dir}/index.html")
    for name, why in rep.missing.items():
        print(f"  figure {name} not drawn: {why}")
    return 0
