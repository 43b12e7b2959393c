"""`pointuv import-checkpoint | export-checkpoint`: checkpoint conversion (`pointuv.interop.checkpoints`).

    pointuv import-checkpoint SRC --format authors --stage coarse|fine --config CONFIG --out OUT [--method NAME]
    pointuv export-checkpoint SRC --format authors --out OUT [--weights ema|model]

OUT of an import is a checkpoint file (*.pt / *.pth) or a run folder (OUT/<stage_key>/checkpoint.pt,
what `pointuv sample --checkpoint OUT` looks up); docs/authors.md walks through the release.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from harness.cli.options import FORMATTER, add_config_options
from harness.registry import get_method, load_run_config
from pointuv.interop.checkpoints import export_authors_checkpoint, import_authors_checkpoint

FORMATS = ("authors",)


def add_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "import-checkpoint",
        formatter_class=FORMATTER,
        help="convert a released checkpoint (the authors' ckpt.pth) into a pointuv checkpoint",
    )
    p.add_argument("src", type=Path, help="the released checkpoint file")
    p.add_argument("--format", choices=FORMATS, required=True, default=argparse.SUPPRESS, help="layout of SRC")
    p.add_argument(
        "--stage", choices=("coarse", "fine"), required=True, default=argparse.SUPPRESS, help="the network SRC holds"
    )
    add_config_options(
        p,
        "config the checkpoint is used with (configs/paper/<category>.yaml; CLIP ones: <category>-text|image.yaml)",
        required=True,
    )
    p.add_argument("--method", default="pointuv", help="registry name whose stage key the checkpoint gets")
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        default=argparse.SUPPRESS,
        help="checkpoint file (*.pt, *.pth) or run folder (OUT/<stage_key>/checkpoint.pt)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing output checkpoint")
    p.set_defaults(func=run_import)

    p = subparsers.add_parser(
        "export-checkpoint",
        formatter_class=FORMATTER,
        help="write a pointuv checkpoint's weights in a released layout (the authors' ckpt.pth)",
    )
    p.add_argument("src", type=Path, help="a pointuv checkpoint file or stage folder")
    p.add_argument("--format", choices=FORMATS, required=True, default=argparse.SUPPRESS, help="layout to write")
    p.add_argument("--out", type=Path, required=True, default=argparse.SUPPRESS, help="file to write")
    p.add_argument("--weights", choices=("ema", "model"), default="ema", help="which weights of SRC")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    p.set_defaults(func=run_export)


def run_import(args: argparse.Namespace) -> int:
    method = get_method(args.method, load_run_config(args.config, list(args.overrides)))
    path = import_authors_checkpoint(args.src, stage=args.stage, method=method, out=args.out, overwrite=args.overwrite)
    print(f"{args.src} -> {path} ({args.method}:{args.stage})")
    return 0


def run_export(args: argparse.Namespace) -> int:
    path = export_authors_checkpoint(args.src, args.out, weights=args.weights, overwrite=args.overwrite)
    print(f"{args.src} -> {path} ({args.format} layout)")
    return 0
