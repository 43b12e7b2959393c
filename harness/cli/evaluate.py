"""`pointuv evaluate`: FID / KID (+ LPIPS) of generated textures or textured meshes on a prepared dataset.

    pointuv evaluate --data PREPARED_DIR --textures DIR [--split test] [--json OUT]
        FID / KID (and LPIPS diversity with --lpips) of generated textures on a prepared
        dataset's meshes. Textures: DIR/<shape id>.png (sample 0) or DIR/<shape id>/<k>.png
        (samples k = 0, 1, ...), each R x R RGB in the shape's atlas.
    pointuv evaluate --data PREPARED_DIR --meshes DIR [--tolerance 0.02] [--json OUT]
        FID / KID of textured meshes from any method (own UVs + images, vertex or face colours;
        OBJ+MTL+PNG, GLB, PLY), matched to the test shapes by id and checked against their
        geometry (`eval.meshes`: the matching rule, the tolerance, what is skipped), beside the
        floor row: the test shapes' own source meshes through the same path (docs/meshes.md).

The evaluation itself is `harness.dataset_evaluation.evaluate_folder`; this module turns the
flags into its `EvaluationRequest`. --json OUT writes a metrics file (`harness.evaluate_record`;
`-` = stdout) that `pointuv compare` and `pointuv regress --candidate` read; --strict makes any
unscored test shape (or extra texture entry) exit code 1. Every output names the protocol
(label + checksum) and N; `--config` / `--set eval.KEY=VALUE` select the protocol's knobs
(`EvalConfig`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from harness.cli.options import (
    EVAL_CONFIG_HELP,
    FORMATTER,
    add_config_options,
    count,
    eval_protocol,
    non_negative_float,
    say_for,
)
from harness.dataset_evaluation import EvaluationRequest, evaluate_folder
from harness.evaluate_record import check_evaluation_output, check_set_name
from pointuv.config import load_config
from pointuv.train import distributed


def add_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="FID / KID (+ LPIPS) of generated textures on a prepared dataset",
        formatter_class=FORMATTER,
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--data", required=True, help="prepared dataset root")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--textures", help="folder: <shape id>.png or <shape id>/<sample>.png per test shape")
    what.add_argument(
        "--meshes", help="folder of textured meshes (**/<shape id>.obj or **/<shape id>/*.obj, .glb, .ply)"
    )
    p.add_argument(
        "--tolerance",
        type=non_negative_float,
        default=None,
        help="--meshes: largest relative Chamfer distance to the test shape (default eval.meshes.DEFAULT_TOLERANCE)",
    )
    p.add_argument("--split", default="test", help="dataset split to evaluate")
    p.add_argument(
        "--json",
        default=None,
        help="write the result here as a metrics file (`pointuv compare` / `regress --candidate` read it); - = stdout",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing --json file that is not an evaluation file pointuv wrote",
    )
    p.add_argument("--cache", default=None, help="feature / G-buffer cache folder (default: DATA/.cache/eval)")
    p.add_argument("--no-cache", action="store_true", help="keep nothing on disk")
    p.add_argument(
        "--bootstrap", type=count, default=None, help="bootstrap resamples over meshes (default: eval.bootstrap)"
    )
    p.add_argument(
        "--lpips", action="store_true", help="also LPIPS diversity over each shape's samples (needs >= 2 per shape)"
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="exit 1 when any test shape is not scored (no mesh, refused or unreadable) or --textures has "
        "entries for no test shape",
    )
    p.add_argument("--name", default=None, help="the scored set's name in the --json file (default: meshes / textures)")
    p.add_argument(
        "--no-floor",
        action="store_true",
        help="--meshes: skip the floor row (the test shapes' own source meshes through the same path)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_config_options(p, EVAL_CONFIG_HELP, config_type=None)
    p.set_defaults(func=run_evaluate)


def run_evaluate(args) -> int:
    """FID / KID (and LPIPS) of a texture folder; under torchrun each rank extracts the features
    of its shard of the shapes and rank 0 computes and writes the result (`harness.shards`)."""
    info = distributed.init_distributed()
    try:
        # what the run will write, checked before any work: not a file pointuv did not write, not
        # a name of a row the file adds itself
        if args.json and args.json != "-":
            check_evaluation_output(Path(args.json), args.overwrite)
        if args.name is not None:
            check_set_name(args.name)
        cfg, protocol = eval_protocol(args)
        full_cfg = load_config(args.config, args.overrides)
        return evaluate_folder(request(args), cfg, full_cfg, protocol, info, say_for(args.json))
    finally:
        distributed.shutdown()


def request(args: argparse.Namespace) -> EvaluationRequest:
    """The evaluation the flags ask for."""
    return EvaluationRequest(
        data=args.data,
        split=args.split,
        textures=args.textures,
        meshes=args.meshes,
        json=args.json,
        name=args.name,
        tolerance=args.tolerance,
        bootstrap=args.bootstrap,
        lpips=args.lpips,
        strict=args.strict,
        floor=not args.no_floor,
        cache=None if args.no_cache else (args.cache or Path(args.data) / ".cache" / "eval"),
        progress=not args.quiet,
    )
