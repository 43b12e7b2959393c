"""`pointuv` command line: one subcommand per job.

Each subcommand lives in the module that owns its job and exposes `register(subparsers)`,
which adds a parser whose `func(args) -> int` runs it. Expected failures (bad input, missing
files) print one clear line and return a non-zero exit code; they never print a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# module paths whose `register(subparsers)` adds subcommands, in `--help` order
COMMAND_MODULES = [
    "pointuv.data.prepare",
    "pointuv.data.toyset",
    "pointuv.methods.commands",
    "pointuv.interop.commands",
    "eval.bench",
    "eval.commands",
    "eval.report",
    "eval.compare",
    "eval.regress",
]


class CLIError(Exception):
    """An expected failure: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pointuv",
        description="Point-UV diffusion texture generation: prepare meshes, train, sample, evaluate, report.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in COMMAND_MODULES:
        importlib.import_module(mod).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except CLIError as e:
        print(f"pointuv {args.command}: error: {e}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError, KeyError) as e:
        # Library errors (ConfigError, DatasetError, ...) carry a message naming the file.
        print(f"pointuv {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
