"""LPIPS network benchmark: seconds per protocol-size image for each LPIPS network.

LPIPS diversity runs every render of every sample through the network once (the pairs reuse the
features), so seconds per image times the number of renders is what a run's LPIPS costs. Timed:
the trunk features (`LPIPSModel.features`) of uint8 images at the protocol's side, for the
random-trunk AlexNet (the same arithmetic as the paper's AlexNet-LPIPS, whose weights need not
be present) and the shift-tolerant AlexNet of `st-alex` (needs the pinned stlpips-pytorch
wheel's file), interleaved `--repeats` times, each the fastest; on a shared machine the seconds
move with its load, the ratio much less.

    .venv/bin/python benchmarks/lpips_networks.py                   # 512 px, batch 4, 1 thread
    .venv/bin/python benchmarks/lpips_networks.py --threads 2 --renders 576
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval.lpips_diversity import build_lpips  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--side", type=int, default=512, help="image side (the protocol's resolution)")
    ap.add_argument("--batch", type=int, default=4, help="images per forward (a mesh's views)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--renders", type=int, default=0, help="also print the total for this many renders")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    models = {"alexnet (random trunk)": build_lpips("random"), "st-alex": build_lpips("st-alex")}
    x = torch.randint(
        0, 256, (args.batch, 3, args.side, args.side), dtype=torch.uint8, generator=torch.Generator().manual_seed(0)
    )
    best = dict.fromkeys(models, float("inf"))
    for _ in range(args.repeats):
        for name, m in models.items():
            t0 = time.perf_counter()
            m.features(x)
            best[name] = min(best[name], (time.perf_counter() - t0) / args.batch)
    base = best["alexnet (random trunk)"]
    print(f"{args.side} x {args.side}, batch {args.batch}, {args.threads} thread(s), best of {args.repeats}")
    for name, s in best.items():
        total = f"; {args.renders} renders: {s * args.renders / 60:.1f} min" if args.renders else ""
        print(f"  {name:24s} {s:.3f} s / image ({s / base:.1f} x){total}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
