"""Source-mesh loading and validation: any OBJ / GLB / glTF / PLY file -> one clean `SourceMesh`.

A file is read as a scene (trimesh), every triangle geometry is moved to its instance position
and merged into one indexed mesh whose coincident vertices are welded (so xatlas and the
normals see one connected surface across material boundaries). Appearance stays attached to
the faces, not the vertices: every face keeps its material, and per-corner source UVs and
vertex colours, so the GT transfer can look up exactly what the file says at any point of any
face. The mesh is then normalised into [-0.5, 0.5]^3 (bounding box centred, longest side 1).

Appearance precedence per face (what `pointuv.data.transfer` samples):
  1. the material's texture image through the face's source UVs (OBJ `map_Kd` alone, as
     Blender's importer uses it; glTF `baseColorTexture` times `baseColorFactor`, as the spec says);
  2. else the face's vertex colours;
  3. else the material's diffuse / base colour (OBJ `Kd`, glTF `baseColorFactor`), or
     `DEFAULT_COLOR` (Blender's default material grey) when the file defines none.
Texture alpha is composited onto white (as `pointuv.io.load_rgb` does); vertex-colour alpha
is ignored.

Missing or unreadable texture images (a material names a file that does not exist, is not an
image, is truncated, or claims more than `pointuv.io.MAX_IMAGE_PIXELS` pixels) follow
`data.on_missing_texture`: "fallback" (default) uses the material colour and records a
warning that ends up in the manifest, meta.json and the prepare summary; "fail" refuses the
mesh. The same holds for a texture the mesh's UVs cannot apply (`usable_uv`): faces without
texture coordinates (an OBJ with `map_Kd` but no `vt`), with NaN / infinite ones, or with
ones too large for float32 to address a texel. Companion files (MTL libraries, textures, glTF
buffers) are only read from inside the
mesh's texture root (`texture_root`: the mesh's folder, or the shape folder of ShapeNet's
`<id>/models/model_normalized.obj` layout, whose textures sit in `<id>/images/`); a reference
outside it (`map_Kd ../../etc/passwd`) is refused and never opened.

Rejected files raise `MeshError` (a ValueError) naming the file and the problem; files with
an extension we do not read raise `UnsupportedMeshError` and are reported as skipped.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from pointuv.data.companions import RootedResolver, companions, declared_textures, source_files, texture_root
from pointuv.errors import PointUVError, SettingError, exception_summary, path_problem
from pointuv.io import MAX_IMAGE_PIXELS, image_to_rgb

__all__ = [
    "MESH_EXTENSIONS",
    "MeshError",
    "UnsupportedMeshError",
    "Material",
    "SourceMesh",
    "load_mesh",
    "source_files",
    "texture_root",
    "pil_to_rgb",
    "face_normals",
    "corner_normals",
]

MESH_EXTENSIONS = (".obj", ".glb", ".gltf", ".ply")
DEFAULT_COLOR = (0.8, 0.8, 0.8)
DEGENERATE_AREA = 1e-12  # triangle area (normalised units, longest side 1) below which a face is dropped
WELD_DIGITS = 9  # vertices equal to 1e-9 of the longest side are welded


class MeshError(PointUVError, ValueError):
    """A mesh file that cannot be used (message names the file and the problem)."""


class UnsupportedMeshError(MeshError):
    """A file whose extension is not one we read (reported as skipped, not failed)."""


@dataclass
class Material:
    """Appearance of a group of faces.

    Attributes:
        name: material name from the file ("" if none).
        color: (3,) float32 in [0, 1], diffuse / base colour used when there is no image.
        image: (H, W, 3) float32 in [0, 1] texture, row 0 = top (v = 1), or None.
        image_factor: (3,) float32 multiplier applied to image samples (glTF baseColorFactor; 1 for OBJ).
        image_problem: why a declared texture image could not be decoded ("" if none).
    """

    name: str
    color: np.ndarray
    image: np.ndarray | None = None
    image_factor: np.ndarray = field(default_factory=lambda: np.ones(3, np.float32))
    image_problem: str = ""  # why a texture the file declares could not be decoded ("" = none)


@dataclass
class SourceMesh:
    """A validated, welded, normalised source mesh with per-face appearance.

    Attributes:
        path: the file it came from.
        vertices: (V, 3) float64 in [-0.5, 0.5]^3, longest bounding-box side 1, centred.
        faces: (F, 3) int64 indices into `vertices`; no degenerate faces.
        face_material: (F,) int64 index into `materials`.
        corner_uv: (F, 3, 2) float32 source UVs per face corner (v up), NaN where the face has none.
        corner_color: (F, 3, 3) float32 vertex colours in [0, 1] per corner, NaN where none.
        materials: the materials `face_material` indexes.
        center: (3,) float64 bounding-box centre of the raw mesh (normalised = (raw - center) * scale).
        scale: float, 1 / longest side of the raw bounding box.
        num_input_faces: faces in the file before cleaning.
        num_degenerate: faces dropped as degenerate.
        warnings: human-readable notes about what was repaired or assumed.
    """

    path: Path
    vertices: np.ndarray
    faces: np.ndarray
    face_material: np.ndarray
    corner_uv: np.ndarray
    corner_color: np.ndarray
    materials: list[Material]
    center: np.ndarray
    scale: float
    num_input_faces: int
    num_degenerate: int = 0
    warnings: list[str] = field(default_factory=list)

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])


# --------------------------------------------------------------------------- appearance


def pil_to_rgb(image) -> np.ndarray:
    """PIL image -> (H, W, 3) float32 in [0, 1], alpha composited onto white, 16-bit scaled
    (`pointuv.io.image_to_rgb`, the project's one image conversion)."""
    return image_to_rgb(image)[0]


def _decoded(img, mname: str) -> tuple[np.ndarray | None, str]:
    """A texture trimesh handed over (lazily opened), decoded; (None, reason) if it cannot be."""
    if img is None:
        return None, ""
    try:
        w, h = img.size
        if w * h > MAX_IMAGE_PIXELS:
            return None, f"claims {w} x {h} pixels, more than {MAX_IMAGE_PIXELS} (a decompression bomb?)"
        return pil_to_rgb(img), ""
    except Exception as e:  # noqa: BLE001 - PIL raises OSError, SyntaxError, zlib.error ... on bad bytes
        return None, f"cannot be decoded ({exception_summary(e)})"


def _rgb01(color, default=DEFAULT_COLOR) -> np.ndarray:
    if color is None:
        return np.asarray(default, np.float32)
    c = np.asarray(color, np.float64).ravel()[:3]
    if c.size < 3:
        return np.asarray(default, np.float32)
    if c.max() > 1.0 or np.issubdtype(np.asarray(color).dtype, np.integer):
        c = c / 255.0
    return np.clip(c, 0.0, 1.0).astype(np.float32)


def _material_of(visual, name: str) -> Material:
    mat = getattr(visual, "material", None)
    if mat is None:
        return Material(name=name, color=np.asarray(DEFAULT_COLOR, np.float32))
    mname = getattr(mat, "name", None) or name
    if isinstance(mat, trimesh.visual.material.PBRMaterial):
        factor = _rgb01(mat.baseColorFactor, default=(1.0, 1.0, 1.0))
        image, problem = _decoded(mat.baseColorTexture, mname)
        return Material(mname, factor, image, factor, problem)
    image, problem = _decoded(getattr(mat, "image", None), mname)
    kd = (getattr(mat, "kwargs", None) or {}).get("kd")  # the MTL's float Kd; `diffuse` is 8-bit
    color = _rgb01(kd, default=(1.0, 1.0, 1.0)) if kd is not None else _rgb01(getattr(mat, "diffuse", None))
    return Material(mname, color, image, image_problem=problem)


def _geometry_appearance(geom: trimesh.Trimesh, name: str):
    """(material, corner_uv (F,3,2) or None, corner_color (F,3,3) or None) of one geometry."""
    visual = geom.visual
    faces = geom.faces
    if isinstance(visual, trimesh.visual.TextureVisuals):
        material = _material_of(visual, name)
        uv = None if visual.uv is None else np.asarray(visual.uv)
        corner_uv = None
        if _per_vertex(uv, len(geom.vertices), 2):  # a damaged file can carry 1-D or short UVs
            corner_uv = np.asarray(uv[:, :2], np.float32)[faces]
        vc = visual.vertex_attributes.get("color") if hasattr(visual, "vertex_attributes") else None
        corner_color = None
        if vc is not None and _per_vertex(np.asarray(vc), len(geom.vertices), 3):
            corner_color = _rgb01_rows(vc)[faces]
        return material, corner_uv, corner_color
    material = Material(name=name, color=np.asarray(DEFAULT_COLOR, np.float32))
    kind = getattr(visual, "kind", None)
    if kind == "vertex" and _per_vertex(np.asarray(visual.vertex_colors), len(geom.vertices), 3):
        return material, None, _rgb01_rows(visual.vertex_colors)[faces]
    if kind == "face" and _per_vertex(np.asarray(visual.face_colors), len(faces), 3):
        fc = _rgb01_rows(visual.face_colors)
        return material, None, np.repeat(fc[:, None, :], 3, axis=1)
    return material, None, None


# a float32 UV of magnitude >= 2^23 / (texture size) is spaced more than one texel apart: it no
# longer addresses the texture (and 1e30 would overflow the texel index)
UV_TEXEL_LIMIT = float(2**23)


def usable_uv(corner_uv: np.ndarray | None, image_hw: tuple[int, int], num_faces: int) -> tuple[np.ndarray | None, str]:
    """The faces' UVs with those that cannot address a texture of `image_hw` texels set to NaN
    (such faces take the material colour), and what was wrong ("" if nothing).

    Args:
        corner_uv: (F, 3, 2) float32 UVs per face corner, or None (the file has none).
        image_hw: (H, W) of the material's texture image.

    Returns:
        (corner_uv or None, problem): problem names how many of the F faces lost the texture
        and why (no texture coordinates, NaN / infinite ones, or ones too large to address a
        texel, `UV_TEXEL_LIMIT`).
    """
    if num_faces == 0:
        return corner_uv, ""
    if corner_uv is None:
        return None, f"any of its {num_faces} faces: the mesh has no texture coordinates (no vt / TEXCOORD_0)"
    finite = np.isfinite(corner_uv).all(axis=(1, 2))
    with np.errstate(invalid="ignore"):
        small = (np.abs(corner_uv) * float(max(image_hw)) < UV_TEXEL_LIMIT).all(axis=(1, 2))
    nonfinite, huge = int((~finite).sum()), int((finite & ~small).sum())
    if not nonfinite and not huge:
        return corner_uv, ""
    why = [f"{nonfinite} with NaN or infinite texture coordinates"] * bool(nonfinite) + [
        f"{huge} with texture coordinates too large to address a texel (|uv| x {max(image_hw)} >= 2^23)"
    ] * bool(huge)
    out = corner_uv.copy()
    out[~(finite & small)] = np.nan
    return out, f"{nonfinite + huge} of its {num_faces} faces ({'; '.join(why)})"


def _per_vertex(a: np.ndarray | None, n: int, columns: int) -> bool:
    """True if `a` is an (n, >= columns) numeric array (one row per vertex or face)."""
    return a is not None and a.ndim == 2 and len(a) == n and a.shape[1] >= columns and a.dtype.kind in "biuf"


def _rgb01_rows(colors) -> np.ndarray:
    c = np.asarray(colors)
    rgb = c[:, :3].astype(np.float32)
    if np.issubdtype(c.dtype, np.integer) or rgb.max(initial=0.0) > 1.0:
        rgb = rgb / 255.0
    return np.clip(rgb, 0.0, 1.0)


# --------------------------------------------------------------------------- loading


def _read_scene(path: Path, resolver: RootedResolver) -> trimesh.Scene:
    # trimesh logs (rather than raises) on missing textures and libraries; we report those ourselves
    log = logging.getLogger("trimesh")
    level = log.level
    log.setLevel(logging.CRITICAL)
    try:
        loaded = trimesh.load(str(path), force="scene", process=False, resolver=resolver)
    except Exception as e:  # trimesh raises anything from struct.error to KeyError on bad bytes
        raise MeshError(f"{path}: unreadable mesh file ({exception_summary(e)})") from None
    finally:
        log.setLevel(level)
    if not isinstance(loaded, trimesh.Scene):
        raise MeshError(f"{path}: unreadable mesh file (loader returned {type(loaded).__name__})")
    return loaded


def _geometries(scene: trimesh.Scene, path: Path) -> list[tuple[str, trimesh.Trimesh]]:
    """Every non-empty triangle geometry at its instance position; malformed ones (vertices that
    are not 3-D, faces that are not triangles or index past the vertices) are refused."""
    out = []
    graph = scene.graph
    for node in sorted(graph.nodes_geometry):
        transform, geom_name = graph[node]
        geom = scene.geometry.get(geom_name)
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        name = str(geom_name)
        v, f = np.asarray(geom.vertices), np.asarray(geom.faces)
        if v.ndim != 2 or v.shape[1] != 3:
            raise MeshError(f"{path}: geometry {name!r} has vertices of shape {v.shape}, not (V, 3)")
        if f.ndim != 2 or f.shape[1] != 3:
            raise MeshError(f"{path}: geometry {name!r} is not triangulated (faces {f.shape})")
        if f.min() < 0 or f.max() >= len(v):
            raise MeshError(f"{path}: geometry {name!r} has face indices outside its {len(v)} vertices")
        try:
            g = geom.copy()
            if not np.allclose(transform, np.eye(4)):
                g.apply_transform(transform)
        except Exception as e:  # noqa: BLE001 - trimesh fails on inconsistent attributes (colours, UVs) in many ways
            raise MeshError(f"{path}: geometry {name!r} is malformed ({exception_summary(e)})") from None
        out.append((name, g))
    return out


def load_mesh(
    path: str | Path, max_faces: int = 500_000, on_missing_texture: str = "fallback", root: str | Path | None = None
) -> SourceMesh:
    """Read, validate, weld and normalise one mesh file.

    Args:
        path: an .obj / .glb / .gltf / .ply file (OBJ: MTL and textures beside it, as referenced).
        max_faces: meshes with more triangles are refused (`data.max_faces`).
        on_missing_texture: "fallback" (material colour + warning) or "fail", for missing and
            unreadable texture images alike.
        root: companion files must lie inside it; None = `texture_root(path)`.

    Raises:
        UnsupportedMeshError: the extension is not one of `MESH_EXTENSIONS`.
        MeshError: empty / unreadable file, no faces, NaN or inf vertices, out-of-range face
            indices, too many faces, every face degenerate, a companion file outside the
            root, or a missing / unreadable texture with "fail".
    """
    path = Path(path)
    root = _check_mesh_file(path, on_missing_texture, root)
    warnings: list[str] = []
    textures = declared_textures(path, warnings)  # (missing, declared)
    resolver = RootedResolver(path, root)
    geoms = _geometries(_read_scene(path, resolver), path)
    num_input = int(sum(len(g.faces) for _, g in geoms))
    if num_input == 0:
        raise MeshError(f"{path}: no faces (not a triangle mesh, or nothing could be parsed)")
    if num_input > max_faces:
        raise MeshError(f"{path}: {num_input} faces exceeds data.max_faces={max_faces}")

    verts, faces, fmat, cuv, ccol, materials = [], [], [], [], [], []
    offset = 0
    for name, g in geoms:
        v = np.asarray(g.vertices, np.float64)
        f = np.asarray(g.faces, np.int64)
        material, uv, col = _checked_appearance(path, g, name, textures, resolver, on_missing_texture, warnings)
        materials.append(material)
        n = len(f)
        verts.append(v)
        faces.append(f + offset)
        fmat.append(np.full(n, len(materials) - 1, np.int64))
        cuv.append(uv if uv is not None else np.full((n, 3, 2), np.nan, np.float32))
        ccol.append(col if col is not None else np.full((n, 3, 3), np.nan, np.float32))
        offset += len(v)

    vertices, center, scale = _unit_box(np.concatenate(verts), path, num_input)
    vertices, faces_a = _weld(vertices, np.concatenate(faces))
    keep = _non_degenerate(vertices, faces_a)
    num_degenerate = int((~keep).sum())
    if not keep.any():
        raise MeshError(f"{path}: all {num_input} faces are degenerate (zero area)")
    if num_degenerate:
        warnings.append(f"dropped {num_degenerate} degenerate faces of {num_input}")
    faces_a = faces_a[keep]
    vertices, faces_a = _compact(vertices, faces_a)
    return SourceMesh(
        path=path,
        vertices=vertices,
        faces=faces_a,
        face_material=np.concatenate(fmat)[keep],
        corner_uv=np.concatenate(cuv)[keep],
        corner_color=np.concatenate(ccol)[keep],
        materials=materials,
        center=center,
        scale=scale,
        num_input_faces=num_input,
        num_degenerate=num_degenerate,
        warnings=warnings,
    )


def _check_mesh_file(path: Path, on_missing_texture: str, root: str | Path | None) -> Path:
    """Refuse, before trimesh opens it, a file of an unknown kind, unreadable or empty, or one
    whose companion files (MTL, textures) lie outside the texture root; the root."""
    if path.suffix.lower() not in MESH_EXTENSIONS:
        raise UnsupportedMeshError(
            f"{path}: unsupported extension {path.suffix!r} (reads {', '.join(MESH_EXTENSIONS)})"
        )
    if on_missing_texture not in ("fallback", "fail"):
        raise SettingError(f"on_missing_texture must be 'fallback' or 'fail', got {on_missing_texture!r}")
    problem = path_problem(path)
    if problem is not None:
        raise MeshError(f"{path}: {problem}")
    if path.stat().st_size == 0:
        raise MeshError(f"{path}: empty file")
    root = Path(root) if root is not None else texture_root(path)
    outside = companions(path, root)[1]
    if outside:
        raise MeshError(f"{path}: {outside[0]} lies outside the texture root {root}; refused, not opened")
    return root


def _checked_appearance(path: Path, g, name: str, textures: tuple, resolver, on_missing_texture: str, warnings):
    """(material, corner uv (F, 3, 2) or None, corner colours (F, 3, 3) or None) of one geometry;
    a texture that is missing, unreadable or cannot be applied fails with "fail" and otherwise
    falls back to the material's colour with a warning. `textures`: (missing, declared), the
    images the file names, from `declared_textures`."""
    missing, declared = textures
    material, uv, col = _geometry_appearance(g, name)
    if material.image is None and material.name in missing:
        ref = missing[material.name]
        if on_missing_texture == "fail":
            raise MeshError(f"{path}: texture image {ref} of material {material.name!r} is missing")
        warnings.append(f"texture image {ref} of material {material.name!r} is missing; used its colour")
    elif material.image is None and (material.image_problem or material.name in declared):
        ref = declared.get(material.name, "")
        why = material.image_problem or resolver.problems.get(ref) or "could not be read"
        what = (
            f"texture image {ref} of material {material.name!r}"
            if ref
            else f"the texture of material {material.name!r}"
        )
        if on_missing_texture == "fail":
            raise MeshError(f"{path}: {what} {why}")
        warnings.append(f"{what} {why}; used its colour")
    if material.image is not None:
        uv, problem = usable_uv(uv, material.image.shape[:2], len(g.faces))
        if problem:
            what = f"the texture of material {material.name!r} cannot be applied to {problem}"
            if on_missing_texture == "fail":
                raise MeshError(f"{path}: {what}")
            warnings.append(f"{what}; used its colour there")
    return material, uv, col


def _unit_box(vertices: np.ndarray, path: Path, num_input: int) -> tuple[np.ndarray, np.ndarray, float]:
    """(V, 3) float64 vertices -> (vertices centred on their bounding box and scaled to unit
    longest side, the box centre (3,), the scale); NaN / infinite vertices and a mesh of zero
    extent are refused."""
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise MeshError(f"{path}: {int(bad.sum())} of {len(vertices)} vertices are NaN or infinite")
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    extent = float((hi - lo).max())
    if not extent > 0.0:
        raise MeshError(f"{path}: all {num_input} faces are degenerate (the mesh has zero extent)")
    center = (lo + hi) / 2.0
    scale = 1.0 / extent
    return (vertices - center) * scale, center, scale


def _weld(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    key = np.round(vertices, WELD_DIGITS)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return vertices[first], inverse.reshape(-1)[faces]


def _non_degenerate(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    distinct = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return distinct & (area > DEGENERATE_AREA)


def _compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    used, inverse = np.unique(faces.ravel(), return_inverse=True)
    return vertices[used], inverse.reshape(faces.shape).astype(np.int64)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) float64 unit normals from the winding (right-hand rule)."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def corner_normals(vertices: np.ndarray, faces: np.ndarray, crease_angle: float) -> np.ndarray:
    """Smooth normals per face corner, not smoothed across creases.

    Each corner's normal is the area-weighted mean of the normals of the faces sharing its
    vertex whose normal is within `crease_angle` degrees of this face's normal, so flat
    regions and sharp edges (a cube's 90 deg edges) keep exact face normals.

    Returns:
        (F, 3, 3) float64 unit normals.
    """
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # 2 * area * normal
    fn = cross / np.maximum(np.linalg.norm(cross, axis=1, keepdims=True), 1e-300)
    nf = len(faces)
    corner_vertex = faces.ravel()  # (3F,)
    corner_face = np.repeat(np.arange(nf), 3)
    order = np.argsort(corner_vertex, kind="stable")
    sorted_v = corner_vertex[order]
    starts = np.searchsorted(sorted_v, np.arange(len(vertices)))
    valence = np.bincount(corner_vertex, minlength=len(vertices))
    # every (corner, incident face of its vertex) pair
    counts = valence[corner_vertex]
    pair_corner = np.repeat(np.arange(3 * nf), counts)
    local = np.arange(pair_corner.size) - np.repeat(np.cumsum(counts) - counts, counts)
    pair_face = corner_face[order[starts[corner_vertex[pair_corner]] + local]]
    cos = np.einsum("ij,ij->i", fn[corner_face[pair_corner]], fn[pair_face])
    ok = cos >= np.cos(np.radians(crease_angle)) - 1e-12
    acc = np.zeros((3 * nf, 3))
    for c in range(3):
        acc[:, c] = np.bincount(pair_corner[ok], weights=cross[pair_face[ok], c], minlength=3 * nf)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    acc = np.where(norm > 0, acc / np.maximum(norm, 1e-300), fn[corner_face])
    return acc.reshape(nf, 3, 3)
