"""`pointuv`: the parser of every subcommand, and `main`, the console script's entry point.

The subcommands are the modules named in `COMMANDS`, one per job, in `--help` order; each adds
its parser in `add_command(subparsers)` with `func(args) -> int` to run it. Expected failures (the
project's own errors, `pointuv.errors.PointUVError`, and OS errors of the user's environment: see
`expected_failure` and docs/outputs.md) print one line naming the file and return exit code 2 (a
`PointUVError`'s `exit_code`); a bug keeps its traceback.

A command's module imports the library it runs (torch, the renderer, the gate, ...), which takes
seconds, so `main` loads only the module of the command it was given, and `pointuv --help` loads
none: it lists the commands from `COMMANDS`. `build_parser` loads them all (the full parser, for
tests and docs); tests/cli/test_cli_main.py checks the two agree.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from types import ModuleType

from pointuv.errors import PointUVError, is_user_os_error, os_error_line

DESCRIPTION = "Point-UV diffusion texture generation: prepare meshes, train, sample, evaluate, report."

# command -> (the module under harness.cli that adds its parser, its line in `pointuv --help`),
# in `--help` order; import-checkpoint and export-checkpoint are one module
COMMANDS: dict[str, tuple[str, str]] = {
    "prepare": ("prepare", "source meshes -> prepared shapes (atlas, maps, GT texture, points, style labels)"),
    "toyset": ("toyset", "generate the procedural toy set as textured OBJ files (and optionally prepare it)"),
    "methods": ("methods", "list the registered methods and ablation variants"),
    "train": ("train", "train a method's stages (works under torchrun, DDP)"),
    "sample": ("sample", "generate textures (PNG, intermediate maps, textured OBJ and GLB)"),
    "info": ("info", "parameter counts of every network at a config"),
    "import-checkpoint": (
        "checkpoints",
        "convert a released checkpoint (the authors' ckpt.pth) into a pointuv checkpoint",
    ),
    "export-checkpoint": (
        "checkpoints",
        "write a pointuv checkpoint's weights in a released layout (the authors' ckpt.pth)",
    ),
    "bench": ("bench", "the whole pipeline: toy set / data -> train -> sample -> render -> metrics -> reports"),
    "render": ("render", "protocol views of a prepared shape or a mesh file as PNG + cameras.json"),
    "metrics": ("metrics", "FID / KID between two folders of images"),
    "evaluate": ("evaluate", "FID / KID (+ LPIPS) of generated textures on a prepared dataset"),
    "cache": ("cache", "size of an evaluation cache, or empty it"),
    "report": ("report", "rebuild a run's tables, figures and HTML page from its metrics.json"),
    "compare": (
        "compare",
        "paired A - B of FID / KID / LPIPS and the diagnostics between two runs on the same protocol and meshes",
    ),
    "regress": (
        "regress",
        "regression gate: evaluate a checkpoint under a baseline's protocol (exit 1 = worse, 2 = error)",
    ),
}


def command_module(module: str) -> ModuleType:
    """The command module `harness.cli.<module>`, imported now: deferred so that a command loads
    only the library it runs, not every command's."""
    return importlib.import_module(f"harness.cli.{module}")


def _top_parser() -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    parser = argparse.ArgumentParser(
        prog="pointuv", description=DESCRIPTION, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    return parser, parser.add_subparsers(dest="command", metavar="COMMAND")


def build_parser(commands: list[str] | None = None) -> argparse.ArgumentParser:
    """The `pointuv` parser with the subcommands of `commands` (default: all of them), each
    added by its module; a module that adds two commands adds both."""
    parser, sub = _top_parser()
    modules = dict.fromkeys(COMMANDS[c][0] for c in (commands or COMMANDS))
    for module in modules:
        command_module(module).add_command(sub)
    return parser


def help_parser() -> argparse.ArgumentParser:
    """The top-level parser for `pointuv --help`: every command's name and line, none loaded."""
    parser, sub = _top_parser()
    for name, (_, line) in COMMANDS.items():
        sub.add_parser(name, help=line)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = argv[0] if argv else None
    if command is None or command in ("-h", "--help"):
        help_parser().print_help()
        return 0
    # a known command loads its own module; anything else gets the top-level parser's error
    parser = build_parser([command]) if command in COMMANDS else help_parser()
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
