"""The prepared-shape contract: what `pointuv prepare` writes and every method reads.

On disk, one folder per shape id under a dataset root::

    ROOT/
      manifest.json          per shape: source, source_hash, config_hash, status, reason, split,
                             frame {"normalisation": "unit-cube" | "none", bbox (none only), ...}
      splits.json            {"train": [ids], "test": [ids]}
      style.json             {"labels": {id: int}, "k": int, ...}   (style labels, all splits)
      style_model.npz        PCA + k-means parameters used to label new shapes
      config.yaml            the resolved config of the preparation run
      <shape_id>/
        maps.npz             coord (R,R,3) f32, normal (R,R,3) f32, mask (R,R) bool,
                             texture (R,R,3) f32 in [0, 1] (GT, dilated outside the mask)
        points.npz           xyz (K,3) f32, normal (K,3) f32, color (K,3) f32 in [0, 1],
                             texel (K,2) int64 (row, col) of the texel each point came from
        atlas.npz            vertices (V,3) f32 normalised, faces (F,3) int64, uv (V,2) f32
        model.obj/.mtl, texture.png   the normalised mesh in the new atlas, for viewers
        meta.json            shape_id, category, source, num_faces, resolution, ...
        optional, `--source authors` only (`pointuv.data.authors`):
        texture_hom.png      (R,R,3) uint8, their GT texture dilated outside the charts
                             (`uv_texture_hom_512.png`; the real texture of their evaluation)
        clip_text.npy        (M,768) or (768,) float32 OpenAI CLIP ViT-L/14 text embeddings
        clip_image.npy       the same for images (read by pointuv-text / pointuv-image,
                             pointuv.methods.conditional)
        shape_release.npz    coord, normal (R,R,3) f32 as their release has them, off the charts
                             too (NaN normals 0): the shape map their networks see
        coarse_release.png   (R,R,3) uint8, their released coarse map (`save_fpsuv_4096`), when
                             the release has one: their fine stage's training condition

Frames: `--source meshes` / `shapenet` normalise every mesh into [-0.5, 0.5]^3 (bounding box
centred, longest side 1; manifest frame normalisation "unit-cube"); `--source authors` keeps
the release's own frame (normalisation "none", bounding box recorded), because that frame is
the one their published numbers were rendered in. `coord`, `points` and `vertices` share the
shape's frame. `PreparedDataset.normalisation` says which a dataset used.

Texture-space convention (used everywhere): an R x R image array is indexed [row, col] with
row 0 at the top of the PNG; texel (row i, col j) has its centre at u = (j + 0.5) / R,
v = 1 - (i + 0.5) / R (OBJ convention, v up). Shape ids may contain "/" (a path relative to
the source root); they are used verbatim as sub-folders, so every id read from a file
(manifest.json, splits.json, style.json, a sample folder's samples.json) is checked against
`SHAPE_ID` by `check_shape_id`: segments joined by "/", none empty, "." or "..", no backslash
or control character, and no leading "/", so a path built from an id stays inside its root.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pointuv.errors import PointUVError, SettingError, path_problem
from pointuv.io import load_npz_or_none, load_rgb, read_json

MAPS_FILE = "maps.npz"
POINTS_FILE = "points.npz"
ATLAS_FILE = "atlas.npz"
META_FILE = "meta.json"
MANIFEST_FILE = "manifest.json"
SPLITS_FILE = "splits.json"
STYLE_FILE = "style.json"
STYLE_MODEL_FILE = "style_model.npz"
TEXTURE_HOM_FILE = "texture_hom.png"
SHAPE_RELEASE_FILE = "shape_release.npz"
SHAPE_MAP_SOURCES = ("masked", "release")
COARSE_RELEASE_FILE = "coarse_release.png"
CLIP_DIM = 768
CLIP_FILES = {"text": "clip_text.npy", "image": "clip_image.npy"}
NORMALISATION_UNIT_CUBE = "unit-cube"  # centred bounding box, longest side 1 (pointuv.data.mesh)
NORMALISATION_NONE = "none"  # the source file's own frame (the authors' release)


class DatasetError(PointUVError, ValueError):
    """A prepared dataset or shape that is missing or malformed."""


# one id segment: not "." or "..", no "/", backslash (a Windows separator) or control character
_SEGMENT = r"(?!\.\.?(?:/|$))[^/\\\x00-\x1f\x7f]+"
SHAPE_ID = re.compile(rf"{_SEGMENT}(?:/{_SEGMENT})*")


class ShapeIdError(DatasetError):
    """A shape id that would name a path outside its root (or no path at all)."""


def check_shape_id(shape_id: object, where: str | Path) -> str:
    """`shape_id` if it is a valid id (`SHAPE_ID`), else a `ShapeIdError` naming `where` (the
    file it was read from) and the id: `ROOT / shape_id` then stays inside ROOT."""
    if not isinstance(shape_id, str) or SHAPE_ID.fullmatch(shape_id) is None:
        raise ShapeIdError(
            f"{where}: invalid shape id {shape_id!r}: an id is a relative path of non-empty segments "
            "joined by '/', none of them '.' or '..' (no backslash or control character)"
        )
    return shape_id


def shape_path(root: str | Path, shape_id: str, where: str | Path) -> Path:
    """ROOT/<shape_id>, the id checked (`check_shape_id`)."""
    return Path(root) / check_shape_id(shape_id, where)


@dataclass(frozen=True)
class PreparedShape:
    """One prepared shape, all arrays as numpy.

    Attributes:
        shape_id: the id (mesh path relative to the source root, no extension).
        coord: (R, R, 3) float32, surface position per texel in the shape's frame ([-0.5, 0.5]
            when normalised, see the module docstring); 0 outside mask.
        normal: (R, R, 3) float32, unit surface normal per texel; 0 outside mask.
        mask: (R, R) bool, texel covered by a chart.
        texture: (R, R, 3) float32 in [0, 1], ground-truth texture (dilated outside mask; the
            release's training target unchanged for `--source authors`).
        points: (K, 3) float32, farthest-point samples on the surface.
        point_normals: (K, 3) float32 unit normals at the points.
        point_colors: (K, 3) float32 in [0, 1], GT colour at the points.
        point_texels: (K, 2) int64 (row, col) texel each point was taken from.
        vertices: (V, 3) float32, mesh vertices in atlas order, in the shape's frame.
        faces: (F, 3) int64 triangle indices into `vertices`.
        uv: (V, 2) float32 atlas coordinates in [0, 1] (v up).
        category: category name ("chair", ...), "" if unknown.
        style_label: k-means style cluster, or None if labels were not computed.
        root: the shape's folder.
    """

    shape_id: str
    coord: np.ndarray
    normal: np.ndarray
    mask: np.ndarray
    texture: np.ndarray
    points: np.ndarray
    point_normals: np.ndarray
    point_colors: np.ndarray
    point_texels: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    category: str = ""
    style_label: int | None = None
    root: Path | None = None
    meta: dict = field(default_factory=dict)

    @property
    def resolution(self) -> int:
        return int(self.mask.shape[0])

    def shape_map(self, source: str = "masked") -> torch.Tensor:
        """x_shape = [normal, mask, coord]: (7, R, R) float32 tensor (paper eq. 1).

        source: "masked" (normal and coord 0 off the charts, the prepared maps) | "release"
        (normal and coord as the source release has them off the charts too, the maps the
        authors' networks see: `shape_release.npz`, written by `--source authors`; a shape
        without one has no other values than its prepared maps, which are used).
        """
        if source not in SHAPE_MAP_SOURCES:
            raise SettingError(f"shape_map source {source!r}: expected one of {', '.join(SHAPE_MAP_SOURCES)}")
        normal, coord = self.normal, self.coord
        if source == "release" and self.root is not None and (self.root / SHAPE_RELEASE_FILE).is_file():
            raw = _read_npz(self.root, SHAPE_RELEASE_FILE, ("coord", "normal"))
            normal, coord = raw["normal"].astype(np.float32), raw["coord"].astype(np.float32)
        m = self.mask[..., None].astype(np.float32)
        x = np.concatenate([normal, m, coord], axis=-1)
        return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1))).float()

    def texture_tensor(self) -> torch.Tensor:
        """GT texture as (3, R, R) float32 in [0, 1]."""
        return torch.from_numpy(np.ascontiguousarray(self.texture.transpose(2, 0, 1))).float()

    def mask_tensor(self) -> torch.Tensor:
        """(1, R, R) float32 in {0, 1}."""
        return torch.from_numpy(self.mask[None].astype(np.float32))


def load_shape(shape_dir: str | Path, shape_id: str | None = None, style_label: int | None = None) -> PreparedShape:
    """Read one prepared shape folder.

    Raises:
        DatasetError: naming the folder and the missing or malformed file.
    """
    d = Path(shape_dir)
    maps = _read_npz(d, MAPS_FILE, ("coord", "normal", "mask", "texture"))
    pts = _read_npz(d, POINTS_FILE, ("xyz", "normal", "color", "texel"))
    atlas = _read_npz(d, ATLAS_FILE, ("vertices", "faces", "uv"))
    try:
        meta = read_json(d / META_FILE) if (d / META_FILE).exists() else {}
    except (OSError, ValueError) as e:
        raise DatasetError(
            f"{d / META_FILE}: prepared shape is unreadable ({e}); re-prepare the dataset (`pointuv prepare`)"
        ) from None
    return PreparedShape(
        shape_id=shape_id if shape_id is not None else meta.get("shape_id", d.name),
        coord=maps["coord"].astype(np.float32),
        normal=maps["normal"].astype(np.float32),
        mask=maps["mask"].astype(bool),
        texture=maps["texture"].astype(np.float32),
        points=pts["xyz"].astype(np.float32),
        point_normals=pts["normal"].astype(np.float32),
        point_colors=pts["color"].astype(np.float32),
        point_texels=pts["texel"].astype(np.int64),
        vertices=atlas["vertices"].astype(np.float32),
        faces=atlas["faces"].astype(np.int64),
        uv=atlas["uv"].astype(np.float32),
        category=meta.get("category", ""),
        style_label=style_label,
        root=d,
        meta=meta,
    )


def _read_npz(d: Path, name: str, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The arrays of one of a prepared shape's `.npz` files. It is source data, not a cache:
    a missing, truncated or corrupt file is an error naming it (never a `BadZipFile`)."""
    p = d / name
    problem = path_problem(p)
    if problem is not None:
        raise DatasetError(
            f"{d}: prepared shape is incomplete, {name}: {problem}; re-prepare the dataset (`pointuv prepare`)"
        )
    arrays = load_npz_or_none(p, keys)
    if arrays is None:
        raise DatasetError(
            f"{p}: truncated, corrupt or lacking one of {', '.join(keys)}; re-prepare the dataset (`pointuv prepare`)"
        )
    return arrays


def load_coarse_release(shape_dir: str | Path) -> np.ndarray | None:
    """The authors' released coarse map of a shape (`coarse_release.png`), or None without one.

    Returns:
        (R, R, 3) float32 in [0, 1] (their 8-bit levels / 255), or None.
    """
    p = Path(shape_dir) / COARSE_RELEASE_FILE
    return load_rgb(p)[0].astype(np.float32) / 255.0 if p.is_file() else None


def load_texture_hom(shape_dir: str | Path) -> np.ndarray:
    """The dilated GT texture of a shape prepared from the authors' release.

    Returns:
        (R, R, 3) float32 in [0, 1].

    Raises:
        DatasetError: naming the folder when the shape has none (only `--source authors` writes it).
    """
    p = Path(shape_dir) / TEXTURE_HOM_FILE
    if not p.is_file():
        raise DatasetError(
            f"{p}: missing; only shapes prepared with `pointuv prepare --source authors` have the dilated GT texture"
        )
    return load_rgb(p)[0].astype(np.float32) / 255.0


def load_clip(shape_dir: str | Path, kind: str) -> np.ndarray:
    """CLIP embeddings of a prepared shape (`kind` "text" or "image").

    Returns:
        (M, 768) float32, one row per caption / render.

    Raises:
        DatasetError: naming the file when it is missing, unreadable or not (M, 768) float32.
    """
    if kind not in CLIP_FILES:
        raise DatasetError(f"CLIP embedding kind must be one of {', '.join(CLIP_FILES)}, got {kind!r}")
    p = Path(shape_dir) / CLIP_FILES[kind]
    if not p.is_file():
        raise DatasetError(
            f"{p}: missing; CLIP {kind} embeddings come from the authors' release (chair and table only)"
        )
    try:
        a = np.load(p, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise DatasetError(f"{p}: unreadable CLIP embeddings ({e})") from None
    if a.ndim != 2 or a.shape[1] != CLIP_DIM or a.shape[0] < 1 or a.dtype != np.float32:
        raise DatasetError(f"{p}: CLIP {kind} embeddings are {a.dtype} {a.shape}, expected float32 (M, {CLIP_DIM})")
    return a


class PreparedDataset:
    """A prepared dataset root: ids by split, style labels, lazy shape loading.

    Ids are returned sorted, so nothing depends on the order files are listed.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not (self.root / MANIFEST_FILE).is_file():
            raise DatasetError(f"{self.root}: not a prepared dataset (no {MANIFEST_FILE}); run `pointuv prepare` first")
        self.manifest: dict[str, dict] = _read_json(self.root / MANIFEST_FILE, dict)
        splits_path = self.root / SPLITS_FILE
        self.splits: dict[str, list[str]] = _read_json(splits_path, dict) if splits_path.exists() else {}
        style_path = self.root / STYLE_FILE
        self.style: dict = _read_json(style_path, dict) if style_path.exists() else {}
        for sid, entry in self.manifest.items():
            check_shape_id(sid, self.root / MANIFEST_FILE)
            if not isinstance(entry, dict):
                raise DatasetError(f"{self.root / MANIFEST_FILE}: entry of {sid!r} is not an object")
        for split, ids in self.splits.items():
            if not isinstance(ids, list):
                raise DatasetError(f"{splits_path}: split {split!r} is not a list of ids")
            for sid in ids:
                check_shape_id(sid, splits_path)
        for sid in self.style.get("labels") or {}:
            check_shape_id(sid, style_path)
        self._cache: dict[str, PreparedShape] = {}

    def shape_dir(self, shape_id: str) -> Path:
        """ROOT/<shape_id>: the prepared folder of a shape (the id checked, `check_shape_id`)."""
        return shape_path(self.root, shape_id, self.root / MANIFEST_FILE)

    @cached_property
    def prepared_ids(self) -> list[str]:
        return sorted(k for k, v in self.manifest.items() if v.get("status") == "prepared")

    def ids(self, split: str | None = None) -> list[str]:
        """Sorted ids of prepared shapes, optionally of one split ("train" / "test")."""
        if split is None:
            return list(self.prepared_ids)
        if split not in self.splits:
            raise DatasetError(f"{self.root}: no split {split!r} (have {sorted(self.splits)})")
        ok = set(self.prepared_ids)
        return sorted(i for i in self.splits[split] if i in ok)

    @property
    def normalisation(self) -> str:
        """The frame of the prepared shapes: "unit-cube", "none" (source frame), or both joined by ","."""
        kinds = {
            (v.get("frame") or {}).get("normalisation", NORMALISATION_UNIT_CUBE)
            for k, v in self.manifest.items()
            if v.get("status") == "prepared"
        }
        return ",".join(sorted(kinds))

    @property
    def num_styles(self) -> int:
        return int(self.style.get("k", 0))

    def style_label(self, shape_id: str) -> int | None:
        v = self.style.get("labels", {}).get(shape_id)
        return None if v is None else int(v)

    def __contains__(self, shape_id: str) -> bool:
        return shape_id in set(self.prepared_ids)

    def __getitem__(self, shape_id: str) -> PreparedShape:
        if shape_id not in self._cache:
            if shape_id not in self:
                raise DatasetError(f"{self.root}: no prepared shape {shape_id!r}")
            self._cache[shape_id] = load_shape(self.shape_dir(shape_id), shape_id, self.style_label(shape_id))
        return self._cache[shape_id]

    def shapes(self, split: str | None = None) -> list[PreparedShape]:
        return [self[i] for i in self.ids(split)]


def _read_json(path: Path, kind: type) -> Any:
    """A dataset index file as `kind`, or a `DatasetError` naming it."""
    try:
        doc = read_json(path)
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: unreadable ({e}); re-prepare the dataset (`pointuv prepare`)") from None
    if not isinstance(doc, kind):
        raise DatasetError(f"{path}: expected a JSON {kind.__name__}, got {type(doc).__name__}")
    return doc
