"""Seconds per shape of `pointuv prepare` at paper scale (R = 512, K = 4096), and xatlas's share.

Two kinds of mesh at ~5k and ~20k faces, each a textured OBJ (own UVs, 512 x 512 PNG):
an organic one (noise-displaced icosphere, like car bodies) and a CAD-like one (a toy chair
subdivided, large flat charts). Every stage of the real per-shape path is timed (load,
xatlas, rasterisation + maps, GT transfer, FPS, writing), printed side by side with the
xatlas share and the reference xatlas timings of docs/data.md (0.4 s / 4.7 s).

    python benchmarks/prepare.py [--repeats 1] [--backproject]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pointuv.config import DataConfig  # noqa: E402
from pointuv.data.atlas import unwrap  # noqa: E402
from pointuv.data.prepare import prepare_shape  # noqa: E402
from pointuv.data.sources import SourceItem  # noqa: E402
from pointuv.data.textured_mesh import write_obj_mtl  # noqa: E402
from pointuv.data.toyset import generate_toy, value_noise  # noqa: E402
from pointuv.io import save_png  # noqa: E402

REFERENCE_XATLAS = {5000: 0.4, 20000: 4.7}


def organic(subdivisions: int) -> trimesh.Trimesh:
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    d = value_noise(s.vertices, seed=1, frequency=1.5)
    v = s.vertices * (0.7 + 0.6 * d)[:, None] * np.array([1.0, 0.6, 0.8])
    return trimesh.Trimesh(v, s.faces, process=False)


def cad(subdivisions: int) -> trimesh.Trimesh:
    m = generate_toy("chair", 0, seed=0).mesh
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    for _ in range(subdivisions):
        v, f = trimesh.remesh.subdivide(v, f)
    return trimesh.Trimesh(v, f, process=False)


def write_textured(mesh: trimesh.Trimesh, folder: Path, name: str) -> Path:
    atlas = unwrap(np.asarray(mesh.vertices), np.asarray(mesh.faces, np.int64), 512, 2)
    rng = np.random.default_rng(0)
    save_png(folder / f"{name}.png", rng.random((512, 512, 3)))
    return write_obj_mtl(folder / f"{name}.obj", atlas.vertices, atlas.uv, atlas.faces, f"{name}.png")[0]


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--repeats", type=int, default=1, help="runs per mesh (the fastest is reported)")
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--points", type=int, default=4096)
    ap.add_argument("--backproject", action="store_true", help="also time gt_method=backproject (50 views at 512)")
    args = ap.parse_args()
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass

    meshes = [
        ("organic", 5000, organic(4)),
        ("organic", 20000, organic(5)),
        ("cad", 5000, cad(2)),
        ("cad", 20000, cad(3)),
    ]
    methods = ["direct"] + (["backproject"] if args.backproject else [])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for kind, target, mesh in meshes:
            src = write_textured(mesh, tmp / "src", f"{kind}_{target}")
            for method in methods:
                data = DataConfig(resolution=args.resolution, num_points=args.points, gt_method=method)
                best = None
                for r in range(args.repeats):
                    out = tmp / f"out_{method}_{r}"
                    t0 = time.perf_counter()
                    entry = prepare_shape(SourceItem(f"{kind}_{target}", src, ""), data, out)
                    total = time.perf_counter() - t0
                    if entry["status"] != "prepared":
                        print(f"{kind} {target}: {entry['reason']}", file=sys.stderr)
                        return 1
                    meta = json.loads((out / f"{kind}_{target}" / "meta.json").read_text())
                    sec = meta["seconds"]
                    sec["write+hash"] = total - sum(sec.values())
                    if best is None or total < best[0]:
                        best = (total, sec, meta)
                rows.append((kind, len(mesh.faces), target, method, *best))

    stages = ["load", "xatlas", "rasterize", "transfer", "fps", "write+hash"]
    head = f"{'mesh':8s} {'faces':>6s} {'gt':>11s} {'total s':>8s} " + " ".join(f"{s:>10s}" for s in stages)
    head += f" {'xatlas %':>9s} {'ref xatlas s':>16s} {'charts':>7s} {'coverage':>8s}"
    print(f"pointuv prepare, R={args.resolution}, K={args.points}, one process, torch threads 1")
    print(head)
    for kind, faces, target, method, total, sec, meta in rows:
        line = f"{kind:8s} {faces:6d} {method:>11s} {total:8.2f} " + " ".join(
            f"{sec.get(s, 0.0):10.3f}" for s in stages
        )
        line += (
            f" {100 * sec['xatlas'] / total:8.1f}% {REFERENCE_XATLAS[target]:16.1f} "
            f"{meta['chart_count']:7d} {meta['coverage']:8.3f}"
        )
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
