"""Deferred texture rendering: a texture seen through a precomputed G-buffer.

The geometry of a mesh never changes between its real and generated renders, nor between
the many textures a sweep renders, so rasterisation happens once per (mesh, view) into a
`GBuffer` (see `pointuv.render.gbuffer`) and rendering a texture is a bilinear lookup.
The lookup is differentiable in the texture, which is what the fine stage's rendering
loss needs.

Bilinear lookups at chart borders blend in texels just outside the chart mask, so the
textures a lookup reads are finished the same way everywhere they are compared: a 3 x 3
dilation outside the mask (`dilate_outside_mask`, the rendering loss) or the authors'
mask-then-dilate (`mask_and_dilate`, the fine sampler's "mask_dilate" output and the
evaluation protocol's fake textures).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass
class GBuffer:
    """Per-pixel surface attributes for V views of one mesh (float32, CPU or any device).

    Attributes:
        uv: (V, H, W, 2) float32 atlas coordinate (u, v) in [0, 1], v up; 0 where not mask.
        mask: (V, H, W) bool, pixel sees the mesh.
        depth: (V, H, W) float32 camera-space distance along the view axis; 0 where not mask.
        normal: (V, H, W, 3) float32 world-space unit normal; 0 where not mask.
        face_id: (V, H, W) int64 triangle index, -1 where not mask.
    """

    uv: torch.Tensor
    mask: torch.Tensor
    depth: torch.Tensor
    normal: torch.Tensor
    face_id: torch.Tensor

    @property
    def num_views(self) -> int:
        return int(self.uv.shape[0])

    @property
    def resolution(self) -> tuple[int, int]:
        return int(self.uv.shape[1]), int(self.uv.shape[2])

    def to(self, device: torch.device | str) -> "GBuffer":
        return GBuffer(*(getattr(self, k).to(device) for k in ("uv", "mask", "depth", "normal", "face_id")))


def uv_to_grid(uv: torch.Tensor) -> torch.Tensor:
    """Atlas (u, v), v up, -> `grid_sample` coordinates (x, y) in [-1, 1], y down.

    With align_corners=False, u = (j + 0.5) / R lands exactly on texel column j's centre.
    """
    return torch.stack([uv[..., 0] * 2.0 - 1.0, 1.0 - uv[..., 1] * 2.0], dim=-1)


def render_texture(texture: torch.Tensor, gbuffer: GBuffer, background: float = 1.0) -> torch.Tensor:
    """Render textures through a G-buffer: unlit bilinear lookup, no mipmaps, no antialiasing.

    Args:
        texture: (B, 3, R, R) float in [0, 1] (any float dtype, any device), the atlas images.
            B textures of the same mesh; each is rendered in every view.
        gbuffer: V views of that mesh (same device as `texture`).
        background: value of pixels that see no surface (paper protocol: white = 1.0).

    Returns:
        (B, V, 3, H, W) tensor, same dtype as `texture`; differentiable in `texture`.
    """
    if texture.dim() != 4 or texture.shape[1] != 3:
        raise ValueError(f"texture must be (B, 3, R, R), got {tuple(texture.shape)}")
    b = texture.shape[0]
    v, h, w = gbuffer.mask.shape
    grid = uv_to_grid(gbuffer.uv.to(texture.dtype)).reshape(1, v * h, w, 2).expand(b, -1, -1, -1)
    img = F.grid_sample(texture, grid, mode="bilinear", padding_mode="border", align_corners=False)
    img = img.reshape(b, 3, v, h, w).permute(0, 2, 1, 3, 4)
    mask = gbuffer.mask.to(texture.device)[None, :, None]
    return torch.where(mask, img, torch.full_like(img, background))


def dilate_outside_mask(texture: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """3 x 3 max-pool dilation applied only outside the chart mask (the authors' choice).

    Bilinear lookups at chart borders blend in texels just outside the mask; dilating both
    textures the same way keeps those pixels comparable.

    Args:
        texture: (B, 3, R, R) float in [0, 1].
        mask: (B, 1, R, R) float or bool, 1 = inside a chart.

    Returns:
        (B, 3, R, R), equal to `texture` inside the mask; differentiable.
    """
    m = mask.to(torch.bool)
    return torch.where(m, texture, F.max_pool2d(texture, kernel_size=3, stride=1, padding=1))


def mask_and_dilate(texture: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The authors' finishing of a generated texture: texture x mask, then one 3 x 3 max
    dilation written outside the mask (cv2.dilate with a 3 x 3 ones kernel, one iteration).

    Off-chart texels next to a chart take the per-channel maximum of their on-chart
    neighbours; the others are 0. Idempotent, and commutes with any monotone per-texel
    quantisation (so dilating before or after writing 8-bit PNG levels agrees).

    Args:
        texture: (B, 3, R, R) float in [0, 1].
        mask: (B, 1, R, R) float or bool, 1 = inside a chart.

    Returns:
        (B, 3, R, R): `texture` inside the mask.
    """
    m = mask.to(texture.dtype)
    return dilate_outside_mask(texture * m, m)
