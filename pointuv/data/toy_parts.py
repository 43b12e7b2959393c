"""What the toy generator knows about a prepared toy shape: per-face parts and their families.

`pointuv prepare --source meshes` on a folder written by `pointuv toyset` (it holds
`toyset.json`) adds `toy.json` to every prepared toy shape folder (`TOY_PARTS_FILE`), so the
toy set's own diagnostics (`eval.toy_diagnostics`, docs/diagnostics.md) can tell which texel
belongs to which part without the source folder:

    {"version": 1, "style": "wood", "scheme": "two_tone",
     "parts": [{"name": "seat", "group": "surface", "appearance": 0, "color": "wood",
                "pattern": "wood_grain"}, ...],
     "face_part": [0, 0, ..., 3]}          # (F,) index into parts, per face of atlas.npz

The parts come from regenerating the toy (`pointuv.data.toyset.generate_toy`, a pure function of
the seed the manifest records); preparation keeps the face order of the toy's OBJ (xatlas and
the loader keep it), which is checked face by face: the prepared face centroids, mapped back
through the recorded normalisation, must lie on the toy's (`MATCH_TOLERANCE`). A shape that does
not match gets no file, and the reason is returned.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pointuv.data.shape import ATLAS_FILE, META_FILE
from pointuv.data.toyset import TOYSET_MANIFEST, generate_toy
from pointuv.errors import InputDataError
from pointuv.io import atomic_write_json, read_json

TOY_PARTS_FILE = "toy.json"
TOY_PARTS_VERSION = 1
# largest distance (source mesh units) between a prepared face centroid and the toy face it is
# taken for: float32 round-off of the normalisation is ~1e-7 (a toy is ~1 unit across)
MATCH_TOLERANCE = 1e-4


@dataclass(frozen=True)
class ToyParts:
    """A toy shape's parts (`toy.json`).

    Attributes:
        style: the shape's style colour family (`pointuv.data.toyset.PALETTE`).
        scheme: how its parts share appearances (`SCHEMES`).
        parts: per part: name, group ("surface" | "frame"), appearance index, colour family,
            pattern family (`PATTERNS`).
        face_part: (F,) int64 part index of every atlas face.
    """

    style: str
    scheme: str
    parts: list[dict]
    face_part: np.ndarray

    def to_json(self) -> dict:
        return {
            "version": TOY_PARTS_VERSION,
            "style": self.style,
            "scheme": self.scheme,
            "parts": self.parts,
            "face_part": [int(p) for p in self.face_part],
        }


def toy_parts(entry: dict, vertices: np.ndarray, faces: np.ndarray, meta: dict) -> tuple[ToyParts | None, str]:
    """The parts of a prepared toy shape from its `toyset.json` entry.

    Args:
        entry: the shape's entry in `toyset.json` (category, seed = [seed, category code, index]).
        vertices, faces: the prepared atlas mesh (normalised frame).
        meta: the prepared meta.json (its normalisation maps the atlas back to the toy's frame).

    Returns:
        (parts, "") or (None, reason) when the prepared faces are not the toy's.
    """
    seed, _, index = entry["seed"]
    toy = generate_toy(entry["category"], int(index), int(seed))
    faces = np.asarray(faces, np.int64)
    if len(faces) != len(toy.mesh.faces):
        return None, f"{len(faces)} prepared faces, the toy has {len(toy.mesh.faces)}"
    norm = meta.get("normalisation", {})
    center, scale = np.asarray(norm.get("center", [0, 0, 0]), np.float64), float(norm.get("scale", 1.0))
    got = np.asarray(vertices, np.float64)[faces].mean(1) / scale + center
    want = np.asarray(toy.mesh.vertices, np.float64)[np.asarray(toy.mesh.faces)].mean(1)
    err = float(np.abs(got - want).max()) if len(faces) else 0.0
    if not err <= MATCH_TOLERANCE:
        return None, f"prepared faces are not in the toy's order (largest centroid offset {err:.3g})"
    parts = [
        {
            "name": p["name"],
            "group": p["group"],
            "appearance": int(p["appearance"]),
            "color": toy.appearances[p["appearance"]].color_name,
            "pattern": toy.appearances[p["appearance"]].pattern,
        }
        for p in toy.parts
    ]
    return ToyParts(toy.style, toy.scheme, parts, np.asarray(toy.face_part, np.int64)), ""


def load_toy_parts(shape_dir: str | Path | None, num_faces: int | None = None) -> ToyParts | None:
    """The shape folder's `toy.json`, or None when it has none (not a toy shape).

    Raises:
        InputDataError: a file that does not parse, or whose face count is not `num_faces`.
    """
    if shape_dir is None:
        return None
    p = Path(shape_dir) / TOY_PARTS_FILE
    if not p.is_file():
        return None
    try:
        d = read_json(p)
        parts = ToyParts(str(d["style"]), str(d["scheme"]), list(d["parts"]), np.asarray(d["face_part"], np.int64))
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputDataError(f"{p}: unreadable toy parts file ({e}); re-prepare the dataset") from None
    if num_faces is not None and len(parts.face_part) != num_faces:
        raise InputDataError(f"{p}: {len(parts.face_part)} face parts for {num_faces} faces; re-prepare the dataset")
    if len(parts.face_part) and (parts.face_part.min() < 0 or parts.face_part.max() >= len(parts.parts)):
        raise InputDataError(f"{p}: face part index outside the {len(parts.parts)} parts; re-prepare the dataset")
    return parts


def add_toy_parts(source_root: Path, out: Path, ids: list[str]) -> tuple[list[str], dict[str, str]]:
    """Write `toy.json` into every prepared shape of `ids` that `source_root/toyset.json` lists
    and that lacks it. Returns (ids written, {id: reason} for toys whose faces did not match)."""
    man_path = Path(source_root) / TOYSET_MANIFEST
    if not man_path.is_file():
        return [], {}
    shapes = read_json(man_path).get("shapes", {})
    written, failed = [], {}
    for sid in ids:
        d = Path(out) / sid
        if sid not in shapes or (d / TOY_PARTS_FILE).is_file():
            continue
        atlas = np.load(d / ATLAS_FILE)
        meta = read_json(d / META_FILE)
        parts, reason = toy_parts(shapes[sid], atlas["vertices"], atlas["faces"], meta)
        if parts is None:
            failed[sid] = reason
            continue
        atomic_write_json(d / TOY_PARTS_FILE, parts.to_json())
        written.append(sid)
    return written, failed
