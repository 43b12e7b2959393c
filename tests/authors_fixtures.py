"""A small synthetic release in the authors' dataset layout (RELEASE.md section 2), for the tests.

The mesh is a bent, off-centre sheet of four triangles whose two charts are laid out
asymmetrically in UV space and share a 3D edge with separate UVs (a seam), so a flipped,
transposed or renormalised read shows. Every texel inside a chart gets the exact surface point
and normal at its centre's UV; the GT colour is a function of the 3D position, so the test can
check colours against the surface without reading this module's maps.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image

CHAIR = "03001627"
# 3D corners (not centred, not unit size) and the per-corner UVs of each triangle
CORNERS = np.array(
    [
        [0.10, 0.20, 0.30],
        [0.90, 0.25, 0.30],
        [0.85, 1.40, 0.35],
        [0.05, 1.30, 0.30],
        [1.30, 0.30, 0.90],
        [1.35, 1.45, 1.00],
    ]
)
FACES = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])
FACE_UV = np.array(
    [
        [[0.05, 0.10], [0.45, 0.12], [0.43, 0.92]],
        [[0.05, 0.10], [0.43, 0.92], [0.06, 0.88]],
        [[0.55, 0.30], [0.95, 0.32], [0.93, 0.70]],
        [[0.55, 0.30], [0.93, 0.70], [0.56, 0.68]],
    ]
)
LO, HI = np.array([0.0, 0.0, 0.0]), np.array([1.5, 1.5, 1.1])


def color_of(points: np.ndarray) -> np.ndarray:
    """The GT colour of a surface point: (..., 3) position -> (..., 3) in [0, 1]."""
    return np.clip((points - LO) / (HI - LO), 0.0, 1.0)


def _texel_surface(vertices: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mask, coord, normal) at every texel centre (u = (j+.5)/r, v = 1-(i+.5)/r), PNG rows."""
    i, j = np.mgrid[0:r, 0:r]
    uv = np.stack([(j + 0.5) / r, 1.0 - (i + 0.5) / r], -1).reshape(-1, 2)
    mask = np.zeros(len(uv), bool)
    coord = np.zeros((len(uv), 3))
    normal = np.zeros((len(uv), 3))
    for f, tri in zip(FACES, FACE_UV):
        a = np.array([[tri[0, 0], tri[1, 0], tri[2, 0]], [tri[0, 1], tri[1, 1], tri[2, 1]], [1.0, 1.0, 1.0]])
        bary = np.linalg.solve(a, np.concatenate([uv, np.ones((len(uv), 1))], 1).T).T
        inside = (bary >= 0).all(1) & ~mask
        p = vertices[f]
        n = np.cross(p[1] - p[0], p[2] - p[0])
        coord[inside] = bary[inside] @ p
        normal[inside] = n / np.linalg.norm(n)
        mask |= inside
    return mask.reshape(r, r), coord.reshape(r, r, 3), normal.reshape(r, r, 3)


def write_obj(path: Path, vertices: np.ndarray) -> None:
    """Their OBJ style: mtllib first, v, vt, then `f v/vt` triangles with per-corner UVs."""
    vt, vt_index = np.unique(FACE_UV.reshape(-1, 2), axis=0, return_inverse=True)  # corners of a chart share a vt
    lines = ["mtllib material.mtl"] + ["v %.9f %.9f %.9f" % tuple(v) for v in vertices]
    lines += ["vt %.9f %.9f" % tuple(t) for t in vt]
    lines.append("usemtl material_0")
    for k, f in enumerate(FACES):
        lines.append("f " + " ".join(f"{f[c] + 1}/{vt_index.reshape(-1)[3 * k + c] + 1}" for c in range(3)))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    (path.parent / "material.mtl").write_text("newmtl material_0\nKd 1 1 1\nmap_Kd uv_texture_512.png\n")


def write_shape(
    root: Path,
    sid: str,
    offset: float = 0.0,
    r: int = 32,
    k: int = 48,
    seed: int = 0,
    label: int | None = None,
    clip: dict | None = None,
) -> dict:
    """One shape of the release at resolution `r` with `k` coarse points.

    Returns:
        {"vertices", "mask", "coord", "normal", "point_texels"}: what was written, PNG rows.
    """
    rng = np.random.default_rng(seed)
    vertices = CORNERS + np.array([offset, 0.0, -offset])
    mask, coord, normal = _texel_surface(vertices, r)
    d = root / "uv_model_512" / CHAIR / sid
    write_obj(d / "uv_texture_512.obj", vertices)
    tex = np.full((r, r, 3), 0.25)
    tex[..., 0] = np.linspace(0, 1, r)[None, :]  # off-chart content that a flip would move
    tex[mask] = color_of(coord[mask])
    tex8 = np.rint(tex * 255).astype(np.uint8)
    Image.fromarray(tex8).save(d / "uv_texture_512.png")
    hom = tex8.copy()
    hom[~mask] = (rng.random(((~mask).sum(), 3)) * 255).astype(np.uint8)
    Image.fromarray(hom).save(d / "uv_texture_hom_512.png")
    m8 = np.where(mask, rng.integers(200, 256, mask.shape), rng.integers(0, 60, mask.shape)).astype(np.uint8)
    Image.fromarray(m8).save(d / "uv_mask_512.png")
    # their position file: rows bottom-up; junk positions and NaN normals outside the charts
    pos = np.where(mask[..., None], coord, rng.normal(size=coord.shape) * 5)
    nrm = np.where(mask[..., None], normal, np.nan)
    np.savez(d / "uv_position_512.npz", points=pos[::-1].reshape(-1, 3), normals=nrm[::-1].reshape(-1, 3))
    valid = np.argwhere(mask)
    pick = valid[np.sort(rng.choice(len(valid), k, replace=False))]
    pr, pc = pick.T
    c = root / "coarse_model" / CHAIR
    (c / "save_4096").mkdir(parents=True, exist_ok=True)
    np.savez(
        c / "save_4096" / f"{sid}.npz",
        points=coord[pr, pc].astype(np.float32),
        normal=normal[pr, pc].astype(np.float32),
        color=(tex8[pr, pc] / 255.0).astype(np.float32),
    )
    if label is not None:
        (c / "pca_json").mkdir(parents=True, exist_ok=True)
        (c / "pca_json" / f"{sid}.json").write_text(json.dumps({"label": label, "weight": 0.5}))
    for kind, tensor in (clip or {}).items():
        p = root / f"clip_{kind}_data" / CHAIR / f"{sid}.pt"
        p.parent.mkdir(parents=True, exist_ok=True)
        torch.save(tensor, p)
    return {"vertices": vertices, "mask": mask, "coord": coord, "normal": normal, "point_texels": pick}


def write_splits(root: Path, splits: dict[str, list[str]]) -> None:
    d = root / "final_split_files" / CHAIR
    d.mkdir(parents=True, exist_ok=True)
    for name, ids in splits.items():
        (d / f"{name}.lst").write_text("".join(f"{i}\n" for i in ids))


def write_release(root: Path, r: int = 32, k: int = 48) -> dict:
    """Three chairs (two train with labels 3 and 7, one test), CLIP text for one, image for two.

    Returns:
        id -> what `write_shape` returned, plus "clip": {id: {kind: (M, 768) array}}.
    """
    g = torch.Generator().manual_seed(0)
    clip = {
        "1a2b": {"text": torch.randn(2, 1, 768, generator=g), "image": torch.randn(1, 1, 768, generator=g)},
        "5e6f": {"image": torch.randn(1, 768, generator=g)},
    }
    out = {
        "1a2b": write_shape(root, "1a2b", 0.0, r, k, 1, label=3, clip=clip["1a2b"]),
        "3c4d": write_shape(root, "3c4d", 0.2, r, k, 2, label=7),
        "5e6f": write_shape(root, "5e6f", -0.1, r, k, 3, clip=clip["5e6f"]),
    }
    write_splits(root, {"train": ["1a2b", "3c4d"], "test": ["5e6f"], "train_text": ["1a2b"]})
    out["clip"] = {sid: {kind: t.reshape(-1, 768).numpy() for kind, t in kinds.items()} for sid, kinds in clip.items()}
    return out


def write_coarse_png(root: Path, sid: str, mask: np.ndarray, seed: int) -> np.ndarray:
    """Their released coarse map `save_fpsuv_4096/<id>.png`: RGB uint8, black off the charts."""
    rng = np.random.default_rng(seed)
    img = np.where(mask[..., None], rng.integers(0, 256, mask.shape + (3,)), 0).astype(np.uint8)
    d = root / "coarse_model" / CHAIR / "save_fpsuv_4096"
    d.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).save(d / f"{sid}.png")
    return img


def write_variant_release(root: Path, r: int = 32, k: int = 48) -> dict:
    """A release with the four file variants their loader accepts (RELEASE facts, their reads):

    - "a768":  a CLIP text file holding one (768,) tensor (theirs batches and squeezes it);
    - "nanpt": a coarse point file with a NaN normal (their loader sets it to 0);
    - "lab7f": a style label written as 7.0 (their `astype(int)`);
    - "notxt": listed in test_text.lst, without a CLIP text file (their text loader would fail);
    plus released coarse maps `save_fpsuv_4096/<id>.png` for the training shapes but "lab7f".

    Returns:
        id -> what `write_shape` returned, plus "clip_a768" (768,) and "coarse_png" {id: uint8 map}.
    """
    g = torch.Generator().manual_seed(1)
    clip768 = torch.randn(768, generator=g)
    out = {
        "a768": write_shape(root, "a768", 0.0, r, k, 11, label=2, clip={"text": clip768}),
        "nanpt": write_shape(root, "nanpt", 0.15, r, k, 12, label=5),
        "lab7f": write_shape(root, "lab7f", 0.3, r, k, 13, label=1),
        "notxt": write_shape(root, "notxt", -0.2, r, k, 14),
        "clean": write_shape(root, "clean", -0.3, r, k, 15, clip={"text": torch.randn(1, 768, generator=g)}),
    }
    pts = root / "coarse_model" / CHAIR / "save_4096" / "nanpt.npz"
    z = dict(np.load(pts))
    z["normal"][[3, 17]] = np.nan
    np.savez(pts, **z)
    (root / "coarse_model" / CHAIR / "pca_json" / "lab7f.json").write_text('{"label": 7.0, "weight": 0.25}')
    write_splits(
        root,
        {
            "train": ["a768", "nanpt", "lab7f"],
            "test": ["notxt", "clean"],
            "train_text": ["a768"],
            "test_text": ["notxt", "clean"],
        },
    )
    out["clip_a768"] = clip768.numpy()
    out["coarse_png"] = {
        sid: write_coarse_png(root, sid, out[sid]["mask"], 20 + i) for i, sid in enumerate(("a768", "nanpt"))
    }
    return out
