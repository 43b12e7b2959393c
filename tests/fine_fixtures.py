"""Tiny synthetic inputs for the fine-stage tests: a textured plane atlas and a fake G-buffer."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from pointuv.data.shape import PreparedShape
from pointuv.ops.sampling import knn_interpolate
from pointuv.render.deferred import GBuffer


def plane_shape(
    resolution: int = 16, num_points: int = 48, shape_id: str = "plane", phase: float = 0.0
) -> PreparedShape:
    """A square in z = 0 whose chart covers uv [0.125, 0.875]^2, with a striped GT texture.

    The atlas is the identity map (x, y) = (u - 0.5, v - 0.5), so texel coords are exact.
    """
    r = resolution
    i, j = np.meshgrid(np.arange(r), np.arange(r), indexing="ij")
    u, v = (j + 0.5) / r, 1.0 - (i + 0.5) / r
    mask = (u > 0.125) & (u < 0.875) & (v > 0.125) & (v < 0.875)
    coord = (np.stack([u - 0.5, v - 0.5, np.zeros_like(u)], -1) * mask[..., None]).astype(np.float32)
    normal = np.zeros((r, r, 3), np.float32)
    normal[..., 2] = mask
    texture = np.stack(
        [0.1 + 0.8 * (np.sin(u * 25 + phase) > 0), 0.2 + 0.6 * v, np.full_like(u, 0.3 + 0.1 * phase)], -1
    ).astype(np.float32)
    rng = np.random.default_rng(0)
    flat = np.flatnonzero(mask.ravel())
    sel = np.sort(rng.choice(flat, num_points, replace=False))
    corners = np.array([[-0.375, -0.375, 0], [0.375, -0.375, 0], [0.375, 0.375, 0], [-0.375, 0.375, 0]], np.float32)
    return PreparedShape(
        shape_id=shape_id,
        coord=coord,
        normal=normal,
        mask=mask,
        texture=texture,
        points=coord.reshape(-1, 3)[sel],
        point_normals=normal.reshape(-1, 3)[sel],
        point_colors=texture.reshape(-1, 3)[sel],
        point_texels=np.stack([sel // r, sel % r], -1).astype(np.int64),
        vertices=corners,
        faces=np.array([[0, 1, 2], [0, 2, 3]], np.int64),
        uv=(corners[:, :2] + 0.5).astype(np.float32),
        category="toy",
    )


def knn_conditions(shape: PreparedShape) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference coarse map (3-NN of the points' GT colours) and a one-region smooth map."""
    r = shape.resolution
    m = torch.from_numpy(shape.mask)
    c = knn_interpolate(
        torch.from_numpy(shape.point_colors),
        torch.from_numpy(shape.points),
        torch.from_numpy(shape.coord.reshape(-1, 3)),
    )
    c = c.reshape(r, r, 3) * m[..., None]
    s = torch.where(m[..., None], c[m].mean(0), torch.zeros(3))
    return c.permute(2, 0, 1).contiguous(), s.permute(2, 0, 1).contiguous()


def fake_gbuffer(vertices, faces, uv, cameras, resolution) -> GBuffer:
    """An orthographic view of the plane: pixel (i, j) sees atlas (u, v) = ((j+.5)/H, 1-(i+.5)/H)
    inside [0.2, 0.8]^2, shifted by azimuth / 3600 so views differ."""
    v = len(cameras)
    i, j = torch.meshgrid(torch.arange(resolution), torch.arange(resolution), indexing="ij")
    base = torch.stack([(j + 0.5) / resolution, 1 - (i + 0.5) / resolution], -1).float()
    mask = ((base > 0.2) & (base < 0.8)).all(-1)
    uvs = torch.stack([(base + cam.azimuth / 3600.0) * mask[..., None] for cam in cameras])
    masks = mask[None].expand(v, -1, -1).clone()
    return GBuffer(
        uv=uvs,
        mask=masks,
        depth=masks.float(),
        normal=torch.zeros(v, resolution, resolution, 3),
        face_id=torch.where(masks, 0, -1),
    )


class RecordingModel(nn.Module):
    """Stand-in fine network: records its inputs and predicts a learnable constant plus a
    fixed function of x_t (so the loss has gradients and depends on the noise)."""

    def __init__(self):
        super().__init__()
        self.bias = nn.Parameter(torch.zeros(3))
        self.calls: list[dict[str, torch.Tensor | None]] = []

    def forward(self, x_t, t, shape_map, coarse_map=None, smooth_map=None, cond=None):
        self.calls.append(
            {
                "x": x_t.detach().clone(),
                "t": t.clone(),
                "coarse": None if coarse_map is None else coarse_map.detach().clone(),
                "smooth": None if smooth_map is None else smooth_map.detach().clone(),
            }
        )
        return 0.1 * x_t + self.bias[None, :, None, None]
