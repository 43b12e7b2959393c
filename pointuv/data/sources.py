"""Where `pointuv prepare`'s shapes come from: discovering source meshes, and train / test splits.

Sources: ShapeNetCore v2 (`ROOT/<synset>/<model_id>/models/model_normalized.obj`; id = model
id) and any folder of meshes (every .obj / .glb / .gltf / .ply under ROOT; id = path relative
to ROOT without extension; category = its top-level folder). The authors' release has its own
reader (`pointuv.data.authors`).

Split file formats: JSON `{"train": [ids], "test": [ids], ...}`; text lines `<id> <split>`
(`#` comments); or ShapeNet's CSV (`id,synsetId,subSynsetId,modelId,split`). Without a split
file, `seeded_split` gives a deterministic stratified split.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

from pointuv.data.mesh import MESH_EXTENSIONS
from pointuv.data.shape import ShapeIdError, check_shape_id
from pointuv.errors import PointUVError

SHAPENET_SYNSETS = {"chair": "03001627", "table": "04379243", "car": "02958343", "bench": "02828884"}
SHAPENET_MESH = Path("models") / "model_normalized.obj"
# files that live beside meshes and are not meshes themselves
COMPANION_EXTENSIONS = {
    ".mtl",
    ".png",
    ".jpg",
    ".jpeg",
    ".bmp",
    ".tga",
    ".tif",
    ".tiff",
    ".gif",
    ".webp",
    ".exr",
    ".hdr",
    ".bin",
    ".json",
    ".txt",
    ".md",
    ".csv",
    ".yaml",
    ".yml",
    ".npz",
    ".npy",
    ".log",
}


class PrepareError(PointUVError, ValueError):
    """A shape that cannot be prepared with these settings, or a bad prepare invocation."""


# --------------------------------------------------------------------------- discovery


@dataclass(frozen=True)
class SourceItem:
    shape_id: str
    path: Path
    category: str
    files: tuple[Path, ...] = ()  # further source files, hashed with `path` and its companions
    problem: str = ""  # why it cannot be prepared at all (a failed item, never opened)


def named_item(path: Path, rel: Path, category: str) -> SourceItem:
    """The item of a source file at `rel` under the root, or a failed one (`problem` set) when
    its name cannot be a shape id: a name that is not valid UTF-8 (the id is then its bytes'
    repr, so the report names it), or an id `pointuv.data.shape.check_shape_id` refuses."""
    sid = rel.with_suffix("").as_posix()
    try:
        str(path).encode("utf-8")
    except UnicodeEncodeError:
        return SourceItem(
            repr(os.fsencode(path)),
            path,
            "",
            problem="file name is not valid UTF-8; rename it (shape ids are UTF-8 text)",
        )
    try:
        check_shape_id(sid, path)
    except ShapeIdError as e:
        return SourceItem(sid, path, "", problem=str(e))
    return SourceItem(sid, path, category)


def discover_shapenet(root: Path, category: str | None) -> tuple[list[SourceItem], dict[str, str]]:
    """ShapeNetCore v2 models of one category ("all": the four paper categories present)."""
    if category in (None, "", "all"):
        cats = {c: s for c, s in SHAPENET_SYNSETS.items() if (root / s).is_dir()}
    elif category in SHAPENET_SYNSETS:
        cats = {category: SHAPENET_SYNSETS[category]}
    else:
        raise PrepareError(f"--category {category!r}: ShapeNet categories are {', '.join(SHAPENET_SYNSETS)} or all")
    items, skipped, seen = [], {}, {}
    for cat, synset in cats.items():
        d = root / synset
        if not d.is_dir():
            raise PrepareError(f"{d}: no ShapeNet synset folder for {cat} ({synset}) under {root}")
        for model in sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith(".")):
            mesh = model / SHAPENET_MESH
            if not mesh.is_file():
                skipped[str(model)] = f"no {SHAPENET_MESH} in the model folder"
                continue
            if model.name in seen:
                skipped[str(mesh)] = f"duplicate model id {model.name} (also in {seen[model.name]})"
                continue
            seen[model.name] = str(mesh)
            items.append(named_item(mesh, Path(model.name), cat))
    return items, skipped


def discover_meshes(
    root: Path, category: str | None, exclude: Path | None = None
) -> tuple[list[SourceItem], dict[str, str]]:
    """Every mesh file under `root`; category = top-level folder; non-mesh companions ignored."""
    items, skipped, seen = [], {}, {}
    exclude = exclude.resolve() if exclude is not None else None
    for dirpath, dirnames, filenames in os.walk(root):
        d = Path(dirpath)
        dirnames[:] = sorted(
            n for n in dirnames if not n.startswith(".") and (exclude is None or (d / n).resolve() != exclude)
        )
        for name in sorted(filenames):
            if name.startswith("."):
                continue
            p = d / name
            ext = p.suffix.lower()
            rel = p.relative_to(root)
            if ext not in MESH_EXTENSIONS:
                if ext not in COMPANION_EXTENSIONS:
                    skipped[_printable(p)] = (
                        f"unsupported extension {ext or '(none)'!r} (reads {', '.join(MESH_EXTENSIONS)})"
                    )
                continue
            cat = rel.parts[0] if len(rel.parts) > 1 else ""
            if category not in (None, "", "all") and cat != category:
                continue
            item = named_item(p, rel, cat)
            if item.shape_id in seen:
                skipped[_printable(p)] = f"duplicate shape id {item.shape_id!r} (also {seen[item.shape_id]})"
                continue
            seen[item.shape_id] = _printable(p)
            items.append(item)
    return items, skipped


def _printable(p: Path) -> str:
    """A path as text that JSON and a terminal can hold: its bytes' repr if it is not UTF-8."""
    try:
        str(p).encode("utf-8")
    except UnicodeEncodeError:
        return repr(os.fsencode(p))
    return str(p)


# --------------------------------------------------------------------------- splits


def read_split_file(path: str | Path) -> dict[str, str]:
    """id -> split name from a JSON, text or ShapeNet CSV split file.

    Raises:
        PrepareError: naming the file (and line) that does not parse.
    """
    path = Path(path)
    if not path.is_file():
        raise PrepareError(f"{path}: split file not found")
    text = path.read_text()
    out: dict[str, str] = {}
    if path.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except ValueError as e:
            raise PrepareError(f"{path}: not valid JSON ({e})") from None
        if not isinstance(doc, dict) or not all(isinstance(v, list) for v in doc.values()):
            raise PrepareError(f'{path}: expected {{"train": [ids], "test": [ids]}}')
        for split, ids in doc.items():
            for i in ids:
                _assign(out, str(i), str(split), path)
        return out
    if path.suffix.lower() == ".csv":
        import pandas as pd  # deferred: only CSV split files need pandas (~0.5 s to import)

        df = pd.read_csv(path, dtype=str)
        if not {"modelId", "split"} <= set(df.columns):
            raise PrepareError(f"{path}: CSV split file needs columns modelId and split (has {list(df.columns)})")
        for mid, split in zip(df["modelId"], df["split"]):
            _assign(out, mid, split, path)
        return out
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2:
            raise PrepareError(f"{path}:{n}: expected '<id> <split>', got {line!r}")
        _assign(out, parts[0], parts[1], path)
    return out


def _assign(out: dict[str, str], sid: str, split: str, path: Path) -> None:
    if out.get(sid, split) != split:
        raise PrepareError(f"{path}: id {sid!r} is in both {out[sid]!r} and {split!r}")
    out[sid] = split


def seeded_split(items: list[SourceItem], test_fraction: float, seed: int) -> dict[str, str]:
    """Deterministic train/test split, stratified by category, independent of listing order.

    Within each category, ids are ordered by sha1(seed:id) and the first round(fraction * n)
    go to test.
    """
    by_cat: dict[str, list[str]] = {}
    for it in items:
        by_cat.setdefault(it.category, []).append(it.shape_id)
    out = {}
    for ids in by_cat.values():
        ranked = sorted(ids, key=lambda i: hashlib.sha1(f"{seed}:{i}".encode()).hexdigest())
        n_test = int(round(test_fraction * len(ranked)))
        for r, sid in enumerate(ranked):
            out[sid] = "test" if r < n_test else "train"
    return out
