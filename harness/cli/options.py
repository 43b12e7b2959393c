"""Flags shared by the commands: `--config` and `--set`, declared in one place, and what the
evaluation commands read from them."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable

from eval.protocol import Protocol, protocol_from_config
from pointuv.config import EvalConfig, load_config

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
