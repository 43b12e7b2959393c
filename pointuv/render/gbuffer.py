"""G-buffers: per-pixel surface attributes of a mesh seen from protocol cameras.

A G-buffer is computed in two steps:
  1. visibility: which triangle each pixel centre sees, by embree ray casting ("raycast",
     trimesh + embreex) or GL rasterisation ("pyrender", `pointuv.render.pyrender_backend`);
  2. resolution: the exact intersection of the pixel-centre ray (`Camera.rays`) with that
     triangle, in float64 (Moller-Trumbore), giving barycentrics, the atlas uv, the depth and the
     face normal.
Step 2 is shared, so the backends agree exactly wherever they pick the same triangle; they differ
only on pixels whose centre lies on a triangle edge (within float32 rounding), where the two
triangles meet at the same 3D point anyway.

`compute_gbuffer(..., cache_dir=...)` keeps results on disk, content-addressed by the mesh
arrays, the cameras, the resolution and the backend (`gbuffer_key`), written atomically. The
file holds only the covered pixels (pixel index, face id, uv, depth); normals come back from
the face ids.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from pointuv.io import atomic_path, content_hash, load_npz_or_none, sha1_array
from pointuv.render.camera import Camera
from pointuv.render.deferred import GBuffer

BACKENDS = ("raycast", "pyrender")
GBUFFER_FORMAT = 1   # bump when the meaning or layout of cached G-buffers changes


def mesh_hash(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray) -> str:
    """sha1 of the geometry and atlas as float64 / int64 (so float32 and float64 copies of the
    same values hash alike)."""
    return content_hash([sha1_array(np.asarray(a, dt)) for a, dt in ((vertices, np.float64), (faces, np.int64),
                                                                       (uv, np.float64))], None)


def cameras_key(cameras: Sequence[Camera]) -> list[list[float]]:
    """The numbers that define a list of cameras (for content keys)."""
    return [[c.azimuth, c.elevation, c.radius, c.fovy] for c in cameras]


def gbuffer_key(mesh_sha1: str, cameras: Sequence[Camera], resolution: int, backend: str) -> str:
    payload = {"format": GBUFFER_FORMAT, "mesh": mesh_sha1, "cameras": cameras_key(cameras),
               "resolution": int(resolution), "backend": backend}
    return content_hash(payload, None)


# --------------------------------------------------------------------------- visibility


def pixel_rays(camera: Camera, resolution: int, pix: np.ndarray | None = None) -> np.ndarray:
    """Unit directions (N, 3) float64 of the rays through the centres of pixels `pix` (flat,
    row-major, row 0 at the top; all pixels if None). The same rays as `Camera.rays`, without
    materialising the rays of pixels that are not needed."""
    t = np.tan(np.radians(camera.fovy) / 2.0)
    if pix is None:
        pix = np.arange(resolution * resolution)
    row, col = np.divmod(pix, resolution)
    x = ((col + 0.5) / resolution * 2.0 - 1.0) * t
    y = (1.0 - (row + 0.5) / resolution * 2.0) * t
    rot = camera.cam_to_world()[:3, :3]
    d = x[:, None] * rot[:, 0] + y[:, None] * rot[:, 1] - rot[:, 2]
    return d / np.sqrt(np.einsum("ij,ij->i", d, d))[:, None]


def _raycast_face_ids(vertices: np.ndarray, faces: np.ndarray, cameras: Sequence[Camera], resolution: int) -> np.ndarray:
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    caster = RayMeshIntersector(mesh)
    out = np.empty((len(cameras), resolution * resolution), np.int64)
    for i, cam in enumerate(cameras):
        d = pixel_rays(cam, resolution)
        out[i] = caster.intersects_first(np.broadcast_to(cam.position, d.shape), d)
    return out


def face_ids(vertices: np.ndarray, faces: np.ndarray, cameras: Sequence[Camera], resolution: int,
             backend: str = "raycast") -> np.ndarray:
    """(len(cameras), H*W) int64 index of the triangle each pixel centre sees, -1 for none."""
    if backend == "raycast":
        return _raycast_face_ids(vertices, faces, cameras, resolution)
    if backend == "pyrender":
        from pointuv.render import pyrender_backend

        return pyrender_backend.face_ids(vertices, faces, cameras, resolution)
    raise ValueError(f"unknown G-buffer backend {backend!r}; choose one of {BACKENDS}")


# --------------------------------------------------------------------------- resolution


def ray_triangle(origin: np.ndarray, dirs: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact intersection of rays with given triangles (Moller-Trumbore, float64).

    Args:
        origin: (3,) ray origin; dirs: (N, 3) unit directions; tri: (N, 3, 3) triangle corners.

    Returns:
        bary (N, 3) barycentric weights of the corners, clipped to the triangle (a rasteriser's
        edge pixel may fall a rounding error outside), and t (N,) distance along the ray.
    """
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = _cross(dirs, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin[None] - v0
    b1 = np.einsum("ij,ij->i", s, p) * inv
    q = _cross(s, e1)
    b2 = np.einsum("ij,ij->i", dirs, q) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    bary = np.stack([1.0 - b1 - b2, b1, b2], axis=1)
    # a ray grazing its triangle edge-on: take the centroid, at its distance along the ray
    bary[~ok] = 1.0 / 3.0
    t[~ok] = np.einsum("ij,ij->i", tri[~ok].mean(axis=1) - origin[None], dirs[~ok])
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    return bary, t


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross is several times slower on (N, 3) rows
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) float64 unit geometric normals (right-handed winding); 0 for degenerate faces."""
    tri = vertices[faces]
    n = _cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(norm > 0, n / np.where(norm > 0, norm, 1.0), 0.0)


@dataclass
class PixelHits:
    """The covered pixels of one view and the exact surface point each pixel centre sees.

    Attributes:
        pix: (N,) int64 flat pixel index (row-major, row 0 at the top).
        face: (N,) int64 triangle index.
        bary: (N, 3) float64 barycentric weights of the triangle's corners.
        depth: (N,) float64 camera-space distance along the view axis.
    """

    pix: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    depth: np.ndarray


def pixel_hits(vertices: np.ndarray, faces: np.ndarray, cameras: Sequence[Camera], resolution: int,
               backend: str = "raycast") -> list[PixelHits]:
    """Visibility by `backend`, then the exact ray-triangle intersection per covered pixel.

    Args:
        vertices: (V, 3) float; faces: (F, 3) int; cameras: the views; resolution: H = W.

    Returns:
        one `PixelHits` per camera.
    """
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    ids = face_ids(vertices, faces, cameras, resolution, backend)
    out = []
    for cam, fid in zip(cameras, ids):
        pix = np.flatnonzero(fid >= 0)
        f = fid[pix]
        d = pixel_rays(cam, resolution, pix)
        bary, t = ray_triangle(cam.position, d, vertices[faces[f]])
        forward = -cam.cam_to_world()[:3, 2]
        out.append(PixelHits(pix=pix, face=f, bary=bary, depth=t * (d @ forward)))
    return out


@dataclass
class SparseView:
    """The covered pixels of one view, as the G-buffer stores them.

    Attributes:
        pix: (N,) int64 flat pixel index (row-major, row 0 at the top).
        face: (N,) int64 triangle index.
        uv: (N, 2) float32 atlas coordinate (v up), exactly the values `GBuffer.uv` holds.
        depth: (N,) float32 camera-space distance along the view axis.
    """

    pix: np.ndarray
    face: np.ndarray
    uv: np.ndarray
    depth: np.ndarray


def assemble(views: Sequence[SparseView], normals_f: np.ndarray, resolution: int) -> GBuffer:
    """Dense `GBuffer` from sparse views; `normals_f` (F, 3) gives each face's normal."""
    v, n = len(views), resolution * resolution
    uv = np.zeros((v, n, 2), np.float32)
    depth = np.zeros((v, n), np.float32)
    normal = np.zeros((v, n, 3), np.float32)
    fid = np.full((v, n), -1, np.int64)
    for i, sv in enumerate(views):
        uv[i, sv.pix] = sv.uv
        depth[i, sv.pix] = sv.depth
        normal[i, sv.pix] = normals_f[sv.face]
        fid[i, sv.pix] = sv.face
    shape = (v, resolution, resolution)
    return GBuffer(
        uv=torch.from_numpy(uv.reshape(*shape, 2)),
        mask=torch.from_numpy(fid.reshape(shape) >= 0),
        depth=torch.from_numpy(depth.reshape(shape)),
        normal=torch.from_numpy(normal.reshape(*shape, 3)),
        face_id=torch.from_numpy(fid.reshape(shape)),
    )


# --------------------------------------------------------------------------- cache


def _cache_file(cache_dir: Path, key: str) -> Path:
    return Path(cache_dir) / "gbuffer" / key[:2] / f"{key}.npz"


def _save_views(path: Path, views: Sequence[SparseView]) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(
                fh,
                counts=np.array([len(sv.pix) for sv in views], np.int64),
                pix=np.concatenate([sv.pix for sv in views]).astype(np.int32),
                face=np.concatenate([sv.face for sv in views]).astype(np.int32),
                uv=np.concatenate([sv.uv for sv in views]),
                depth=np.concatenate([sv.depth for sv in views]),
            )


def _load_views(path: Path) -> list[SparseView] | None:
    keys = ("counts", "pix", "face", "uv", "depth")
    arrays = load_npz_or_none(path, keys)
    if arrays is None:
        return None   # absent, truncated or corrupt entry: recompute and overwrite
    counts, pix, face, uv, depth = (arrays[k] for k in keys)
    bounds = np.concatenate([[0], np.cumsum(counts)])
    return [SparseView(pix[a:b].astype(np.int64), face[a:b].astype(np.int64), uv[a:b], depth[a:b])
            for a, b in zip(bounds[:-1], bounds[1:])]


# --------------------------------------------------------------------------- entry points


def _checked(vertices, faces, uv, cameras, backend):
    if backend not in BACKENDS:
        raise ValueError(f"unknown G-buffer backend {backend!r}; choose one of {BACKENDS}")
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    uv = np.asarray(uv, np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"expected vertices (V, 3) and faces (F, 3), got {vertices.shape} and {faces.shape}")
    if uv.shape != (len(vertices), 2):
        raise ValueError(f"expected uv (V, 2) = ({len(vertices)}, 2), got {uv.shape}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"face indices outside the {len(vertices)} vertices")
    if not cameras:
        raise ValueError("a G-buffer needs at least one camera")
    return vertices, faces, uv


def sparse_gbuffer(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, cameras: Sequence[Camera],
                   resolution: int, backend: str = "raycast", cache_dir: str | Path | None = None) -> list[SparseView]:
    """The G-buffer's covered pixels per view (what `compute_gbuffer` densifies and caches).

    Same arguments as `compute_gbuffer`; returns one `SparseView` per camera.
    """
    vertices, faces, uv = _checked(vertices, faces, uv, cameras, backend)
    path = None
    if cache_dir is not None:
        path = _cache_file(Path(cache_dir), gbuffer_key(mesh_hash(vertices, faces, uv), cameras, resolution, backend))
        views = _load_views(path) if path.is_file() else None
        if views is not None and len(views) == len(cameras):
            return views
    views = [SparseView(h.pix, h.face, np.einsum("nk,nkc->nc", h.bary, uv[faces[h.face]]).astype(np.float32),
                        h.depth.astype(np.float32))
             for h in pixel_hits(vertices, faces, cameras, resolution, backend)]
    if path is not None:
        _save_views(path, views)
    return views


def compute_gbuffer(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, cameras: Sequence[Camera],
                    resolution: int, backend: str = "raycast", cache_dir: str | Path | None = None) -> GBuffer:
    """G-buffer of a mesh from each camera, through pixel centres.

    Args:
        vertices: (V, 3) float (float32 or float64), normalised mesh.
        faces: (F, 3) int triangle indices.
        uv: (V, 2) float atlas coordinates in [0, 1], v up.
        cameras: the views (`Camera`, OpenGL conventions).
        resolution: image side H = W in pixels.
        backend: "raycast" (embree; the reference) or "pyrender" (GL rasteriser, faster).
        cache_dir: folder for content-addressed cached G-buffers (None = no cache).

    Returns:
        `GBuffer` on the CPU: uv (V, H, W, 2) float32, mask (V, H, W) bool, depth (V, H, W)
        float32 (camera-space distance along the view axis), normal (V, H, W, 3) float32
        (world-space geometric face normal), face_id (V, H, W) int64 (-1 = background).
    """
    views = sparse_gbuffer(vertices, faces, uv, cameras, resolution, backend, cache_dir)
    return assemble(views, face_normals(np.asarray(vertices, np.float64), np.asarray(faces, np.int64)), resolution)
