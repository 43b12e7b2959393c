"""A prepared shape's folder on disk: writing one whole, swapping it in, and recognising ours.

Every source (`pointuv.data.prepare`, `pointuv.data.authors`) writes its shapes through
`write_shape_dir` into a staging folder and `swap_in` moves it into place in one rename, so a
killed run never leaves a half-written shape. Only folders holding nothing but our files
(`SHAPE_FILES`, `OPTIONAL_SHAPE_FILES`) are ever replaced.
"""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path

import numpy as np

from pointuv.data.content import CONTENT_VERSION, PARTS, shape_content
from pointuv.data.shape import (
    ATLAS_FILE,
    CLIP_FILES,
    COARSE_RELEASE_FILE,
    MAPS_FILE,
    META_FILE,
    POINTS_FILE,
    SHAPE_RELEASE_FILE,
    TEXTURE_HOM_FILE,
)
from pointuv.data.sources import PrepareError
from pointuv.data.textured_mesh import write_textured_mesh
from pointuv.data.toy_parts import TOY_PARTS_FILE
from pointuv.io import atomic_save_npz, atomic_write_json, read_json

SHAPE_FILES = (MAPS_FILE, POINTS_FILE, ATLAS_FILE, "model.obj", "model.mtl", "texture.png", META_FILE)
# what a source may add to a shape folder (the authors' release: dilated GT twin, CLIP embeddings;
# the toy set: its parts, `pointuv.data.toy_parts`)
OPTIONAL_SHAPE_FILES = (TEXTURE_HOM_FILE, SHAPE_RELEASE_FILE, COARSE_RELEASE_FILE, *CLIP_FILES.values(), TOY_PARTS_FILE)


def write_shape_dir(d: Path, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Write a prepared shape's files into `d` (a staging folder), meta.json last.

    `arrays`: coord, normal, mask, texture (the maps), xyz, point_normal, color, texel (the
    points), vertices, faces, uv (the atlas), as `pointuv.data.shape` documents them.
    """
    atomic_save_npz(
        d / MAPS_FILE, coord=arrays["coord"], normal=arrays["normal"], mask=arrays["mask"], texture=arrays["texture"]
    )
    atomic_save_npz(
        d / POINTS_FILE, xyz=arrays["xyz"], normal=arrays["point_normal"], color=arrays["color"], texel=arrays["texel"]
    )
    atomic_save_npz(d / ATLAS_FILE, vertices=arrays["vertices"], faces=arrays["faces"], uv=arrays["uv"])
    write_textured_mesh(d, arrays["vertices"], arrays["faces"], arrays["uv"], arrays["texture"], glb=False)
    # the content stages read, recorded so a later edit of the files is told apart (`pointuv.data.content`)
    found = shape_content(d, str(meta.get("category", "")))
    content = {"version": CONTENT_VERSION, **{p: found[p] for p in PARTS}}
    atomic_write_json(d / META_FILE, {**meta, "content": content})  # last: its presence marks the folder complete


def swap_in(staging: Path, final: Path, out: Path) -> None:
    """Replace `final` by the complete folder `staging` in one rename (the old one, if ours, goes
    through `out/.trash`). A folder at `final` that is not a prepared shape is never touched."""
    final.parent.mkdir(parents=True, exist_ok=True)
    trash = None
    if final.exists() and not is_shape_folder(final):
        raise PrepareError(f"{final}: exists and is not a prepared shape folder; not replaced (move it away)")
    if final.exists():
        trash = out / ".trash" / uuid.uuid4().hex
        trash.parent.mkdir(parents=True, exist_ok=True)
        os.replace(final, trash)
    os.replace(staging, final)
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)


def is_shape_folder(d: Path) -> bool:
    """Only what we wrote is ever replaced: a folder holding nothing but prepared-shape files."""
    ours = set(SHAPE_FILES) | set(OPTIONAL_SHAPE_FILES)
    return d.is_dir() and all(p.name in ours or (p.name.startswith(".") and ".tmp" in p.name) for p in d.iterdir())


def shape_folder_complete(d: Path, src_hash: str, cfg_hash: str) -> bool:
    """True if `d` holds every file of a prepared shape made from these inputs."""
    if not all((d / f).is_file() for f in SHAPE_FILES):
        return False
    try:
        meta = read_json(d / META_FILE)
    except (OSError, ValueError):
        return False
    return meta.get("source_hash") == src_hash and meta.get("config_hash") == cfg_hash
