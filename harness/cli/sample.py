"""`pointuv sample`: generate textures into a sample folder (`pointuv.methods.runs.sample_method`).

    pointuv sample --config C --data PREPARED --method NAME --checkpoint RUN_DIR --out DIR [--split test] [--samples S]

The folder is what `pointuv evaluate --textures DIR` reads (`pointuv.data.samples`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from harness.cli.options import FORMATTER, add_config_options
from harness.registry import get_method, load_run_config
from pointuv.methods.runs import sample_method, sampling_knobs


def add_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sample", formatter_class=FORMATTER, help="generate textures (PNG, intermediate maps, textured OBJ and GLB)"
    )
    add_config_options(p, "run config (YAML)", required=True)
    p.add_argument("--data", type=Path, required=True, default=argparse.SUPPRESS, help="prepared dataset folder")
    p.add_argument("--method", required=True, default=argparse.SUPPRESS, help="registry name (see `pointuv methods`)")
    p.add_argument(
        "--checkpoint",
        nargs="+",
        required=True,
        default=argparse.SUPPRESS,
        metavar="CKPT",
        help=(
            "a run folder (stages found by key), a checkpoint file (single-stage methods), or STAGE=PATH for each stage"
        ),
    )
    p.add_argument("--out", type=Path, required=True, default=argparse.SUPPRESS, help="output folder")
    p.add_argument("--split", default="test", help="split to sample when --ids is not given")
    p.add_argument("--ids", nargs="*", default=None, help="shape ids to sample; None = the whole --split")
    p.add_argument("--samples", type=int, default=1, help="textures per shape")
    p.add_argument("--seed", type=int, default=0, help="run seed; texture k of shape s is seeded from (seed, s, k)")
    p.add_argument(
        "--t-c", dest="t_c", type=float, default=None, help="condition truncation t_c; None = the config's fine.t_c"
    )
    p.add_argument(
        "--sample-steps", type=int, default=None, help="reverse steps; None = the config's diffusion.sample_steps"
    )
    p.add_argument(
        "--style", type=int, default=None, help="style label for every texture; None = drawn per texture from its seed"
    )
    p.add_argument("--batch-size", type=int, default=8, help="textures per network batch (results do not depend on it)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda[:i]")
    p.add_argument("--no-mesh", action="store_true", help="skip the textured OBJ / GLB exports")
    p.add_argument("--overwrite", action="store_true", help="resample everything, replacing what --out holds")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    method = get_method(args.method, load_run_config(args.config, list(args.overrides)))
    knobs = sampling_knobs(method, {"t_c": args.t_c, "sample_steps": args.sample_steps, "style": args.style})
    done = sample_method(
        method,
        args.data,
        args.checkpoint,
        args.out,
        ids=args.ids,
        split=args.split,
        samples=args.samples,
        seed=args.seed,
        knobs=knobs,
        batch_size=args.batch_size,
        device=args.device,
        mesh=not args.no_mesh,
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    if done is not None:  # rank 0 (or the only process)
        print(
            f"{done.made} textures written, {done.total - done.made} already there: {done.out}"
            + (f" ({done.world_size} processes)" if done.distributed else "")
        )
    return 0
