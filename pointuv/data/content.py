"""What a prepared shape holds, by content: the hashes a stage's key takes of the data it reads.

A stage is redone when, and only when, a byte it reads changed (docs/outputs.md), so its key
hashes the prepared files, not the manifest's account of how they were made. A shape's content
comes in two parts, because stages read different parts of it:

    geometry   maps.npz coord / normal / mask, points.npz xyz / normal / texel, atlas.npz
               vertices / faces / uv, the CLIP embeddings (a conditional method's input) and
               meta.json's category: what a method samples from and what renders see
    texture    maps.npz texture, points.npz color, texture_hom.png: the ground truth
    parts      toy.json (a toy shape's part labels, colours and style family; "" when absent):
               what the toy diagnostics score a texture against, written after preparation

A sampled texture depends on the test shapes' geometry only; the real renders, the oracle row
and training on geometry and texture; the diagnostics on all three. `PARTS` (geometry, texture)
is what preparation records in meta.json and what a key takes by default; `ALL_PARTS` adds parts.
Arrays are hashed by dtype, shape and values
(`pointuv.io.sha1_array`), not by file bytes: a `.npz` holds zip timestamps, so two
preparations of the same source give different bytes and the same arrays.

Reading every array of a large dataset on each run would take minutes, so `ContentIndex`
remembers the hashes per shape folder under the files' `os.stat` identity (inode, size,
modification and change times: `ctime` is set by the kernel on every write and no copy
preserves it), in a JSON file of the run (`cache/prepared_content.json`); a folder whose files
changed in the last two seconds is not remembered, since a second write within the clock's
granularity could keep the identity.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from pointuv.data.shape import ATLAS_FILE, CLIP_FILES, MAPS_FILE, META_FILE, POINTS_FILE, TEXTURE_HOM_FILE, DatasetError
from pointuv.data.toy_parts import TOY_PARTS_FILE
from pointuv.io import atomic_write_json, content_hash, load_npz_or_none, read_json, sha1_array, sha1_file

PARTS = ("geometry", "texture")
ALL_PARTS = (*PARTS, "parts")
# file -> {part: arrays of that part}
NPZ_PARTS: dict[str, dict[str, tuple[str, ...]]] = {
    MAPS_FILE: {"geometry": ("coord", "normal", "mask"), "texture": ("texture",)},
    POINTS_FILE: {"geometry": ("xyz", "normal", "texel"), "texture": ("color",)},
    ATLAS_FILE: {"geometry": ("vertices", "faces", "uv")},
}
# optional files hashed whole, by part
FILE_PARTS: dict[str, str] = {**{f: "geometry" for f in CLIP_FILES.values()}, TEXTURE_HOM_FILE: "texture"}
CONTENT_VERSION = 1
RACY_NS = 2_000_000_000  # files changed this recently (ns) are read again next time


def shape_content(shape_dir: str | Path, category: str | None = None) -> dict[str, str]:
    """{"geometry": hash, "texture": hash, "parts": hash} of a prepared shape folder, read from its
    files (`category` None: meta.json's).

    Raises:
        DatasetError: a required file is missing or unreadable (naming it).
    """
    d = Path(shape_dir)
    parts: dict[str, list[Any]] = {p: [] for p in PARTS}
    for name, by_part in NPZ_PARTS.items():
        keys = tuple(k for ks in by_part.values() for k in ks)
        arrays = load_npz_or_none(d / name, keys) if (d / name).is_file() else None
        if arrays is None:
            raise DatasetError(
                f"{d / name}: missing, truncated or lacking one of {', '.join(keys)}; "
                "re-prepare the dataset (`pointuv prepare`)"
            )
        for part, ks in by_part.items():
            parts[part] += [[name, k, sha1_array(np.asarray(arrays[k]))] for k in ks]
    for name, part in FILE_PARTS.items():
        if (d / name).is_file():
            parts[part].append([name, sha1_file(d / name)])
    parts["geometry"].append(["category", _meta(d).get("category", "") if category is None else category])
    out = {p: content_hash(v, None) for p, v in parts.items()}
    out["parts"] = sha1_file(d / TOY_PARTS_FILE) if (d / TOY_PARTS_FILE).is_file() else ""
    return out


def _meta(d: Path) -> dict:
    try:
        doc = read_json(d / META_FILE)
    except (OSError, ValueError):
        return {}
    return doc if isinstance(doc, dict) else {}


def _identity(d: Path) -> list:
    """The stat identity of every file `shape_content` reads (None for an absent one)."""
    out = []
    for name in (*NPZ_PARTS, *FILE_PARTS, META_FILE, TOY_PARTS_FILE):
        try:
            st = os.stat(d / name)
        except OSError:
            out.append(None)
            continue
        out.append([st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns])
    return out


def recorded_content(shape_dir: str | Path) -> dict[str, str] | None:
    """The content meta.json recorded when the shape was prepared (`pointuv.data.shape_folder`),
    or None for a shape prepared before it was recorded."""
    rec = _meta(Path(shape_dir)).get("content")
    if (
        isinstance(rec, dict)
        and rec.get("version") == CONTENT_VERSION
        and all(isinstance(rec.get(p), str) for p in PARTS)
    ):
        return {p: rec[p] for p in PARTS}
    return None


class ContentIndex:
    """`shape_content` remembered per shape folder under its files' stat identity, checked
    against what preparation recorded: `edited` lists the shape folders whose files no longer
    hold the content meta.json records (changed after `pointuv prepare` wrote them).

    `path` None keeps nothing between runs (every shape is read once per index).
    """

    def __init__(self, path: str | Path | None = None):
        self.path = Path(path) if path is not None else None
        self.edited: set[str] = set()
        self._entries: dict[str, dict] = {}
        self._dirty = False
        if self.path is not None and self.path.is_file():
            try:
                doc = read_json(self.path)
            except (OSError, ValueError):
                doc = {}  # an unreadable index is rebuilt from the files
            if isinstance(doc, dict) and doc.get("version") == CONTENT_VERSION and isinstance(doc.get("shapes"), dict):
                self._entries = doc["shapes"]

    def content(self, shape_dir: str | Path) -> dict[str, str]:
        """`shape_content(shape_dir)`, read again only when one of its files changed."""
        d = Path(shape_dir).resolve()
        ident = _identity(d)
        hit = self._entries.get(str(d))
        if (
            isinstance(hit, dict)
            and hit.get("stat") == json.loads(json.dumps(ident))
            and isinstance(hit.get("content"), dict)
            and set(hit["content"]) == set(ALL_PARTS)
        ):
            content, edited = dict(hit["content"]), bool(hit.get("edited"))
        else:
            content = shape_content(d)
            recorded = recorded_content(d)
            edited = recorded is not None and any(recorded[p] != content[p] for p in PARTS)
            # a file changed within the clock's granularity of this read could change again
            # unseen under the same stat identity (git's "racy" entries): not remembered
            recent = time.time_ns() - RACY_NS
            if all(s is None or s[3] < recent for s in ident):
                self._entries[str(d)] = {"stat": ident, "content": content, "edited": edited}
                self._dirty = True
        if edited:
            self.edited.add(str(d))
        return content

    def save(self) -> None:
        """Write the index (atomically) if anything was added."""
        if self.path is not None and self._dirty:
            atomic_write_json(self.path, {"version": CONTENT_VERSION, "shapes": self._entries})
            self._dirty = False
