"""The textured-mesh export: a mesh in its atlas with one texture, for any viewer.

Written by preparation (`<shape_id>/model.obj|.mtl, texture.png` of a prepared shape) and by
sampling (`<id>/<k>/model.obj|.mtl, texture.png, model.glb` of a sample folder)::

    model.obj      v (V lines, 7 decimals), vt (V lines, the atlas uv, v up), f v/vt (1-based)
    model.mtl      one material, `map_Kd texture.png`
    texture.png    R x R RGB, row 0 = top (v = 1), the texture-space convention of
                   `pointuv.data.shape`
    model.glb      the same mesh and texture as binary glTF (optional)

Every vertex carries its own uv (atlas vertex order), so `v` and `vt` share indices.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image

from pointuv.io import atomic_write_bytes, atomic_write_text, save_png


def mtl_text(texture_name: str = "texture.png") -> str:
    """The one material of every OBJ the project writes: white, diffuse map `texture_name`
    (a file beside the MTL)."""
    return f"newmtl material0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd {texture_name}\n"


MTL_TEXT = mtl_text()


def obj_text(vertices: np.ndarray, uv: np.ndarray, faces: np.ndarray, mtl_name: str = "model.mtl") -> str:
    """Wavefront OBJ of a mesh whose vertices carry their own UVs (atlas vertex order).

    Args:
        vertices: (V, 3) float positions; uv: (V, 2) float in [0, 1]; faces: (F, 3) int, 0-based.
    """
    head = f"# pointuv prepared shape\nmtllib {mtl_name}\no shape\nusemtl material0\n"
    v = "".join("v %.7f %.7f %.7f\n" % tuple(r) for r in np.asarray(vertices, np.float64))
    vt = "".join("vt %.7f %.7f\n" % tuple(r) for r in np.asarray(uv, np.float64))
    f1 = np.asarray(faces, np.int64) + 1
    f = "".join("f %d/%d %d/%d %d/%d\n" % (a, a, b, b, c, c) for a, b, c in f1)
    return head + v + vt + "s off\n" + f


def write_obj_mtl(
    obj: str | Path, vertices: np.ndarray, uv: np.ndarray, faces: np.ndarray, texture_name: str
) -> list[Path]:
    """`obj` (see `obj_text`) and the MTL of the same stem beside it (`mtl_text(texture_name)`),
    each atomically; returns [obj, mtl]."""
    obj = Path(obj)
    mtl = obj.with_suffix(".mtl")
    return [
        atomic_write_text(obj, obj_text(vertices, uv, faces, mtl.name)),
        atomic_write_text(mtl, mtl_text(texture_name)),
    ]


def texture_hwc(texture) -> np.ndarray:
    """(3, R, R) tensor or (R, R, 3) array in [0, 1] -> (R, R, 3) array (row 0 = top)."""
    if hasattr(texture, "permute"):
        return texture.detach().float().cpu().permute(1, 2, 0).numpy()
    return np.asarray(texture)


def write_textured_mesh(
    folder: str | Path, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, texture, glb: bool = True
) -> list[Path]:
    """Write model.obj, model.mtl, texture.png (and model.glb) into `folder`, each atomically.

    Args:
        vertices: (V, 3) float32; faces: (F, 3) int64; uv: (V, 2) float32 (the shape's atlas).
        texture: (3, R, R) float tensor or (R, R, 3) array, float in [0, 1] or uint8.
        glb: also write the binary glTF.

    Returns:
        The files written, in that order.
    """
    folder = Path(folder)
    image = texture_hwc(texture)
    written = [
        *write_obj_mtl(folder / "model.obj", vertices, uv, faces, "texture.png"),
        save_png(folder / "texture.png", image),
    ]
    if glb:
        import trimesh  # deferred: only the GLB export needs trimesh (~0.7 s to import)

        with Image.open(io.BytesIO(written[-1].read_bytes())) as im:
            material = trimesh.visual.material.SimpleMaterial(image=im.convert("RGB"))
        visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
        mesh = trimesh.Trimesh(vertices, faces, visual=visual, process=False)
        written.append(atomic_write_bytes(folder / "model.glb", mesh.export(file_type="glb")))
    return written
