"""Flags shared by the commands: `--config` and `--set`, declared in one place, what the
evaluation commands read from them, and the types of numeric options (`finite_float`, `count`,
...: a number parsed as a number, in its interval, or a one-line argparse error)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable

from eval.protocol import Protocol, protocol_from_config
from pointuv.config import EvalConfig, load_config, range_problem

# every subcommand's help shows the defaults
FORMATTER = argparse.ArgumentDefaultsHelpFormatter

SET_METAVAR = "KEY.PATH=VALUE"
SET_HELP = "config override, repeatable, e.g. --set train.steps=200 (the value is read as YAML)"


def add_config_options(
    p: argparse.ArgumentParser, config_help: str, *, required: bool = False, config_type: type | None = Path
) -> None:
    """`--config` (a YAML file; what it is used for is `config_help`) and `--set KEY.PATH=VALUE`
    (repeatable, collected in `args.overrides`, applied after the file by
    `pointuv.config.load_config`)."""
    p.add_argument(
        "--config",
        type=config_type,
        required=required,
        default=argparse.SUPPRESS if required else None,
        help=config_help,
    )
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar=SET_METAVAR, help=SET_HELP)


# what `--config` is to the evaluation commands (render, metrics, evaluate)
EVAL_CONFIG_HELP = "YAML config whose `eval:` section sets the protocol knobs"


def eval_protocol(args: argparse.Namespace) -> tuple[EvalConfig, Protocol]:
    """The `eval:` section of `--config` / `--set`, and the protocol it selects."""
    cfg = load_config(args.config, args.overrides).eval
    return cfg, protocol_from_config(cfg)


def say_for(json_target: str | None) -> Callable[..., None]:
    """print for the human-readable lines: stderr when `--json -` keeps stdout for the JSON."""
    stream = sys.stderr if json_target == "-" else sys.stdout
    return lambda *a: print(*a, file=stream)


# --------------------------------------------------------------------------- numeric option types


def _number(kind: type, name: str, lo: float | None, hi: float | None, lo_open: bool = False, hi_open: bool = False):
    """An argparse `type=` reading a `kind` (int or float) that must lie in the interval
    (`pointuv.config.range_problem`, the rule configs are checked with): `nan`, `inf`, `-5` for a
    count are refused with "argument --x: 'nan': must be a finite number"."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: not {'an integer' if kind is int else 'a number'}") from None
        problem = range_problem(float(value), lo, hi, lo_open, hi_open)
        if problem:
            raise argparse.ArgumentTypeError(f"{text!r}: {problem}")
        return value

    parse.__name__ = name
    return parse


finite_float = _number(float, "finite_float", None, None)
non_negative_float = _number(float, "non_negative_float", 0.0, None)
fraction = _number(float, "fraction", 0.0, 1.0)  # t_c, a share in [0, 1]
count = _number(int, "count", 0, None)  # resamples, seeds, indices: 0 allowed
positive_int = _number(int, "positive_int", 1, None)  # samples, steps, batch sizes, workers
