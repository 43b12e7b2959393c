"""`pointuv regress`: the regression gate (`harness.regress`). Exit 0 (not worse), 1 (worse),
2 (could not compare: the reason is printed, and written as an erroring JUnit case with --junit)."""

from __future__ import annotations

import argparse
import sys
import traceback
from pathlib import Path

from harness import regress
from harness.cli.options import FORMATTER, add_config_options, non_negative_float
from harness.regress import DEFAULT_METRICS, RULES, GateRequest, RegressError, gate
from harness.regress_junit import is_junit_file, is_regress_out_file, write_junit, write_junit_error
from harness.runner import bench_folder
from pointuv.errors import PointUVError
from pointuv.outdir import OutputDirError, writable_file


def add_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "regress",
        formatter_class=FORMATTER,
        help="regression gate: evaluate a checkpoint under a baseline's protocol (exit 1 = worse, 2 = error)",
        description=regress.__doc__.split("\n\n")[0],
    )
    p.add_argument("--baseline", type=Path, required=True, help="baseline metrics.json (or its folder)")
    p.add_argument("--method", required=True, help="registry name of the method the checkpoint belongs to")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument(
        "--checkpoint",
        nargs="+",
        metavar="CKPT",
        help="a run folder (stages found by key), a checkpoint file (single-stage methods), "
        "or STAGE=PATH for each stage",
    )
    what.add_argument(
        "--candidate",
        type=Path,
        default=None,
        help="an already measured candidate instead: a metrics file of `pointuv evaluate --json` or a "
        "bench run, gated paired against the baseline (same protocol and test shapes)",
    )
    add_config_options(p, "config the checkpoint was trained with; None = the baseline's resolved config")
    p.add_argument(
        "--data",
        type=Path,
        default=None,
        help="prepared dataset; None = the baseline's (a toy set is rebuilt under --work if absent)",
    )
    p.add_argument("--work", type=Path, default=Path("runs/regress"), help="scratch folder (samples, renders, caches)")
    p.add_argument("--metrics", default=DEFAULT_METRICS, help="comma-separated metrics to gate on")
    p.add_argument("--sigma", type=non_negative_float, default=None, help="override gate.sigma (unpaired rows only)")
    p.add_argument(
        "--rule",
        choices=RULES,
        default="sign-flip",
        help="decision of paired FID / KID rows: a sign-flip permutation test over meshes (exact false-alarm "
        "control), or the paired bootstrap's one-sided bound (docs/regression-gate.md)",
    )
    p.add_argument("--out", type=Path, default=None, help="also write the candidate's metrics here (JSON)")
    p.add_argument(
        "--junit",
        type=Path,
        default=None,
        help="also write the decision as JUnit XML (one test case per category and metric; an error "
        "that stops the gate is one erroring case), for CI systems to show per metric",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing --junit / --out file that the gate did not write",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Exit 0 (not worse), 1 (worse), 2 (could not compare: the reason is printed)."""
    junit = getattr(args, "junit", None)
    try:  # the output files, before any work: never a file the gate did not write (the baseline included)
        if junit is not None:
            writable_file(junit, is_junit_file, overwrite=args.overwrite, flag="--junit")
        if args.out is not None:
            writable_file(args.out, is_regress_out_file, overwrite=args.overwrite, flag="--out")
    except OutputDirError as e:
        print(f"pointuv regress: error: {e}", file=sys.stderr)
        return 2
    try:
        request = GateRequest(
            baseline=args.baseline,
            method=args.method,
            checkpoint=args.checkpoint,
            candidate=args.candidate,
            config=args.config,
            overrides=tuple(args.overrides),
            data=args.data,
            work=args.work,
            metrics=args.metrics,
            sigma=args.sigma,
            rule=args.rule,
            out=args.out,
            quiet=args.quiet,
        )
        if request.candidate is not None:
            verdict = gate(request)
        else:
            # --work is a bench run folder: ours or refused, and one run at a time
            with bench_folder(Path(request.work), log=lambda line: print(f"pointuv regress: {line}", file=sys.stderr)):
                verdict = gate(request)
    except (RegressError, PointUVError, FileNotFoundError, ValueError) as e:
        print(f"pointuv regress: error: {e}", file=sys.stderr)
        if junit is not None:
            write_junit_error(junit, args.method, str(e))
        return 2
    except Exception as e:  # an unexpected failure must not read as "worse" (exit 1)
        traceback.print_exc()
        print("pointuv regress: error: evaluation failed (traceback above)", file=sys.stderr)
        if junit is not None:
            write_junit_error(junit, args.method, f"evaluation failed: {type(e).__name__}: {e}")
        return 2
    print(verdict.render())
    if junit is not None:
        write_junit(junit, verdict)
        print(f"JUnit report: {junit}")
    return 1 if verdict.failed else 0
