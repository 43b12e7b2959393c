"""`pointuv`: the parser of every subcommand, and `main`, the console script's entry point.

The subcommands are the modules imported below, one per job, in `--help` order; each adds its
parser in `add_command(subparsers)` with `func(args) -> int` to run it. Expected failures (the
project's own errors, OS errors of the user's environment: see `expected_failure` and
docs/outputs.md) print one line naming the file and return exit code 2; a bug keeps its traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from harness.cli import (
    bench,
    cache,
    checkpoints,
    compare,
    evaluate,
    info,
    methods,
    metrics,
    prepare,
    regress,
    render,
    report,
    sample,
    toyset,
    train,
)
from pointuv.errors import PointUVError, is_user_os_error, os_error_line

# the command modules in `--help` order (import-checkpoint and export-checkpoint are one module)
COMMANDS = (
    prepare,
    toyset,
    methods,
    train,
    sample,
    info,
    checkpoints,
    bench,
    render,
    metrics,
    evaluate,
    cache,
    report,
    compare,
    regress,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pointuv",
        description="Point-UV diffusion texture generation: prepare meshes, train, sample, evaluate, report.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command in COMMANDS:
        command.add_command(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except Exception as e:  # noqa: BLE001 - sorted below: expected failures print one line, bugs re-raise
        line = expected_failure(e)
        if line is None:
            raise
        print(f"pointuv {args.command}: error: {line}", file=sys.stderr)
        return 2


_PROJECT_ROOTS = tuple(
    str(Path(__file__).resolve().parents[2] / d) + os.sep for d in ("pointuv", "eval", "harness", "baselines")
)


def expected_failure(e: BaseException) -> str | None:
    """The one line to print for an expected failure, or None for a bug (shown as a traceback).

    Expected: the project's own errors (`PointUVError`, and error classes defined in the
    project that do not derive from it yet), OS errors of the user's environment (no space,
    permission, a file where a folder should be, a symlink loop, ...: one line naming the
    path), and a plain `ValueError` / `FileNotFoundError` our own code raised on purpose. A
    `KeyError`, or a `ValueError` raised inside a library, is a bug and is not swallowed.
    """
    if isinstance(e, PointUVError):
        return str(e)
    if isinstance(e, OSError) and e.errno is not None and is_user_os_error(e):
        return os_error_line(e)
    if isinstance(e, (ValueError, FileNotFoundError)):
        if type(e).__module__.split(".")[0] in ("pointuv", "eval", "harness", "baselines") or _raised_by_project(e):
            return str(e)
    return None


def _raised_by_project(e: BaseException) -> bool:
    tb = e.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    return os.path.abspath(tb.tb_frame.f_code.co_filename).startswith(_PROJECT_ROOTS)
