"""Protocol renders: textures on a prepared mesh, seen from the protocol's cameras.

`render_views` gives float renders (B, V, 3, H, W) through cached dense G-buffers;
`ViewLookup` gives the same images as 8 bits from the covered pixels only (what the feature
extractor sees). `real_texture` and `fake_texture` apply the protocol's texture rules
(`Protocol.prepare_real` / `prepare_fake`) to a shape's GT and to a generated texture: every
render path (bench render sets, features, LPIPS, `pointuv evaluate`) goes through them, so
`authors-v1` is evaluated their way everywhere. `EvalInputError` is the evaluation's input
error, raised by every stage.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from eval.cache import EvalCache
from eval.protocol import Protocol, get_protocol
from eval.resize import quantize
from pointuv.data.shape import TEXTURE_HOM_FILE, PreparedShape, load_texture_hom
from pointuv.errors import PointUVError
from pointuv.render.camera import Camera
from pointuv.render.deferred import render_texture, uv_to_grid
from pointuv.render.gbuffer import SparseView, compute_gbuffer, sparse_gbuffer


class EvalInputError(PointUVError, ValueError):
    """Textures or images that cannot be evaluated (the message names the item and the fix)."""


def _gbuffer(shape: PreparedShape, cameras: Sequence[Camera], protocol: Protocol, cache: EvalCache):
    return compute_gbuffer(
        shape.vertices, shape.faces, shape.uv, cameras, protocol.resolution, protocol.gbuffer_backend, cache.gbuffer_dir
    )


class ViewLookup:
    """Protocol images of one mesh from one camera set, straight to 8 bits.

    Holds the covered pixels of the views (`pointuv.render.gbuffer.sparse_gbuffer`) with their
    `grid_sample` coordinates, built once and reused for every texture rendered through them
    (the real one and each generated sample).
    """

    def __init__(self, views: Sequence[SparseView], resolution: int):
        self.resolution = resolution
        self.pix = [torch.from_numpy(v.pix) for v in views]
        self.counts = [len(v.pix) for v in views]
        self.grid = uv_to_grid(torch.from_numpy(np.concatenate([v.uv for v in views]))).reshape(1, 1, -1, 2)

    @classmethod
    def of_shape(
        cls, shape: PreparedShape, cameras: Sequence[Camera], protocol: Protocol, cache_dir: str | Path | None = None
    ) -> "ViewLookup":
        views = sparse_gbuffer(
            shape.vertices, shape.faces, shape.uv, cameras, protocol.resolution, protocol.gbuffer_backend, cache_dir
        )
        return cls(views, protocol.resolution)

    def render_uint8(self, texture: torch.Tensor, background: float) -> torch.Tensor:
        """(3, R, R) float32 texture -> (V, 3, H, W) uint8 protocol images.

        Equal to `quantize(render_texture(texture[None], gbuffer, background)[0])` for the
        dense G-buffer of the same views (same uv, same `grid_sample`), computed on the covered
        pixels only.
        """
        vals = F.grid_sample(texture[None], self.grid, mode="bilinear", padding_mode="border", align_corners=False)
        vals = quantize(vals[0, :, 0])
        bg = quantize(torch.tensor(float(background)))
        n = self.resolution * self.resolution
        out = torch.full((len(self.pix), 3, n), int(bg), dtype=torch.uint8)
        for i, (pix, chunk) in enumerate(zip(self.pix, vals.split(self.counts, dim=1))):
            out[i][:, pix] = chunk
        return out.reshape(len(self.pix), 3, self.resolution, self.resolution)


def check_texture(shape: PreparedShape, texture: torch.Tensor, what: str) -> torch.Tensor:
    r = shape.resolution
    if not isinstance(texture, torch.Tensor):
        texture = torch.as_tensor(np.asarray(texture))
    if texture.dim() != 3 or tuple(texture.shape) != (3, r, r):
        raise EvalInputError(
            f"{what}: texture must be (3, {r}, {r}) to match the atlas of shape "
            f"{shape.shape_id!r}, got {tuple(texture.shape)}"
        )
    if not texture.is_floating_point():
        raise EvalInputError(f"{what}: texture must be float in [0, 1], got {texture.dtype}")
    if not torch.isfinite(texture).all():
        raise EvalInputError(f"{what}: texture has NaN or infinite values")
    return texture.detach().to(torch.float32).cpu()


def real_texture(shape: PreparedShape, protocol: Protocol) -> torch.Tensor:
    """The texture a shape's real render uses: (3, R, R) float32 in [0, 1].

    The prepared GT, or its dilated twin (`texture_hom.png`, `pointuv.data.shape.load_texture_hom`)
    where the protocol asks for it and the shape has one (`Protocol.prepare_real`). The twin is
    read only then, so pointuv-v1 never touches it.
    """
    gt = shape.texture_tensor()
    if (
        protocol.real_texture != "gt_dilated"
        or shape.root is None
        or not (Path(shape.root) / TEXTURE_HOM_FILE).is_file()
    ):
        return protocol.prepare_real(gt)
    hom = torch.from_numpy(np.ascontiguousarray(load_texture_hom(shape.root).transpose(2, 0, 1)))
    if tuple(hom.shape) != tuple(gt.shape):
        raise EvalInputError(
            f"{Path(shape.root) / TEXTURE_HOM_FILE}: dilated GT is {tuple(hom.shape)}, the atlas "
            f"texture of shape {shape.shape_id!r} is {tuple(gt.shape)}"
        )
    return protocol.prepare_real(gt, hom)


def fake_texture(shape: PreparedShape, texture: torch.Tensor, protocol: Protocol) -> torch.Tensor:
    """A generated (3, R, R) texture as the protocol renders it (`Protocol.prepare_fake` with
    the shape's chart mask): unchanged under "raw", masked + dilated once under "mask_dilate"."""
    return protocol.prepare_fake(texture, shape.mask_tensor())


def render_views(
    shape: PreparedShape,
    textures: torch.Tensor,
    protocol: Protocol | None = None,
    *,
    role: str = "fake",
    samples: Sequence[int] | None = None,
    cache_dir: str | Path | None = None,
) -> torch.Tensor:
    """Protocol renders of textures on one mesh.

    Args:
        shape: the prepared mesh (atlas vertices, faces, uv).
        textures: (B, 3, R, R) float in [0, 1], B textures in the shape's atlas.
        protocol: default pointuv-v1.
        role: "fake" (generated) or "real" (GT) cameras.
        samples: sample index of each texture (default 0..B-1); only matters for unpaired cameras.
        cache_dir: G-buffer cache folder (None = none).

    Returns:
        (B, V, 3, H, W) float32 in [0, 1], unquantised (`eval.resize.quantize` gives the PNG levels).
    """
    protocol = protocol or get_protocol()
    if textures.dim() != 4:
        raise EvalInputError(f"textures must be (B, 3, R, R), got {tuple(textures.shape)}")
    samples = list(range(len(textures))) if samples is None else list(samples)
    if len(samples) != len(textures):
        raise EvalInputError(f"{len(samples)} sample indices for {len(textures)} textures")
    tex = torch.stack(
        [check_texture(shape, t, f"shape {shape.shape_id!r} texture {i}") for i, t in enumerate(textures)]
    )
    cache = EvalCache(cache_dir)
    out = torch.empty(len(tex), protocol.views, 3, protocol.resolution, protocol.resolution)
    by_stream: dict[str, list[int]] = defaultdict(list)
    for i, s in enumerate(samples):
        by_stream[protocol.camera_stream(role, s)].append(i)
    for idx in by_stream.values():
        cams = protocol.cameras(shape.shape_id, role, samples[idx[0]])
        out[idx] = render_texture(tex[idx], _gbuffer(shape, cams, protocol, cache), protocol.background)
    return out
