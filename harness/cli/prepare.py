"""`pointuv prepare`: source meshes -> prepared shapes (`pointuv.data.prepare`)."""

from __future__ import annotations

import argparse

import yaml

from harness.cli.options import FORMATTER, add_config_options
from pointuv.config import load_config, to_dict
from pointuv.data.prepare import find_sources, prepare
from pointuv.data.transfer import GT_METHODS

SOURCES = ("shapenet", "meshes", "authors")


def add_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "prepare",
        help="source meshes -> prepared shapes (atlas, maps, GT texture, points, style labels)",
        formatter_class=FORMATTER,
        description=(
            "Prepare source meshes into the prepared-shape layout of pointuv.data.shape: atlas, shape maps, "
            "GT texture, K FPS points, style labels. Resumable; failed shapes are listed and give exit code 1."
        ),
    )
    add_config_options(p, "YAML config (None: built-in paper-scale defaults)", config_type=None)
    p.add_argument(
        "--source", choices=SOURCES, default="meshes", help="source layout (authors: the authors' preprocessed release)"
    )
    p.add_argument("--root", required=True, help="source root folder")
    p.add_argument(
        "--category",
        default=None,
        help="chair|table|car|bench|all, or a top-level mesh folder (None: every mesh of a --source meshes "
        "folder; the config's category for shapenet / authors)",
    )
    p.add_argument("--out", required=True, help="prepared dataset root")
    p.add_argument(
        "--split-file",
        default=None,
        help="JSON / text / ShapeNet CSV split file (None: seeded split from data.test_fraction, data.split_seed)",
    )
    p.add_argument(
        "--gt-method", choices=GT_METHODS, default=None, help="GT texture transfer (None: the config's data.gt_method)"
    )
    p.add_argument("--workers", type=int, default=None, help="worker processes (None: the config's data.workers)")
    p.add_argument(
        "--retry-failed", action="store_true", help="recompute shapes that failed before with unchanged inputs"
    )
    p.add_argument(
        "--dry-run", action="store_true", help="print the resolved config and the shapes found, prepare nothing"
    )
    p.set_defaults(func=run)


def resolved_category(category: str | None, source: str, config_category: str) -> str:
    """The category `prepare` takes: `--category`, else every mesh of a plain mesh folder (whose
    categories are its top-level folders, not ShapeNet's), else the config's category."""
    if category is not None:
        return category
    return "all" if source == "meshes" else config_category


def run(args: argparse.Namespace) -> int:
    overrides = list(args.overrides)
    if args.gt_method is not None:
        overrides.append(f"data.gt_method={args.gt_method}")
    if args.workers is not None:
        overrides.append(f"data.workers={args.workers}")
    cfg = load_config(args.config, overrides)
    cat = resolved_category(args.category, args.source, cfg.category)
    if args.dry_run:
        print(yaml.safe_dump({"data": to_dict(cfg.data), "category": cat}, sort_keys=False), end="")
        items, skipped = find_sources(args.source, args.root, cat, args.out, args.split_file)
        print(f"{len(items)} shapes found, {len(skipped)} files skipped under {args.root}")
        return 0
    summary = prepare(cfg, args.source, args.root, args.out, cat, args.split_file, retry_failed=args.retry_failed)
    print(summary.format())
    return 0 if summary.ok else 1
