"""Atomic file writes, content hashes and image I/O shared by every stage.

Content hashes: `content_hash` (a JSON-serialisable value), `sha1_file` (a file's bytes) and
`sha1_array` (an array's dtype, shape and bytes) are the project's only ways to fingerprint
inputs, so a marker, a cache key and a manifest agree on what "the same input" means.

Every file the project writes goes through `atomic_write*`: the data lands in a temporary
file in the same folder and is renamed over the target, so a killed run never leaves a
half-written file and never destroys what was there before.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from PIL import Image


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` if the block succeeds.

    The temporary name keeps the target's suffix so libraries that dispatch on the
    extension (numpy, PIL, trimesh) write the right format.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def atomic_save_npz(path: str | Path, **arrays: np.ndarray) -> Path:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
    return Path(path)


def content_hash(obj: Any, length: int | None = 16) -> str:
    """sha1 of the canonical JSON of `obj` (sorted keys, no spaces; non-JSON values as `str`).

    Args:
        obj: any JSON-serialisable value (dicts, lists, numbers, strings; Paths and other
            objects are hashed through `str`).
        length: hex digits kept (16 for markers and fingerprints; None = all 40).
    """
    blob = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str).encode()
    digest = hashlib.sha1(blob).hexdigest()
    return digest if length is None else digest[:length]


def sha1_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


def sha1_array(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    h = hashlib.sha1(str((a.dtype.str, a.shape)).encode())
    h.update(a.tobytes())
    return h.hexdigest()


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an H x W x 3 image (float in [0, 1] or uint8) as PNG, atomically."""
    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        arr = np.clip(np.rint(np.asarray(arr, np.float64) * 255.0), 0, 255).astype(np.uint8)
    with atomic_path(path) as tmp:
        Image.fromarray(arr).save(tmp, format="PNG")
    return Path(path)


def load_rgb(path: str | Path) -> tuple[np.ndarray, bool]:
    """Read an image as H x W x 3 uint8, compositing any alpha onto white.

    Returns:
        (image, had_alpha). PIL's `convert("RGB")` would drop alpha without compositing.
    """
    with Image.open(path) as im:
        im.load()
        had_alpha = im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info)
        if had_alpha:
            rgba = np.asarray(im.convert("RGBA"), np.float64) / 255.0
            rgb = rgba[..., :3] * rgba[..., 3:] + (1.0 - rgba[..., 3:])
            return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8), True
        return np.asarray(im.convert("RGB"), np.uint8).copy(), False
