"""`pointuv render`: protocol views of one shape as PNG + cameras.json.

    pointuv render SHAPE_DIR_OR_MESH [--texture PNG] --out DIR

cameras.json gives per view: azimuth, elevation, radius, fovy and the 4x4 camera-to-world
matrix, OpenGL convention. A prepared shape folder renders its GT texture (or --texture, an
atlas-sized PNG); a raw mesh file (.obj/.glb/.gltf/.ply) is normalised as preparation does
(`pointuv.data.mesh.load_mesh`) and renders its own materials (or --texture through its own UVs).
`--config` / `--set eval.KEY=VALUE` select the protocol's knobs (`EvalConfig`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from eval.api import render_views
from eval.meshes import render_mesh
from eval.renders import fake_texture, real_texture
from eval.resize import quantize
from harness.cli.options import EVAL_CONFIG_HELP, FORMATTER, add_config_options, eval_protocol
from pointuv.config import load_config
from pointuv.data.mesh import MESH_EXTENSIONS, load_mesh
from pointuv.data.shape import load_shape
from pointuv.io import atomic_write_json, load_rgb, save_png
from pointuv.outdir import claim_output_dir, json_has_fields


def add_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "render",
        help="protocol views of a prepared shape or a mesh file as PNG + cameras.json",
        formatter_class=FORMATTER,
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("source", help="prepared shape folder (with atlas.npz) or a mesh file (.obj/.glb/.gltf/.ply)")
    p.add_argument(
        "--texture",
        default=None,
        help="texture PNG (atlas-sized for a prepared shape); default: the GT / the mesh's materials",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--role",
        choices=("real", "fake"),
        default=None,
        help="camera stream (only matters with unpaired cameras); default real without --texture, else fake",
    )
    p.add_argument("--sample", type=int, default=0, help="sample index (unpaired cameras only)")
    p.add_argument(
        "--shape-id", default=None, help="id that seeds the cameras (default: the shape's id / the file stem)"
    )
    add_config_options(p, EVAL_CONFIG_HELP, config_type=None)
    p.set_defaults(func=run_render)


def _render_prepared(src: Path, texture: Path | None, protocol, role: str, sample: int, shape_id: str | None):
    shape = load_shape(src, shape_id)
    if texture is None:
        tex = real_texture(shape, protocol)
    else:
        img, _ = load_rgb(texture)
        if img.shape[:2] != (shape.resolution, shape.resolution):
            raise ValueError(
                f"{texture}: texture is {img.shape[1]}x{img.shape[0]}, the atlas of {src} is "
                f"{shape.resolution}x{shape.resolution}"
            )
        tex = torch.from_numpy(img.transpose(2, 0, 1).astype(np.float32) / 255.0)
        if role == "fake":
            tex = fake_texture(shape, tex, protocol)
    cams = protocol.cameras(shape.shape_id, role, sample)
    images = render_views(shape, tex[None], protocol, role, samples=[sample])[0]
    return shape.shape_id, cams, images


def _render_mesh_file(
    src: Path,
    texture: Path | None,
    protocol,
    role: str,
    sample: int,
    shape_id: str | None,
    on_missing_texture: str = "fallback",
):
    mesh = load_mesh(src, on_missing_texture=on_missing_texture)
    for w in mesh.warnings:  # what was assumed (e.g. a texture its UVs cannot apply): said, counted
        print(f"pointuv render: warning: {src}: {w}", file=sys.stderr)
    sid = shape_id or src.stem
    cams = protocol.cameras(sid, role, sample)
    tex_img = None
    if texture is not None:
        if not np.isfinite(mesh.corner_uv).all():
            raise ValueError(f"{src}: --texture needs UVs on every face; this mesh has faces without UVs")
        tex_img = load_rgb(texture)[0].astype(np.float32) / 255.0
    return sid, cams, render_mesh(mesh, mesh.vertices, cams, protocol, tex_img)


def run_render(args) -> int:
    _, protocol = eval_protocol(args)
    src = Path(args.source)
    texture = Path(args.texture) if args.texture else None
    if texture is not None and not texture.is_file():
        raise FileNotFoundError(f"{texture}: texture file not found")
    role = args.role or ("real" if texture is None else "fake")
    if src.is_dir():
        if not (src / "atlas.npz").is_file():
            raise FileNotFoundError(
                f"{src}: not a prepared shape folder (no atlas.npz); give a shape folder of a "
                "prepared dataset or a mesh file"
            )
        sid, cams, images = _render_prepared(src, texture, protocol, role, args.sample, args.shape_id)
    elif src.is_file() and src.suffix.lower() in MESH_EXTENSIONS:
        on_missing = load_config(args.config, args.overrides).data.on_missing_texture
        sid, cams, images = _render_mesh_file(src, texture, protocol, role, args.sample, args.shape_id, on_missing)
    else:
        raise FileNotFoundError(
            f"{src}: neither a prepared shape folder nor a mesh file ({', '.join(MESH_EXTENSIONS)})"
        )
    # a folder of an earlier version: our cameras.json (its protocol, views and convention fields)
    out = claim_output_dir(
        args.out, "render", legacy=lambda d: json_has_fields(d / "cameras.json", ("protocol", "views", "convention"))
    )
    names = []
    for i, img in enumerate(quantize(images)):
        names.append(f"view_{i:02d}.png")
        save_png(out / names[-1], img.permute(1, 2, 0).numpy())
    atomic_write_json(
        out / "cameras.json",
        {
            "protocol": protocol.to_json(),
            "shape_id": sid,
            "source": str(src),
            "role": role,
            "sample": args.sample,
            "texture": str(texture) if texture else None,
            "resolution": protocol.resolution,
            "convention": (
                "OpenGL camera-to-world (camera looks down -z, +y up); azimuth about +y from +z towards +x, degrees"
            ),
            "views": [
                {
                    "file": n,
                    "index": i,
                    "azimuth": c.azimuth,
                    "elevation": c.elevation,
                    "radius": c.radius,
                    "fovy": c.fovy,
                    "cam_to_world": c.cam_to_world().tolist(),
                }
                for i, (n, c) in enumerate(zip(names, cams))
            ],
        },
    )
    print(f"{len(names)} views of {sid} -> {out} ({protocol})")
    return 0
