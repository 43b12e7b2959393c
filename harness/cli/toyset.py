"""`pointuv toyset`: generate the procedural toy set (`pointuv.data.toyset`) and optionally prepare it
(`pointuv.data.prepare`)."""

from __future__ import annotations

import argparse

from harness.cli.options import FORMATTER, add_config_options
from pointuv.config import load_config
from pointuv.data.prepare import prepare
from pointuv.data.toyset import __doc__ as TOYSET_DOC
from pointuv.data.toyset import generate_toyset


def add_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "toyset",
        help="generate the procedural toy set as textured OBJ files (and optionally prepare it)",
        formatter_class=FORMATTER,
        description=TOYSET_DOC.split("\n\n")[0],
    )
    add_config_options(
        p, "YAML config; its toyset and data sections are used (None: built-in defaults)", config_type=None
    )
    p.add_argument("--out", required=True, help="folder for the generated meshes")
    p.add_argument(
        "--prepare-out", default=None, help="also prepare the meshes into this dataset root (None: only generate)"
    )
    p.add_argument(
        "--workers", type=int, default=None, help="prepare worker processes (None: the config's data.workers)"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    overrides = list(args.overrides) + ([f"data.workers={args.workers}"] if args.workers is not None else [])
    cfg = load_config(args.config, overrides)
    manifest = generate_toyset(cfg.toyset, args.out)
    print(
        f"toyset: {len(manifest['shapes'])} meshes ({', '.join(cfg.toyset.categories)}) "
        f"in {manifest['seconds']:.1f} s -> {args.out}"
    )
    if args.prepare_out is None:
        return 0
    summary = prepare(cfg, "meshes", args.out, args.prepare_out, category="all")
    print(summary.format())
    return 0 if summary.ok else 1
