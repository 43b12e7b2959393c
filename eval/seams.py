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
    _, weld = np.unique(np.asarray(vertices, np.float64), axis=0, return_inverse=True)
    pid = weld.reshape(-1)[faces]  # (F, 3) welded point ids
    i0 = np.concatenate([np.full(f, a) for a, _ in EDGES])
    i1 = np.concatenate([np.full(f, b) for _, b in EDGES])
    face = np.tile(np.arange(f), len(EDGES))
    p0, p1 = pid[face, i0], pid[face, i1]
    lo_first = p0 <= p1
    c_lo, c_hi = np.where(lo_first, i0, i1), np.where(lo_first, i1, i0)  # corner of the lower / higher point id
    key = np.stack([np.minimum(p0, p1), np.maximum(p0, p1)], 1)
    order = np.lexsort((face, key[:, 1], key[:, 0]))
    key, face, c_lo, c_hi = key[order], face[order], c_lo[order], c_hi[order]
    start = np.flatnonzero(np.r_[True, np.any(key[1:] != key[:-1], axis=1)])
    count = np.diff(np.r_[start, len(key)])
    first = np.repeat(start, count)
    other = np.flatnonzero(np.arange(len(key)) != first)  # every edge entry paired with its group's first
    a, b = first[other], other
    uv_a = np.stack([corner_uv[face[a], c_lo[a]], corner_uv[face[a], c_hi[a]]], 1)  # (E, 2, 2)
    uv_b = np.stack([corner_uv[face[b], c_lo[b]], corner_uv[face[b], c_hi[b]]], 1)
    seam = np.any(np.abs(uv_a - uv_b) > 1e-7, axis=(1, 2))
    if face_key is not None:
        fk = np.asarray(face_key)
        seam |= fk[face[a]] != fk[face[b]]
    a, b, uv_a, uv_b = a[seam], b[seam], uv_a[seam], uv_b[seam]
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
    rows = np.repeat(np.arange(f), 3)
    g = coo_matrix((np.ones(3 * f), (rows, faces.reshape(-1))), shape=(f, num_vertices)).tocsr()
    _, labels = connected_components(g @ g.T, directed=False)
    return labels.astype(np.int64)


@dataclass(frozen=True)
class SeamTexels:
    """The covered texels on the two sides of an atlas's seams: (S, 2) int64 (row, col) each,
    sample i's texel in face a's chart and in face b's chart."""

    a: np.ndarray
    b: np.ndarray

    @property
    def n(self) -> int:
        return int(len(self.a))


def seam_texels(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, resolution: int, raster=None) -> SeamTexels:
    """For every seam sample of a prepared atlas (`seams_of_atlas`), the covered texel of each
    side's chart whose centre is nearest the sample's UV there (texels are assigned to faces by
    `pointuv.data.atlas.rasterize`, charts are the faces connected through shared vertices;
    `raster`: the atlas's rasterisation when the caller has it).

    Reading covered texels (not a bilinear mix with the gutter) keeps what lies outside the
    charts, which a method may fill with anything, out of the measure."""
    from scipy.spatial import cKDTree

    from pointuv.data.atlas import rasterize

    faces = np.asarray(faces, np.int64)
    seams = seams_of_atlas(vertices, faces, uv, resolution)
    if seams.n == 0:
        return SeamTexels(np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64))
    r = int(resolution)
    raster = rasterize(uv, faces, r) if raster is None else raster
    chart_of_face = face_charts(faces, len(uv))
    texel_chart = chart_of_face[raster.face]
    centres = np.stack([(raster.texel[:, 1] + 0.5) / r, 1.0 - (raster.texel[:, 0] + 0.5) / r], 1)
    corner = np.asarray(uv, np.float64)[faces]
    # one tree over (u, v, CHART_SPACING * chart): a texel of another chart is never nearer
    # than one of the sample's own chart (UV distances are below sqrt(2))
    tree = cKDTree(np.concatenate([centres, CHART_SPACING * texel_chart[:, None]], 1))
    present = np.zeros(int(chart_of_face.max()) + 1, bool)
    present[texel_chart] = True
    out = []
    for face, bary in ((seams.face_a, seams.bary_a), (seams.face_b, seams.bary_b)):
        p = np.einsum("sk,skc->sc", bary, corner[face])
        want = chart_of_face[face]
        pick = tree.query(np.concatenate([p, CHART_SPACING * want[:, None]], 1))[1]
        out.append(np.where(present[want], pick, -1))
    ok = (out[0] >= 0) & (out[1] >= 0)  # a chart too small to cover a texel centre has no texel
    return SeamTexels(raster.texel[out[0][ok]], raster.texel[out[1][ok]])


def atlas_seam_jump(seams: SeamTexels, texture: np.ndarray) -> float | None:
    """Seam jump of an atlas texture: the mean RGB distance between the texels on the two sides.

    Args:
        seams: `seam_texels` of the shape.
        texture: (R, R, 3) float in [0, 1], row 0 at the top.

    Returns:
        The mean colour jump across the seams, or None when the atlas has no seam.
    """
    img = np.asarray(texture, np.float64)
    return seam_jump_of(img[seams.a[:, 0], seams.a[:, 1]], img[seams.b[:, 0], seams.b[:, 1]])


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
    from pointuv.data.transfer import sample_source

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
