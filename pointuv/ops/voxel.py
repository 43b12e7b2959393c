"""Point <-> voxel transfer of PVCNN (Liu et al. 2019) in pure PyTorch.

Exact equivalents of PVD's CUDA kernels `avg_voxelize` and `trilinear_devoxelize` and of
PVCNN's `Voxelization` module. Everything that depends only on point positions (voxel of
each point, the 8 corners and trilinear weights) is computed once in a `VoxelGrid`, because
a mesh's points never move while its colours are denoised over hundreds of steps.

Layouts: positions (B, N, 3) float; features (B, C, N); grids (B, C, r, r, r) indexed
[x, y, z], flat voxel index x * r^2 + y * r + z (the kernels' order).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pointuv.errors import SettingError


def normalize_voxel_coords(xyz: torch.Tensor, resolution: int, eps: float = 0.0) -> torch.Tensor:
    """PVCNN's normalisation into voxel units.

    Centre the points, divide by twice the largest distance from the centre (+ eps), add 0.5
    (so the cloud fits the unit cube), scale to r and clamp to [0, r - 1].

    Args:
        xyz: (B, N, 3) float positions.
    Returns:
        (B, N, 3) float continuous voxel coordinates in [0, r - 1].
    """
    centred = xyz - xyz.mean(dim=1, keepdim=True)
    radius = centred.norm(dim=2, keepdim=True).amax(dim=1, keepdim=True)
    unit = centred / (radius * 2.0 + eps) + 0.5
    return torch.clamp(unit * resolution, 0, resolution - 1)


def voxel_indices(norm_coords: torch.Tensor, resolution: int) -> torch.Tensor:
    """Flat voxel index of each point, rounding to the nearest voxel (half to even, as torch.round).

    Args:
        norm_coords: (B, N, 3) from `normalize_voxel_coords`.
    Returns:
        (B, N) int64 in [0, r^3).
    """
    v = torch.round(norm_coords).long()
    return (v[..., 0] * resolution + v[..., 1]) * resolution + v[..., 2]


def avg_voxelize(features: torch.Tensor, voxel_idx: torch.Tensor, resolution: int) -> torch.Tensor:
    """Average the features of the points falling in each voxel (empty voxels are 0).

    Args:
        features: (B, C, N) float.
        voxel_idx: (B, N) int64 flat voxel indices.
    Returns:
        (B, C, r, r, r) float, differentiable in `features`.
    """
    b, c, n = features.shape
    r3 = resolution**3
    sums = features.new_zeros(b, c, r3).scatter_add_(2, voxel_idx[:, None, :].expand(b, c, n), features)
    counts = features.new_zeros(b, 1, r3).scatter_add_(2, voxel_idx[:, None, :], features.new_ones(b, 1, n))
    return (sums / counts.clamp_min(1.0)).view(b, c, resolution, resolution, resolution)


def trilinear_corners(norm_coords: torch.Tensor, resolution: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The 8 voxel corners around each point and their trilinear weights.

    The lower corner is floor(x); the upper one is floor(x) + 1 where the fractional part is
    positive and floor(x) otherwise (the kernel's rule; it keeps x = r - 1 inside the grid).

    Args:
        norm_coords: (B, N, 3) continuous voxel coordinates in [0, r - 1].
    Returns:
        corner_idx (B, 8, N) int64 flat indices and weights (B, 8, N) float summing to 1 over
        the corners, corner order (x, y, z) bits 000, 001, ..., 111 with z fastest.
    """
    lo_f = torch.floor(norm_coords)
    frac = norm_coords - lo_f
    lo = lo_f.long()
    hi = torch.where(frac > 0, lo + 1, lo)
    idx, w = [], []
    for bx in (0, 1):
        x, wx = (hi[..., 0], frac[..., 0]) if bx else (lo[..., 0], 1 - frac[..., 0])
        for by in (0, 1):
            y, wy = (hi[..., 1], frac[..., 1]) if by else (lo[..., 1], 1 - frac[..., 1])
            for bz in (0, 1):
                z, wz = (hi[..., 2], frac[..., 2]) if bz else (lo[..., 2], 1 - frac[..., 2])
                idx.append((x * resolution + y) * resolution + z)
                w.append(wx * wy * wz)
    return torch.stack(idx, dim=1), torch.stack(w, dim=1)


def trilinear_devoxelize(grid: torch.Tensor, corner_idx: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Trilinear interpolation of a voxel grid at the points.

    Args:
        grid: (B, C, r, r, r) float.
        corner_idx, weights: (B, 8, N) from `trilinear_corners`.
    Returns:
        (B, C, N) float, differentiable in `grid`.
    """
    b, c = grid.shape[:2]
    flat = grid.reshape(b, c, -1)
    n = corner_idx.shape[2]
    w = weights.to(grid.dtype)
    out = None
    for k in range(8):
        term = flat.gather(2, corner_idx[:, k : k + 1, :].expand(b, c, n)) * w[:, k : k + 1, :]
        out = term if out is None else out + term
    return out


@dataclass(frozen=True, eq=False)  # tensor fields: compare explicitly, hash by identity
class VoxelGrid:
    """Where a fixed point cloud lands in an r^3 grid: everything PVConv needs except features.

    Attributes:
        resolution: r.
        norm_coords: (B, N, 3) float continuous voxel coordinates in [0, r - 1].
        voxel_idx: (B, N) int64 voxel of each point (for averaging).
        corner_idx: (B, 8, N) int64 corners (for trilinear devoxelisation).
        corner_weights: (B, 8, N) float trilinear weights.
    """

    resolution: int
    norm_coords: torch.Tensor
    voxel_idx: torch.Tensor
    corner_idx: torch.Tensor
    corner_weights: torch.Tensor

    @staticmethod
    def build(xyz: torch.Tensor, resolution: int, eps: float = 0.0) -> "VoxelGrid":
        """From (B, N, 3) positions (treated as constants: no gradient flows to them)."""
        if resolution < 1:
            raise SettingError(f"VoxelGrid: resolution={resolution} must be >= 1")
        nc = normalize_voxel_coords(xyz.detach(), resolution, eps)
        ci, cw = trilinear_corners(nc, resolution)
        return VoxelGrid(resolution, nc, voxel_indices(nc, resolution), ci, cw)

    def voxelize(self, features: torch.Tensor) -> torch.Tensor:
        """(B, C, N) -> (B, C, r, r, r) average per voxel."""
        return avg_voxelize(features, self.voxel_idx, self.resolution)

    def devoxelize(self, grid: torch.Tensor) -> torch.Tensor:
        """(B, C, r, r, r) -> (B, C, N) trilinear at the points."""
        return trilinear_devoxelize(grid, self.corner_idx, self.corner_weights)

    def to(self, device: torch.device | str) -> "VoxelGrid":
        return VoxelGrid(
            self.resolution,
            *(t.to(device) for t in (self.norm_coords, self.voxel_idx, self.corner_idx, self.corner_weights)),
        )
