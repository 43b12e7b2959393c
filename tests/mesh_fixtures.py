"""Small analytic meshes written as real files, for the preparation tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from PIL import Image


def box_soup(extents=(1.0, 1.0, 1.0), center=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A box as 12 triangles with 36 unshared corners (what many exporters write)."""
    m = trimesh.creation.box(extents=extents)
    v = (m.vertices[m.faces].reshape(-1, 3) + np.asarray(center)).astype(np.float64)
    return v, np.arange(len(v)).reshape(-1, 3)


def write_obj(
    path: Path, vertices, faces, uv=None, mtl: str | None = None, material: str | None = None, vertex_colors=None
) -> Path:
    """Minimal OBJ writer: optional per-vertex uv (same index as v) and vertex colours."""
    lines = []
    if mtl:
        lines.append(f"mtllib {mtl}")
    for i, v in enumerate(np.asarray(vertices, np.float64)):
        if vertex_colors is not None:
            c = vertex_colors[i]
            lines.append("v %.9f %.9f %.9f %.6f %.6f %.6f" % (*v, *c))
        else:
            lines.append("v %.9f %.9f %.9f" % tuple(v))
    if uv is not None:
        lines += ["vt %.9f %.9f" % tuple(t) for t in np.asarray(uv, np.float64)]
    if material:
        lines.append(f"usemtl {material}")
    for f in np.asarray(faces) + 1:
        lines.append("f " + " ".join(f"{a}/{a}" if uv is not None else str(a) for a in f))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def write_mtl(path: Path, materials: dict[str, dict]) -> Path:
    """materials: name -> {"Kd": (r, g, b), "map_Kd": "file.png"}."""
    out = []
    for name, m in materials.items():
        out.append(f"newmtl {name}")
        if "Kd" in m:
            out.append("Kd %.6f %.6f %.6f" % tuple(m["Kd"]))
        if "map_Kd" in m:
            out.append(f"map_Kd {m['map_Kd']}")
    path.write_text("\n".join(out) + "\n")
    return path


def uv_gradient_png(path: Path, size: int = 64) -> Path:
    """Texture whose colour at a texel centre is (u, v, 0.5): linear, so bilinear lookups are exact."""
    j = (np.arange(size) + 0.5) / size
    i = 1.0 - (np.arange(size) + 0.5) / size
    img = np.stack(np.broadcast_arrays(j[None, :], i[:, None], np.full((size, size), 0.5)), -1)
    Image.fromarray(np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)).save(path)
    return path


def planar_uv(vertices: np.ndarray) -> np.ndarray:
    """u = 0.1 + 0.8 (x + 0.5), v = 0.1 + 0.8 (y + 0.5): away from the wrap borders."""
    v = np.asarray(vertices)
    return np.stack([0.1 + 0.8 * (v[:, 0] + 0.5), 0.1 + 0.8 * (v[:, 1] + 0.5)], axis=1)


def textured_box(folder: Path, name: str = "box") -> Path:
    """Unit box OBJ whose texture colour is the linear function (u, v, 0.5) of planar UVs."""
    v, f = box_soup()
    folder.mkdir(parents=True, exist_ok=True)
    uv_gradient_png(folder / f"{name}.png")
    write_mtl(folder / f"{name}.mtl", {"m": {"Kd": (1, 1, 1), "map_Kd": f"{name}.png"}})
    return write_obj(folder / f"{name}.obj", v, f, uv=planar_uv(v), mtl=f"{name}.mtl", material="m")


def vertex_color_box(path: Path, extents=(1.0, 0.6, 0.2)) -> Path:
    """PLY box with vertex colours = normalised xyz + 0.5 (exact in 8 bits at the corners)."""
    m = trimesh.creation.box(extents=extents)
    vn = m.vertices / max(extents)
    colors = np.clip(np.rint((vn + 0.5) * 255), 0, 255).astype(np.uint8)
    tm = trimesh.Trimesh(
        m.vertices, m.faces, vertex_colors=np.concatenate([colors, np.full((8, 1), 255, np.uint8)], 1), process=False
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    tm.export(path)
    return path


def disjoint_triangles(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n small separate triangles scattered in the unit cube (n charts for xatlas)."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(-0.45, 0.45, (n, 1, 3))
    tri = c + rng.normal(0, 0.02, (n, 3, 3))
    return tri.reshape(-1, 3), np.arange(3 * n).reshape(-1, 3)
