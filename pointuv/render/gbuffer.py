"""G-buffers: per-pixel surface attributes of a mesh seen from protocol cameras.

A G-buffer is computed in two steps:
  1. visibility: which triangle each pixel centre sees. "raycast" is the first triangle embree
     (trimesh + embreex) finds on the pixel-centre ray: the GL rasteriser decides every pixel it
     can and only the rest are ray-cast (`pointuv.render.gl_visibility`; the same ids as casting
     every pixel, which is what happens without a GL context). "pyrender" is GL rasterisation
     alone (`pointuv.render.pyrender_backend`);
  2. resolution: the exact intersection of the pixel-centre ray (`Camera.rays`) with that
     triangle, in float64 (Moller-Trumbore in the camera's frame, `ViewGeometry`), giving
     barycentrics, the atlas uv, the depth and the face normal.
Step 2 is shared, so the backends agree exactly wherever they pick the same triangle; they differ
only on pixels whose centre lies on a triangle edge (within float32 rounding), where the two
triangles meet at the same 3D point anyway.

`compute_gbuffer(..., cache_dir=...)` keeps results on disk, content-addressed by the mesh
arrays, the cameras, the resolution and the backend (`gbuffer_key`), written atomically. The
file holds only the covered pixels (pixel index, face id, uv, depth); normals come back from
the face ids.

Over 500 lines because both exact paths (the rasterised one with its ray-cast resolution, and
casting every pixel) are stated here beside the format they share, so one can be checked
against the other in one place.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from pointuv.cache_store import load_entry, save_entry
from pointuv.errors import InputDataError, SettingError
from pointuv.io import content_hash, sha1_array
from pointuv.render import gl_visibility
from pointuv.render.camera import Camera
from pointuv.render.deferred import GBuffer

BACKENDS = ("raycast", "pyrender")
GBUFFER_FORMAT = 1  # bump when the meaning or layout of cached G-buffers changes


def mesh_hash(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray) -> str:
    """sha1 of the geometry and atlas as float64 / int64 (so float32 and float64 copies of the
    same values hash alike)."""
    return content_hash(
        [sha1_array(np.asarray(a, dt)) for a, dt in ((vertices, np.float64), (faces, np.int64), (uv, np.float64))], None
    )


def cameras_key(cameras: Sequence[Camera]) -> list[list[float]]:
    """The numbers that define a list of cameras (for content keys)."""
    return [[c.azimuth, c.elevation, c.radius, c.fovy] for c in cameras]


def gbuffer_key(mesh_sha1: str, cameras: Sequence[Camera], resolution: int, backend: str) -> str:
    payload = {
        "format": GBUFFER_FORMAT,
        "mesh": mesh_sha1,
        "cameras": cameras_key(cameras),
        "resolution": int(resolution),
        "backend": backend,
    }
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


def _ray_caster(vertices: np.ndarray, faces: np.ndarray):
    # deferred: trimesh's embree scene is only needed when some ray must be cast
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    return RayMeshIntersector(trimesh.Trimesh(vertices, faces, process=False, validate=False))


def _cast(caster, camera: Camera, resolution: int, pix: np.ndarray | None = None) -> np.ndarray:
    """(N,) int64 first triangle hit by the ray through each pixel centre of `pix`, -1 = none."""
    d = pixel_rays(camera, resolution, pix)
    if not len(d):
        return np.empty(0, np.int64)
    return np.asarray(caster.intersects_first(np.broadcast_to(camera.position, d.shape), d), np.int64)


def face_ids(
    vertices: np.ndarray,
    faces: np.ndarray,
    cameras: Sequence[Camera],
    resolution: int,
    backend: str = "raycast",
    rasterize: bool = True,
) -> np.ndarray:
    """(len(cameras), H*W) int64 index of the triangle each pixel centre sees, -1 for none.

    "raycast" gives the first triangle on each pixel's ray (embree); with `rasterize` (and GL
    available) the rasteriser finds it and only the pixels it cannot decide are ray-cast, which
    gives the same ids. "pyrender" is the rasteriser alone.
    """
    if backend == "pyrender":
        from pointuv.render import pyrender_backend  # deferred: pyrender needs a GL context (EGL)

        return pyrender_backend.face_ids(vertices, faces, cameras, resolution)
    if backend != "raycast":
        raise SettingError(f"unknown G-buffer backend {backend!r}; choose one of {BACKENDS}")
    out = np.full((len(cameras), resolution * resolution), -1, np.int64)
    for i, h in enumerate(pixel_hits(vertices, faces, cameras, resolution, backend, rasterize)):
        out[i, h.pix] = h.face
    return out


_gl_warned = False


def _rasterized(
    vertices: np.ndarray, faces: np.ndarray, cameras: Sequence[Camera], geoms: list["ViewGeometry"], resolution: int
) -> list:
    """`gl_visibility.ViewVisibility` per camera (None for a camera some vertex is not in front
    of); all None, with one warning per process, where no GL context opens."""
    global _gl_warned
    depth = [(vertices - c.position) @ -c.cam_to_world()[:3, 2] for c in cameras]
    front = [i for i, z in enumerate(depth) if len(z) and z.min() > 1e-6]
    out: list = [None] * len(cameras)
    if not front or not len(faces):
        return out
    try:
        views = gl_visibility.render_views(
            vertices,
            faces,
            [np.linalg.inv(cameras[i].cam_to_world()) for i in front],
            [geoms[i].planes() for i in front],
            [resolution / (2.0 * np.tan(np.radians(cameras[i].fovy) / 2.0)) for i in front],
            resolution,
        )
    except gl_visibility.GLUnavailable as e:
        if not _gl_warned:
            warnings.warn(
                f"G-buffer: {e}; ray-casting every pixel instead (same result, slower)", RuntimeWarning, stacklevel=3
            )
            _gl_warned = True
        return out
    for i, v in zip(front, views):
        out[i] = v
    return out


# --------------------------------------------------------------------------- resolution


def ray_triangle(origin: np.ndarray, dirs: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact intersection of rays with given triangles (Moller-Trumbore, float64): the reference
    `ViewGeometry.resolve` is tested against.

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
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


_CHUNK = 8192  # pixels per step of `ViewGeometry.resolve`: 64 KB temporaries


class ViewGeometry:
    """A mesh in one camera's frame, to intersect pixel rays with given triangles (float64).

    Moller-Trumbore with the camera at the origin: for the ray d' = (x, y, -1) through a pixel
    centre (x, y on the z = -1 image plane) and a triangle v0 + b1 e1 + b2 e2, the quantities
    det = d'.(e2 x e1), b1 det = d'.(e2 x s) and b2 det = d'.(s x e1) with s = -v0 are one
    3 x 3 product per pixel once the triangle's three vectors are known, and the hit's
    camera-space depth is e2.(s x e1) / det. The same intersection as `ray_triangle`, to float64
    rounding. b_i |det| |d'| times a per-edge constant is the pixel centre's distance in pixels
    from the image of the edge opposite corner i.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, camera: Camera, resolution: int):
        c2w = camera.cam_to_world()
        cam = (np.asarray(vertices, np.float64) - c2w[:3, 3]) @ c2w[:3, :3]  # (V, 3) camera space
        v0, v1, v2 = cam[faces[:, 0]], cam[faces[:, 1]], cam[faces[:, 2]]
        e1, e2, s = v1 - v0, v2 - v0, -v0
        # (3, 3, F): for det, b1 det and b2 det, the factors of the three coordinates of d'
        # (one 1-D array per factor: numpy's per-pixel arithmetic is fastest on flat arrays)
        self.mt = np.ascontiguousarray(np.stack([_cross(e2, e1), _cross(e2, s), _cross(s, e1)]).transpose(0, 2, 1))
        self.hit = np.einsum("ij,ij->i", e2, _cross(s, e1))  # (F,) depth x det
        self.centroid = (v0 + v1 + v2) / 3.0
        self.resolution = resolution
        self.tan = np.tan(np.radians(camera.fovy) / 2.0)
        # the plane through the camera and the edge opposite corner i has normal v_j x v_k; a
        # pixel centre's distance from the edge's image is |d'.(v_j x v_k)| / |its (x, y)| in
        # image-plane units, and d'.(v_j x v_k) = b_i |det| up to sign
        hyp = np.stack([np.hypot(*_cross(a, b)[:, :2].T) for a, b in ((v1, v2), (v2, v0), (v0, v1))], axis=1)
        focal = resolution / (2.0 * self.tan)  # pixels per image-plane unit
        self.px_per_w = np.ascontiguousarray(np.divide(focal, hyp, out=np.full_like(hyp, np.inf), where=hyp > 0).T)

    def planes(self) -> np.ndarray:
        """(F, 4) float64 each triangle's plane in camera space: unit normal n and n.x of its
        points (zeros for a degenerate triangle)."""
        n = self.mt[0].T  # e2 x e1
        norm = np.sqrt(np.einsum("ij,ij->i", n, n))
        inv = np.divide(1.0, norm, out=np.zeros_like(norm), where=norm > 0)
        return np.concatenate([n * inv[:, None], (self.hit * inv)[:, None]], axis=1)

    def resolve(
        self, pix: np.ndarray, face: np.ndarray, edges: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Intersect the rays through pixel centres `pix` (N,) with triangles `face` (N,).

        Returns:
            bary (N, 3) float64 corner weights, clipped to the triangle (as `ray_triangle`);
            depth (N,) float64 camera-space depth of the ray's hit on the triangle's plane;
            inside (N,) float64 signed distance in pixels of the pixel centre from the nearest
            edge of the triangle's image, positive inside (-inf for a ray grazing its plane);
            None unless `edges`.
        """
        n = len(pix)
        bary, depth = np.empty((n, 3)), np.empty(n)
        inside = np.empty(n) if edges else None
        # in chunks: small temporaries are reused from the heap, large ones fault in fresh pages
        for a in range(0, n, _CHUNK):
            part = slice(a, min(n, a + _CHUNK))
            self._resolve(pix[part], face[part], bary[part], depth[part], None if inside is None else inside[part])
        return bary, depth, inside

    def _resolve(self, pix, face, bary, depth, inside) -> None:
        row, col = np.divmod(pix, self.resolution)
        x = ((col + 0.5) / self.resolution * 2.0 - 1.0) * self.tan
        y = (1.0 - (row + 0.5) / self.resolution * 2.0) * self.tan
        # np.take on flat arrays: several times faster than fancy indexing or (N, 3) rows
        det, b1, b2 = (
            np.take(self.mt[k, 0], face) * x + np.take(self.mt[k, 1], face) * y - np.take(self.mt[k, 2], face)
            for k in range(3)
        )
        norm2 = x * x + y * y + 1.0
        ok = np.abs(det) > 1e-14 * np.sqrt(norm2)  # the threshold of `ray_triangle` on unit rays
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        b1 *= inv
        b2 *= inv
        b0 = 1.0 - b1 - b2
        depth[:] = np.take(self.hit, face) * inv
        if inside is not None:
            inside[:] = np.minimum(
                np.minimum(b0 * np.take(self.px_per_w[0], face), b1 * np.take(self.px_per_w[1], face)),
                b2 * np.take(self.px_per_w[2], face),
            ) * np.abs(det)
        if not ok.all():
            # a ray grazing its triangle edge-on: the centroid, at its distance along the ray
            bad = ~ok
            c = self.centroid[face[bad]]
            b0[bad] = b1[bad] = b2[bad] = 1.0 / 3.0
            depth[bad] = (c[:, 0] * x[bad] + c[:, 1] * y[bad] - c[:, 2]) / norm2[bad]
            if inside is not None:
                inside[bad] = -np.inf
        b0, b1, b2 = (np.maximum(b, 0.0) for b in (b0, b1, b2))  # clipped to the triangle
        total = b0 + b1 + b2
        bary[:, 0], bary[:, 1], bary[:, 2] = b0 / total, b1 / total, b2 / total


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
        cast: how many of the view's pixel rays were ray-cast (all of them without the
            rasteriser, the undecided ones with it, none for "pyrender").
    """

    pix: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    depth: np.ndarray
    cast: int = 0


def pixel_hits(
    vertices: np.ndarray,
    faces: np.ndarray,
    cameras: Sequence[Camera],
    resolution: int,
    backend: str = "raycast",
    rasterize: bool = True,
) -> list[PixelHits]:
    """Visibility by `backend`, then the exact ray-triangle intersection per covered pixel.

    Args:
        vertices: (V, 3) float; faces: (F, 3) int; cameras: the views; resolution: H = W.
        backend: "raycast" (exact) or "pyrender" (GL rasteriser alone).
        rasterize: for "raycast", let the GL rasteriser decide the pixels it can (the same
            result; `gl_visibility`); False casts every pixel's ray.

    Returns:
        one `PixelHits` per camera.
    """
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    n = resolution * resolution
    geoms = [ViewGeometry(vertices, faces, cam, resolution) for cam in cameras]
    if backend == "pyrender":
        views = [(fid, None) for fid in face_ids(vertices, faces, cameras, resolution, "pyrender")]
    elif backend == "raycast":  # the rasteriser's view, None where it cannot be used
        gl = _rasterized(vertices, faces, cameras, geoms, resolution) if rasterize else [None] * len(cameras)
        views = [(None, v) for v in gl]
    else:
        raise SettingError(f"unknown G-buffer backend {backend!r}; choose one of {BACKENDS}")
    casters: list = []  # embree's scene, built on the first cast

    def cast(cam: Camera, pix: np.ndarray | None = None) -> np.ndarray:
        if not casters:
            casters.append(_ray_caster(vertices, faces))
        return _cast(casters[0], cam, resolution, pix)

    out = []
    for cam, geom, (fid, gl) in zip(cameras, geoms, views):
        if gl is not None:
            out.append(_decided_hits(geom, gl, lambda pix: cast(cam, pix)))
            continue
        n_cast = 0
        if fid is None:  # "raycast" without the rasteriser
            fid, n_cast = cast(cam), n
        pix = np.flatnonzero(fid >= 0)
        bary, depth, _ = geom.resolve(pix, fid[pix])
        out.append(PixelHits(pix=pix, face=fid[pix], bary=bary, depth=depth, cast=n_cast))
    return out


def _decided_hits(geom: ViewGeometry, gl, cast) -> PixelHits:
    """One view's hits from the rasteriser's `gl_visibility.ViewVisibility`, with the pixels it
    cannot decide ray-cast by `cast(pix) -> face ids`: a covered pixel whose centre lies within
    the margin of its triangle's edge, or that another triangle may reach at a depth not behind
    its surface point; an empty pixel that any triangle comes near."""
    pix = np.flatnonzero(gl.face >= 0)
    f = gl.face[pix]
    bary, depth, inside = geom.resolve(pix, f, edges=True)
    undecided = (inside < gl_visibility.margin_px()) | (
        gl.rival_depth[pix] <= depth * (1.0 + gl_visibility.DEPTH_MARGIN)
    )
    redo = np.concatenate([pix[undecided], np.flatnonzero((gl.face < 0) & (gl.rival_depth < gl_visibility.NO_RIVAL))])
    fr = cast(redo)
    hit = fr >= 0
    b2, d2, _ = geom.resolve(redo[hit], fr[hit])
    keep = ~undecided
    pix = np.concatenate([pix[keep], redo[hit]])
    order = np.argsort(pix, kind="stable")
    return PixelHits(
        pix=pix[order],
        face=np.concatenate([f[keep], fr[hit]])[order],
        bary=np.concatenate([bary[keep], b2])[order],
        depth=np.concatenate([depth[keep], d2])[order],
        cast=len(redo),
    )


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


def _save_views(cache_dir: Path, key: str, views: Sequence[SparseView]) -> None:
    save_entry(
        cache_dir,
        "gbuffer",
        key,
        {
            "counts": np.array([len(sv.pix) for sv in views], np.int64),
            "pix": np.concatenate([sv.pix for sv in views]).astype(np.int32),
            "face": np.concatenate([sv.face for sv in views]).astype(np.int32),
            "uv": np.concatenate([sv.uv for sv in views]),
            "depth": np.concatenate([sv.depth for sv in views]),
        },
    )


def _load_views(cache_dir: Path, key: str) -> list[SparseView] | None:
    keys = ("counts", "pix", "face", "uv", "depth")
    arrays = load_entry(cache_dir, "gbuffer", key, keys)
    if arrays is None:
        return None  # absent, truncated or corrupt entry: recompute and overwrite
    counts, pix, face, uv, depth = (arrays[k] for k in keys)
    bounds = np.concatenate([[0], np.cumsum(counts)])
    return [
        SparseView(pix[a:b].astype(np.int64), face[a:b].astype(np.int64), uv[a:b], depth[a:b])
        for a, b in zip(bounds[:-1], bounds[1:])
    ]


# --------------------------------------------------------------------------- entry points


def _checked(vertices, faces, uv, cameras, backend):
    if backend not in BACKENDS:
        raise SettingError(f"unknown G-buffer backend {backend!r}; choose one of {BACKENDS}")
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    uv = np.asarray(uv, np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise InputDataError(f"expected vertices (V, 3) and faces (F, 3), got {vertices.shape} and {faces.shape}")
    if uv.shape != (len(vertices), 2):
        raise InputDataError(f"expected uv (V, 2) = ({len(vertices)}, 2), got {uv.shape}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise InputDataError(f"face indices outside the {len(vertices)} vertices")
    if not cameras:
        raise SettingError("a G-buffer needs at least one camera")
    return vertices, faces, uv


def sparse_gbuffer(
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray,
    cameras: Sequence[Camera],
    resolution: int,
    backend: str = "raycast",
    cache_dir: str | Path | None = None,
    rasterize: bool = True,
) -> list[SparseView]:
    """The G-buffer's covered pixels per view (what `compute_gbuffer` densifies and caches).

    Same arguments as `compute_gbuffer`; returns one `SparseView` per camera.
    """
    vertices, faces, uv = _checked(vertices, faces, uv, cameras, backend)
    key = None
    if cache_dir is not None:
        key = gbuffer_key(mesh_hash(vertices, faces, uv), cameras, resolution, backend)
        views = _load_views(Path(cache_dir), key)
        if views is not None and len(views) == len(cameras):
            return views
    corner_uv = np.ascontiguousarray(uv[faces].transpose(1, 2, 0))  # (3 corners, 2, F)
    views = [
        SparseView(h.pix, h.face, _interpolate(h.bary, corner_uv, h.face), h.depth.astype(np.float32))
        for h in pixel_hits(vertices, faces, cameras, resolution, backend, rasterize)
    ]
    if key is not None:
        _save_views(Path(cache_dir), key, views)
    return views


def _interpolate(bary: np.ndarray, corner: np.ndarray, face: np.ndarray) -> np.ndarray:
    """(N, C) float32 of sum over corners k of bary[:, k] * corner[k, :, face] (bary (N, 3) float64,
    corner (3, C, F) float64), in float64, in chunks of flat arrays (see `ViewGeometry.resolve`)."""
    out = np.empty((len(face), corner.shape[1]), np.float32)
    for a in range(0, len(face), _CHUNK):
        f, b = face[a : a + _CHUNK], bary[a : a + _CHUNK]
        for c in range(corner.shape[1]):
            out[a : a + _CHUNK, c] = (
                b[:, 0] * np.take(corner[0, c], f)
                + b[:, 1] * np.take(corner[1, c], f)
                + b[:, 2] * np.take(corner[2, c], f)
            )
    return out


def compute_gbuffer(
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray,
    cameras: Sequence[Camera],
    resolution: int,
    backend: str = "raycast",
    cache_dir: str | Path | None = None,
    rasterize: bool = True,
) -> GBuffer:
    """G-buffer of a mesh from each camera, through pixel centres.

    Args:
        vertices: (V, 3) float (float32 or float64), normalised mesh.
        faces: (F, 3) int triangle indices.
        uv: (V, 2) float atlas coordinates in [0, 1], v up.
        cameras: the views (`Camera`, OpenGL conventions).
        resolution: image side H = W in pixels.
        backend: "raycast" (the first triangle on each pixel-centre ray, exact) or "pyrender"
            (the GL rasteriser's triangle; differs on some edge pixels).
        cache_dir: folder for content-addressed cached G-buffers (None = no cache).
        rasterize: "raycast" lets the GL rasteriser decide every pixel it can and ray-casts only
            the rest (`pointuv.render.gl_visibility`); the result is the same as casting every
            pixel (False, or no GL context: one warning, then every pixel is cast).

    Returns:
        `GBuffer` on the CPU: uv (V, H, W, 2) float32, mask (V, H, W) bool, depth (V, H, W)
        float32 (camera-space distance along the view axis), normal (V, H, W, 3) float32
        (world-space geometric face normal), face_id (V, H, W) int64 (-1 = background).
    """
    views = sparse_gbuffer(vertices, faces, uv, cameras, resolution, backend, cache_dir, rasterize)
    return assemble(views, face_normals(np.asarray(vertices, np.float64), np.asarray(faces, np.int64)), resolution)
