"""The procedural toy set: the embedded default dataset (families and frequencies: docs/toyset.md).

Chairs, tables and benches assembled from boxes and cylinders (`trimesh.creation`) with
proportions drawn per shape. The textures carry the three things that separate the paper's
methods:

- Part-consistent colour across UV charts. Every part (seat, leg, back, ...) is cut into
  several charts, and its colour is one base colour on all of them: a method that denoises
  charts independently (plain UV diffusion) gets seams wrong. How parts share colours is the
  shape's scheme (SCHEMES): uniform 30 %, two-tone surfaces / frame 45 %, per part kind 25 %.
- Fine detail. Each appearance adds a zero-mean solid pattern (PATTERNS: wood grain, stripes,
  checker, value noise; plain 10 %) at periods of a few texels of the toy atlas, so a coarse
  stage on 256 points, or a smooth colour field (Texture Fields), blurs it away.
- A biased colour distribution with rare styles. The style (the surfaces' colour family) is
  drawn from PALETTE: white 32 %, wood 26 %, magenta 16 % (74 % together, as ShapeNet chairs
  are biased), black 8 %, grey 6 %, and the rare red, blue and green at 4 % each, which
  style guidance is meant to recover. Other part groups take other families.

Appearance is a 3D solid texture, continuous across the surface and only cut by UV seams;
`bake_texture(..., detail=False)` gives the base layer alone. Each toy mesh is written as a
textured OBJ (`OUT/<category>/<name>.obj` + .mtl + .png) with its own source UVs (xatlas at
`toyset.texture_resolution`) and the solid texture baked into the PNG, then ingested by
`pointuv prepare --source meshes` exactly like any other mesh folder. Everything is a function
of (toyset.seed, category, index): the same seed gives the same files whatever the order or
number of categories generated. `OUT/toyset.json` records what was generated (style, scheme,
parts, appearances, file hashes).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from pointuv.config import ToysetConfig
from pointuv.data.atlas import rasterize, texel_points, unwrap
from pointuv.data.textured_mesh import write_obj_mtl
from pointuv.data.transfer import dilate
from pointuv.errors import SettingError
from pointuv.io import atomic_write_json, save_png, sha1_file

TOYSET_VERSION = 2
TOYSET_MANIFEST = "toyset.json"
CATEGORY_CODES = {"chair": 0, "table": 1, "bench": 2}  # seeds must not depend on the order in the config

# Colour families, (rgb, probability): the shape's style colour and every other part's colour
# are drawn from it. Biased as ShapeNet chairs are (paper, style guidance): three common
# families cover 74 %, three rare ones 4 % each.
PALETTE = {
    "white": ((0.93, 0.92, 0.89), 0.32),
    "wood": ((0.60, 0.40, 0.22), 0.26),
    "magenta": ((0.78, 0.12, 0.58), 0.16),
    "black": ((0.10, 0.10, 0.11), 0.08),
    "grey": ((0.52, 0.53, 0.55), 0.06),
    "red": ((0.72, 0.14, 0.12), 0.04),
    "blue": ((0.16, 0.27, 0.66), 0.04),
    "green": ((0.18, 0.55, 0.25), 0.04),
}
RARE_COLORS = ("red", "blue", "green")
# How parts share appearances, per shape: one for all parts; one for the surfaces (seat, top,
# back) and another for the frame; one per part kind (the four legs share one).
SCHEMES = {"uniform": 0.30, "two_tone": 0.45, "per_part": 0.25}
# Fine detail of an appearance, probability per appearance (wood takes wood grain 70 % of the
# time before this draw); "plain" has none.
PATTERNS = {"wood_grain": 0.3, "stripes": 0.2, "checker": 0.2, "noise": 0.2, "plain": 0.1}
# Detail frequency (cycles per mesh unit) before a x0.7-1.6 jitter: periods of 3-14 cm, a few
# texels at the toy atlas resolution, so a 256-point coarse stage cannot carry them.
PATTERN_FREQUENCY = {"wood_grain": 18.0, "stripes": 10.0, "checker": 8.0, "noise": 10.0, "plain": 1.0}
# Mean of each pattern's raw value t in [0, 1] over a large area, subtracted so that the detail
# is zero-mean and a part's large-scale colour is its base colour on every chart.
PATTERN_MEAN = {"wood_grain": 0.25, "stripes": 0.5, "checker": 0.5, "noise": 0.5, "plain": 0.0}


# --------------------------------------------------------------------------- appearance


@dataclass(frozen=True)
class Appearance:
    """A solid texture: base colour plus a zero-mean pattern (all JSON-serialisable)."""

    color_name: str
    color: tuple[float, float, float]
    pattern: str
    frequency: float
    axis: tuple[float, float, float]
    amplitude: float
    secondary: tuple[float, float, float]
    noise_seed: int


def _pick(rng: np.random.Generator, table: dict, exclude: tuple[str, ...] = ()) -> str:
    names = [n for n in table if n not in exclude]
    w = np.array([table[n][1] if isinstance(table[n], tuple) else table[n] for n in names], np.float64)
    return names[int(rng.choice(len(names), p=w / w.sum()))]


def random_appearance(rng: np.random.Generator, color_name: str | None = None) -> Appearance:
    """An appearance of colour family `color_name` (drawn from PALETTE when None)."""
    name = _pick(rng, PALETTE) if color_name is None else color_name
    base = np.clip(np.array(PALETTE[name][0]) + rng.normal(0, 0.03, 3), 0, 1)
    pattern = "wood_grain" if name == "wood" and rng.random() < 0.7 else _pick(rng, PATTERNS)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    if pattern == "wood_grain":
        secondary = base * 0.6
    else:
        other = PALETTE[_pick(rng, PALETTE)][0]
        secondary = 0.5 * base + 0.5 * np.array(other) if rng.random() < 0.5 else base * 0.55
    return Appearance(
        color_name=name,
        color=tuple(float(c) for c in base),
        pattern=pattern,
        frequency=float(PATTERN_FREQUENCY[pattern] * rng.uniform(0.7, 1.6)),
        axis=tuple(float(a) for a in axis),
        amplitude=float(rng.uniform(0.5, 0.9)),
        secondary=tuple(float(c) for c in np.clip(secondary, 0, 1)),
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
                    w = (
                        (f[:, 0] if dx else 1 - f[:, 0])
                        * (f[:, 1] if dy else 1 - f[:, 1])
                        * (f[:, 2] if dz else 1 - f[:, 2])
                    )
                    acc = acc + w * lattice[(i0[:, 0] + dx) % 32, (i0[:, 1] + dy) % 32, (i0[:, 2] + dz) % 32]
        out += amp * acc
        total += amp
        amp *= 0.5
    return out / total


def solid_color(p: np.ndarray, a: Appearance) -> np.ndarray:
    """(M, 3) float32 colour in [0, 1] of the solid texture `a` at points `p` (M, 3)."""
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
    # zero-mean detail around the base colour: base + amplitude (t - E[t]) (secondary - base)
    t = a.amplitude * (t - PATTERN_MEAN[a.pattern])[:, None]
    return np.clip(base + t * (sec - base), 0.0, 1.0).astype(np.float32)


# --------------------------------------------------------------------------- geometry


def _box(size, center) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=size, transform=trimesh.transformations.translation_matrix(center))


def _cyl(radius, height, center, sections=20) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    m.apply_transform(trimesh.transformations.rotation_matrix(-math.pi / 2, [1, 0, 0]))  # z-up -> y-up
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
    parts += [
        ("leg", m, "frame")
        for m in _legs(rng, (-w / 2 + inset, w / 2 - inset), (-d / 2 + inset, d / 2 - inset), h, leg_kind, leg)
    ]
    bh, bt = rng.uniform(0.30, 0.55), rng.uniform(0.025, 0.06)
    top = h + t
    if rng.random() < 0.6:
        parts.append(("back", _box((w, bh, bt), (0, top + bh / 2, -d / 2 + bt / 2)), "surface"))
    else:
        n = int(rng.integers(2, 5))
        rail = rng.uniform(0.05, 0.09)
        parts.append(("back_rail", _box((w, rail, bt), (0, top + bh - rail / 2, -d / 2 + bt / 2)), "surface"))
        for x in np.linspace(-w / 2 + leg / 2, w / 2 - leg / 2, n):
            parts.append(
                ("back_slat", _box((leg, bh - rail, bt * 0.8), (x, top + (bh - rail) / 2, -d / 2 + bt / 2)), "frame")
            )
    if rng.random() < 0.3:
        ah = rng.uniform(0.18, 0.26)
        for s in (-1, 1):
            parts.append(
                ("arm_post", _box((leg, ah, leg), (s * (w / 2 - leg / 2), top + ah / 2, d / 2 - leg)), "frame")
            )
            parts.append(
                ("arm", _box((leg * 1.6, leg, d * 0.9), (s * (w / 2 - leg / 2), top + ah + leg / 2, 0)), "frame")
            )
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
        parts += [
            ("leg", m, "frame")
            for m in _legs(
                rng,
                (-w / 2 + leg, w / 2 - leg),
                (-d / 2 + leg, d / 2 - leg),
                h,
                "box" if rng.random() < 0.6 else "cyl",
                leg,
            )
        ]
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
    """One generated toy: mesh with per-face appearance index, and what it is made of.

    `style` is the colour family of the surfaces (seat, top, back), the shape's dominant
    colour; `scheme` says how the parts share appearances (SCHEMES)."""

    name: str
    category: str
    mesh: trimesh.Trimesh
    face_appearance: np.ndarray  # (F,) int64 into `appearances`
    appearances: list[Appearance]
    parts: list[dict]
    style: str = ""
    scheme: str = ""
    face_part: np.ndarray | None = None  # (F,) int64 index into `parts`


def generate_toy(category: str, index: int, seed: int) -> ToyShape:
    """Toy shape `index` of `category`, a pure function of (seed, category, index).

    Draws: the geometry (BUILDERS), the style colour family (PALETTE), the part scheme
    (SCHEMES), then one appearance per group of parts sharing a colour: the surfaces get the
    style colour, every other group a different colour family.
    """
    if category not in BUILDERS:
        raise SettingError(f"toyset: unknown category {category!r} (have {', '.join(BUILDERS)})")
    rng = np.random.default_rng([int(seed), CATEGORY_CODES[category], int(index)])
    parts = BUILDERS[category](rng)
    style = _pick(rng, PALETTE)
    scheme = _pick(rng, SCHEMES)
    if scheme == "uniform":
        keys = ["all" for _ in parts]
    elif scheme == "two_tone":
        keys = [group for _, _, group in parts]
    else:
        keys = [name for name, _, _ in parts]  # parts of one kind (4 legs, 2 arms) share
    order = list(dict.fromkeys(keys))  # first-appearance order: deterministic
    surface_keys = {k for k, (_, _, group) in zip(keys, parts) if group == "surface"}
    appearances, used = [], [style]
    for k in order:
        if k in surface_keys and (scheme != "per_part" or k == keys[0]):
            appearances.append(random_appearance(rng, style))
        else:  # another family than the style's
            name = _pick(rng, PALETTE, exclude=tuple(used))
            used.append(name)
            appearances.append(random_appearance(rng, name))
    meshes, face_app, face_part, info = [], [], [], []
    for p, ((name, m, group), k) in enumerate(zip(parts, keys)):
        meshes.append(m)
        face_app.append(np.full(len(m.faces), order.index(k), np.int64))
        face_part.append(np.full(len(m.faces), p, np.int64))
        info.append({"name": name, "group": group, "faces": int(len(m.faces)), "appearance": order.index(k)})
    mesh = trimesh.util.concatenate(meshes)
    return ToyShape(
        f"{category}_{index:03d}",
        category,
        mesh,
        np.concatenate(face_app),
        appearances,
        info,
        style,
        scheme,
        np.concatenate(face_part),
    )


def bake_texture(toy: ToyShape, resolution: int, gutter: int = 2, dilate_texels: int = 8, detail: bool = True):
    """Source UVs (xatlas) and the solid texture baked into them.

    Args:
        detail: False bakes each part's base colour only (the large-scale layer the detail
            modulates; for tests and figures).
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
            colors[sel] = solid_color(pts[sel], a) if detail else np.float32(a.color)
    return atlas, dilate(raster.scatter(colors), raster.mask, dilate_texels)


def write_toy(toy: ToyShape, out: Path, texture_resolution: int) -> list[Path]:
    """Write OUT/<category>/<name>.obj/.mtl/.png (atomically); returns the paths."""
    atlas, texture = bake_texture(toy, texture_resolution)
    d = Path(out) / toy.category
    obj, mtl, png = d / f"{toy.name}.obj", d / f"{toy.name}.mtl", d / f"{toy.name}.png"
    save_png(png, texture)
    write_obj_mtl(obj, atlas.vertices, atlas.uv, atlas.faces, png.name)
    return [obj, mtl, png]


def generate_toyset(cfg: ToysetConfig, out: str | Path, progress: bool | None = None) -> dict:
    """Generate every toy mesh of `cfg` under `out` and write `out/toyset.json`.

    Returns:
        The toy manifest (also written): config, and per shape id its category, seed,
        parts, appearances and file hashes.
    """
    out = Path(out)
    unknown = [c for c in cfg.categories if c not in BUILDERS]
    if unknown:
        raise SettingError(f"toyset.categories: unknown {unknown} (have {', '.join(BUILDERS)})")
    if cfg.shapes_per_category < 1 or cfg.texture_resolution < 16:
        raise SettingError("toyset: need shapes_per_category >= 1 and texture_resolution >= 16")
    t0 = time.perf_counter()
    shapes = {}
    jobs = [(c, i) for c in cfg.categories for i in range(cfg.shapes_per_category)]
    for c, i in tqdm(
        jobs, desc="toyset", unit="shape", disable=(not sys.stderr.isatty()) if progress is None else not progress
    ):
        toy = generate_toy(c, i, cfg.seed)
        files = write_toy(toy, out, cfg.texture_resolution)
        shapes[f"{c}/{toy.name}"] = {
            "category": c,
            "seed": [cfg.seed, CATEGORY_CODES[c], i],
            "num_faces": int(len(toy.mesh.faces)),
            "style": toy.style,
            "scheme": toy.scheme,
            "parts": toy.parts,
            "appearances": [dataclasses.asdict(a) for a in toy.appearances],
            "files": {p.name: sha1_file(p) for p in files},
        }
    manifest = {
        "generator": "pointuv.data.toyset",
        "version": TOYSET_VERSION,
        "config": dataclasses.asdict(cfg),
        "seconds": round(time.perf_counter() - t0, 3),
        "shapes": shapes,
    }
    atomic_write_json(out / TOYSET_MANIFEST, manifest)
    return manifest
