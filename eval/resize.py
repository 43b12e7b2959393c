"""Renders -> extractor input: 8-bit quantisation (PNG) and the protocol's resize to 299 x 299.

`quantize` is exactly what writing the render as PNG does (`pointuv.io.save_png`): round half to
even of 255 x value in float64, clipped to [0, 255]. Features are always computed from these
8-bit images, so a render evaluated in memory gives the same numbers as its PNG on disk.

Resize modes (the protocol's `resize`):
  * "clean": clean-fid 0.1.35's default (`make_resizer("PIL", False, "bicubic", (299, 299))`):
    each channel converted to a float32 PIL image (mode "F"), resized with PIL bicubic, clipped
    to [0, 255] and kept as float32 (no quantisation after the resize).
  * "legacy": the TF1 bilinear resize that torch-fidelity's Inception applies to uint8 input
    (`interpolate_bilinear_2d_like_tensorflow1x`, align_corners=False), on float32.
"""

from __future__ import annotations

import numpy as np
import torch
from PIL import Image

from pointuv.errors import InputDataError, SettingError

RESIZE_MODES = ("clean", "legacy")


def quantize(images: torch.Tensor) -> torch.Tensor:
    """Float images in [0, 1] (any shape, any float dtype) -> uint8, as `save_png` writes them."""
    x = images.detach().to(torch.float64, copy=True)
    return x.mul_(255.0).round_().clamp_(0, 255).to(torch.uint8)


def _as_nhwc_uint8(images: np.ndarray | torch.Tensor) -> np.ndarray:
    """(N, 3, H, W) uint8 tensor or (N, H, W, 3) uint8 array -> (N, H, W, 3) uint8 array."""
    if isinstance(images, torch.Tensor):
        if images.dtype != torch.uint8 or images.dim() != 4 or images.shape[1] != 3:
            raise InputDataError(f"expected a (N, 3, H, W) uint8 tensor, got {tuple(images.shape)} {images.dtype}")
        return images.permute(0, 2, 3, 1).contiguous().cpu().numpy()
    a = np.asarray(images)
    if a.dtype != np.uint8 or a.ndim != 4 or a.shape[-1] != 3:
        raise InputDataError(f"expected a (N, H, W, 3) uint8 array, got {a.shape} {a.dtype}")
    return a


def resize_clean(images: np.ndarray | torch.Tensor, size: int = 299) -> torch.Tensor:
    """clean-fid "clean" resize.

    Args:
        images: (N, 3, H, W) uint8 tensor or (N, H, W, 3) uint8 array.

    Returns:
        (N, 3, size, size) float32 tensor with values in [0, 255] (not quantised).
    """
    hwc = _as_nhwc_uint8(images)
    out = np.empty((len(hwc), 3, size, size), np.float32)
    for i, im in enumerate(hwc):
        for c in range(3):
            ch = Image.fromarray(im[:, :, c].astype(np.float32), mode="F")
            out[i, c] = np.asarray(ch.resize((size, size), resample=Image.BICUBIC)).clip(0, 255)
    return torch.from_numpy(out)


def resize_legacy(images: np.ndarray | torch.Tensor, size: int = 299) -> torch.Tensor:
    """torch-fidelity's TF1-compatible bilinear resize (what its Inception does to uint8 input).

    Returns:
        (N, 3, size, size) float32 tensor in [0, 255].
    """
    # deferred: torch-fidelity loads torchvision (~2 s); the protocol, which imports this module, needs
    # it only when a view is resized this way
    from torch_fidelity.interpolate_compat_tensorflow import interpolate_bilinear_2d_like_tensorflow1x

    x = torch.from_numpy(_as_nhwc_uint8(images)).permute(0, 3, 1, 2).to(torch.float32)
    return interpolate_bilinear_2d_like_tensorflow1x(x, size=(size, size), align_corners=False)


def resize_for_features(images: np.ndarray | torch.Tensor, mode: str, size: int = 299) -> torch.Tensor:
    """The protocol's resize: "clean" or "legacy" -> (N, 3, size, size) float32 in [0, 255]."""
    if mode == "clean":
        return resize_clean(images, size)
    if mode == "legacy":
        return resize_legacy(images, size)
    raise SettingError(f"unknown resize mode {mode!r}; choose one of {RESIZE_MODES}")
