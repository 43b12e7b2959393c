"""Per-texel colours -> atlas image, shared by the baselines that colour texels directly.

PVD-Tex and Texture Fields produce one colour per valid texel; the atlas they return is
finished the way the GT texture is (`pointuv.data.transfer.dilate`, `data.dilate` rings
beyond the charts), so the renderer's bilinear lookups at chart borders treat generated and
GT textures alike.
"""

from __future__ import annotations

import numpy as np
import torch

from pointuv.data.shape import PreparedShape
from pointuv.data.transfer import dilate
from pointuv.errors import InputDataError


def valid_texels(shape: PreparedShape) -> np.ndarray:
    """(M,) int64 flat row-major indices of the shape's valid texels.

    Raises:
        InputDataError: naming the shape, if its mask has no valid texel.
    """
    idx = np.flatnonzero(shape.mask.reshape(-1))
    if idx.size == 0:
        raise InputDataError(f"{shape.shape_id}: atlas mask has no valid texel")
    return idx


def texels_to_atlas(
    rgb: np.ndarray | torch.Tensor, texels: np.ndarray, mask: np.ndarray, dilate_texels: int
) -> torch.Tensor:
    """Write per-texel colours into the atlas, then dilate beyond the mask like the GT.

    Args:
        rgb: (M, 3) float colours of the texels `texels` (clamped to [0, 1]).
        texels: (M,) int flat row-major indices of valid texels.
        mask: (R, R) bool chart mask.
        dilate_texels: rings grown beyond the mask (`data.dilate`); texels beyond stay 0.

    Returns:
        (3, R, R) float32 in [0, 1] on the CPU, equal to the clamped `rgb` at `texels`.
    """
    r = mask.shape[0]
    rgb = rgb.detach().float().cpu().numpy() if torch.is_tensor(rgb) else np.asarray(rgb, np.float32)
    tex = np.zeros((r * r, 3), np.float32)
    tex[texels] = np.clip(rgb, 0.0, 1.0)
    tex = dilate(tex.reshape(r, r, 3), mask, dilate_texels)
    return torch.from_numpy(np.ascontiguousarray(tex.transpose(2, 0, 1))).clamp(0.0, 1.0)
