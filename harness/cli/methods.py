"""`pointuv methods`: the registered methods and ablation variants, with their stages (`harness.registry`)."""

from __future__ import annotations

import argparse

from harness.cli.options import FORMATTER
from harness.registry import METHODS, get_method
from pointuv.config import Config


def add_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "methods", formatter_class=FORMATTER, help="list the registered methods and ablation variants"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = Config()
    stages = {name: "[" + ", ".join(get_method(name, cfg).stages()) + "]" for name in METHODS}
    w_name, w_stages = max(map(len, METHODS), default=0), max(map(len, stages.values()), default=0)
    for name, spec in METHODS.items():
        print(f"{name:<{w_name}}  {stages[name]:<{w_stages}}  {spec.description}")
    return 0
