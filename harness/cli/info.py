"""`pointuv info`: parameter counts of every network at a config (`pointuv.methods.runs.parameter_rows`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from harness.cli.options import FORMATTER, add_config_options
from harness.registry import METHODS, get_method, load_run_config
from pointuv.io import atomic_write_json
from pointuv.methods.runs import parameter_rows


def add_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("info", formatter_class=FORMATTER, help="parameter counts of every network at a config")
    add_config_options(p, "run config (YAML); None = built-in defaults (paper values)")
    p.add_argument("--methods", nargs="*", default=None, help="methods to list; None = all registered")
    p.add_argument("--json", type=Path, default=None, help="also write the counts as JSON here")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = load_run_config(args.config, list(args.overrides))
    rows = parameter_rows([get_method(name, cfg) for name in args.methods or list(METHODS)])
    width = max((len(r["method"]) for r in rows), default=6)
    print(f"{'method':<{width}}  {'stage':<8} {'parameters':>12}  stage key")
    for r in rows:
        print(f"{r['method']:<{width}}  {r['stage']:<8} {r['parameters']:>12,}  {r['stage_key']}")
    if args.json:
        atomic_write_json(
            args.json, {"config": str(args.config) if args.config else "defaults (paper)", "networks": rows}
        )
    return 0
