"""`pointuv cache DIR [--clean]`: size of an evaluation cache; --clean deletes the entries pointuv
wrote (`eval.cache`), nothing else."""

from __future__ import annotations

import argparse
from pathlib import Path

from eval.cache import cache_entries, clean_cache, format_bytes
from harness.cli.options import FORMATTER


def add_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "cache",
        help="size of an evaluation cache, or empty it",
        formatter_class=FORMATTER,
        description="Size of an evaluation cache (default DATA/.cache/eval) and, with --clean, "
        "delete the entries pointuv wrote there (nothing else).",
    )
    p.add_argument("folder", help="the cache folder (e.g. DATA/.cache/eval)")
    p.add_argument("--clean", action="store_true", help="delete the cache's own entries")
    p.set_defaults(func=run_cache)


def run_cache(args) -> int:
    folder = Path(args.folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: cache folder not found")
    ours, other = cache_entries(folder)
    size = sum(p.stat().st_size for p in ours)
    if not args.clean:
        print(
            f"cache {folder}: {len(ours)} entries, {format_bytes(size)}"
            + (f"; {len(other)} other files (not pointuv's, never deleted)" if other else "")
        )
        return 0
    n, freed, kept = clean_cache(folder)
    print(
        f"cache {folder}: deleted {n} entries, freed {format_bytes(freed)}"
        + (f"; kept {len(kept)} files pointuv did not write: {', '.join(map(str, kept[:5]))}" if kept else "")
    )
    return 0
