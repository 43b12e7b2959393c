"""`pointuv metrics`: FID / KID between two folders of images.

    pointuv metrics --real DIR --fake DIR [--json OUT]

The folders' images are read sorted by name, like clean-fid's folder mode (`eval.api.folder_features`).
The output names the protocol (label + checksum) and N; `--config` / `--set eval.KEY=VALUE`
select the protocol's knobs (`EvalConfig`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from eval.api import IMAGE_EXTENSIONS, compute_metrics, folder_features
from eval.features import inception_weights_sha1
from harness.cli.options import EVAL_CONFIG_HELP, FORMATTER, add_config_options, eval_protocol, say_for
from pointuv.io import atomic_write_json, read_image


def add_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "metrics",
        help="FID / KID between two folders of images",
        formatter_class=FORMATTER,
        description="FID / KID (clean-fid folder mode) between two folders of images, sorted by name.",
    )
    p.add_argument("--real", required=True, help="folder of real images")
    p.add_argument("--fake", required=True, help="folder of generated images")
    p.add_argument("--json", default=None, help="write the result here (- = stdout)")
    p.add_argument("--cache", default=None, help="feature cache folder (default: none)")
    p.add_argument(
        "--bootstrap", type=int, default=None, help="bootstrap resamples over images (default: eval.bootstrap)"
    )
    add_config_options(p, EVAL_CONFIG_HELP, config_type=None)
    p.set_defaults(func=run_metrics)


def run_metrics(args) -> int:
    cfg, protocol = eval_protocol(args)
    kw = dict(
        protocol=protocol, cache_dir=args.cache, weights_path=cfg.inception_weights or None, batch_size=cfg.batch_size
    )
    real, notes_r = folder_features(args.real, **kw)
    fake, notes_f = folder_features(args.fake, **kw)
    notes = notes_r + notes_f
    shape_r, shape_f = _first_size(args.real), _first_size(args.fake)
    if shape_r != shape_f:
        notes.append(
            f"real images are {shape_r[0]}x{shape_r[1]}, generated {shape_f[0]}x{shape_f[1]}; both are resized to "
            f"{protocol.feature_size}"
        )
    boot = cfg.bootstrap if args.bootstrap is None else args.bootstrap
    weights_sha1 = inception_weights_sha1(cfg.inception_weights or None, protocol.weights_sha1)
    res = compute_metrics(real, fake, protocol, weights_sha1, boot, cfg.bootstrap_seed, notes, group_unit="images")
    say_for(args.json)(res.summary())
    payload = {**res.to_json(), "mode": "folders", "real": str(args.real), "fake": str(args.fake)}
    if args.json == "-":
        sys.stdout.write(json.dumps(payload, indent=2) + "\n")
    elif args.json:
        atomic_write_json(args.json, payload)
    return 0


def _first_size(folder) -> tuple[int, int]:
    first = min(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
    h, w = read_image(first)[0].shape[:2]
    return w, h
