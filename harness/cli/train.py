"""`pointuv train`: train a method's stages (`pointuv.methods.runs.train_method`).

pointuv train --config C --data PREPARED --method NAME --out RUN_DIR [--stage all] [--steps N]
              [--set K=V ...] [--dry-run]
torchrun --nproc_per_node 4 -m harness.cli train ...          (data parallel, same result)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import yaml

from harness.cli.options import FORMATTER, add_config_options
from harness.registry import get_method, load_run_config
from pointuv.config import to_dict
from pointuv.methods.runs import stages_to_run, train_method, train_steps
from pointuv.train.checkpoint import CHECKPOINT_FILE, load_checkpoint


def add_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train", formatter_class=FORMATTER, help="train a method's stages (works under torchrun, DDP)"
    )
    add_config_options(p, "run config (YAML)", required=True)
    p.add_argument("--data", type=Path, required=True, default=argparse.SUPPRESS, help="prepared dataset folder")
    p.add_argument("--method", required=True, default=argparse.SUPPRESS, help="registry name (see `pointuv methods`)")
    p.add_argument("--stage", default="all", help="stage to train (e.g. coarse, fine), or all in order")
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        default=argparse.SUPPRESS,
        help="run folder; each stage trains in RUN_DIR/<stage_key>/",
    )
    p.add_argument("--split", default="train", help="split to train on")
    p.add_argument("--steps", type=int, default=None, help="total optimiser steps per stage; None = train.steps")
    p.add_argument("--restart", action="store_true", help="start afresh instead of resuming a stage's checkpoint")
    p.add_argument(
        "--dry-run", action="store_true", help="print the resolved config and the stage folders, train nothing"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    method = get_method(args.method, load_run_config(args.config, list(args.overrides)))
    stages = stages_to_run(method, args.stage)
    steps = train_steps(method, args.steps)
    if args.dry_run:
        print(yaml.safe_dump(to_dict(method.cfg), sort_keys=False), end="")
        print(f"# method {method.variant}: {steps} steps per stage, global batch {method.cfg.train.batch_size}")
        for s in stages:
            ckpt = Path(args.out) / method.stage_key(s) / CHECKPOINT_FILE
            state = f"at step {load_checkpoint(ckpt).get('step', '?')}" if ckpt.is_file() else "new"
            print(f"# stage {s}: {ckpt.parent} ({state})")
        return 0
    train_method(
        method,
        args.data,
        args.out,
        stages=stages,
        steps=steps,
        split=args.split,
        restart=args.restart,
        progress=not args.quiet,
        config_path=args.config,
    )
    return 0
