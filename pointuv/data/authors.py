"""`pointuv prepare --source authors`: the authors' preprocessed ShapeNet release -> prepared shapes.

Their release already holds the atlas, the shape maps, the GT texture and the coarse points, so
nothing is unwrapped, rasterised or transferred here: every array is read, checked and
converted to our contract (`pointuv.data.shape`). What their release holds, per category
(`SYN` = the ShapeNet synset, e.g. 03001627 for chair; `ID` = the model id):

| where (under ROOT)                            | what it is                                   | what we make of it |
|-----------------------------------------------|----------------------------------------------|--------------------|
| `uv_model_512/SYN/ID/uv_texture_512.obj`      | the mesh with per-corner UVs (their atlas)   | `atlas.npz`, `model.obj` (vertices split where a corner's UV differs), in the file's own frame |
| `uv_model_512/SYN/ID/uv_texture_512.png`      | GT texture, RGB uint8, row 0 = v = 1         | `maps.npz` `texture` = value / 255, unchanged |
| `uv_model_512/SYN/ID/uv_texture_hom_512.png`  | the GT texture dilated outside the charts    | `texture_hom.png`, byte-identical pixels (their evaluation's real texture) |
| `uv_model_512/SYN/ID/uv_mask_512.png`         | chart mask, uint8 0 / 255                    | `maps.npz` `mask` = value >= 128 |
| `uv_model_512/SYN/ID/uv_position_512.npz`     | `points`, `normals`: (R*R, 3), rows stored bottom-up | `coord`, `normal`: reshaped to (R, R, 3), rows flipped to the PNG's top-down order, NaN normals -> 0 (a warning when masked texels have them), 0 outside the mask; the same maps with their off-chart values kept as `shape_release.npz` (what their networks see) |
| `coarse_model/SYN/save_4096/ID.npz`           | `points`, `normal`, `color` (K, 3), colour in [0, 1] | `points.npz`; each point's `texel` is the valid texel whose coordinate is nearest to it in 3D; a NaN normal -> 0 (their loader's rule, a warning) |
| `coarse_model/SYN/save_fpsuv_4096/ID.png`     | optional: RGB uint8 coarse map, the fine stage's training condition | `coarse_release.png`, byte-identical pixels |
| `coarse_model/SYN/pca_json/ID.json`           | `{"label": int, "weight": float}`, training shapes only | `style.json` labels (training shapes; test shapes have none); a float label is cast as their `astype(int)` does (a warning) |
| `final_split_files/SYN/{train,test}.lst`      | one model id per line                        | `splits.json` `train` / `test` and each manifest entry's `split` |
| `final_split_files/SYN/{train,test}_text.lst` | optional, the ids with text captions         | extra `splits.json` lists of the same names |
| `clip_{text,image}_data/SYN/ID.pt`            | optional (chair, table): a (M, 1, 768), (M, 768) or (768,) float tensor | `clip_text.npy` / `clip_image.npy`, float32 (M, 768) |

The `_512` and `_4096` in those names are fixed parts of the release's file names, not
settings: the resolution R is read from the texture PNG (every other map must match it) and K
from the point file, so a smaller synthetic release in the same layout prepares the same way.

Frame: meshes are NOT renormalised. Their evaluation renders these raw coordinates, so the
source frame is what frames every published number; each manifest entry records
`frame = {"normalisation": "none", "bbox": [[min xyz], [max xyz]], ...}` (`--source meshes` and
`shapenet` record "unit-cube"). The `data.*` settings that shape the xatlas path (resolution,
gutter, gt_method, ...) do not apply; the hash a shape is keyed on covers only what this reader
uses (`config_hash`).

Bad input: a missing, unreadable or wrongly sized file fails its shape with a reason naming the
file; a split file that does not parse stops the run naming the file and line. What their
loader accepts is accepted, each deviation from a clean file as a warning of its shape (counted
in the prepare summary): a (768,) CLIP tensor, a NaN coarse-point normal, a NaN normal of a masked texel, a float
style label.
The CLIP files are optional inputs of the conditional methods only: one that cannot be read is
a warning and the shape prepares without it, as does a shape listed in `*_text.lst` without its
text embeddings; `pointuv-text` / `pointuv-image` name such a shape when they need it. The batch
machinery (manifest, resume, worker pool, atomic staging) is `pointuv.data.prepare`'s.
(Over 500 lines: every reader of the release is here, beside the table of what it reads, so
their loader's rules live in one place.)
"""  # noqa: E501 (the table rows above cannot be wrapped)

from __future__ import annotations

import time
import traceback
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from pointuv.config import DataConfig
from pointuv.config import config_hash as _hash
from pointuv.data.companions import source_hash
from pointuv.data.shape import (
    CLIP_DIM,
    CLIP_FILES,
    COARSE_RELEASE_FILE,
    META_FILE,
    NORMALISATION_NONE,
    SHAPE_RELEASE_FILE,
    STYLE_FILE,
    TEXTURE_HOM_FILE,
)
from pointuv.data.shape_folder import swap_in, write_shape_dir
from pointuv.data.sources import SHAPENET_SYNSETS as SYNSETS
from pointuv.data.sources import PrepareError, SourceItem
from pointuv.errors import PointUVError
from pointuv.io import atomic_path, atomic_save_npz, atomic_write_json, load_rgb, read_json, save_png

READER_VERSION = 2  # 2: shape_release.npz, coarse_release.png, their loader's tolerance
MASK_THRESHOLD = 128  # their masks are 0 / 255; anything resampled is cut at half
MODEL_DIR, COARSE_DIR, SPLIT_DIR = "uv_model_512", "coarse_model", "final_split_files"
OBJ, TEXTURE, TEXTURE_HOM, MASK, POSITION = (
    "uv_texture_512.obj",
    "uv_texture_512.png",
    "uv_texture_hom_512.png",
    "uv_mask_512.png",
    "uv_position_512.npz",
)
POINTS_DIR, STYLE_DIR, COARSE_PNG_DIR = "save_4096", "pca_json", "save_fpsuv_4096"
SPLITS, EXTRA_SPLITS = ("train", "test"), ("train_text", "test_text")
CLIP_DIRS = {"text": "clip_text_data", "image": "clip_image_data"}


class AuthorsError(PointUVError, ValueError):
    """A file of the authors' release that is missing, unreadable or malformed (message names it)."""


# --------------------------------------------------------------------------- discovery


@dataclass(frozen=True)
class ReleaseFiles:
    """Where one shape's files are in the release (existing or not)."""

    obj: Path
    texture: Path
    texture_hom: Path
    mask: Path
    position: Path
    points: Path
    style: Path | None  # training shapes only
    clip: dict = field(default_factory=dict)  # kind -> Path
    coarse_png: Path | None = None  # their released coarse map (optional)

    def all(self) -> tuple[Path, ...]:
        rest = [self.style] if self.style is not None else []
        rest += [self.coarse_png] if self.coarse_png is not None else []
        return (
            self.obj,
            self.texture,
            self.texture_hom,
            self.mask,
            self.position,
            self.points,
            *rest,
            *(self.clip[k] for k in sorted(self.clip)),
        )


@dataclass(frozen=True)
class ReleaseItem(SourceItem):
    """A `SourceItem` of the release: `path` is its OBJ, `files` every file it is read from."""

    split: str = ""
    release: ReleaseFiles | None = None
    listed_in: tuple = ()  # the `*_text.lst` lists that name the shape


def release_files(root: Path, synset: str, model_id: str, split: str) -> ReleaseFiles:
    d = root / MODEL_DIR / synset / model_id
    c = root / COARSE_DIR / synset
    return ReleaseFiles(
        obj=d / OBJ,
        texture=d / TEXTURE,
        texture_hom=d / TEXTURE_HOM,
        mask=d / MASK,
        position=d / POSITION,
        points=c / POINTS_DIR / f"{model_id}.npz",
        style=c / STYLE_DIR / f"{model_id}.json" if split == "train" else None,
        clip={k: root / sub / synset / f"{model_id}.pt" for k, sub in CLIP_DIRS.items()},
        coarse_png=c / COARSE_PNG_DIR / f"{model_id}.png",
    )


@dataclass
class Release:
    """A category of the release as `pointuv.data.prepare.prepare` consumes it.

    Attributes:
        items: one `SourceItem` per listed shape (path = its OBJ, files = every file read).
        skipped: model folder -> reason (not listed in any split file, duplicate id).
        splits: id -> "train" | "test".
        extra_splits: "train_text" / "test_text" -> ids (only the lists that exist).
        notes: dataset-level remarks for the summary.
    """

    items: list = field(default_factory=list)
    skipped: dict = field(default_factory=dict)
    splits: dict = field(default_factory=dict)
    extra_splits: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)


def read_lst(path: Path) -> list[str]:
    """Ids of one `.lst` split file (one id per line, blank lines ignored).

    Raises:
        AuthorsError: naming the file, and the line, that is missing or not one id.
    """
    if not path.is_file():
        raise AuthorsError(f"{path}: split file not found")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise AuthorsError(f"{path}: split file unreadable ({e})") from None
    ids = []
    for n, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s:
            continue
        if len(s.split()) != 1 or "/" in s or "\\" in s or s.startswith("."):
            raise AuthorsError(f"{path}:{n}: expected one model id per line, got {line!r}")
        ids.append(s)
    return ids


def discover(root: str | Path, category: str | None) -> Release:
    """The shapes of one category ("all": every paper category present) and their splits.

    Raises:
        AuthorsError: unknown category, no synset folder, or a bad split file.
    """
    root = Path(root)
    if category in (None, "", "all"):
        cats = {c: s for c, s in SYNSETS.items() if (root / MODEL_DIR / s).is_dir()}
        if not cats:
            raise AuthorsError(
                f"{root / MODEL_DIR}: no synset folder of {', '.join(SYNSETS)} ({', '.join(SYNSETS.values())})"
            )
    elif category in SYNSETS:
        cats = {category: SYNSETS[category]}
    else:
        raise AuthorsError(f"--category {category!r}: the authors' release has {', '.join(SYNSETS)} or all")
    rel = Release()
    for cat, synset in cats.items():
        models = root / MODEL_DIR / synset
        if not models.is_dir():
            raise AuthorsError(f"{models}: no model folder for {cat} ({synset}) in the authors' release")
        listed: dict[str, str] = {}
        for split in SPLITS:
            lst = root / SPLIT_DIR / synset / f"{split}.lst"
            for sid in read_lst(lst):
                if listed.get(sid, split) != split:
                    raise AuthorsError(f"{lst}: id {sid!r} is also in {listed[sid]}.lst")
                listed[sid] = split
        for split in EXTRA_SPLITS:
            lst = root / SPLIT_DIR / synset / f"{split}.lst"
            if lst.is_file():
                ids = read_lst(lst)
                base = split.split("_")[0]
                off = sorted(i for i in ids if listed.get(i) != base)
                if off:
                    rel.notes.append(f"{lst}: {len(off)} ids are not in {base}.lst (e.g. {off[0]})")
                rel.extra_splits.setdefault(split, []).extend(ids)
        for d in sorted(p for p in models.iterdir() if p.is_dir() and not p.name.startswith(".")):
            if d.name not in listed:
                rel.skipped[str(d)] = f"not listed in {root / SPLIT_DIR / synset}/{{train,test}}.lst"
        for sid in sorted(listed):
            if sid in rel.splits:
                rel.skipped[str(models / sid)] = f"duplicate model id {sid} (also in another category)"
                continue
            files = release_files(root, synset, sid, listed[sid])
            text_lists = tuple(sorted(k for k, ids in rel.extra_splits.items() if sid in ids))
            rel.items.append(
                ReleaseItem(sid, files.obj, cat, files.all(), split=listed[sid], release=files, listed_in=text_lists)
            )
            rel.splits[sid] = listed[sid]
    return rel


def config_hash(data: DataConfig) -> str:
    """The settings a shape prepared by this reader depends on (the xatlas-path ones do not apply)."""
    return _hash(
        {
            "source": "authors",
            "reader_version": READER_VERSION,
            "mask_threshold": MASK_THRESHOLD,
            "normalisation": NORMALISATION_NONE,
            "style_clusters": data.style_clusters,
        }
    )


# --------------------------------------------------------------------------- readers


def _need(path: Path) -> Path:
    if not path.is_file():
        raise AuthorsError(f"{path}: missing")
    return path


def _image(path: Path, resolution: int | None, what: str) -> np.ndarray:
    """(R, R, 3) uint8 of a square PNG; `resolution` None = take it from this file."""
    try:
        img, _ = load_rgb(_need(path))
    except AuthorsError:
        raise
    except Exception as e:  # noqa: BLE001 - PIL raises many types for a damaged file
        raise AuthorsError(f"{path}: unreadable {what} ({type(e).__name__}: {e})") from None
    r = img.shape[0] if resolution is None else resolution
    if img.shape[:2] != (r, r):
        raise AuthorsError(f"{path}: {what} is {img.shape[1]}x{img.shape[0]}, expected {r}x{r}")
    return img


def _npz(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    try:
        with np.load(_need(path), allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise AuthorsError(f"{path}: no array {', '.join(missing)} (has {', '.join(z.files) or 'none'})")
            return {k: np.asarray(z[k]) for k in keys}
    except AuthorsError:
        raise
    except Exception as e:  # noqa: BLE001 - zip / pickle / format errors of a damaged file
        raise AuthorsError(f"{path}: unreadable npz ({type(e).__name__}: {e})") from None


def _rows(a: np.ndarray, n: int | None, path: Path, key: str) -> np.ndarray:
    if a.ndim != 2 or a.shape[1] != 3 or (n is not None and a.shape[0] != n):
        want = f"({n}, 3)" if n is not None else "(K, 3)"
        raise AuthorsError(f"{path}: {key} has shape {a.shape}, expected {want}")
    return a.astype(np.float32)


def read_position(path: Path, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Their coordinate and normal maps in our convention.

    Returns:
        coord, normal: (R, R, 3) float32, row 0 = top of the PNGs (their rows are bottom-up),
        non-finite values kept as they are (the caller masks).
    """
    z = _npz(path, ("points", "normals"))
    n = resolution * resolution
    pos, nrm = (_rows(z[k], n, path, k).reshape(resolution, resolution, 3)[::-1] for k in ("points", "normals"))
    return np.ascontiguousarray(pos), np.ascontiguousarray(nrm)


def read_clip(path: Path, warnings: list[str] | None = None) -> np.ndarray:
    """(M, 768) float32 CLIP embeddings from one `.pt` file ((M, 1, 768) is squeezed on dim 1).

    A (768,) tensor is one embedding, as their loader batches it: it becomes (1, 768) and a
    warning is appended to `warnings`.
    """
    try:
        t = torch.load(_need(path), map_location="cpu", weights_only=True)
    except AuthorsError:
        raise
    except Exception as e:  # noqa: BLE001 - truncated file, or a pickle that is not plain tensors
        raise AuthorsError(f"{path}: unreadable CLIP embedding file ({type(e).__name__}: {e})") from None
    if not isinstance(t, torch.Tensor):
        raise AuthorsError(f"{path}: expected a tensor of CLIP embeddings, got {type(t).__name__}")
    if t.ndim == 3 and t.shape[1] == 1:
        t = t.squeeze(1)
    elif t.ndim == 1 and t.shape[0] == CLIP_DIM:
        t = t[None]
        if warnings is not None:
            warnings.append(
                f"{path}: a ({CLIP_DIM},) tensor, read as one embedding (1, {CLIP_DIM}) as their loader batches it"
            )
    if t.ndim != 2 or t.shape[1] != CLIP_DIM or t.shape[0] < 1 or not t.is_floating_point():
        raise AuthorsError(
            f"{path}: CLIP embeddings have shape {tuple(t.shape)} ({t.dtype}), "
            f"expected float (M, {CLIP_DIM}) or (M, 1, {CLIP_DIM})"
        )
    out = t.to(torch.float32).numpy()
    if not np.isfinite(out).all():
        raise AuthorsError(f"{path}: CLIP embeddings contain NaN or inf")
    return out


def read_style_label(path: Path, num_styles: int, warnings: list[str] | None = None) -> int:
    """The `label` of a `pca_json` file. A float label is cast as their loader's `astype(int)`
    does (towards zero), with a warning appended to `warnings`."""
    try:
        doc = read_json(_need(path))
    except AuthorsError:
        raise
    except (OSError, ValueError) as e:
        raise AuthorsError(f"{path}: unreadable style label ({e})") from None
    label = doc.get("label") if isinstance(doc, dict) else None
    if isinstance(label, float) and np.isfinite(label) and 0 <= int(label) < num_styles:
        if warnings is not None:
            warnings.append(
                f"{path}: style label {label!r} is a float; cast to {int(label)} as their loader's astype(int) does"
            )
        label = int(label)
    if isinstance(label, bool) or not isinstance(label, int) or not 0 <= label < num_styles:
        raise AuthorsError(f'{path}: expected {{"label": int in [0, {num_styles})}} (data.style_clusters), got {doc!r}')
    return label


def read_atlas(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Their OBJ as an atlas mesh: vertices split where a corner's UV differs.

    Returns:
        vertices (V, 3) float64 in the file's frame, faces (F, 3) int64, uv (V, 2) float32 (v up).
    """
    try:
        mesh = trimesh.load(_need(path), file_type="obj", force="mesh", process=False, skip_materials=True)
    except AuthorsError:
        raise
    except Exception as e:  # noqa: BLE001 - trimesh raises many types for a damaged file
        raise AuthorsError(f"{path}: unreadable OBJ ({type(e).__name__}: {e})") from None
    uv = getattr(mesh.visual, "uv", None)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise AuthorsError(f"{path}: no triangles")
    if uv is None or len(uv) != len(mesh.vertices):
        raise AuthorsError(f"{path}: no per-corner UVs (expected 'f v/vt' faces)")
    v, uv = np.asarray(mesh.vertices, np.float64), np.asarray(uv, np.float32)
    if not (np.isfinite(v).all() and np.isfinite(uv).all()):
        raise AuthorsError(f"{path}: non-finite vertex positions or UVs")
    return v, np.asarray(mesh.faces, np.int64), uv


# --------------------------------------------------------------------------- one shape


def compute_shape(item: ReleaseItem, data: DataConfig) -> tuple[dict[str, np.ndarray], dict, dict]:
    """All arrays of one prepared shape from its release files.

    Returns:
        (arrays, extras, info): arrays keyed as `pointuv.data.prepare.compute_shape`'s;
        extras: texture_hom (R, R, 3) uint8 and clip_<kind> (M, 768) float32 when present;
        info: resolution, num_points, style_label, frame, clip counts, warnings, ...

    Raises:
        AuthorsError: naming the file that is missing, unreadable or of the wrong size.
    """
    f = item.release
    warnings: list[str] = []
    tex = _image(f.texture, None, "GT texture")
    r = tex.shape[0]
    hom = _image(f.texture_hom, r, "dilated GT texture")
    mask, coord, normal, raw_coord, raw_normal = _texel_maps(f, r, warnings)
    xyz, pn, pc = _release_points(f, warnings)
    k = len(xyz)
    valid = np.argwhere(mask)  # row-major, as the texels of the xatlas path
    dist, idx = cKDTree(coord[mask].astype(np.float64)).query(xyz.astype(np.float64), k=1)

    vertices, faces, uv = read_atlas(f.obj)
    extras = {"texture_hom": hom, "shape_release": {"coord": raw_coord, "normal": raw_normal}}
    clip_counts = _optional_extras(item, r, extras, warnings)
    arrays = dict(
        coord=coord,
        normal=normal,
        mask=mask,
        texture=tex.astype(np.float32) / 255.0,
        xyz=xyz,
        point_normal=pn,
        color=pc,
        texel=valid[idx].astype(np.int64),
        vertices=vertices.astype(np.float32),
        faces=faces,
        uv=uv,
    )
    info = dict(
        resolution=r,
        num_points=k,
        split=item.split,
        valid_texels=int(mask.sum()),
        coverage=float(mask.mean()),
        style_label=read_style_label(f.style, data.style_clusters, warnings) if f.style is not None else None,
        point_texel_distance_max=float(dist.max()),
        frame=frame_record(vertices),
        clip=clip_counts,
        warnings=warnings,
    )
    return arrays, extras, info


def _texel_maps(f, r: int, warnings: list[str]):
    """(mask (R, R) bool, coord (R, R, 3), normal (R, R, 3), raw_coord, raw_normal) of the
    release's mask and position maps: the masked maps pointuv reads (texels with a non-finite
    position dropped from the mask, non-finite normals 0 as their loader does) and the unmasked
    ones their networks see (off-chart values kept, non-finite values 0). Every repair is a warning."""
    mask_img = _image(f.mask, r, "mask")
    mask = mask_img.max(axis=-1) >= MASK_THRESHOLD
    coord, normal = read_position(f.position, r)
    # what their networks see: the maps unmasked (off-chart values kept), NaN normals -> 0
    raw_coord, raw_normal = coord.copy(), normal.copy()
    raw_normal[~np.isfinite(raw_normal)] = 0.0
    off = ~mask & ~np.isfinite(raw_coord).all(axis=-1)
    if off.any():
        warnings.append(
            f"{f.position}: {int(off.sum())} texels outside the mask have non-finite positions; 0 in the unmasked maps"
        )
        raw_coord[~np.isfinite(raw_coord)] = 0.0
    bad = mask & ~np.isfinite(coord).all(axis=-1)
    if bad.any():
        warnings.append(
            f"{f.position}: {int(bad.sum())} masked texels have non-finite positions; dropped from the mask"
        )
        mask &= ~bad
    if not mask.any():
        raise AuthorsError(f"{f.mask}: no texel inside the mask")
    coord[~mask] = 0.0
    bad_texel_normal = mask & ~np.isfinite(normal).all(axis=-1)
    if bad_texel_normal.any():  # a shape map with zero normals degrades what the networks see
        warnings.append(
            f"{f.position}: {int(bad_texel_normal.sum())} of {int(mask.sum())} masked texels have a non-finite "
            "normal; set to 0 as their loader does"
        )
    normal[~np.isfinite(normal)] = 0.0  # their loader's convention
    normal[~mask] = 0.0
    return mask, coord, normal, raw_coord, raw_normal


def _release_points(f, warnings: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xyz (K, 3), normals (K, 3), colours (K, 3) in [0, 1]) of the release's coarse points;
    non-finite points or colours and colours outside [0, 1] are refused, a non-finite normal is
    0 (their loader's convention, with a warning)."""
    z = _npz(f.points, ("points", "normal", "color"))
    xyz = _rows(z["points"], None, f.points, "points")
    k = len(xyz)
    pn, pc = (_rows(z[key], k, f.points, key) for key in ("normal", "color"))
    if not (np.isfinite(xyz).all() and np.isfinite(pc).all()):
        raise AuthorsError(f"{f.points}: non-finite points or colours")
    bad_normal = ~np.isfinite(pn).all(axis=-1)
    if bad_normal.any():  # their loader sets a NaN normal to 0
        warnings.append(
            f"{f.points}: {int(bad_normal.sum())} points have a non-finite normal; set to 0 as their loader does"
        )
        pn[~np.isfinite(pn)] = 0.0
    if pc.min() < 0.0 or pc.max() > 1.0:
        raise AuthorsError(f"{f.points}: color outside [0, 1] (range {pc.min():.3g}..{pc.max():.3g})")
    return xyz, pn, pc


def _optional_extras(item: ReleaseItem, r: int, extras: dict, warnings: list[str]) -> dict[str, int]:
    """Add to `extras` the shape's released coarse map (R, R, 3) uint8 and CLIP embeddings
    clip_<kind> (M, 768) float32 where the release has them; a bad or missing one is a warning,
    not a failure. Returns {kind: M} of the embeddings read."""
    f = item.release
    if f.coarse_png is not None and f.coarse_png.is_file():
        try:
            extras["coarse_release"] = _image(f.coarse_png, r, "released coarse map")
        except AuthorsError as e:
            warnings.append(f"{e}; the shape prepares without it (the fine stage simulates its coarse map)")
    clip_counts = {}
    for kind in sorted(f.clip):
        if f.clip[kind].is_file():
            # optional, read by the conditional methods only: a bad file does not fail the shape
            try:
                extras[f"clip_{kind}"] = read_clip(f.clip[kind], warnings)
                clip_counts[kind] = int(len(extras[f"clip_{kind}"]))
            except AuthorsError as e:
                warnings.append(
                    f"{e}; the shape prepares without {CLIP_FILES[kind]} (pointuv-{kind} names it if it needs it)"
                )
        elif f"{item.split}_text" in item.listed_in and kind == "text":
            warnings.append(
                f"{f.clip[kind]}: missing, but the shape is listed in {item.split}_text.lst; "
                f"it prepares without {CLIP_FILES[kind]} (pointuv-text names it if it needs it)"
            )
    return clip_counts


def frame_record(vertices: np.ndarray) -> dict:
    """The manifest's frame of a mesh kept in its source frame."""
    v = np.asarray(vertices, np.float64)
    return {
        "normalisation": NORMALISATION_NONE,
        "bbox": [v.min(0).tolist(), v.max(0).tolist()],
        "statement": "vertices, coord and points are in the source file's own frame (not renormalised)",
    }


def _write_extras(d: Path, extras: dict) -> None:
    save_png(d / TEXTURE_HOM_FILE, extras["texture_hom"])
    atomic_save_npz(d / SHAPE_RELEASE_FILE, **extras["shape_release"])
    if "coarse_release" in extras:
        save_png(d / COARSE_RELEASE_FILE, extras["coarse_release"])
    for kind, name in CLIP_FILES.items():
        if f"clip_{kind}" in extras:
            with atomic_path(d / name) as tmp:
                np.save(tmp, extras[f"clip_{kind}"])


def prepare_shape(item: ReleaseItem, data: DataConfig, out: Path, src_hash: str | None = None) -> dict:
    """Prepare one shape of the release into `out/<shape_id>/`; return its manifest entry.

    Same contract as `pointuv.data.prepare.prepare_shape`: a bad shape comes back as status
    "failed" with a reason naming the file, and nothing is written for it.
    """
    out = Path(out)
    entry = {
        "source": str(item.path),
        "category": item.category,
        "source_hash": src_hash,
        "config_hash": config_hash(data),
    }
    t_start = time.perf_counter()
    try:
        if entry["source_hash"] is None:
            entry["source_hash"] = source_hash(item.path, item.files)
        arrays, extras, info = compute_shape(item, data)
        meta = {
            "shape_id": item.shape_id,
            "category": item.category,
            "source": str(item.path),
            "reader": "authors",
            "reader_version": READER_VERSION,
            "source_hash": entry["source_hash"],
            "config_hash": entry["config_hash"],
            "num_faces": int(len(arrays["faces"])),
            "num_vertices": int(len(arrays["vertices"])),
            "normalisation": {"center": [0.0, 0.0, 0.0], "scale": 1.0},
            **info,
            "seconds": {"total": round(time.perf_counter() - t_start, 3)},
        }
        staging = out / ".staging" / uuid.uuid4().hex
        _write_extras(staging, extras)  # before meta.json, which marks the folder complete
        write_shape_dir(staging, arrays, meta)
        swap_in(staging, out / item.shape_id, out)
        entry.update(status="prepared", reason="", warnings=info["warnings"], frame=info["frame"])
    except (AuthorsError, PrepareError) as e:
        entry.update(status="failed", reason=str(e))
    except Exception as e:  # noqa: BLE001 - one bad shape must not stop the batch; the traceback is kept
        entry.update(
            status="failed", reason=f"{item.path}: unexpected {type(e).__name__}: {e}", traceback=traceback.format_exc()
        )
    entry["seconds"] = round(time.perf_counter() - t_start, 3)
    return entry


# --------------------------------------------------------------------------- dataset


def write_style(out: Path, data: DataConfig, prepared_ids: list[str], train_ids: set[str]) -> list[str]:
    """`style.json` from the release's `pca_json` labels of the prepared training shapes.

    Test shapes have no label in the release (their sampler draws one uniformly per shape),
    so they have none here either: `PreparedDataset.style_label` returns None for them.
    """
    labels = {}
    for sid in prepared_ids:
        if sid in train_ids:
            labels[sid] = int(read_json(out / sid / META_FILE)["style_label"])
    atomic_write_json(
        out / STYLE_FILE,
        {
            "labels": labels,
            "k": data.style_clusters,
            "fitted_on": "authors' pca_json (training shapes only)",
            "num_fit": len(labels),
            "warnings": [],
        },
    )
    notes = [] if labels else ["no prepared training shapes: no style labels"]
    without = sorted(sid for sid in labels if not (out / sid / COARSE_RELEASE_FILE).is_file())
    if without:
        notes.append(
            f"{len(without)} of {len(labels)} prepared training shapes have no released coarse map "
            f"({COARSE_DIR}/<synset>/{COARSE_PNG_DIR}/<id>.png, e.g. {without[0]}): with "
            "`fine.coarse_source: release` the fine stage simulates theirs"
        )
    return notes
