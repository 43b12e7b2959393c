"""Seam consistency: the colour jump across UV seams (docs/diagnostics.md).

A UV seam is a mesh edge whose two faces meet in 3D but not in the texture: the same surface
point has a texel on either side of it (two charts, or two ends of one chart). A texture
painted on the surface (the GT, baked from a 3D field) has one colour there; a method that
colours charts independently does not. For every seam edge, `SAMPLES_PER_TEXEL` points per
texel of its longer UV side are taken on the edge (the same 3D points seen from both faces) and
the texture is read on each side: in an atlas at the covered texel of that side's chart nearest the
point (`seam_texels`), on a mesh with its own UVs as `pointuv.data.transfer.sample_source`
reads its material one texel inside each face (`inward`: a bilinear read on the seam itself
would mix in the gutter). The seam jump of a texture is the mean over those
points of the RGB distance ||c_a - c_b||_2 (colours in [0, 1]; 0 = seamless, at most sqrt(3)).
Longer seams count in proportion to their length in texels.

Works on a prepared atlas (vertices split at seams, `seams_of_atlas`) and on any textured mesh
with its own per-corner UVs and materials (`mesh_seam_jump`, for `pointuv evaluate --meshes`).
A mesh without seams has no seam jump: `None` ("not defined"), never NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pointuv.data.atlas import rasterize
from pointuv.data.transfer import sample_source

SAMPLES_PER_TEXEL = 1.0
CHART_SPACING = 10.0
EDGES = ((0, 1), (1, 2), (2, 0))


@dataclass(frozen=True)
class Seams:
    """Sample points on the seam edges of a mesh, as seen from both faces.

    Attributes:
        face_a, face_b: (S,) int64 the two faces of the seam edge each sample lies on.
        bary_a, bary_b: (S, 3) float64 barycentric weights of the sample in face a / face b
            (the same 3D point).
        edges: number of seam edges.
    """

    face_a: np.ndarray
    face_b: np.ndarray
    bary_a: np.ndarray
    bary_b: np.ndarray
    edges: int

    @property
    def n(self) -> int:
        return int(len(self.face_a))


def find_seams(
    vertices: np.ndarray, faces: np.ndarray, corner_uv: np.ndarray, resolution: int, face_key: np.ndarray | None = None
) -> Seams:
    """The seam edges of a mesh and sample points on them.

    Vertices at the same 3D position are the same surface point (a mesh split at its seams
    keeps exact copies of the positions). An edge shared by two faces is a seam when its end
    points have different UVs in the two faces, or the faces' `face_key` (e.g. material)
    differs. Non-manifold edges (more than two faces) pair every face with the first.

    Args:
        vertices: (V, 3) float positions; faces: (F, 3) int.
        corner_uv: (F, 3, 2) float UV per face corner (v up).
        resolution: texels per UV unit, for the number of samples per edge.
        face_key: (F,) int, optional; faces with different keys never share a texture.

    Returns:
        `Seams` (zero samples when the mesh has no seam).
    """
    faces = np.asarray(faces, np.int64)
    f = len(faces)
    corner_uv = np.asarray(corner_uv, np.float64).reshape(f, 3, 2)
    weld, n_points = _weld(np.asarray(vertices, np.float64))
    pid = weld[faces]  # (F, 3) welded point ids
    i0 = np.repeat(np.array([a for a, _ in EDGES], np.int64), f)  # edge entries: all faces' edge 0, 1, 2
    i1 = np.repeat(np.array([b for _, b in EDGES], np.int64), f)
    face = np.tile(np.arange(f), len(EDGES))
    p0 = pid[:, [a for a, _ in EDGES]].T.reshape(-1)  # pid[face, i0]
    p1 = pid[:, [b for _, b in EDGES]].T.reshape(-1)
    lo_first = p0 <= p1
    c_lo, c_hi = np.where(lo_first, i0, i1), np.where(lo_first, i1, i0)  # corner of the lower / higher point id
    k0, k1 = np.minimum(p0, p1), np.maximum(p0, p1)
    # entries ordered by (k0, k1, face), ties in entry order
    if n_points * n_points * max(f, 1) < 1 << 62:  # as one int64 key
        pair = k0 * n_points + k1
        key = pair * f + face
        order = np.argsort(key)
        if len(key) > 1 and np.any(np.diff(key[order]) == 0):  # a face with one edge twice
            order = np.argsort(key, kind="stable")
        pair = pair[order]
        new_edge = pair[1:] != pair[:-1]
    else:
        order = np.lexsort((face, k1, k0))
        k0, k1 = k0[order], k1[order]
        new_edge = (k0[1:] != k0[:-1]) | (k1[1:] != k1[:-1])
    face, c_lo, c_hi = face[order], c_lo[order], c_hi[order]
    start = np.flatnonzero(np.r_[True, new_edge])
    count = np.diff(np.r_[start, len(face)])
    first = np.repeat(start, count)
    other = np.flatnonzero(np.arange(len(face)) != first)  # every edge entry paired with its group's first
    a, b = first[other], other
    flat_uv = corner_uv.reshape(-1, 2)
    lo_a, hi_a = flat_uv[3 * face[a] + c_lo[a]], flat_uv[3 * face[a] + c_hi[a]]  # (E, 2) each
    lo_b, hi_b = flat_uv[3 * face[b] + c_lo[b]], flat_uv[3 * face[b] + c_hi[b]]
    seam = (np.abs(lo_a - lo_b) > 1e-7).any(1) | (np.abs(hi_a - hi_b) > 1e-7).any(1)
    if face_key is not None:
        fk = np.asarray(face_key)
        seam |= fk[face[a]] != fk[face[b]]
    a, b = a[seam], b[seam]
    uv_a = np.stack([lo_a[seam], hi_a[seam]], 1)  # (E, 2, 2) UV of the lower / higher point in face a
    uv_b = np.stack([lo_b[seam], hi_b[seam]], 1)
    length = np.maximum(
        np.linalg.norm(uv_a[:, 1] - uv_a[:, 0], axis=1), np.linalg.norm(uv_b[:, 1] - uv_b[:, 0], axis=1)
    )
    n = np.maximum(1, np.ceil(length * resolution * SAMPLES_PER_TEXEL)).astype(np.int64)
    edge = np.repeat(np.arange(len(a)), n)
    j = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    t = (j + 0.5) / n[edge]  # along lower -> higher point id

    def bary(entries: np.ndarray) -> np.ndarray:
        out = np.zeros((len(edge), 3))
        rows = np.arange(len(edge))
        out[rows, c_lo[entries][edge]] = 1.0 - t
        out[rows, c_hi[entries][edge]] = t
        return out

    return Seams(face[a][edge], face[b][edge], bary(a), bary(b), int(len(a)))


def _weld(points: np.ndarray) -> tuple[np.ndarray, int]:
    """(V,) int64 id of every (V, D) float64 point among the distinct points, numbered in
    lexicographic order (`np.unique(points, axis=0, return_inverse=True)`), and their number."""
    if not len(points) or not np.isfinite(points).all():
        _, inv = np.unique(points, axis=0, return_inverse=True)
        inv = inv.reshape(-1).astype(np.int64)
        return inv, int(inv.max()) + 1 if len(inv) else 0
    order = np.lexsort(points.T[::-1])
    srt = points[order]
    new = np.r_[True, (srt[1:] != srt[:-1]).any(1)]
    ids = np.empty(len(points), np.int64)
    ids[order] = np.cumsum(new) - 1
    return ids, int(new.sum())


def seams_of_atlas(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, resolution: int) -> Seams:
    """`find_seams` of a prepared atlas: per-vertex UVs (V, 2), vertices split at seams."""
    faces = np.asarray(faces, np.int64)
    return find_seams(vertices, faces, np.asarray(uv, np.float64)[faces], resolution)


def seam_jump_of(colour_a: np.ndarray, colour_b: np.ndarray) -> float | None:
    """Mean RGB distance between the (S, 3) colours read on the two sides; None when S = 0."""
    if len(colour_a) == 0:
        return None
    return float(np.linalg.norm(np.asarray(colour_a, np.float64) - np.asarray(colour_b, np.float64), axis=1).mean())


def face_charts(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """(F,) int64 chart id of every atlas face: faces sharing a vertex index are one chart (the
    atlas splits vertices at its seams)."""
    faces = np.asarray(faces, np.int64)
    f = len(faces)
    if f == 0:
        return np.zeros(0, np.int64)
    # components of the vertex graph (each face links its first corner to the other two) ...
    rows = np.concatenate([faces[:, 0], faces[:, 0]])
    cols = np.concatenate([faces[:, 1], faces[:, 2]])
    g = coo_matrix((np.ones(2 * f), (rows, cols)), shape=(num_vertices, num_vertices)).tocsr()
    _, vertex_label = connected_components(g, directed=False)
    # ... numbered in the order of their first face, as the components of the face graph are
    _, first, inv = np.unique(vertex_label[faces[:, 0]], return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[inv.reshape(-1)]


@dataclass(frozen=True)
class SeamTexels:
    """The covered texels on the two sides of an atlas's seams: (S, 2) int64 (row, col) each,
    sample i's texel in face a's chart and in face b's chart."""

    a: np.ndarray
    b: np.ndarray

    @property
    def n(self) -> int:
        return int(len(self.a))


def seam_texels(
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray,
    resolution: int,
    raster=None,
    charts: np.ndarray | None = None,
) -> SeamTexels:
    """For every seam sample of a prepared atlas (`seams_of_atlas`), the covered texel of each
    side's chart whose centre is nearest the sample's UV there (texels are assigned to faces by
    `pointuv.data.atlas.rasterize`, charts are the faces connected through shared vertices;
    `raster`: the atlas's rasterisation, `charts`: its (F,) int64 `face_charts`, when the caller
    has them).

    Reading covered texels (not a bilinear mix with the gutter) keeps what lies outside the
    charts, which a method may fill with anything, out of the measure."""
    faces = np.asarray(faces, np.int64)
    seams = seams_of_atlas(vertices, faces, uv, resolution)
    if seams.n == 0:
        return SeamTexels(np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64))
    r = int(resolution)
    raster = rasterize(uv, faces, r) if raster is None else raster
    chart_of_face = face_charts(faces, len(uv)) if charts is None else np.asarray(charts, np.int64)
    texel_chart = chart_of_face[raster.face]
    corner = np.asarray(uv, np.float64)[faces]
    present = np.zeros(int(chart_of_face.max()) + 1, bool)
    present[texel_chart] = True
    p = np.concatenate(
        [
            np.einsum("sk,skc->sc", bary, corner[face])
            for face, bary in ((seams.face_a, seams.bary_a), (seams.face_b, seams.bary_b))
        ]
    )
    want = chart_of_face[np.concatenate([seams.face_a, seams.face_b])]
    pick = np.full(len(p), -1, np.int64)
    query = np.flatnonzero(present[want])
    pick[query], unsure = _nearest_in_window(p[query], want[query], raster, texel_chart)
    if len(unsure):
        pick[query[unsure]] = _nearest_by_tree(p[query[unsure]], want[query[unsure]], raster, texel_chart)
    out = pick[: seams.n], pick[seams.n :]
    ok = (out[0] >= 0) & (out[1] >= 0)  # a chart too small to cover a texel centre has no texel
    return SeamTexels(raster.texel[out[0][ok]], raster.texel[out[1][ok]])


def _centres(texel: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) float64 of the centres of (..., 2) int64 (row, col) texels."""
    return (texel[..., 1] + 0.5) / r, 1.0 - (texel[..., 0] + 0.5) / r


def _nearest_by_tree(p: np.ndarray, want: np.ndarray, raster, texel_chart: np.ndarray) -> np.ndarray:
    """(Q,) int64 index into `raster.texel` of the covered texel of chart `want` (Q,) nearest the
    (Q, 2) UV points `p`: one k-d tree over (u, v, CHART_SPACING * chart), a texel of another
    chart is never nearer than one of the point's own chart (UV distances are below sqrt(2))."""
    cu, cv = _centres(raster.texel, raster.resolution)
    tree = cKDTree(np.concatenate([np.stack([cu, cv], 1), CHART_SPACING * texel_chart[:, None]], 1))
    return tree.query(np.concatenate([p, CHART_SPACING * want[:, None]], 1))[1]


WINDOW = 2  # texels each side of the texel a seam sample lies in, searched before the tree


def _nearest_in_window(
    p: np.ndarray, want: np.ndarray, raster, texel_chart: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """`_nearest_by_tree` among the (2 WINDOW + 1)^2 texels around each point, where that is sure
    to be the answer: the nearest there is nearer than any texel outside the window and clearly
    nearer than the second (the squared distances are the tree's, in the same float arithmetic,
    so without a near tie both pick the same texel).

    Returns:
        (Q,) int64 index into `raster.texel` (-1 where unsure) and the (U,) int64 unsure points.
    """
    r = raster.resolution
    index = np.full((r, r), -1, np.int64)
    index[raster.texel[:, 0], raster.texel[:, 1]] = np.arange(len(raster.texel))
    chart_img = np.full((r, r), -1, np.int64)
    chart_img[raster.texel[:, 0], raster.texel[:, 1]] = texel_chart
    row0 = np.rint((1.0 - p[:, 1]) * r - 0.5).astype(np.int64)  # the texel each point lies in
    col0 = np.rint(p[:, 0] * r - 0.5).astype(np.int64)
    offs = np.arange(-WINDOW, WINDOW + 1)
    rows = (row0[:, None, None] + offs[None, :, None]).repeat(len(offs), 2).reshape(len(p), -1)
    cols = (col0[:, None, None] + offs[None, None, :]).repeat(len(offs), 1).reshape(len(p), -1)
    inside = (rows >= 0) & (rows < r) & (cols >= 0) & (cols < r)
    rc, cc = np.clip(rows, 0, r - 1), np.clip(cols, 0, r - 1)
    cand = inside & (chart_img[rc, cc] == want[:, None])
    cu, cv = _centres(np.stack([rc, cc], -1), r)
    d = (p[:, :1] - cu) ** 2 + (p[:, 1:] - cv) ** 2
    d[~cand] = np.inf
    best = np.argmin(d, axis=1)
    q = np.arange(len(p))
    bd = d[q, best]
    d[q, best] = np.inf
    second = d.min(axis=1)
    # outside the window a texel centre is at least WINDOW + 0.5 texels away
    sure = (np.sqrt(bd) * r * (1 + 1e-6) < WINDOW + 0.5) & (second > bd + 1e-6 * (bd + 1.0 / r**2))
    pick = np.where(sure, index[rc[q, best], cc[q, best]], -1)
    return pick, np.flatnonzero(~sure)


def atlas_seam_jump(seams: SeamTexels, texture: np.ndarray) -> float | None:
    """Seam jump of an atlas texture: the mean RGB distance between the texels on the two sides.

    Args:
        seams: `seam_texels` of the shape.
        texture: (R, R, 3) float in [0, 1], row 0 at the top.

    Returns:
        The mean colour jump across the seams, or None when the atlas has no seam.
    """
    img = np.asarray(texture)
    return seam_jump_of(
        np.asarray(img[seams.a[:, 0], seams.a[:, 1]], np.float64),
        np.asarray(img[seams.b[:, 0], seams.b[:, 1]], np.float64),
    )


def mesh_seam_jump(source, resolution: int | None = None) -> float | None:
    """Seam jump of a textured mesh with its own UVs (`pointuv.data.mesh.SourceMesh`).

    Faces of different materials never share a texture, so an edge between them is a seam;
    the colour on each side is what `pointuv.data.transfer.sample_source` reads there (texture
    through the corner UVs, vertex colours, material colour).

    Args:
        resolution: texels per UV unit for the sampling density (None: the largest texture's side,
            else 64 samples per unit).

    Returns:
        The mean colour jump, or None when the mesh has no seam.
    """
    if resolution is None:
        sizes = [max(m.image.shape[:2]) for m in source.materials if m.image is not None]
        resolution = max(sizes) if sizes else 64
    uv = np.nan_to_num(np.asarray(source.corner_uv, np.float64), nan=0.0)
    seams = find_seams(source.vertices, source.faces, uv, resolution, face_key=source.face_material)
    if seams.n == 0:
        return None
    corner = uv[np.asarray(source.faces, np.int64)] if uv.ndim == 2 else uv
    sides = [
        sample_source(source, f, inward(b, corner[f], resolution))
        for f, b in ((seams.face_a, seams.bary_a), (seams.face_b, seams.bary_b))
    ]
    return seam_jump_of(*sides)


def inward(bary: np.ndarray, corner_uv: np.ndarray, resolution: int, texels: float = 1.0) -> np.ndarray:
    """Barycentric weights moved towards the face's centroid by `texels` texels in UV (at most half
    way), so that a bilinear read stays on the face's side of the seam (not in the gutter)."""
    p = np.einsum("sk,skc->sc", bary, corner_uv)
    dist = np.linalg.norm(corner_uv.mean(1) - p, axis=1) * resolution
    eps = np.minimum(0.5, texels / np.maximum(dist, 1e-12))[:, None]
    return (1.0 - eps) * bary + eps / 3.0
