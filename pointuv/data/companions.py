"""A mesh file's companions (MTL libraries, texture images, glTF buffers): finding them, keeping
them inside the mesh's texture root, and checking texture bytes before trimesh decodes them.

The texture root is the mesh's folder, or the shape folder of ShapeNet's
`<id>/models/model_normalized.obj` layout (its textures sit in `<id>/images/`). A reference
outside it (`map_Kd ../../etc/passwd`) is never opened: not to read it, not to hash it. See
docs/outputs.md. `source_hash` names a source by the bytes of the mesh and every companion it
references, so preparation redoes a shape whose mesh, material or texture changed.
"""

from __future__ import annotations

import hashlib
import io
import os
from pathlib import Path

import trimesh
from PIL import Image

from pointuv.errors import InputDataError, exception_summary
from pointuv.io import MAX_IMAGE_PIXELS, read_json, sha1_file


def _obj_material_libraries(obj_path: Path) -> list[Path]:
    libs = []
    try:
        with open(obj_path, "rb") as f:
            for raw in f:
                if raw.startswith(b"mtllib"):
                    name = raw[6:].decode("utf-8", "replace").strip()
                    if name:
                        libs.append(obj_path.parent / name)
    except OSError:
        pass
    return libs


def _mtl_textures(mtl_path: Path) -> dict[str, tuple[str, Path]]:
    """material name -> (declared map_Kd reference, resolved path) for one MTL file."""
    out: dict[str, tuple[str, Path]] = {}
    try:
        text = mtl_path.read_text(errors="replace")
    except OSError:
        return out
    current = None
    for line in text.splitlines():
        parts = line.strip().split(None, 1)
        if len(parts) < 2:
            continue
        key, rest = parts[0].lower(), parts[1].strip()
        if key == "newmtl":
            current = rest
        elif key == "map_kd" and current is not None:
            # options (-s 1 1 1, -o ...) precede the file name; a name may contain spaces
            ref = rest if (mtl_path.parent / rest).exists() else rest.split()[-1]
            out[current] = (ref, _resolve_texture(mtl_path.parent, ref))
    return out


def _resolve_texture(folder: Path, ref: str) -> Path:
    ref = ref.replace("\\", "/")
    p = folder / ref
    if p.exists():
        return p
    alt = folder / Path(ref).name  # trimesh also looks beside the MTL by base name
    return alt if alt.exists() else p


def _gltf_uris(path: Path) -> list[Path]:
    try:
        doc = read_json(path)
    except (OSError, ValueError):
        return []
    uris = [b.get("uri") for b in doc.get("buffers", [])] + [i.get("uri") for i in doc.get("images", [])]
    return [path.parent / u for u in uris if isinstance(u, str) and not u.startswith("data:")]


def texture_root(path: str | Path) -> Path:
    """The folder a mesh's companion files must lie in: the mesh's folder, or the shape folder
    for ShapeNet's `<id>/models/model_normalized.obj` layout (textures in `<id>/images/`)."""
    path = Path(path)
    return path.parent.parent if path.parent.name == "models" else path.parent


def _inside(p: Path, root: Path) -> bool:
    try:
        return Path(p).resolve().is_relative_to(Path(root).resolve())
    except (OSError, RuntimeError):  # a symlink loop: not provably inside
        return False


def companions(path: Path, root: Path) -> tuple[list[Path], list[str]]:
    """(companion files inside `root`, existing or not; references outside it, never opened)."""
    files, outside = [], []
    suffix = path.suffix.lower()
    if suffix == ".obj":
        for lib in _obj_material_libraries(path):
            if not _inside(lib, root):
                outside.append(f"material library {lib}")
                continue
            files.append(lib)
            for ref, tex in _mtl_textures(lib).values():
                (files.append(tex) if _inside(tex, root) else outside.append(f"texture image {ref} (-> {tex})"))
    elif suffix == ".gltf":
        for u in _gltf_uris(path):
            (files.append(u) if _inside(u, root) else outside.append(f"buffer / image {u}"))
    return files, outside


def source_files(path: str | Path, root: str | Path | None = None) -> list[Path]:
    """The mesh file and every companion it references inside its texture root (MTL libraries,
    texture images, glTF buffers), existing or not, so a content hash changes when any of them
    does. References outside the root are left out: they are refused, never opened."""
    path = Path(path)
    files = [path] + companions(path, Path(root) if root is not None else texture_root(path))[0]
    seen, out = set(), []
    for f in files:
        if f not in seen:
            seen.add(f)
            out.append(f)
    return out


class RootedResolver(trimesh.resolvers.FilePathResolver):
    """trimesh's file resolver, serving companions from inside `root` only (not just the mesh's
    own folder, so ShapeNet's `../images/` textures load), and noting why an image was refused."""

    def __init__(self, mesh_path: Path, root: Path):
        super().__init__(str(mesh_path))
        self.root = Path(root).resolve()
        self.problems: dict[str, str] = {}  # reference as written -> reason

    def absolute(self, name: str) -> Path:
        path = (Path(self.parent).resolve() / name.strip()).resolve()
        if not path.is_relative_to(self.root):
            raise InputDataError(f"{name!r} lies outside the texture root {self.root}")
        return path

    def get(self, name: str):
        data = super().get(name)
        if Path(name.strip()).suffix.lower() not in (".mtl", ".bin"):
            self.problems[name.strip()] = _image_bytes_problem(data)
            if self.problems[name.strip()]:
                raise InputDataError(self.problems[name.strip()])  # trimesh then leaves the image out
        return data


def _image_bytes_problem(data: bytes) -> str:
    """Why `data` is not a texture we can use ("" if it is): checked here because trimesh
    drops (or, on copy, crashes on) what it cannot decode without saying so."""
    try:
        im = Image.open(io.BytesIO(data))
    except Exception:  # noqa: BLE001 - whatever PIL raises, it is not an image
        return "is not an image file"
    with im:
        w, h = im.size
        if w * h > MAX_IMAGE_PIXELS:
            return f"claims {w} x {h} pixels, more than {MAX_IMAGE_PIXELS} (a decompression bomb?)"
        try:
            im.load()
        except Exception as e:  # noqa: BLE001 - truncated or corrupt data
            return f"cannot be decoded ({exception_summary(e)})"
    return ""


def declared_textures(path: Path, warnings: list[str]) -> tuple[dict[str, str], dict[str, str]]:
    """OBJ only: (material -> declared texture that does not exist, material -> declared texture
    that exists); notes missing MTL files. Call after the root check (it reads the MTL files)."""
    if path.suffix.lower() != ".obj":
        return {}, {}
    missing, present = {}, {}
    for lib in _obj_material_libraries(path):
        if not lib.is_file():
            warnings.append(f"material library {lib.name} is missing; used the default colour")
            continue
        for mat, (ref, resolved) in _mtl_textures(lib).items():
            (present if resolved.is_file() else missing)[mat] = ref
    return missing, present


def source_hash(path: str | Path, extra: tuple[Path, ...] = ()) -> str:
    """sha1 over the mesh file, every companion it references and `extra` (missing ones included)."""
    path = Path(path)
    h = hashlib.sha1()
    for f in dict.fromkeys([*source_files(path), *extra]):
        try:
            rel = os.path.relpath(f, path.parent)
        except ValueError:
            rel = str(f)
        h.update(rel.encode() + b"\0")
        h.update((sha1_file(f) if f.is_file() else "missing").encode() + b"\n")
    return h.hexdigest()
