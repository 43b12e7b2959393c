"""The fine stage's rendering loss (paper supplement, "Unconditional Texture Generation").

Per training shape, 4 random views (azimuth U[0, 360), elevation U[0, 30), the protocol
camera) are rendered at 1024 x 1024 with the predicted and the GT texture, both dilated 3 x 3
outside the chart mask first; a 224 x 224 patch inside the object's image-space bounding box
is cut from each, and the loss is the L1 distance between the patches.

Rendering is deferred (`pointuv.render.deferred`): a patch is a crop of a `GBuffer`, and
rendering a texture through it is a differentiable bilinear lookup. Ray casting a
1024 x 1024 G-buffer is what costs (about a second per view on a CPU core), and the geometry
never changes, so `RenderBank` casts it once per shape and view and keeps only patches:
for each shape a fixed, seeded set of `views` random views, and in each view `crops`
random patches (together `views * crops` patches); a training step draws 4 distinct patches
from the bank. The authors' code does the same when per-shape cameras are supplied (it draws
4 of the fixed Blender views per step); without them it draws fresh views every step, which
`RenderBank(views=0)` reproduces exactly, at the cost of 4 full casts per shape and step.

Memory: a patch keeps its G-buffer crop (uv, mask, depth, normal, face_id: 33 bytes a
pixel), so a bank costs views * crops * crop^2 * 33 bytes per shape: 53 MB at the paper's
sizes with the default 8 x 4 patches, 4.3 MB at the toy config's 128 / 64. Banks live in an
LRU of `max_shapes` shapes, and with `cache_dir` also on disk, content-addressed by the atlas
mesh and every bank parameter.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from pointuv.config import FineConfig
from pointuv.data.shape import PreparedShape
from pointuv.errors import SettingError
from pointuv.io import atomic_save_npz, content_hash, sha1_array
from pointuv.render.camera import Camera
from pointuv.render.deferred import GBuffer, dilate_outside_mask, render_texture
from pointuv.render.gbuffer import compute_gbuffer
from pointuv.seeds import render_bank_seed

MAX_ELEVATION_DEG = 30.0
GBUFFER_FIELDS = ("uv", "mask", "depth", "normal", "face_id")

# (vertices (V,3), faces (F,3), uv (V,2), cameras, resolution) -> GBuffer of len(cameras) views.
GBufferFn = Callable[[np.ndarray, np.ndarray, np.ndarray, list[Camera], int], GBuffer]


def raycast_gbuffer(
    vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, cameras: list[Camera], resolution: int
) -> GBuffer:
    """The evaluation G-buffer (`pointuv.render.gbuffer.compute_gbuffer`, ray-cast backend)."""
    return compute_gbuffer(vertices, faces, uv, cameras, resolution, backend="raycast")


def random_cameras(n: int, generator: torch.Generator) -> list[Camera]:
    """n protocol cameras: azimuth U[0, 360), elevation U[0, 30) degrees, drawn from `generator`."""
    u = torch.rand(n, 2, generator=generator, dtype=torch.float64)
    return [Camera(azimuth=float(a) * 360.0, elevation=float(e) * MAX_ELEVATION_DEG) for a, e in u]


def crop_origins(mask: torch.Tensor, crop: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """Admissible top-left corners of a crop x crop patch "inside the object's bounding box".

    Per axis, with the mask's bounding box [lo, hi): if the box is at least `crop` long the
    patch lies inside it (origin in [lo, hi - crop]); otherwise the patch covers the whole box
    (origin in [hi - crop, lo]), clamped to the image. An empty mask admits any origin.

    Args:
        mask: (H, W) bool, the pixels that see the mesh.

    Returns:
        ((row_min, row_max), (col_min, col_max)), inclusive.
    """
    out = []
    for axis in (1, 0):  # rows: reduce over columns; cols: reduce over rows
        full = mask.shape[1 - axis]
        if crop > full:
            raise SettingError(f"render crop {crop} exceeds the render resolution {full}")
        hit = torch.nonzero(mask.any(dim=axis)).flatten()
        if hit.numel() == 0:
            out.append((0, full - crop))
            continue
        lo, hi = int(hit[0]), int(hit[-1]) + 1
        if hi - lo >= crop:
            out.append((lo, hi - crop))
        else:
            out.append((max(0, hi - crop), min(lo, full - crop)))
    return out[0], out[1]


def crop_gbuffer(gb: GBuffer, view: int, row: int, col: int, crop: int) -> GBuffer:
    """One view's crop x crop window starting at (row, col), as a 1-view GBuffer."""
    rs, cs = slice(row, row + crop), slice(col, col + crop)
    return GBuffer(*(getattr(gb, k)[view : view + 1, rs, cs].clone() for k in GBUFFER_FIELDS))


def cat_gbuffers(gbs: Sequence[GBuffer]) -> GBuffer:
    """Concatenate G-buffers of equal resolution along the view axis."""
    return GBuffer(*(torch.cat([getattr(g, k) for g in gbs]) for k in GBUFFER_FIELDS))


def random_patches(
    shape: PreparedShape,
    cameras: Sequence[Camera],
    crops_per_view: int,
    resolution: int,
    crop: int,
    generator: torch.Generator,
    gbuffer_fn: GBufferFn,
) -> GBuffer:
    """Render `cameras` at `resolution` and cut `crops_per_view` random patches from each.

    Views are cast one at a time, so peak memory is one full G-buffer.

    Returns:
        GBuffer of len(cameras) * crops_per_view patches (crop x crop), view-major.
    """
    patches = []
    for cam in cameras:
        gb = gbuffer_fn(shape.vertices, shape.faces, shape.uv, [cam], resolution)
        (r0, r1), (c0, c1) = crop_origins(gb.mask[0], crop)
        for _ in range(crops_per_view):
            r = int(torch.randint(r0, r1 + 1, (1,), generator=generator))
            c = int(torch.randint(c0, c1 + 1, (1,), generator=generator))
            patches.append(crop_gbuffer(gb, 0, r, c, crop))
    return cat_gbuffers(patches)


def _qualified_name(fn: Callable) -> str:
    """module.qualname of a function, or of a callable object's class (part of cache keys)."""
    obj = fn if hasattr(fn, "__qualname__") else type(fn)
    return f"{obj.__module__}.{obj.__qualname__}"


class RenderBank:
    """Per-shape patches of the rendering loss (see the module docstring).

    Args:
        views: fixed random views per shape; 0 = fresh views at every draw (the paper's
            procedure, no caching).
        crops: patches cut from each view.
        resolution: render side (paper 1024).
        crop: patch side (paper 224).
        seed: bank seed; a shape's views depend only on (seed, shape id).
        gbuffer_fn: G-buffer renderer (default: the evaluation ray caster).
        cache_dir: optional folder of per-shape bank files (atomic, content-addressed).
        max_shapes: shapes kept in memory (least recently used are evicted).
    """

    def __init__(
        self,
        views: int,
        crops: int,
        resolution: int,
        crop: int,
        *,
        seed: int = 0,
        gbuffer_fn: GBufferFn | None = None,
        cache_dir: str | Path | None = None,
        max_shapes: int = 256,
    ):
        if views < 0 or crops < 1:
            raise SettingError(f"RenderBank: need views >= 0 and crops >= 1, got views={views}, crops={crops}")
        if not 1 <= crop <= resolution:
            raise SettingError(f"RenderBank: crop {crop} must be in [1, resolution={resolution}]")
        self.views, self.crops, self.resolution, self.crop, self.seed = views, crops, resolution, crop, seed
        self.gbuffer_fn = gbuffer_fn or raycast_gbuffer
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.max_shapes = max_shapes
        self._banks: OrderedDict[tuple[str, str], GBuffer] = OrderedDict()

    @classmethod
    def from_config(cls, cfg: FineConfig, **kwargs) -> "RenderBank":
        """Bank sized by `cfg.render_bank_views`, `render_bank_crops`, `render_resolution`, `render_crop`."""
        return cls(cfg.render_bank_views, cfg.render_bank_crops, cfg.render_resolution, cfg.render_crop, **kwargs)

    @property
    def size(self) -> int:
        """Patches per shape (0 in fresh-view mode)."""
        return self.views * self.crops

    def patches(self, shape: PreparedShape) -> GBuffer:
        """Every bank patch of `shape`: GBuffer (views * crops, crop, crop), built on first use."""
        if self.views == 0:
            raise ValueError("RenderBank(views=0) draws fresh views and keeps no patches")
        key = (shape.shape_id, str(shape.root))
        if key in self._banks:
            self._banks.move_to_end(key)
            return self._banks[key]
        bank = self._load(shape) if self.cache_dir is not None else None
        if bank is None:
            g = torch.Generator().manual_seed(render_bank_seed(shape.shape_id, self.seed))
            bank = random_patches(
                shape, random_cameras(self.views, g), self.crops, self.resolution, self.crop, g, self.gbuffer_fn
            )
            if self.cache_dir is not None:
                self._save(shape, bank)
        self._banks[key] = bank
        while len(self._banks) > self.max_shapes:
            self._banks.popitem(last=False)
        return bank

    def draw(self, shape: PreparedShape, n: int, generator: torch.Generator) -> GBuffer:
        """n patches for one training step: distinct bank patches, or n fresh views.

        Args:
            generator: the step's randomness (which patches; in fresh mode also the views and crops).

        Returns:
            GBuffer (n, crop, crop).
        """
        if self.views == 0:
            return random_patches(
                shape, random_cameras(n, generator), 1, self.resolution, self.crop, generator, self.gbuffer_fn
            )
        bank = self.patches(shape)
        if n > self.size:
            raise SettingError(f"RenderBank: cannot draw {n} distinct patches from a bank of {self.size}")
        idx = torch.randperm(self.size, generator=generator)[:n]
        return GBuffer(*(getattr(bank, k)[idx] for k in GBUFFER_FIELDS))

    # -- disk cache --------------------------------------------------------------------

    def _cache_path(self, shape: PreparedShape) -> Path:
        spec = {
            "v": sha1_array(shape.vertices),
            "f": sha1_array(shape.faces),
            "uv": sha1_array(shape.uv),
            "id": shape.shape_id,
            "views": self.views,
            "crops": self.crops,
            "resolution": self.resolution,
            "crop": self.crop,
            "seed": self.seed,
            "renderer": _qualified_name(self.gbuffer_fn),
        }
        key = content_hash(spec, 20)
        return self.cache_dir / f"{key}.npz"

    def _load(self, shape: PreparedShape) -> GBuffer | None:
        path = self._cache_path(shape)
        if not path.is_file():
            return None
        with np.load(path) as z:
            return GBuffer(*(torch.from_numpy(z[k]) for k in GBUFFER_FIELDS))

    def _save(self, shape: PreparedShape, bank: GBuffer) -> None:
        atomic_save_npz(self._cache_path(shape), **{k: getattr(bank, k).numpy() for k in GBUFFER_FIELDS})


def rendering_loss(
    pred_x0: torch.Tensor, x0: torch.Tensor, mask: torch.Tensor, patches: Sequence[GBuffer]
) -> torch.Tensor:
    """L_render = mean |render(pred) - render(GT)| over the drawn patches (supplement eq. 9).

    Args:
        pred_x0: (B, 3, R, R) float, predicted texture in [-1, 1] (gradient flows here).
        x0: (B, 3, R, R) float, GT texture in [-1, 1] (no gradient).
        mask: (B, 1, R, R) chart mask.
        patches: B G-buffers, patches[b] with V_b views of shape b, on x0's device.

    Returns:
        (B,): per sample, the mean absolute difference over every pixel and channel of its
        rendered patches (background pixels are 1.0 in both and add 0).
    """
    if len(patches) != pred_x0.shape[0]:
        raise ValueError(f"rendering_loss: {len(patches)} patch sets for a batch of {pred_x0.shape[0]}")
    pred = dilate_outside_mask((pred_x0 + 1.0) / 2.0, mask)
    gt = dilate_outside_mask((x0.detach() + 1.0) / 2.0, mask)
    losses = [
        (render_texture(pred[b : b + 1], gb) - render_texture(gt[b : b + 1], gb)).abs().mean()
        for b, gb in enumerate(patches)
    ]
    return torch.stack(losses)
