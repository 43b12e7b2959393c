"""`pointuv`: the parser of every subcommand, and `main`, the console script's entry point.

The subcommands are the modules imported below, one per job, in `--help` order; each adds its
parser in `add_command(subparsers)` with `func(args) -> int` to run it. Expected failures (the
project's own errors, `pointuv.errors.PointUVError`, and OS errors of the user's environment: see
`expected_failure` and docs/outputs.md) print one line naming the file and return exit code 2 (a
`PointUVError`'s `exit_code`); a bug keeps its traceback.
"""

from __future__ import annotations

import argparse
import sys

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
    except (PointUVError, OSError) as e:
        line = expected_failure(e)
        if line is None:
            raise
        print(f"pointuv {args.command}: error: {line}", file=sys.stderr)
        return e.exit_code if isinstance(e, PointUVError) else 2


def expected_failure(e: BaseException) -> str | None:
    """The one line to print for an expected failure, or None for a bug (shown as a traceback).

    Expected, by type alone: the project's own errors (`PointUVError`: bad input, bad config,
    bad file), and OS errors of the user's environment (no space, permission, a file where a
    folder should be, a symlink loop, ...: one line naming the path). Anything else, a plain
    `ValueError` or `KeyError` included, is a bug and keeps its traceback.
    """
    if isinstance(e, PointUVError):
        return str(e)
    if isinstance(e, OSError) and e.errno is not None and is_user_os_error(e):
        return os_error_line(e)
    return None
