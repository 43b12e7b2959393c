"""The procedural toy set (docs/data.md, "Toy set"): the embedded default dataset.

Chairs, tables and benches assembled from boxes and cylinders (`trimesh.creation`) with
proportions drawn per shape. Appearance is a 3D solid texture, so it is continuous across the
surface and only cut by UV seams: each part group (frame, surfaces) gets a base colour from a
deliberately biased palette (mostly white, wood and magenta, as the paper observes for ShapeNet
chairs) and a high-frequency pattern (wood grain, stripes, checker, value noise) so that a fine
stage has detail to add over a coarse one.

Each toy mesh is written as a textured OBJ (`OUT/<category>/<name>.obj` + .mtl + .png) with
its own source UVs (xatlas at `toyset.texture_resolution`) and the solid texture baked into the
PNG, then ingested by `pointuv prepare --source meshes` exactly like any other mesh folder.
Everything is a function of (toyset.seed, category, index): the same seed gives the same
files whatever the order or number of categories generated. `OUT/toyset.json` records what was
generated (parts, colours, patterns, file hashes).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from pointuv.config import ToysetConfig, load_config
from pointuv.data.atlas import rasterize, texel_points, unwrap
from pointuv.data.transfer import dilate
from pointuv.io import atomic_write_json, atomic_write_text, save_png, sha1_file

TOYSET_VERSION = 1
TOYSET_MANIFEST = "toyset.json"
CATEGORY_CODES = {"chair": 0, "table": 1, "bench": 2}   # seeds must not depend on the order in the config
# (rgb, weight): mostly white, wood, magenta
PALETTE = {
    "white": ((0.93, 0.92, 0.89), 0.36),
    "wood": ((0.60, 0.40, 0.22), 0.28),
    "magenta": ((0.78, 0.12, 0.58), 0.16),
    "black": ((0.10, 0.10, 0.11), 0.07),
    "grey": ((0.52, 0.53, 0.55), 0.05),
    "red": ((0.72, 0.14, 0.12), 0.04),
    "blue": ((0.16, 0.27, 0.66), 0.04),
}
PATTERNS = {"wood_grain": 0.3, "stripes": 0.2, "checker": 0.2, "noise": 0.2, "plain": 0.1}


# --------------------------------------------------------------------------- appearance


@dataclass(frozen=True)
class Appearance:
    """A solid texture: base colour, pattern and its parameters (all JSON-serialisable)."""

    color_name: str
    color: tuple[float, float, float]
    pattern: str
    frequency: float
    axis: tuple[float, float, float]
    amplitude: float
    secondary: tuple[float, float, float]
    noise_seed: int


def _pick(rng: np.random.Generator, table: dict) -> str:
    names = list(table)
    w = np.array([table[n][1] if isinstance(table[n], tuple) else table[n] for n in names], np.float64)
    return names[int(rng.choice(len(names), p=w / w.sum()))]


def random_appearance(rng: np.random.Generator) -> Appearance:
    name = _pick(rng, PALETTE)
    base = np.clip(np.array(PALETTE[name][0]) + rng.normal(0, 0.03, 3), 0, 1)
    pattern = "wood_grain" if name == "wood" and rng.random() < 0.7 else _pick(rng, PATTERNS)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    if pattern == "wood_grain":
        secondary = base * 0.6
    else:
        other = PALETTE[_pick(rng, PALETTE)][0]
        secondary = 0.5 * base + 0.5 * np.array(other) if rng.random() < 0.5 else base * 0.55
    freq = {"wood_grain": 18.0, "stripes": 10.0, "checker": 8.0, "noise": 10.0, "plain": 1.0}[pattern]
    return Appearance(
        color_name=name, color=tuple(float(c) for c in base), pattern=pattern,
        frequency=float(freq * rng.uniform(0.7, 1.6)), axis=tuple(float(a) for a in axis),
        amplitude=float(rng.uniform(0.5, 0.9)), secondary=tuple(float(c) for c in np.clip(secondary, 0, 1)),
        noise_seed=int(rng.integers(0, 2**31 - 1)),
    )


def value_noise(p: np.ndarray, seed: int, frequency: float, octaves: int = 3) -> np.ndarray:
    """Smooth 3D value noise in [0, 1] (trilinear on a periodic 32^3 random lattice, fBm)."""
    lattice = np.random.default_rng(seed).random((32, 32, 32))
    out = np.zeros(len(p))
    amp, total = 1.0, 0.0
    for o in range(octaves):
        q = p * frequency * (2**o) + 17.0 * o
        i0 = np.floor(q).astype(np.int64)
        f = q - i0
        f = f * f * (3 - 2 * f)
        acc = 0.0
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    w = (f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1]) * (f[:, 2] if dz else 1 - f[:, 2])
                    acc = acc + w * lattice[(i0[:, 0] + dx) % 32, (i0[:, 1] + dy) % 32, (i0[:, 2] + dz) % 32]
        out += amp * acc
        total += amp
        amp *= 0.5
    return out / total


def solid_color(p: np.ndarray, a: Appearance) -> np.ndarray:
    """(M, 3) float32 colour of the solid texture `a` at points `p` (M, 3)."""
    base = np.asarray(a.color)
    sec = np.asarray(a.secondary)
    axis = np.asarray(a.axis)
    if a.pattern == "plain":
        t = np.zeros(len(p))
    elif a.pattern == "stripes":
        t = (np.sin(2 * np.pi * a.frequency * (p @ axis)) > 0).astype(np.float64)
    elif a.pattern == "checker":
        t = (np.floor(a.frequency * p).astype(np.int64).sum(axis=1) % 2).astype(np.float64)
    elif a.pattern == "noise":
        t = value_noise(p, a.noise_seed, a.frequency)
    elif a.pattern == "wood_grain":
        along = p @ axis
        radial = np.linalg.norm(p - along[:, None] * axis + 0.3, axis=1)
        warp = value_noise(p, a.noise_seed, 3.0, octaves=2)
        rings = np.mod(a.frequency * radial + 2.0 * warp, 1.0)
        t = rings**3
    else:
        raise ValueError(f"unknown pattern {a.pattern!r}")
    t = a.amplitude * t[:, None]
    return np.clip(base * (1 - t) + sec * t, 0.0, 1.0).astype(np.float32)


# --------------------------------------------------------------------------- geometry


def _box(size, center) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=size, transform=trimesh.transformations.translation_matrix(center))


def _cyl(radius, height, center, sections=20) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    m.apply_transform(trimesh.transformations.rotation_matrix(-math.pi / 2, [1, 0, 0]))   # z-up -> y-up
    m.apply_translation(center)
    return m


def _legs(rng, xs, zs, top, kind, size):
    parts = []
    for x in xs:
        for z in zs:
            if kind == "box":
                parts.append(_box((size, top, size), (x, top / 2, z)))
            else:
                parts.append(_cyl(size / 2, top, (x, top / 2, z)))
    return parts


def make_chair(rng: np.random.Generator) -> list[tuple[str, trimesh.Trimesh, str]]:
    """[(part name, mesh, group)]: group "frame" or "surface" picks the appearance."""
    w, d = rng.uniform(0.42, 0.62), rng.uniform(0.40, 0.60)
    h, t = rng.uniform(0.38, 0.50), rng.uniform(0.03, 0.08)
    leg_kind = "box" if rng.random() < 0.6 else "cyl"
    leg = rng.uniform(0.03, 0.06)
    inset = leg / 2 + rng.uniform(0.0, 0.04)
    parts = [("seat", _box((w, t, d), (0, h + t / 2, 0)), "surface")]
    parts += [("leg", m, "frame") for m in _legs(rng, (-w / 2 + inset, w / 2 - inset), (-d / 2 + inset, d / 2 - inset), h, leg_kind, leg)]
    bh, bt = rng.uniform(0.30, 0.55), rng.uniform(0.025, 0.06)
    top = h + t
    if rng.random() < 0.6:
        parts.append(("back", _box((w, bh, bt), (0, top + bh / 2, -d / 2 + bt / 2)), "surface"))
    else:
        n = int(rng.integers(2, 5))
        rail = rng.uniform(0.05, 0.09)
        parts.append(("back_rail", _box((w, rail, bt), (0, top + bh - rail / 2, -d / 2 + bt / 2)), "surface"))
        for x in np.linspace(-w / 2 + leg / 2, w / 2 - leg / 2, n):
            parts.append(("back_slat", _box((leg, bh - rail, bt * 0.8), (x, top + (bh - rail) / 2, -d / 2 + bt / 2)), "frame"))
    if rng.random() < 0.3:
        ah = rng.uniform(0.18, 0.26)
        for s in (-1, 1):
            parts.append(("arm_post", _box((leg, ah, leg), (s * (w / 2 - leg / 2), top + ah / 2, d / 2 - leg)), "frame"))
            parts.append(("arm", _box((leg * 1.6, leg, d * 0.9), (s * (w / 2 - leg / 2), top + ah + leg / 2, 0)), "frame"))
    return parts


def make_table(rng: np.random.Generator) -> list[tuple[str, trimesh.Trimesh, str]]:
    h, t = rng.uniform(0.55, 0.78), rng.uniform(0.03, 0.07)
    round_top = rng.random() < 0.35
    if round_top:
        r = rng.uniform(0.35, 0.6)
        parts = [("top", _cyl(r, t, (0, h + t / 2, 0), sections=40), "surface")]
        w = d = r * 1.2
    else:
        w, d = rng.uniform(0.8, 1.5), rng.uniform(0.5, 0.95)
        parts = [("top", _box((w, t, d), (0, h + t / 2, 0)), "surface")]
    if round_top and rng.random() < 0.7 or rng.random() < 0.15:
        pr = rng.uniform(0.04, 0.08)
        parts.append(("pedestal", _cyl(pr, h, (0, h / 2, 0)), "frame"))
        parts.append(("base", _cyl(rng.uniform(0.18, 0.3), 0.04, (0, 0.02, 0), sections=32), "frame"))
    else:
        leg_kind = "box" if rng.random() < 0.6 else "cyl"
        leg = rng.uniform(0.04, 0.08)
        inset = leg / 2 + rng.uniform(0.0, 0.08)
        hw, hd = (w / 2 - inset, d / 2 - inset) if not round_top else (w / 2.8, d / 2.8)
        parts += [("leg", m, "frame") for m in _legs(rng, (-hw, hw), (-hd, hd), h, leg_kind, leg)]
        if rng.random() < 0.4 and not round_top:
            st = rng.uniform(0.02, 0.04)
            parts.append(("stretcher", _box((2 * hw, st, st), (0, h * 0.25, -hd)), "frame"))
            parts.append(("stretcher", _box((2 * hw, st, st), (0, h * 0.25, hd)), "frame"))
    return parts


def make_bench(rng: np.random.Generator) -> list[tuple[str, trimesh.Trimesh, str]]:
    w, d = rng.uniform(1.0, 1.7), rng.uniform(0.3, 0.45)
    h, t = rng.uniform(0.38, 0.48), rng.uniform(0.04, 0.08)
    parts = [("seat", _box((w, t, d), (0, h + t / 2, 0)), "surface")]
    if rng.random() < 0.5:
        pt = rng.uniform(0.04, 0.07)
        for s in (-1, 1):
            parts.append(("panel_leg", _box((pt, h, d * 0.9), (s * (w / 2 - pt / 2 - 0.05), h / 2, 0)), "frame"))
    else:
        leg = rng.uniform(0.04, 0.07)
        parts += [("leg", m, "frame") for m in _legs(rng, (-w / 2 + leg, w / 2 - leg), (-d / 2 + leg, d / 2 - leg), h,
                                                     "box" if rng.random() < 0.6 else "cyl", leg)]
    if rng.random() < 0.5:
        bh, bt = rng.uniform(0.25, 0.4), rng.uniform(0.03, 0.05)
        parts.append(("back", _box((w, bh, bt), (0, h + t + bh / 2 + 0.05, -d / 2 + bt / 2)), "surface"))
        for x in (-w / 2 + 0.1, w / 2 - 0.1):
            parts.append(("back_post", _box((0.04, 0.06, bt), (x, h + t + 0.03, -d / 2 + bt / 2)), "frame"))
    return parts


BUILDERS = {"chair": make_chair, "table": make_table, "bench": make_bench}


# --------------------------------------------------------------------------- one toy


@dataclass
class ToyShape:
    """One generated toy: mesh with per-face appearance index, and what it is made of."""

    name: str
    category: str
    mesh: trimesh.Trimesh
    face_appearance: np.ndarray       # (F,) int64 into `appearances`
    appearances: list[Appearance]
    parts: list[dict]


def generate_toy(category: str, index: int, seed: int) -> ToyShape:
    """Toy shape `index` of `category`, a pure function of (seed, category, index)."""
    if category not in BUILDERS:
        raise ValueError(f"toyset: unknown category {category!r} (have {', '.join(BUILDERS)})")
    rng = np.random.default_rng([int(seed), CATEGORY_CODES[category], int(index)])
    parts = BUILDERS[category](rng)
    frame = random_appearance(rng)
    surface = frame if rng.random() < 0.45 else random_appearance(rng)
    appearances = [frame, surface]
    meshes, face_app, info = [], [], []
    for name, m, group in parts:
        a = 0 if group == "frame" else 1
        meshes.append(m)
        face_app.append(np.full(len(m.faces), a, np.int64))
        info.append({"name": name, "group": group, "faces": int(len(m.faces))})
    mesh = trimesh.util.concatenate(meshes)
    return ToyShape(f"{category}_{index:03d}", category, mesh, np.concatenate(face_app), appearances, info)


def bake_texture(toy: ToyShape, resolution: int, gutter: int = 2, dilate_texels: int = 8):
    """Source UVs (xatlas) and the solid texture baked into them.

    Returns:
        (atlas, texture (R, R, 3) float32 in [0, 1], dilated beyond the charts).
    """
    atlas = unwrap(np.asarray(toy.mesh.vertices), np.asarray(toy.mesh.faces, np.int64), resolution, gutter)
    raster = rasterize(atlas.uv, atlas.faces, resolution)
    pts = texel_points(atlas, raster)
    app = toy.face_appearance[raster.face]
    colors = np.zeros((len(pts), 3), np.float32)
    for i, a in enumerate(toy.appearances):
        sel = app == i
        if sel.any():
            colors[sel] = solid_color(pts[sel], a)
    return atlas, dilate(raster.scatter(colors), raster.mask, dilate_texels)


def write_toy(toy: ToyShape, out: Path, texture_resolution: int) -> list[Path]:
    """Write OUT/<category>/<name>.obj/.mtl/.png (atomically); returns the paths."""
    from pointuv.data.textured_mesh import obj_text

    atlas, texture = bake_texture(toy, texture_resolution)
    d = Path(out) / toy.category
    obj, mtl, png = d / f"{toy.name}.obj", d / f"{toy.name}.mtl", d / f"{toy.name}.png"
    save_png(png, texture)
    atomic_write_text(mtl, f"newmtl material0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd {png.name}\n")
    atomic_write_text(obj, obj_text(atlas.vertices, atlas.uv, atlas.faces, mtl.name))
    return [obj, mtl, png]


def generate_toyset(cfg: ToysetConfig, out: str | Path, progress: bool | None = None) -> dict:
    """Generate every toy mesh of `cfg` under `out` and write `out/toyset.json`.

    Returns:
        The toy manifest (also written): config, and per shape id its category, seed,
        parts, appearances and file hashes.
    """
    import sys

    from tqdm import tqdm

    out = Path(out)
    unknown = [c for c in cfg.categories if c not in BUILDERS]
    if unknown:
        raise ValueError(f"toyset.categories: unknown {unknown} (have {', '.join(BUILDERS)})")
    if cfg.shapes_per_category < 1 or cfg.texture_resolution < 16:
        raise ValueError("toyset: need shapes_per_category >= 1 and texture_resolution >= 16")
    t0 = time.perf_counter()
    shapes = {}
    jobs = [(c, i) for c in cfg.categories for i in range(cfg.shapes_per_category)]
    for c, i in tqdm(jobs, desc="toyset", unit="shape", disable=(not sys.stderr.isatty()) if progress is None else not progress):
        toy = generate_toy(c, i, cfg.seed)
        files = write_toy(toy, out, cfg.texture_resolution)
        shapes[f"{c}/{toy.name}"] = {
            "category": c, "seed": [cfg.seed, CATEGORY_CODES[c], i], "num_faces": int(len(toy.mesh.faces)),
            "parts": toy.parts, "appearances": [dataclasses.asdict(a) for a in toy.appearances],
            "files": {p.name: sha1_file(p) for p in files},
        }
    manifest = {
        "generator": "pointuv.data.toyset", "version": TOYSET_VERSION, "config": dataclasses.asdict(cfg),
        "seconds": round(time.perf_counter() - t0, 3), "shapes": shapes,
    }
    atomic_write_json(out / TOYSET_MANIFEST, manifest)
    return manifest


# --------------------------------------------------------------------------- CLI


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "toyset", help="generate the procedural toy set as textured OBJ files (and optionally prepare it)",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter, description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--config", default=None, help="YAML config; its toyset and data sections are used (None: built-in defaults)")
    p.add_argument("--out", required=True, help="folder for the generated meshes")
    p.add_argument("--prepare-out", default=None, help="also prepare the meshes into this dataset root (None: only generate)")
    p.add_argument("--workers", type=int, default=None, help="prepare worker processes (None: the config's data.workers)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE", help="config override, repeatable")
    p.set_defaults(func=run)


def run(args) -> int:
    overrides = list(args.overrides) + ([f"data.workers={args.workers}"] if args.workers is not None else [])
    cfg = load_config(args.config, overrides)
    manifest = generate_toyset(cfg.toyset, args.out)
    print(f"toyset: {len(manifest['shapes'])} meshes ({', '.join(cfg.toyset.categories)}) in {manifest['seconds']:.1f} s -> {args.out}")
    if args.prepare_out is None:
        return 0
    from pointuv.data.prepare import prepare

    summary = prepare(cfg, "meshes", args.out, args.prepare_out, category="all")
    print(summary.format())
    return 0 if summary.ok else 1
