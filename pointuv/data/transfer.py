"""Ground-truth texture in the new atlas (docs/data.md, paper supplement "UV Map Process").

Two ways to colour every valid texel:

- "direct" (default): the closest point on the source mesh to a texel's surface point is that
  point itself, on the same source face (the atlas re-parameterises the source triangles, face
  for face), so the texel takes the source appearance there exactly: the source texture through
  the face's own UVs (bilinear, GL repeat wrap, texel centres at (j + 0.5) / W), else vertex
  colours, else the material colour (precedence documented in `pointuv.data.mesh`). No
  occlusion holes, no nearest-surface ambiguity on thin parts.
- "backproject" (the paper's pipeline): render `data.backproject_views` unlit views of the source
  mesh with pyrender (EGL, flat shading, mipmapped textures) plus depth, lift every foreground
  pixel to a coloured 3D point, and give each texel the 1/d^2-weighted mean of its k = 3 nearest
  points. Silhouette pixels (anti-aliased against the background) are dropped. Texels on
  surfaces no camera sees take the colour of the nearest seen surface, as in the paper.

`dilate` then spreads the texture `data.dilate` texels beyond the mask, so bilinear lookups at
chart borders never mix in the empty background.
"""

from __future__ import annotations

import math
import os

import numpy as np
from scipy import ndimage

from pointuv.data.atlas import Raster
from pointuv.data.maps import knn_interpolate_np
from pointuv.data.mesh import SourceMesh
from pointuv.errors import PointUVError, SettingError
from pointuv.render.camera import PAPER_FOVY_DEG, Camera
from pointuv.render.gl_visibility import load_before_gl

GT_METHODS = ("direct", "backproject")


class TransferError(PointUVError, ValueError):
    """The GT texture could not be computed (e.g. back-projection saw nothing)."""


# --------------------------------------------------------------------------- sampling


def bilinear_sample(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup with GL_REPEAT wrap.

    Args:
        image: (H, W, C) float array, row 0 = top (v = 1).
        uv: (M, 2) float (u, v), v up; texel (i, j) centre at u = (j + 0.5) / W, v = 1 - (i + 0.5) / H.

    Returns:
        (M, C) float32.
    """
    h, w = image.shape[:2]
    x = uv[:, 0] * w - 0.5
    y = (1.0 - uv[:, 1]) * h - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    xa, xb = np.mod(x0, w), np.mod(x0 + 1, w)
    ya, yb = np.mod(y0, h), np.mod(y0 + 1, h)
    top = image[ya, xa] * (1 - fx) + image[ya, xb] * fx
    bot = image[yb, xa] * (1 - fx) + image[yb, xb] * fx
    return (top * (1 - fy) + bot * fy).astype(np.float32)


def sample_source(source: SourceMesh, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Source appearance at points given by (face, barycentric weights).

    Args:
        face: (M,) int64 source face index.
        bary: (M, 3) float barycentric weights in that face.

    Returns:
        (M, 3) float32 RGB in [0, 1].
    """
    colors = np.stack([m.color for m in source.materials]).astype(np.float32)
    mat = source.face_material[face]
    out = colors[mat].copy()
    cc = source.corner_color[face]  # (M, 3, 3)
    has_vc = np.isfinite(cc[:, 0, 0])
    if has_vc.any():
        out[has_vc] = np.einsum("mk,mkc->mc", bary[has_vc], cc[has_vc])
    cuv = source.corner_uv[face]  # (M, 3, 2)
    has_uv = np.isfinite(cuv[:, 0, 0])
    for mi, m in enumerate(source.materials):
        if m.image is None:
            continue
        sel = has_uv & (mat == mi)
        if sel.any():
            uv = np.einsum("mk,mkc->mc", bary[sel], cuv[sel].astype(np.float64))
            out[sel] = bilinear_sample(m.image, uv) * m.image_factor
    return np.clip(out, 0.0, 1.0)


def direct_transfer(source: SourceMesh, raster: Raster) -> np.ndarray:
    """(M, 3) float32 GT colour of each covered texel by direct transfer.

    `raster.face` indexes the atlas faces, which are the source faces in the same order.
    """
    return sample_source(source, raster.face, raster.bary)


# --------------------------------------------------------------------------- back-projection


def backprojection_cameras(views: int, fovy: float = PAPER_FOVY_DEG) -> list[Camera]:
    """`views` cameras on a Fibonacci sphere, far enough to see the whole unit cube.

    Deterministic: view i sits at height z = 1 - 2 (i + 0.5) / n, golden-angle azimuth steps.
    """
    radius = 1.05 * (math.sqrt(3.0) / 2.0) / math.sin(math.radians(fovy) / 2.0)
    golden = math.degrees(math.pi * (3.0 - math.sqrt(5.0)))
    cams = []
    for i in range(views):
        z = 1.0 - 2.0 * (i + 0.5) / views
        cams.append(
            Camera(azimuth=(i * golden) % 360.0, elevation=math.degrees(math.asin(z)), radius=radius, fovy=fovy)
        )
    return cams


def _pyrender_scene(source: SourceMesh):
    import pyrender  # deferred: pyrender binds its GL platform (EGL) on import; only this transfer renders

    scene = pyrender.Scene(bg_color=[1.0, 1.0, 1.0, 1.0], ambient_light=[1.0, 1.0, 1.0])
    corner_pos = source.vertices[source.faces].astype(np.float32)  # unindexed: appearance is per corner
    has_uv = np.isfinite(source.corner_uv[:, 0, 0])
    has_vc = np.isfinite(source.corner_color[:, 0, 0])
    prims = []
    for mi, m in enumerate(source.materials):
        in_mat = source.face_material == mi
        textured = in_mat & has_uv if m.image is not None else np.zeros_like(in_mat)
        vertex_col = in_mat & ~textured & has_vc
        plain = in_mat & ~textured & ~has_vc
        if textured.any():
            tex = pyrender.Texture(
                source=np.clip(np.rint(m.image * 255), 0, 255).astype(np.uint8), source_channels="RGB"
            )
            mat = pyrender.MetallicRoughnessMaterial(
                baseColorFactor=[*m.image_factor.tolist(), 1.0], baseColorTexture=tex, doubleSided=True
            )
            prims.append(
                pyrender.Primitive(
                    positions=corner_pos[textured].reshape(-1, 3),
                    texcoord_0=source.corner_uv[textured].reshape(-1, 2),
                    material=mat,
                )
            )
        if vertex_col.any():
            cols = np.concatenate(
                [source.corner_color[vertex_col].reshape(-1, 3), np.ones((3 * vertex_col.sum(), 1), np.float32)], 1
            )
            mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], doubleSided=True)
            prims.append(
                pyrender.Primitive(positions=corner_pos[vertex_col].reshape(-1, 3), color_0=cols, material=mat)
            )
        if plain.any():
            mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=[*m.color.tolist(), 1.0], doubleSided=True)
            prims.append(pyrender.Primitive(positions=corner_pos[plain].reshape(-1, 3), material=mat))
    scene.add(pyrender.Mesh(prims))
    return scene


def backproject_point_cloud(
    source: SourceMesh, views: int, resolution: int, fovy: float = PAPER_FOVY_DEG
) -> tuple[np.ndarray, np.ndarray]:
    """Render unlit views of the source mesh and lift their pixels to a coloured point cloud.

    Returns:
        xyz (P, 3) float64 points on the seen surface (normalised frame) and rgb (P, 3) float32
        in [0, 1] (8-bit rendered colours).
    """
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import pyrender  # deferred: after PYOPENGL_PLATFORM is set, which pyrender reads on import

    scene = _pyrender_scene(source)
    cams = backprojection_cameras(views, fovy)
    near, far = 0.05, 2.0 * cams[0].radius
    node = scene.add(pyrender.PerspectiveCamera(yfov=math.radians(fovy), znear=near, zfar=far, aspectRatio=1.0))
    load_before_gl()
    renderer = pyrender.OffscreenRenderer(resolution, resolution)
    t = math.tan(math.radians(fovy) / 2.0)
    xs = ((np.arange(resolution) + 0.5) / resolution * 2.0 - 1.0) * t
    ys = (1.0 - (np.arange(resolution) + 0.5) / resolution * 2.0) * t
    gx, gy = np.meshgrid(xs, ys)
    pts, cols = [], []
    try:
        for cam in cams:
            c2w = cam.cam_to_world()
            scene.set_pose(node, c2w)
            color, depth = renderer.render(scene, flags=pyrender.RenderFlags.FLAT)
            fg = ndimage.binary_erosion(depth > 0, structure=np.ones((3, 3), bool), border_value=0)
            d = depth[fg].astype(np.float64)
            p_cam = np.stack([gx[fg] * d, gy[fg] * d, -d], axis=1)
            pts.append(p_cam @ c2w[:3, :3].T + c2w[:3, 3])
            cols.append(color[fg].astype(np.float32) / 255.0)
    finally:
        renderer.delete()
    xyz = np.concatenate(pts) if pts else np.zeros((0, 3))
    if len(xyz) == 0:
        raise TransferError(f"{source.path}: back-projection saw no surface in {views} views")
    return xyz, np.concatenate(cols)


def backproject_transfer(source: SourceMesh, query: np.ndarray, views: int, resolution: int, k: int = 3) -> np.ndarray:
    """(M, 3) float32 GT colour at surface points `query` (M, 3) by back-projection + k-NN."""
    xyz, rgb = backproject_point_cloud(source, views, resolution)
    return np.clip(knn_interpolate_np(rgb, xyz, query, k), 0.0, 1.0)


# --------------------------------------------------------------------------- texture image


def dilate(texture: np.ndarray, mask: np.ndarray, texels: int) -> np.ndarray:
    """Grow a texture `texels` rings beyond its mask (8-neighbour mean of filled texels per ring).

    Args:
        texture: (R, R, C) float, meaningful where `mask`.
        mask: (R, R) bool.
        texels: rings to add (`data.dilate`); texels beyond stay 0.

    Returns:
        (R, R, C) float32; unchanged inside the mask.
    """
    filled = mask.copy()
    out = np.where(mask[..., None], texture, 0.0).astype(np.float32)
    kernel = np.ones((3, 3), np.float32)
    for _ in range(int(texels)):
        w = ndimage.convolve(filled.astype(np.float32), kernel, mode="constant")
        ring = ~filled & (w > 0)
        if not ring.any():
            break
        for c in range(out.shape[2]):
            s = ndimage.convolve(out[..., c] * filled, kernel, mode="constant")
            out[..., c] = np.where(ring, s / np.maximum(w, 1.0), out[..., c])
        filled |= ring
    return out


def gt_texture(
    source: SourceMesh,
    raster: Raster,
    points: np.ndarray,
    method: str = "direct",
    dilate_texels: int = 4,
    views: int = 50,
    view_resolution: int = 512,
) -> tuple[np.ndarray, np.ndarray]:
    """GT texture of a shape in its new atlas.

    Args:
        source: the source mesh (its faces are the atlas faces).
        raster: covered texels of the atlas.
        points: (M, 3) surface point of each covered texel (`atlas.texel_points`).
        method: "direct" or "backproject".

    Returns:
        texture (R, R, 3) float32 in [0, 1], dilated outside the mask, and the (M, 3) float32
        colours of the covered texels.
    """
    if method == "direct":
        colors = direct_transfer(source, raster)
    elif method == "backproject":
        colors = backproject_transfer(source, points, views, view_resolution)
    else:
        raise SettingError(f"data.gt_method must be one of {GT_METHODS}, got {method!r}")
    texture = dilate(raster.scatter(colors), raster.mask, dilate_texels)
    return np.clip(texture, 0.0, 1.0), colors
