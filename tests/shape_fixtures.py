"""Small PreparedShapes built in memory (a lat-long sphere, icospheres) and written as a prepared
dataset, shared by the stage, evaluation and CLI tests."""

import json
import math
from pathlib import Path

import numpy as np
import trimesh
import xatlas

from pointuv.config import CoarseConfig, Config, DiffusionConfig, load_config
from pointuv.data.prepare import prepare
from pointuv.data.shape import PreparedDataset, PreparedShape
from pointuv.data.toyset import generate_toyset

R = 16  # atlas side of `icosphere_shape` (texels)


def sphere_color(xyz):
    """A smooth colour function on the sphere, in [0, 1]."""
    return np.clip(0.5 + 0.9 * xyz * np.array([1.0, -1.0, 0.6]), 0.0, 1.0).astype(np.float32)


def toy_sphere_shape(k=128, r=16, style_label=1, shape_id="sphere"):
    """A PreparedShape of a radius-0.5 sphere: lat-long atlas, Fibonacci points, colour by position."""
    rows, cols = np.meshgrid(np.arange(r), np.arange(r), indexing="ij")
    theta = (rows + 0.5) / r * math.pi
    phi = (cols + 0.5) / r * 2 * math.pi
    normal = np.stack([np.sin(theta) * np.cos(phi), np.cos(theta), np.sin(theta) * np.sin(phi)], -1).astype(np.float32)
    coord = 0.5 * normal
    mask = np.ones((r, r), bool)
    mask[:, -1] = False  # a seam column outside the chart
    coord[~mask] = 0
    normal[~mask] = 0
    i = np.arange(k) + 0.5
    y = 1 - 2 * i / k
    ang = math.pi * (1 + 5**0.5) * i
    pn = np.stack([np.sqrt(1 - y * y) * np.cos(ang), y, np.sqrt(1 - y * y) * np.sin(ang)], -1).astype(np.float32)
    pts = 0.5 * pn
    tex = sphere_color(coord)
    return PreparedShape(
        shape_id=shape_id,
        coord=coord,
        normal=normal,
        mask=mask,
        texture=tex,
        points=pts,
        point_normals=pn,
        point_colors=sphere_color(pts),
        point_texels=np.zeros((k, 2), np.int64),
        vertices=np.zeros((3, 3), np.float32),
        faces=np.zeros((1, 3), np.int64),
        uv=np.zeros((3, 2), np.float32),
        category="toy",
        style_label=style_label,
    )


def tiny_cfg(**kw) -> CoarseConfig:
    """A coarse-stage config small enough to train in a test (8 sampling steps); `kw` overrides."""
    base = dict(
        width_multiplier=0.25,
        voxel_resolution_multiplier=0.25,
        center_multiplier=1 / 16,
        dropout=0.0,
        diffusion=DiffusionConfig(variance="learned_range", sample_steps=8),
    )
    base.update(kw)
    return CoarseConfig(**base)


def icosphere_shape(i: int) -> PreparedShape:
    """Shape i of a small test set: an icosphere of radius 0.3 + 0.05 i, its xatlas atlas, a random
    (R, R, 3) float32 texture in [0, 1) seeded by i, category "cat"."""
    m = trimesh.creation.icosphere(subdivisions=1, radius=0.3 + 0.05 * i)
    vmap, f, uv = xatlas.parametrize(m.vertices, m.faces)
    rng = np.random.default_rng(i)
    z = np.zeros((R, R, 3), np.float32)
    return PreparedShape(
        shape_id=f"cat/s{i}",
        coord=z,
        normal=z,
        mask=np.ones((R, R), bool),
        texture=rng.random((R, R, 3)).astype(np.float32),
        points=np.zeros((4, 3), np.float32),
        point_normals=np.zeros((4, 3), np.float32),
        point_colors=np.zeros((4, 3), np.float32),
        point_texels=np.zeros((4, 2), np.int64),
        vertices=m.vertices[vmap].astype(np.float32),
        faces=f.astype(np.int64),
        uv=uv.astype(np.float32),
        category="cat",
    )


def write_prepared(root: Path, shapes) -> None:
    """`shapes` written as a prepared dataset under `root` (every shape in the test split)."""
    root.mkdir(parents=True)
    for s in shapes:
        d = root / s.shape_id
        d.mkdir(parents=True)
        np.savez(d / "maps.npz", coord=s.coord, normal=s.normal, mask=s.mask, texture=s.texture)
        np.savez(d / "points.npz", xyz=s.points, normal=s.point_normals, color=s.point_colors, texel=s.point_texels)
        np.savez(d / "atlas.npz", vertices=s.vertices, faces=s.faces, uv=s.uv)
        (d / "meta.json").write_text(json.dumps({"shape_id": s.shape_id, "category": s.category}))
    (root / "manifest.json").write_text(json.dumps({s.shape_id: {"status": "prepared"} for s in shapes}))
    (root / "splits.json").write_text(json.dumps({"train": [], "test": [s.shape_id for s in shapes]}))


def tiny_toyset(root: Path, test_fraction: float) -> tuple[PreparedDataset, Config]:
    """3 chairs + 3 tables of the procedural toy set generated under root/src and prepared under
    root/prepared at R = 32, K = 64, 2 style labels (a few seconds); `test_fraction` of each
    category in the test split. Returns the dataset and the config it was prepared with."""
    cfg = load_config(
        None,
        [
            "category=all",
            "toyset.shapes_per_category=3",
            "toyset.texture_resolution=64",
            "data.resolution=32",
            "data.gutter=1",
            "data.num_points=64",
            "data.style_clusters=2",
            "data.workers=1",
            f"data.test_fraction={test_fraction}",
        ],
    )
    generate_toyset(cfg.toyset, root / "src", progress=False)
    summary = prepare(cfg, "meshes", root / "src", root / "prepared", category="all", progress=False)
    assert not summary.failed, summary.failed
    return PreparedDataset(root / "prepared"), cfg
