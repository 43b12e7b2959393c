"""The generated-sample folder: what `pointuv sample` and `pointuv bench` write and evaluation reads.

On disk, under a sample folder DIR (`pointuv sample --out DIR`, or `RUN/samples/<set>/`)::

    DIR/
      samples.json              the manifest (`write_manifest`), one schema:
                                  fingerprint   what made the textures (method, knobs, stages or
                                                checkpoints, seed); a folder holds one fingerprint
                                  checkpoint    the --checkpoint values, or null (bench: in fingerprint)
                                  data          the prepared dataset root
                                  textures      [{shape_id, sample, seed, texture, intermediates}],
                                                sorted by (shape_id, sample)
      <shape_id>/<k>.png        texture k of the shape: R x R RGB uint8 in the shape's atlas,
                                row 0 = top (the texture-space convention of `pointuv.data.shape`)
      <shape_id>/<k>/           optional extras of texture k (`pointuv sample` only):
        <name>.png                an intermediate atlas map (3, R, R) in [0, 1] (Point-UV: coarse, smooth)
        <name>.npz                any other intermediate, array under key <name> (e.g. point_colors (K, 3))
        model.obj|.mtl, texture.png, model.glb   the textured mesh (`pointuv.data.textured_mesh`)

In memory a texture is a (3, R, R) float32 tensor in [0, 1]; written through `save_png`
(rounded to the nearest of 256 levels, clipped) and read back as level / 255. Shape ids may
contain "/" and are used verbatim as sub-folders. A second layout is read (not written) for
textures made elsewhere: `DIR/<shape_id>.png` as sample 0 (`load_texture_folder`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np
import torch

from pointuv.data.shape import check_shape_id, shape_path
from pointuv.data.textured_mesh import texture_hwc
from pointuv.errors import PointUVError
from pointuv.io import atomic_save_npz, atomic_write_json, load_rgb, read_json, save_png

SAMPLES_FILE = "samples.json"


class SampleFolderError(PointUVError, ValueError):
    """A sample folder, texture or manifest that is missing or malformed (names the file)."""


# --------------------------------------------------------------------------- one texture


def texture_path(folder: str | Path, shape_id: str, sample: int) -> Path:
    """DIR/<shape_id>/<k>.png (the id checked: the path stays inside DIR)."""
    return shape_path(folder, shape_id, Path(folder) / SAMPLES_FILE) / f"{int(sample)}.png"


def extras_dir(folder: str | Path, shape_id: str, sample: int) -> Path:
    """DIR/<shape_id>/<k>/: intermediates and the textured mesh of texture k."""
    return shape_path(folder, shape_id, Path(folder) / SAMPLES_FILE) / str(int(sample))


def write_texture(folder: str | Path, shape_id: str, sample: int, texture: torch.Tensor) -> Path:
    """Write a (3, R, R) float texture in [0, 1] as DIR/<shape_id>/<k>.png (atomically)."""
    return save_png(texture_path(folder, shape_id, sample), np.clip(texture_hwc(texture), 0.0, 1.0))


def read_texture(path: str | Path) -> tuple[torch.Tensor, bool]:
    """A texture PNG -> ((3, R, R) float32 in [0, 1], had_alpha); alpha is composited onto white."""
    rgb, had_alpha = load_rgb(path)
    return torch.from_numpy(rgb.transpose(2, 0, 1).astype(np.float32) / 255.0), had_alpha


def write_intermediate(folder: Path, name: str, value: torch.Tensor, resolution: int) -> Path:
    """An atlas map (3, R, R) in [0, 1] as `<name>.png`; anything else (e.g. point colours) as `<name>.npz`."""
    if tuple(value.shape) == (3, resolution, resolution):
        return save_png(folder / f"{name}.png", texture_hwc(value))
    return atomic_save_npz(folder / f"{name}.npz", **{name: value.detach().cpu().numpy()})


# --------------------------------------------------------------------------- manifest


def manifest_entry(shape_id: str, sample: int, seed: int, intermediates: Iterable[str] = ()) -> dict:
    """One `textures` row of samples.json."""
    return {
        "shape_id": shape_id,
        "sample": int(sample),
        "seed": int(seed),
        "texture": f"{shape_id}/{int(sample)}.png",
        "intermediates": sorted(intermediates),
    }


def write_manifest(
    folder: str | Path,
    fingerprint: dict,
    entries: Iterable[dict],
    checkpoint: Sequence[str] | None = None,
    data: str | Path | None = None,
) -> Path:
    """Write DIR/samples.json (schema in the module docstring), entries sorted by (shape_id, sample)."""
    return atomic_write_json(
        Path(folder) / SAMPLES_FILE,
        {
            "fingerprint": fingerprint,
            "checkpoint": list(checkpoint) if checkpoint is not None else None,
            "data": str(data) if data is not None else None,
            "textures": sorted(entries, key=lambda e: (e["shape_id"], e["sample"])),
        },
    )


def read_manifest(folder: str | Path) -> dict | None:
    """DIR/samples.json as a dict, or None when the folder has none.

    Raises:
        SampleFolderError: the file is not valid JSON or lacks `fingerprint` / `textures`.
    """
    path = Path(folder) / SAMPLES_FILE
    if not path.is_file():
        return None
    try:
        manifest = read_json(path)
    except ValueError as e:
        raise SampleFolderError(f"{path}: not valid JSON ({e}); remove it or use another output folder") from None
    if (
        not isinstance(manifest, dict)
        or "fingerprint" not in manifest
        or not isinstance(manifest.get("textures"), list)
    ):
        raise SampleFolderError(f"{path}: not a samples manifest (needs 'fingerprint' and a 'textures' list)")
    for row in manifest["textures"]:
        check_shape_id(row.get("shape_id") if isinstance(row, dict) else None, path)
    return manifest


# --------------------------------------------------------------------------- lazy reading


class SampleTextures(Mapping):
    """A sample folder's textures, {(shape id, k): (3, R, R) float32 in [0, 1]}, each read from
    DIR/<shape_id>/<k>.png when accessed, so a paper-scale set never sits in memory whole.

    Args:
        folder: the sample folder; ids: the shapes; samples: textures per shape (k < samples).
        missing_hint: appended to the error for a missing file (how to make it).
    """

    def __init__(self, folder: str | Path, ids: Sequence[str], samples: int, missing_hint: str = ""):
        self.folder, self.ids, self.samples = Path(folder), list(ids), int(samples)
        self.missing_hint = missing_hint
        self._keys = [(sid, k) for sid in self.ids for k in range(self.samples)]
        self._key_set = set(self._keys)

    def __getitem__(self, key: tuple[str, int]) -> torch.Tensor:
        sid, k = key
        if key not in self._key_set:
            raise KeyError(key)
        path = texture_path(self.folder, sid, k)
        if not path.is_file():
            raise SampleFolderError(
                f"{path}: texture missing" + (f"; {self.missing_hint}" if self.missing_hint else "")
            )
        return read_texture(path)[0]

    def __contains__(self, key: object) -> bool:
        return key in self._key_set

    def __iter__(self) -> Iterator[tuple[str, int]]:
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)

    def per_shape(self) -> "PerShapeTextures":
        """{shape id: (samples, 3, R, R)}, also read on access (what LPIPS diversity takes)."""
        return PerShapeTextures(self)


class PerShapeTextures(Mapping):
    """{shape id: (S, 3, R, R) float32} over a `SampleTextures`, stacked on access."""

    def __init__(self, textures: SampleTextures):
        self.textures = textures

    def __getitem__(self, sid: str) -> torch.Tensor:
        return torch.stack([self.textures[(sid, k)] for k in range(self.textures.samples)])

    def __contains__(self, sid: object) -> bool:
        return sid in self.textures.ids

    def __iter__(self) -> Iterator[str]:
        return iter(self.textures.ids)

    def __len__(self) -> int:
        return len(self.textures.ids)


def load_texture_folder(
    folder: str | Path, shapes: Sequence[Any]
) -> tuple[dict[tuple[str, int], torch.Tensor], list[str]]:
    """Generated textures for `shapes` from a folder, and loading notices (alpha composited).

    Layout (per shape id): either `FOLDER/<id>/<k>.png` with k = 0, 1, ... (what this module
    writes) or `FOLDER/<id>.png` (sample 0); not both. Each PNG is R x R RGB in the shape's atlas.

    Args:
        shapes: `PreparedShape`s (shape_id, resolution).

    Raises:
        SampleFolderError: missing folder, a shape with no texture (naming the paths looked for),
            both layouts for one shape, a non-integer sample file name, or a size other than
            the atlas resolution (naming the file and the expected size).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise SampleFolderError(f"{folder}: textures folder not found")
    out: dict[tuple[str, int], torch.Tensor] = {}
    alpha: list[str] = []
    for s in shapes:
        single, multi = folder / f"{s.shape_id}.png", folder / s.shape_id
        files: list[tuple[int, Path]] = []
        if multi.is_dir():
            for p in sorted(multi.glob("*.png")):
                if not p.stem.isdigit():
                    raise SampleFolderError(
                        f"{p}: sample textures must be named <sample index>.png (0.png, 1.png, ...)"
                    )
                files.append((int(p.stem), p))
        if single.is_file():
            if files:
                raise SampleFolderError(f"{single} and {multi}/: both layouts for shape {s.shape_id!r}; keep one")
            files = [(0, single)]
        if not files:
            raise SampleFolderError(f"no texture for shape {s.shape_id!r}: expected {single} or {multi}/<sample>.png")
        for k, p in files:
            tex, had_alpha = read_texture(p)
            if tuple(tex.shape[1:]) != (s.resolution, s.resolution):
                raise SampleFolderError(
                    f"{p}: texture is {tex.shape[2]}x{tex.shape[1]}, the atlas of shape "
                    f"{s.shape_id!r} is {s.resolution}x{s.resolution}; write textures at the "
                    "prepared resolution (data.resolution)"
                )
            if had_alpha:
                alpha.append(str(p.relative_to(folder)))
            out[(s.shape_id, k)] = tex
    notices = (
        [
            f"{folder}: {len(alpha)} texture(s) with alpha composited onto white: "
            + ", ".join(alpha[:5])
            + (" ..." if len(alpha) > 5 else "")
        ]
        if alpha
        else []
    )
    return out, notices


def extra_texture_entries(folder: str | Path, ids: Sequence[str]) -> list[str]:
    """Entries of a texture folder that belong to none of `ids` (a train shape, an unknown id):
    `<x>.png` files and `<x>/` folders of `<k>.png`, named by their path relative to `folder`
    without the extension, sorted. Shape ids may contain '/' (`chair/chair_000`)."""
    folder = Path(folder)
    wanted = set(ids)
    extra = set()
    for p in folder.rglob("*.png"):
        rel = p.relative_to(folder).with_suffix("")
        single = rel.as_posix()
        owner = rel.parent.as_posix() if p.stem.isdigit() and rel.parent != Path(".") else None
        if single in wanted or owner in wanted:
            continue
        if any(single.startswith(i + "/") for i in wanted):
            continue  # a file inside a wanted shape's folder (checked on loading)
        extra.add(owner if owner is not None and not (folder / f"{owner}.png").is_file() else single)
    return sorted(extra)
