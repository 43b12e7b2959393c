"""The UV atlas and the geometry maps (paper supplement "UV Map Process").

`unwrap` runs xatlas once to cut the mesh into charts, then re-packs those charts (cheap:
xatlas packs a UV mesh without recomputing charts) into exactly one square R x R atlas with
`gutter` texels between charts, choosing the largest texel density that fits. A single pass
at a requested resolution gives a non-square atlas whose normalised UVs would stretch texels.

`rasterize` finds, for every texel centre, the atlas triangle it lies in and its barycentric
coordinates (vectorised over triangles and their bounding boxes; no per-texel Python loop).
`surface_maps` turns that into the coordinate map, normal map and mask. Texel centres follow
the convention of `pointuv.data.shape`: texel (i, j) is at u = (j + 0.5) / R, v = 1 - (i + 0.5) / R.

Normals: `normals="face"` (default) gives each texel its triangle's face normal, exact on flat
parts and faithful to the mesh as authored; `normals="smooth"` interpolates per-corner normals
smoothed across edges sharper than `crease_angle` only (see `mesh.corner_normals`). Both give a
cube's exact face normals. Orientation follows the source winding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import xatlas

from pointuv.data.mesh import corner_normals, face_normals
from pointuv.errors import PointUVError, SettingError


class AtlasError(PointUVError, ValueError):
    """xatlas could not produce a usable single-atlas parameterisation."""


@dataclass(frozen=True)
class Atlas:
    """A mesh cut and packed into one square atlas.

    Attributes:
        vertices: (V, 3) float64 positions, atlas vertex order (seams duplicate vertices).
        faces: (F, 3) int64 into `vertices`; face f is face f of the input mesh, corners in order.
        uv: (V, 2) float64 in [0, 1] (v up).
        vmapping: (V,) int64 input vertex each atlas vertex copies.
        resolution: R.
        chart_count: number of charts.
        texels_per_unit: texel density (texels per normalised-mesh unit).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    vmapping: np.ndarray
    resolution: int
    chart_count: int
    texels_per_unit: float

    def uv_area_texels(self) -> float:
        """Total atlas triangle area in texels (the area the mask should cover)."""
        t = self.uv[self.faces] * self.resolution
        e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
        return float(0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum())


def _pack(uv_pixels: np.ndarray, indices: np.ndarray, resolution: int, gutter: int, tpu: float):
    a = xatlas.Atlas()
    a.add_uv_mesh(uv_pixels.astype(np.float32), indices.astype(np.uint32))
    po = xatlas.PackOptions()
    po.padding = int(gutter)
    po.bilinear = True
    po.resolution = int(resolution)
    po.texels_per_unit = float(tpu)
    a.generate(xatlas.ChartOptions(), po)
    return a


def unwrap(vertices: np.ndarray, faces: np.ndarray, resolution: int, gutter: int, refine_steps: int = 2) -> Atlas:
    """xatlas charts packed into one R x R atlas.

    Args:
        vertices: (V, 3) float positions (normalised mesh).
        faces: (F, 3) int triangle indices, no degenerate faces.
        resolution: atlas side R in texels.
        gutter: texels of padding between charts (`data.gutter`).
        refine_steps: bisection steps searching the largest texel density that still fits.

    Raises:
        AtlasError: xatlas fails, drops or reorders faces, or the charts fit no R x R atlas.
    """
    f32 = np.ascontiguousarray(vertices, np.float32)
    try:
        a = xatlas.Atlas()
        a.add_mesh(f32, np.ascontiguousarray(faces, np.uint32))
        po = xatlas.PackOptions()
        po.padding = int(gutter)
        po.bilinear = True
        po.resolution = int(resolution)
        a.generate(xatlas.ChartOptions(), po)
    except Exception as e:  # the binding raises RuntimeError / ValueError with xatlas's message
        raise AtlasError(f"xatlas failed ({type(e).__name__}: {e})") from None
    if a.chart_count < 1 or a.atlas_count < 1 or a.width < 1 or a.height < 1:
        raise AtlasError(f"xatlas produced no charts ({a.chart_count} charts, {a.atlas_count} atlases)")
    vm1, idx1, uv1 = a[0]
    vm1 = np.asarray(vm1, np.int64)
    idx1 = np.asarray(idx1, np.int64)
    if idx1.shape != faces.shape or not np.array_equal(vm1[idx1], faces):
        raise AtlasError(f"xatlas dropped or reordered faces ({len(idx1)} of {len(faces)} returned)")
    pixels = np.asarray(uv1, np.float64) * np.array([a.width, a.height])
    if not np.isfinite(pixels).all():
        raise AtlasError("xatlas returned non-finite UVs")

    # pass 2: re-pack the same charts into one square atlas at the largest density that fits
    base = resolution / max(a.width, a.height)
    lo, packed = None, None
    f = 1.0
    for _ in range(12):
        b = _pack(pixels, idx1, resolution, gutter, base * f)
        if b.atlas_count == 1:
            lo, packed = f, b
            break
        f *= 0.85
    if packed is None:
        raise AtlasError(
            f"{a.chart_count} charts do not fit one {resolution}x{resolution} atlas with gutter {gutter} "
            f"(raise data.resolution or lower data.gutter)"
        )
    hi = lo * 1.15
    for _ in range(refine_steps):
        mid = 0.5 * (lo + hi)
        b = _pack(pixels, idx1, resolution, gutter, base * mid)
        if b.atlas_count == 1:
            lo, packed = mid, b
        else:
            hi = mid
    vm2, idx2, uv2 = packed[0]
    vm2 = np.asarray(vm2, np.int64)
    idx2 = np.asarray(idx2, np.int64)
    if packed.width != resolution or packed.height != resolution or not np.array_equal(vm2[idx2], idx1):
        raise AtlasError("xatlas re-packing changed the faces or the atlas size")
    vmapping = vm1[vm2]
    return Atlas(
        vertices=np.asarray(vertices, np.float64)[vmapping],
        faces=idx2,
        uv=np.asarray(uv2, np.float64),
        vmapping=vmapping,
        resolution=int(resolution),
        chart_count=int(packed.chart_count),
        texels_per_unit=float(a.texels_per_unit * base * lo),
    )


@dataclass(frozen=True)
class Raster:
    """Atlas triangles rasterised at texel centres.

    Attributes:
        resolution: R.
        texel: (M, 2) int64 (row, col) of every covered texel, row-major order.
        face: (M,) int64 triangle containing the texel centre.
        bary: (M, 3) float64 barycentric weights of the centre in that triangle (sum 1, >= 0).
    """

    resolution: int
    texel: np.ndarray
    face: np.ndarray
    bary: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """(R, R) bool: texel covered by a chart."""
        m = np.zeros((self.resolution, self.resolution), bool)
        m[self.texel[:, 0], self.texel[:, 1]] = True
        return m

    def scatter(self, values: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """(M, C) per-texel values -> (R, R, C) float32 image, `fill` outside the mask."""
        values = np.asarray(values)
        out = np.full((self.resolution, self.resolution) + values.shape[1:], fill, np.float32)
        out[self.texel[:, 0], self.texel[:, 1]] = values
        return out


def rasterize(uv: np.ndarray, faces: np.ndarray, resolution: int, max_candidates: int = 1 << 22) -> Raster:
    """Which triangle covers each texel centre, and where.

    A centre on an edge shared by two triangles goes to the one it is deeper inside (largest
    minimum barycentric weight; ties to the lower face index), so the result does not depend
    on the order triangles are visited.

    Args:
        uv: (V, 2) float atlas coordinates in [0, 1] (v up).
        faces: (F, 3) int triangles.
        resolution: R.

    Returns:
        `Raster` with the covered texels.
    """
    r = int(resolution)
    p = np.asarray(uv, np.float64)[faces]  # (F, 3, 2)
    px = p[..., 0] * r  # texel-space x (columns)
    py = (1.0 - p[..., 1]) * r  # texel-space y (rows, down)
    j0 = np.clip(np.ceil(px.min(1) - 0.5), 0, r - 1).astype(np.int64)
    j1 = np.clip(np.floor(px.max(1) - 0.5), 0, r - 1).astype(np.int64)
    i0 = np.clip(np.ceil(py.min(1) - 0.5), 0, r - 1).astype(np.int64)
    i1 = np.clip(np.floor(py.max(1) - 0.5), 0, r - 1).astype(np.int64)
    nx = np.maximum(j1 - j0 + 1, 0)
    ny = np.maximum(i1 - i0 + 1, 0)
    e1x, e1y = px[:, 1] - px[:, 0], py[:, 1] - py[:, 0]
    e2x, e2y = px[:, 2] - px[:, 0], py[:, 2] - py[:, 0]
    det = e1x * e2y - e1y * e2x
    counts = np.where(np.abs(det) > 1e-12, nx * ny, 0)
    px0, py0 = np.ascontiguousarray(px[:, 0]), np.ascontiguousarray(py[:, 0])

    lin_all, face_all, bary_all, depth_all = [], [], [], []
    tri_ids = np.flatnonzero(counts)
    csum = np.cumsum(counts[tri_ids])
    start = 0
    while start < len(tri_ids):
        base = csum[start - 1] if start else 0
        stop = int(np.searchsorted(csum, base + max_candidates, side="right"))
        stop = max(stop, start + 1)
        tri = tri_ids[start:stop]
        c = counts[tri]

        def each(per_triangle: np.ndarray) -> np.ndarray:  # a per-triangle value on each candidate
            return np.repeat(per_triangle[tri], c)

        t = np.repeat(tri, c)
        row, col = np.divmod(np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c), each(nx))
        jj = each(j0) + col
        ii = each(i0) + row
        dx = jj + 0.5 - each(px0)
        dy = ii + 0.5 - each(py0)
        e2yt, e2xt, d = each(e2y), each(e2x), each(det)
        b1 = (dx * e2yt - dy * e2xt) / d
        b2 = (each(e1x) * dy - each(e1y) * dx) / d
        b0 = 1.0 - b1 - b2
        depth = np.minimum(np.minimum(b0, b1), b2)
        ok = np.flatnonzero(depth >= -1e-9)
        lin_all.append(ii[ok] * r + jj[ok])
        face_all.append(t[ok])
        bary_all.append((b0[ok], b1[ok], b2[ok]))
        depth_all.append(depth[ok])
        start = stop
    if not lin_all:
        empty = np.zeros((0,), np.int64)
        return Raster(r, np.zeros((0, 2), np.int64), empty, np.zeros((0, 3)))
    face = np.concatenate(face_all)
    lin, pick = _texel_winners(np.concatenate(lin_all), face, np.concatenate(depth_all), r)
    face = face[pick]
    bary = np.stack([np.concatenate(b)[pick] for b in zip(*bary_all)], axis=1)
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    texel = np.stack([lin // r, lin % r], axis=1)
    return Raster(r, texel, face, bary)


def _texel_winners(lin: np.ndarray, face: np.ndarray, depth: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray]:
    """The candidate that wins each covered texel: per texel the deepest (largest minimum
    barycentric weight), then the lowest face (a triangle gives a texel once, so the winner is
    unique). `lin`, `face`, `depth`: (C,) per candidate (texel index i * R + j, its triangle, its
    depth). Returns (covered texel indices (T,) in row-major order, the winning candidate of each (T,))."""
    # most texels have one candidate, only the shared ones are sorted
    n_cand = np.bincount(lin, minlength=r * r)
    shared = np.flatnonzero(n_cand[lin] > 1)
    keep = np.ones(len(lin), bool)
    if len(shared):
        order = shared[np.lexsort((face[shared], -depth[shared], lin[shared]))]
        keep[order[1:][lin[order[1:]] == lin[order[:-1]]]] = False
    pick = np.full(r * r, -1, np.int64)
    kept = np.flatnonzero(keep)
    pick[lin[kept]] = kept
    covered = np.flatnonzero(pick >= 0)  # row-major
    return covered, pick[covered]


def texel_points(atlas: Atlas, raster: Raster) -> np.ndarray:
    """(M, 3) float64 surface point at each covered texel centre."""
    tri = atlas.vertices[atlas.faces[raster.face]]  # (M, 3, 3)
    return np.einsum("mk,mkc->mc", raster.bary, tri)


def texel_normals(
    vertices: np.ndarray, faces: np.ndarray, raster: Raster, normals: str = "face", crease_angle: float = 30.0
) -> np.ndarray:
    """(M, 3) float64 unit normal at each covered texel centre.

    Args:
        vertices, faces: the welded input mesh (the atlas's faces index it through `vmapping`;
            face order is shared, so normals are computed without the atlas's seam splits).
        normals: "face" (flat) or "smooth" (crease-angle interpolated corner normals).
    """
    if normals == "face":
        return face_normals(vertices, faces)[raster.face]
    if normals == "smooth":
        cn = corner_normals(vertices, faces, crease_angle)[raster.face]
        n = np.einsum("mk,mkc->mc", raster.bary, cn)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    raise SettingError(f"data.normals must be 'face' or 'smooth', got {normals!r}")


def surface_maps(
    vertices: np.ndarray,
    faces: np.ndarray,
    atlas: Atlas,
    raster: Raster,
    normals: str = "face",
    crease_angle: float = 30.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The shape maps of the paper: coordinate map, normal map and mask.

    Returns:
        coord (R, R, 3) float32 in [-0.5, 0.5] (0 outside the mask), normal (R, R, 3) float32
        unit (0 outside), mask (R, R) bool.
    """
    coord = raster.scatter(texel_points(atlas, raster))
    normal = raster.scatter(texel_normals(vertices, faces, raster, normals, crease_angle))
    return coord, normal, raster.mask
