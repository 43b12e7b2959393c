"""What each difference of the authors' coarse -> fine hand-off does to FID / KID.

Under the authors' sampler knobs (docs/samplers.md) four details of the hand-off follow their
code: `clamp_points` (spread the unclipped point colours, clamp the map), `coarse_png` (the
coarse map through their 8-bit PNG, floor levels, the smooth map from it), `levels` (the
texture floored to 8 bits) and `schedule_dtype` (float32 fine constants). This script samples
one set of textures with all four as theirs, then one set per knob switched back to the
`pointuv` choice, and one with all four switched back, every set from the same texture seeds
(so the sets differ only by the knob), and prints FID / KID of each against the GT renders
under `authors-v1`, with each set's difference from the first.

It reuses a bench run's prepared shapes and Point-UV checkpoints (the micro bench is enough):

    pointuv bench --config configs/micro.yaml --out /tmp/micro
    .venv/bin/python benchmarks/authors_handoff.py --run /tmp/micro --samples 4
    .venv/bin/python benchmarks/authors_handoff.py --run /tmp/micro --samples 4 --method pointuv-no-fine

Every prepared shape of the run (training and test) is sampled `--samples` times: with the micro
run's 10 shapes that is 40 textures, 80 renders per set, too few for FID to mean much in
absolute terms, but the sets are paired (same shapes, seeds and cameras), so a difference that
a knob makes shows. Also printed per set: the share of texels whose written 8-bit level differs
from the first set's.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval.extraction import evaluate_textures  # noqa: E402
from eval.protocol import protocol_from_config  # noqa: E402
from harness.registry import get_method  # noqa: E402
from pointuv.config import load_config  # noqa: E402
from pointuv.data.shape import PreparedDataset  # noqa: E402
from pointuv.seeds import texture_seed  # noqa: E402
from pointuv.train.checkpoint import load_models  # noqa: E402

AUTHORS = ["coarse.sampler.preset=authors", "fine.sampler.preset=authors", "eval.protocol=authors-v1"]
# (label, overrides on top of AUTHORS): each hand-off knob switched back to the pointuv choice
VARIANTS = [
    ("authors (all four theirs)", []),
    ("clamp_points: clamp, then spread", ["coarse.sampler.clamp_points=true"]),
    ("coarse_png: float hand-off", ["fine.sampler.coarse_png=false"]),
    ("levels: nearest", ["fine.sampler.levels=round"]),
    ("schedule_dtype: float64", ["fine.sampler.schedule_dtype=float64"]),
    (
        "all four ours",
        [
            "coarse.sampler.clamp_points=true",
            "fine.sampler.coarse_png=false",
            "fine.sampler.levels=round",
            "fine.sampler.schedule_dtype=float64",
        ],
    ),
]


def sample_set(cfg, run: Path, shapes, samples: int, method_name: str) -> dict[tuple[str, int], torch.Tensor]:
    """(shape id, k) -> texture (3, R, R) in [0, 1], at the 8-bit levels it would be written at."""
    method = get_method(method_name, cfg)
    models = load_models(method, run / "train")
    out = {}
    for shape in shapes:
        for k in range(samples):
            tex = method.sample(models, [shape], [texture_seed(cfg.seed, shape.shape_id, k)])[0]
            out[(shape.shape_id, k)] = torch.round(tex.clamp(0, 1) * 255) / 255  # as save_png writes it
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--run", type=Path, required=True, help="a `pointuv bench` output folder (config.yaml, data/, train/)"
    )
    p.add_argument("--samples", type=int, default=4, help="textures per shape")
    p.add_argument("--method", default="pointuv", help="pointuv, or pointuv-no-fine (the coarse map is the texture)")
    p.add_argument("--set", dest="overrides", action="append", default=[], help="extra config overrides")
    args = p.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    ds = PreparedDataset(args.run / "data")
    shapes = [ds[i] for i in ds.ids()]
    n = len(shapes) * args.samples
    print(
        f"{args.method}: {len(shapes)} shapes x {args.samples} samples = {n} textures per set, run {args.run}",
        flush=True,
    )
    print("| variant | FID | dFID | KID x 1e3 | dKID x 1e3 | texels moved | s |")
    print("|---|---|---|---|---|---|---|", flush=True)
    base = None
    for label, extra in VARIANTS:
        cfg = load_config(args.run / "config.yaml", [*AUTHORS, *extra, *args.overrides])
        t0 = time.perf_counter()
        textures = sample_set(cfg, args.run, shapes, args.samples, args.method)
        if base is not None and all(torch.equal(textures[key], base[0][key]) for key in textures):
            fid, kid = base[1], base[2]  # the same bytes: the same numbers, not recomputed
        else:
            res = evaluate_textures(
                shapes,
                textures,
                protocol_from_config(cfg.eval),
                cache_dir=args.run / "cache",
                progress=False,
                bootstrap=0,
                weights_path=cfg.eval.inception_weights or None,
            )
            fid, kid = res.fid, res.kid.mean
        if base is None:
            base = (textures, fid, kid)
        moved = np.mean([float((textures[key] != base[0][key]).any(0).float().mean()) for key in textures])
        print(
            f"| {label} | {fid:.3f} | {fid - base[1]:+.3f} | {kid * 1e3:.3f} | {(kid - base[2]) * 1e3:+.3f} | "
            f"{moved:.2%} | {time.perf_counter() - t0:.0f} |",
            flush=True,
        )
    print(
        f"{len(res.fake.features)} fake / {len(res.real.features)} real renders per set, protocol {res.protocol.name}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
