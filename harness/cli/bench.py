"""`pointuv bench`: the whole pipeline into one run folder (`harness.bench.run_bench`)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import yaml

from eval.schema import METRICS_FILE
from harness import bench as bench_module
from harness.bench import BenchOptions, bench_plan, run_bench
from harness.cli.options import FORMATTER, add_config_options
from harness.registry import load_run_config
from pointuv.config import to_dict


def add_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "bench",
        formatter_class=FORMATTER,
        help="the whole pipeline: toy set / data -> train -> sample -> render -> metrics -> reports",
        description=bench_module.__doc__.split("\n\n")[0],
    )
    add_config_options(p, "run config (YAML), e.g. configs/toy.yaml", required=True)
    p.add_argument("--out", type=Path, default=None, help="run folder; None = runs/<config name>")
    p.add_argument(
        "--data",
        type=Path,
        default=None,
        help="prepared dataset, or a ShapeNet / mesh folder to prepare; None = generate the toy set",
    )
    p.add_argument(
        "--source", choices=("auto", "shapenet", "meshes"), default="auto", help="layout of an unprepared --data"
    )
    p.add_argument(
        "--checkpoint",
        dest="checkpoints",
        action="append",
        default=[],
        metavar="[METHOD:]STAGE=PATH",
        help="use this checkpoint for a stage instead of training it, repeatable: coarse=PATH applies to "
        "every bench method whose coarse stage it fits, pointuv:fine=PATH to one method (checked "
        "against its stage and config); e.g. from `pointuv import-checkpoint`",
    )
    p.add_argument("--report", type=Path, default=None, help="also write the report here (e.g. reports/toy)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda[:i]")
    p.add_argument("--dry-run", action="store_true", help="print the resolved config and the plan, run nothing")
    p.add_argument("--quiet", action="store_true", help="no progress bars or stage lines")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = load_run_config(args.config, args.overrides)
    out = args.out or Path("runs") / cfg.name
    opts = BenchOptions(
        out=out,
        data=args.data,
        source=args.source,
        report=args.report,
        device=args.device,
        progress=not args.quiet,
        quiet=args.quiet,
        checkpoints=tuple(args.checkpoints),
    )
    if args.dry_run:
        lines = bench_plan(cfg, opts)  # a bad --checkpoint fails before any output
        print(yaml.safe_dump(to_dict(cfg), sort_keys=False), end="")
        print("\n".join(lines))
        return 0
    t0 = time.perf_counter()
    bench, mf = run_bench(cfg, opts)
    if not bench.runner.is_main:
        return 0
    print(bench.runner.summary())
    print(
        f"bench {cfg.name}: {len(mf.methods)} methods, protocol {mf.protocol.name} ({mf.protocol.checksum}), "
        f"{sum(len(v) for v in mf.dataset.test_ids.values())} test meshes; {time.perf_counter() - t0:.1f} s this "
        f"invocation -> {out / METRICS_FILE}" + (f", report {args.report}" if args.report else "")
    )
    return 0
