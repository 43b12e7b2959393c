"""Scoring textured meshes from any method (`pointuv evaluate --data PREPARED --meshes DIR`).

A method that does not write textures in our atlases (Texturify, the authors' released result
folders, anything exported as a mesh) is scored from its meshes: each mesh renders its own
appearance (its own UVs and texture images, vertex colours or face colours; OBJ+MTL+PNG, GLB,
PLY, read by `pointuv.data.mesh.load_mesh`) from the protocol's generated-texture cameras of
the test shape it belongs to, and the real set is the test shapes' GT renders, exactly as in
`pointuv evaluate --textures` and bench. The protocol's fake-texture rule (`mask_dilate`)
concerns atlas textures and does not apply; the real-texture rule does.

Matching (`MATCH_RULE`): a file belongs to test shape ID when its path relative to DIR,
without the extension, ends with ID (`DIR/**/ID.obj`), or when its folder's path does
(`DIR/**/ID/<any name>.obj`, how the authors' result folders are laid out). A file that matches
two ids, and an id that two files match, are refused (no guessing). Files that match no test
shape are reported as skipped; test shapes without a mesh are listed as missing.

Geometry check (`GEOMETRY_RULE`): after the normalisation the dataset was prepared with (the
unit cube of `load_mesh`, or none for the authors' frame), `SURFACE_POINTS` seeded surface
samples of each mesh are compared (scipy cKDTree) with the test shape's atlas mesh: the
symmetric Chamfer distance (mean of both directions' mean nearest-neighbour distances) over the
test shape's longest bounding-box side must not exceed `--tolerance` (default
`DEFAULT_TOLERANCE`, a few times what identical geometry measures from the sampling alone); the
Hausdorff distance is reported beside it. A mesh beyond it is
skipped with both numbers: the cameras would not frame it as they frame the test shape.

Each used mesh's seam jump (`eval.seams.mesh_seam_jump`, docs/diagnostics.md: the colour jump
across its own UV seams and material boundaries; null for a mesh without seams) is recorded
beside its geometry numbers. Its other diagnostics (`eval.diagnostics`: detail and colour against
the GT, and the toy rows where the test shape has `toy.json`) are measured on its appearance
carried into the test shape's atlas (`mesh_in_atlas`: each covered texel reads the mesh at the
nearest of `ATLAS_SAMPLES_PER_TEXEL` seeded surface samples per texel, projected onto that
sample's face), and recorded per mesh (`MeshScore.diagnostics`). With `render_dir`, the renders
the features were computed from are written as PNGs there, as the bench lays them out
(`harness.swd_sets.render_paths`: sample 0), for the SWD.

Floor (`FLOOR_NAME`, `source_mesh_files`): the test shapes' own source meshes, read from the
paths the dataset's manifest records, scored through the same path on the same shapes. Their
FID is what a perfect method's meshes score under this evaluation, the floor every other row
sits above (docs/meshes.md says why it is not 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree
from tqdm import tqdm

from eval.diagnostics import mesh_diagnostics
from eval.extraction import Extractor, real_features
from eval.feature_sets import FeatureSet, compute_metrics
from eval.renders import EvalInputError
from eval.resize import quantize
from eval.seams import inward, mesh_seam_jump
from pointuv.data.atlas import rasterize
from pointuv.data.mesh import MESH_EXTENSIONS, load_mesh
from pointuv.data.shape import NORMALISATION_NONE, PreparedShape
from pointuv.data.transfer import bilinear_sample, sample_source
from pointuv.errors import MissingInputError
from pointuv.io import save_png
from pointuv.render.gbuffer import pixel_hits

MATCH_RULE = (
    "a mesh file belongs to test shape ID when its path relative to the folder, without the extension, ends "
    "with ID, or its parent folder's path does; a file matching two ids or an id matched by two files is refused"
)
SURFACE_POINTS = 50_000
# measured at 20,000 samples on a toy chair: identical geometry 0.0047 (the samples' spacing,
# falling as 1 / sqrt(samples)), its upper half stretched 1.5 x sideways 0.017 (tests/harness/test_eval_meshes.py)
DEFAULT_TOLERANCE = 0.01
ATLAS_SAMPLES_PER_TEXEL = 4  # surface samples of a mesh per covered texel of the atlas it is carried into
NEIGHBOURS = 8  # nearest samples searched for one on a face turned the texel's way
GEOMETRY_RULE = (
    f"symmetric Chamfer distance between {SURFACE_POINTS} seeded surface samples of the mesh and of the "
    "test shape, over the test shape's longest bounding-box side, after the dataset's normalisation"
)


@dataclass
class MeshMatch:
    """Mesh files matched to test shapes: id -> file; unmatched files; test ids without a file."""

    files: dict[str, Path]
    unmatched: list[Path] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)


def _ends_with(parts: tuple[str, ...], sid: tuple[str, ...]) -> bool:
    return len(parts) >= len(sid) and parts[len(parts) - len(sid) :] == sid


def match_meshes(folder: str | Path, test_ids: Sequence[str]) -> MeshMatch:
    """Every mesh file under `folder` (recursively) matched to `test_ids` by `MATCH_RULE`.

    Raises:
        EvalInputError: no mesh files, a file matching two ids, an id matched by two files
            (naming them all).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise MissingInputError(f"{folder}: --meshes folder not found")
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS)
    if not files:
        raise EvalInputError(f"{folder}: no mesh files ({', '.join(MESH_EXTENSIONS)}) found")
    ids = {sid: tuple(sid.split("/")) for sid in test_ids}
    by_id: dict[str, list[Path]] = {}
    unmatched, problems = [], []
    for f in files:
        parts = f.relative_to(folder).with_suffix("").parts
        hits = sorted({sid for sid, p in ids.items() if _ends_with(parts, p) or _ends_with(parts[:-1], p)})
        if not hits:
            unmatched.append(f)
        elif len(hits) > 1:
            problems.append(f"{f} matches test shapes {', '.join(hits)}")
        else:
            by_id.setdefault(hits[0], []).append(f)
    problems += [
        f"test shape {sid} is matched by {len(fs)} files: {', '.join(map(str, fs))}"
        for sid, fs in sorted(by_id.items())
        if len(fs) > 1
    ]
    if problems:
        raise EvalInputError(f"{folder}: ambiguous mesh files ({MATCH_RULE}): " + "; ".join(problems))
    return MeshMatch({sid: fs[0] for sid, fs in sorted(by_id.items())}, unmatched, sorted(set(test_ids) - set(by_id)))


def mesh_vertices(mesh, normalisation: str) -> np.ndarray:
    """(V, 3) float64 vertices of a loaded mesh in the dataset's frame: `load_mesh` normalises
    into the unit cube; the authors' frame ("none") keeps the file's own coordinates."""
    if normalisation == NORMALISATION_NONE:
        return mesh.vertices / mesh.scale + mesh.center
    return np.asarray(mesh.vertices, np.float64)


def _surface_points(vertices: np.ndarray, faces: np.ndarray, seed: int) -> np.ndarray:
    tm = trimesh.Trimesh(vertices=np.asarray(vertices, np.float64), faces=np.asarray(faces, np.int64), process=False)
    return np.asarray(trimesh.sample.sample_surface(tm, SURFACE_POINTS, seed=seed)[0])


def geometry_difference(
    vertices: np.ndarray, faces: np.ndarray, shape: PreparedShape, seed: int = 0
) -> tuple[float, float]:
    """(symmetric Chamfer, Hausdorff) distance between a mesh and a test shape's atlas mesh,
    both over the test shape's longest bounding-box side (`GEOMETRY_RULE`)."""
    a = _surface_points(vertices, faces, seed)
    b = _surface_points(shape.vertices, shape.faces, seed + 1)
    d_ab = cKDTree(b).query(a)[0]
    d_ba = cKDTree(a).query(b)[0]
    extent = float((shape.vertices.max(0) - shape.vertices.min(0)).max())
    return 0.5 * (d_ab.mean() + d_ba.mean()) / extent, max(d_ab.max(), d_ba.max()) / extent


def render_mesh(mesh, vertices: np.ndarray, cameras, protocol, texture: np.ndarray | None = None) -> torch.Tensor:
    """Protocol views of a loaded mesh's own appearance (or `texture`, (H, W, 3) float in [0, 1],
    through its UVs): (V, 3, R, R) float32 in [0, 1], background elsewhere, unquantised."""
    r = protocol.resolution
    images = torch.full((len(cameras), 3, r, r), float(protocol.background))
    for v, hits in enumerate(pixel_hits(vertices, mesh.faces, cameras, r, protocol.gbuffer_backend)):
        if texture is None:
            rgb = sample_source(mesh, hits.face, hits.bary)
        else:
            uv = np.einsum("nk,nkc->nc", hits.bary, mesh.corner_uv[hits.face].astype(np.float64))
            rgb = bilinear_sample(texture, uv)
        flat = images[v].reshape(3, -1)
        flat[:, torch.from_numpy(hits.pix)] = torch.from_numpy(np.ascontiguousarray(rgb.T, dtype=np.float32))
    return images


def mesh_in_atlas(mesh, vertices: np.ndarray, shape: PreparedShape, seed: int = 0) -> np.ndarray:
    """A mesh's own appearance carried into a test shape's atlas: (3, R, R) float32 in [0, 1], 0
    outside the charts (never read by the diagnostics).

    Each covered texel's surface point (its atlas triangle at the texel centre, moved 1/20 texel
    into the triangle) takes the mesh's colour (`pointuv.data.transfer.sample_source`) at its
    closest point on the faces of its `NEIGHBOURS` nearest among `ATLAS_SAMPLES_PER_TEXEL` x
    (covered texels) seeded surface samples (at least 20,000), among the faces turned the same way
    as the texel's (all of them when none is). The samples are seeded, so the texture is a
    function of the mesh and the shape alone.

    Args:
        mesh: `pointuv.data.mesh.SourceMesh`; vertices: (V, 3) its vertices in the dataset's frame.
    """
    r = shape.resolution
    raster = rasterize(shape.uv, shape.faces, r)
    # a texel centre on its triangle's edge is moved a twentieth of a texel inside it
    # (`eval.seams.inward`), so that its nearest samples lie on the texel's side of the edge
    bary_in = inward(raster.bary, np.asarray(shape.uv, np.float64)[shape.faces[raster.face]], r, texels=0.05)
    points = np.einsum("mk,mkc->mc", bary_in, np.asarray(shape.vertices, np.float64)[shape.faces[raster.face]])
    tm = trimesh.Trimesh(
        vertices=np.asarray(vertices, np.float64), faces=np.asarray(mesh.faces, np.int64), process=False
    )
    n = max(ATLAS_SAMPLES_PER_TEXEL * len(points), 20_000)
    samples, face = trimesh.sample.sample_surface(tm, n, seed=seed)
    # the closest point on the faces of the nearest samples, among those turned the texel's way:
    # the two sides of a part thinner than the samples' spacing (a seat, a table top) never read
    # each other, and a texel near an edge reads the face it is closest to, not the sample's
    atlas_tri = np.asarray(shape.vertices, np.float64)[shape.faces[raster.face]]
    normal = np.cross(atlas_tri[:, 1] - atlas_tri[:, 0], atlas_tri[:, 2] - atlas_tri[:, 0])
    near = cKDTree(samples).query(points, k=NEIGHBOURS)[1]
    cand = np.asarray(face, np.int64)[near]  # (M, k) faces of the k nearest samples
    facing = np.einsum("mkc,mc->mk", tm.face_normals[cand], normal) > 0
    facing |= ~facing.any(1, keepdims=True)  # none turned its way: any of them
    m, k = cand.shape
    closest = trimesh.triangles.closest_point(tm.triangles[cand.reshape(-1)], np.repeat(points, k, axis=0))
    dist = np.linalg.norm(closest - np.repeat(points, k, axis=0), axis=1).reshape(m, k)
    best = np.argmin(np.where(facing, dist, np.inf), axis=1)  # ties: the nearer sample's face
    f = cand[np.arange(m), best]
    on_face = closest.reshape(m, k, 3)[np.arange(m), best]
    bary = trimesh.triangles.points_to_barycentric(tm.triangles[f], on_face)
    bary = np.clip(np.nan_to_num(bary, nan=1.0 / 3.0), 0.0, None)
    bary /= np.maximum(bary.sum(axis=1, keepdims=True), 1e-12)
    colours = sample_source(mesh, f, bary)
    return np.ascontiguousarray(raster.scatter(colours).transpose(2, 0, 1), dtype=np.float32)


def mesh_diagnostics_of(mesh, vertices: np.ndarray, shape: PreparedShape, seam_jump: float | None) -> dict:
    """One mesh's diagnostics as `eval.diagnostics.texture_set_diagnostics` records them: those of
    `mesh_in_atlas`, with the seam jump the mesh's own (`eval.seams.mesh_seam_jump`, given) and the
    GT's atlas seam jump beside it."""
    d = mesh_diagnostics(shape, [mesh_in_atlas(mesh, vertices, shape)])
    return {"values": {**d.values, "seam_jump": seam_jump}, "families": d.families, "gt": d.gt}


@dataclass
class MeshScore:
    """What `evaluate_meshes` measured: the metrics, the files used (id -> path and geometry
    difference), every file or id left out with the reason, and how many test shapes there were."""

    result: object  # eval.feature_sets.EvalResult
    used: dict[str, dict] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)
    total: int = 0  # test shapes asked for
    diagnostics: dict[str, dict] = field(default_factory=dict)  # id -> `mesh_diagnostics_of` of its mesh

    @property
    def scored_line(self) -> str:
        """'scored 8 of 10 test shapes (1 without a mesh, 1 refused or unreadable)'."""
        refused = sum(1 for why in self.skipped.values() if not why.startswith(UNMATCHED))
        return f"scored {len(self.used)} of {self.total} test shapes" + (
            f" ({len(self.missing)} without a mesh, {refused} refused or unreadable)"
            if len(self.used) < self.total
            else ""
        )

    def to_json(self) -> dict:
        return {
            **self.result.to_json(),
            "mode": "meshes",
            "match_rule": MATCH_RULE,
            "geometry_rule": GEOMETRY_RULE,
            "meshes": self.used,
            "skipped": self.skipped,
            "missing": self.missing,
            "scored": len(self.used),
            "test_shapes": self.total,
        }


UNMATCHED = "matches no test shape id"
# the oracle ("floor") row of a mesh evaluation: the test set's own source meshes
FLOOR_NAME = "source-meshes"
FLOOR_NOTE = (
    "the test shapes' own source meshes (manifest.json 'source') scored through the same path: the floor "
    "of this evaluation, what a perfect method's meshes would score; above 0 by the difference between "
    "the source's own textures and their resampling into the prepared atlas (the real set), docs/meshes.md"
)


def source_mesh_files(shapes: Sequence[PreparedShape], manifest: dict) -> tuple[dict[str, Path], dict[str, str]]:
    """(id -> source mesh file, id -> why not) of the test shapes, from the prepared dataset's
    manifest (`source`, the path preparation read)."""
    files, missing = {}, {}
    for s in shapes:
        src = (manifest.get(s.shape_id) or {}).get("source")
        if not src:
            missing[s.shape_id] = "the manifest records no source file"
        elif not Path(src).is_file():
            missing[s.shape_id] = f"source file {src} not found"
        else:
            files[s.shape_id] = Path(src)
    return files, missing


def evaluate_meshes(
    shapes: Sequence[PreparedShape],
    folder: str | Path,
    protocol,
    normalisation: str,
    tolerance: float = DEFAULT_TOLERANCE,
    cache_dir: str | Path | None = None,
    bootstrap: int = 200,
    bootstrap_seed: int = 0,
    weights_path: str | Path | None = None,
    batch_size: int = 16,
    max_faces: int = 500_000,
    progress: bool = False,
    render_dir: str | Path | None = None,
) -> MeshScore:
    """FID / KID of the meshes under `folder` against the GT of the test shapes they match.

    Args:
        shapes: the test shapes; normalisation: the dataset's frame (`PreparedDataset.normalisation`).
        tolerance: the largest accepted relative Chamfer distance (`GEOMETRY_RULE`).

    Raises:
        EvalInputError: ambiguous files, or fewer than 2 usable meshes (listing every skip).
    """
    by_id = {s.shape_id: s for s in shapes}
    match = match_meshes(folder, list(by_id))
    return evaluate_mesh_files(
        shapes,
        match.files,
        protocol,
        normalisation,
        tolerance,
        cache_dir,
        bootstrap,
        bootstrap_seed,
        weights_path,
        batch_size,
        max_faces,
        progress,
        skipped={str(f): UNMATCHED for f in match.unmatched},
        missing=match.missing,
        where=str(folder),
        render_dir=render_dir,
    )


def evaluate_mesh_files(
    shapes: Sequence[PreparedShape],
    files: dict[str, Path],
    protocol,
    normalisation: str,
    tolerance: float = DEFAULT_TOLERANCE,
    cache_dir: str | Path | None = None,
    bootstrap: int = 200,
    bootstrap_seed: int = 0,
    weights_path: str | Path | None = None,
    batch_size: int = 16,
    max_faces: int = 500_000,
    progress: bool = False,
    skipped: dict[str, str] | None = None,
    missing: Sequence[str] = (),
    where: str = "meshes",
    render_dir: str | Path | None = None,
) -> MeshScore:
    """FID / KID and the per-mesh diagnostics of mesh files already matched to test shapes
    (`files`: id -> file), each checked against its test shape's geometry (`GEOMETRY_RULE`); see
    `evaluate_meshes`. `render_dir`: also write each used mesh's renders as
    `<render_dir>/<id>/s0_view<v>.png` (the bench's layout of a sample set)."""
    if "," in normalisation:
        raise EvalInputError(
            f"the test shapes were prepared in several frames ({normalisation}); a mesh can be "
            "checked and framed against one only: evaluate each source's shapes separately"
        )
    by_id = {s.shape_id: s for s in shapes}
    skipped = dict(skipped or {})
    used: dict[str, dict] = {}
    diagnostics: dict[str, dict] = {}
    feats: list[np.ndarray] = []
    extract = Extractor(protocol, weights_path, batch_size)
    for sid, path in tqdm(files.items(), desc=f"mesh renders ({Path(where).name})", disable=not progress):
        scored = _score_mesh(path, by_id[sid], protocol, normalisation, tolerance, max_faces, extract, render_dir)
        if isinstance(scored, str):
            skipped[str(path)] = scored
            continue
        feats.append(scored[0])
        diagnostics[sid], used[sid] = scored[1], scored[2]
    missing = list(missing)
    if len(used) < 2:
        raise EvalInputError(
            f"{where}: {len(used)} usable mesh(es), FID / KID need at least 2; skipped: "
            + ("; ".join(f"{k}: {v}" for k, v in skipped.items()) or "none")
            + (f"; test shapes without a mesh: {', '.join(missing)}" if missing else "")
        )
    ids = list(used)
    v = protocol.views
    fake = FeatureSet(
        np.concatenate(feats),
        np.repeat(np.asarray(ids, dtype=str), v),
        np.tile(np.arange(v), len(ids)),
        np.zeros(len(ids) * v, np.int64),
    )
    real = real_features(
        [by_id[i] for i in ids],
        protocol,
        cache_dir=cache_dir,
        progress=progress,
        weights_path=weights_path,
        batch_size=batch_size,
    )
    res = compute_metrics(
        real, fake, protocol, weights_sha1=extract.sha1, bootstrap=bootstrap, bootstrap_seed=bootstrap_seed
    )
    if missing:
        res.warnings.append(
            f"{len(missing)} test shapes have no mesh and are not scored: {', '.join(missing[:20])}"
            + (" ..." if len(missing) > 20 else "")
        )
    if skipped:
        res.warnings.append(f"{len(skipped)} mesh files skipped (see 'skipped')")
    return MeshScore(res, used, skipped, missing, total=len(shapes), diagnostics=diagnostics)


def _score_mesh(
    path: Path,
    shape: PreparedShape,
    protocol,
    normalisation: str,
    tolerance: float,
    max_faces: int,
    extract,
    render_dir,
) -> tuple[np.ndarray, dict, dict] | str:
    """One mesh file matched to test shape `shape`: (its views' Inception features (V, 2048)
    float32, its per-mesh diagnostics, its `used` record: file, Chamfer, Hausdorff, seam jump),
    or why it is skipped (unreadable, or its geometry differs beyond `tolerance`). With
    `render_dir`, its views are also written as `<render_dir>/<id>/s0_view<v>.png`."""
    sid = shape.shape_id
    try:
        mesh = load_mesh(path, max_faces=max_faces)
    except (ValueError, OSError) as e:
        return f"unreadable: {e}"
    verts = mesh_vertices(mesh, normalisation)
    chamfer, hausdorff = geometry_difference(verts, mesh.faces, shape)
    if not chamfer <= tolerance:
        return (
            f"geometry differs from test shape {sid}: Chamfer {chamfer:.4f}, Hausdorff "
            f"{hausdorff:.4f} (relative to its longest side; tolerance {tolerance:g})"
        )
    images = quantize(render_mesh(mesh, verts, protocol.cameras(sid, "fake", 0), protocol))
    features = np.asarray(extract(images), np.float32)
    if render_dir is not None:
        for v, img in enumerate(images):
            save_png(Path(render_dir) / sid / f"s0_view{v}.png", img.permute(1, 2, 0).numpy())
    seam = mesh_seam_jump(mesh)  # a diagnostic (docs/diagnostics.md); None: no seams
    record = {
        "file": str(path),
        "chamfer": round(float(chamfer), 6),
        "hausdorff": round(float(hausdorff), 6),
        "seam_jump": seam,
    }
    return features, mesh_diagnostics_of(mesh, verts, shape, seam), record
