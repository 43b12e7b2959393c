"""PVCNN2, the point-voxel diffusion backbone of PVD (Zhou et al. 2021), in pure PyTorch.

The layer table and the way PVD's builder reads it are reproduced exactly (docs/methods.md,
"PVCNN2"; parameter counts in docs/authors.md): 4 set-abstraction (SA) groups and 4
feature-propagation (FP) groups, 14 PVConvs
(SA group 0 two, SA groups 1 and 2 one each, FP groups 3 + 3 + 2 + 2), voxel attention only
in the PVConv of SA group 1, global attention over the 16 deepest points, GroupNorm(8) +
Swish everywhere, squeeze-excitation in every PVConv, a sinusoidal time embedding through
two linear layers concatenated to the features of every group after the first.

Everything that depends only on the point positions (FPS centres, ball-query neighbours,
relative neighbour offsets, voxel cells and trilinear weights, three-NN interpolation
weights of every level) lives in a `PointStructure`, computed by `PVCNN2.structure(xyz)`
once per mesh and passed back into `forward` at every timestep.

One deliberate simplification: PVD carries the time embedding as a per-point feature
through grouping, max-pooling and interpolation, where it stays the same vector (up to
rounding in the interpolation); here it is kept as one (B, E) vector and broadcast where PVD
concatenates it, which is the same network at a fraction of the cost.

Over 500 lines because the whole PVCNN2 builder (blocks, SA / FP modules and the layer table)
is one concept, read top to bottom beside PVD's layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import torch
from torch import nn

from pointuv.errors import SettingError
from pointuv.ops.conv import fast_path_available, voxel_conv3d
from pointuv.ops.grouping import ball_query, gather_points, grouping, three_interpolate, three_nn, three_nn_weights
from pointuv.ops.sampling import farthest_point_sample
from pointuv.ops.voxel import VoxelGrid

# PVD's table. SA: ((out channels, PVConv blocks, voxel resolution) or None,
#                   (centres, radius, neighbours, MLP widths)).
# FP: ((MLP widths), (out channels, PVConv blocks, voxel resolution)).
PVD_SA_BLOCKS = (
    ((32, 2, 32), (1024, 0.1, 32, (32, 64))),
    ((64, 3, 16), (256, 0.2, 32, (64, 128))),
    ((128, 3, 8), (64, 0.4, 32, (128, 256))),
    (None, (16, 0.8, 32, (256, 256, 512))),
)
PVD_FP_BLOCKS = (
    ((256, 256), (256, 3, 8)),
    ((256, 256), (256, 3, 8)),
    ((256, 128), (128, 2, 16)),
    ((128, 128, 64), (64, 2, 32)),
)


def scaled_width(channels: int, multiplier: float) -> int:
    """channels * multiplier to the nearest multiple of 8 (halves up; GroupNorm(8)), at least 8.

    Equals PVD's int(multiplier * channels) whenever that is a multiple of 8 (e.g. 1.0, 0.5, 0.25).
    """
    return max(8, math.floor(channels * multiplier / 8.0 + 0.5) * 8)


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """PVD's sinusoidal embedding of integer timesteps.

    Args:
        t: (B,) int64 (or float) timesteps.
    Returns:
        (B, dim) float32 [sin(t f_i), cos(t f_i)], f_i = 10000^(-i / (dim/2 - 1)), zero-padded if dim is odd.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) / (half - 1) * torch.arange(half, dtype=torch.float32, device=t.device))
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.sin(args), torch.cos(args)], dim=1)
    return nn.functional.pad(emb, (0, 1)) if dim % 2 else emb


class SharedMLP(nn.Sequential):
    """1x1 convolutions, each followed by GroupNorm(8) and Swish; dim 1 on (B, C, N), dim 2 on (B, C, M, K)."""

    def __init__(self, in_channels: int, out_channels: Sequence[int] | int, dim: int = 1):
        conv = {1: nn.Conv1d, 2: nn.Conv2d}[dim]
        layers: list[nn.Module] = []
        for oc in [out_channels] if isinstance(out_channels, int) else out_channels:
            layers += [conv(in_channels, oc, 1), nn.GroupNorm(8, oc), nn.SiLU()]
            in_channels = oc
        super().__init__(*layers)
        self.out_channels = in_channels


class Attention(nn.Module):
    """PVD's non-local block: softmax(q^T k) without 1/sqrt(C) scaling, residual, GroupNorm + Swish.

    Works on (B, C, N) (dim 1) or (B, C, r, r, r) (dim 3) by flattening the positions.
    """

    def __init__(self, channels: int, num_groups: int = 8, dim: int = 3):
        super().__init__()
        conv = {1: nn.Conv1d, 3: nn.Conv3d}[dim]
        self.q, self.k, self.v, self.out = (conv(channels, channels, 1) for _ in range(4))
        self.norm = nn.GroupNorm(num_groups, channels)
        self.act = nn.SiLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c = x.shape[:2]
        q, k, v = (f(x).reshape(b, c, -1) for f in (self.q, self.k, self.v))
        w = torch.softmax(torch.bmm(q.transpose(1, 2), k), dim=-1)
        h = torch.bmm(v, w.transpose(1, 2)).reshape(x.shape)
        return self.act(self.norm(self.out(h) + x))


class SE3d(nn.Module):
    """Squeeze-excitation over a voxel grid (reduction 8, ReLU inside as PVD's `with_se_relu`)."""

    def __init__(self, channels: int, reduction: int = 8):
        super().__init__()
        self.fc = nn.Sequential(
            nn.Linear(channels, max(1, channels // reduction), bias=False),
            nn.ReLU(inplace=True),
            nn.Linear(max(1, channels // reduction), channels, bias=False),
            nn.Sigmoid(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.fc(x.mean(dim=(2, 3, 4)))[:, :, None, None, None]


class VoxelConv3d(nn.Conv3d):
    """nn.Conv3d that always takes oneDNN on CPU float32, forward and backward.

    PyTorch's dispatch sends a batch-1 3x3x3 convolution over a small grid (N*C*D*H <= 20480)
    to its native im2col kernel, 3-8x slower than oneDNN here, and its backward of small-batch
    3D convolutions is 5-15x slower than the forward; `pointuv.ops.conv.voxel_conv3d` computes
    both gradients with oneDNN forward convolutions (same result up to float rounding).
    """

    def _conv_forward(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        if self.padding_mode == "zeros" and fast_path_available(
            x, weight, self.stride, self.dilation, self.groups, self.padding
        ):
            return voxel_conv3d(x, weight, bias)
        return super()._conv_forward(x, weight, bias)


class PVConv(nn.Module):
    """Point-voxel convolution: average-voxelise, two 3x3x3 convs (+ attention, SE), devoxelise
    trilinearly, add a per-point 1x1 branch."""

    def __init__(
        self, in_channels: int, out_channels: int, resolution: int, attention: bool = False, dropout: float = 0.1
    ):
        super().__init__()
        self.resolution = resolution
        self.voxel_layers = nn.Sequential(
            VoxelConv3d(in_channels, out_channels, 3, padding=1),
            nn.GroupNorm(8, out_channels),
            nn.SiLU(),
            nn.Dropout(dropout),
            VoxelConv3d(out_channels, out_channels, 3, padding=1),
            nn.GroupNorm(8, out_channels),
            Attention(out_channels, 8, dim=3) if attention else nn.SiLU(),
            SE3d(out_channels),
        )
        self.point_features = SharedMLP(in_channels, out_channels, dim=1)

    def forward(self, features: torch.Tensor, grid: VoxelGrid) -> torch.Tensor:
        """(B, C_in, N) features of points placed by `grid` -> (B, C_out, N)."""
        voxels = self.voxel_layers(grid.voxelize(features))
        return grid.devoxelize(voxels) + self.point_features(features)


class SAModule(nn.Module):
    """PointNet++ set abstraction: group ball-query neighbours, [offset, features] -> MLP -> max."""

    def __init__(self, in_channels: int, mlp: Sequence[int]):
        super().__init__()
        self.mlp = SharedMLP(in_channels + 3, mlp, dim=2)
        self.out_channels = self.mlp.out_channels

    def forward(self, features: torch.Tensor, offsets: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
        """features (B, C, N), offsets (B, 3, M, K), neighbors (B, M, K) -> (B, C_out, M)."""
        grouped = torch.cat([offsets, grouping(features, neighbors)], dim=1)
        return self.mlp(grouped).amax(dim=-1)


@dataclass(frozen=True)
class SALevel:
    """One SA group after width / resolution scaling."""

    conv_channels: int | None
    conv_blocks: int
    resolution: int | None
    num_centers: int
    radius: float
    num_neighbors: int
    mlp: tuple[int, ...]


@dataclass(frozen=True)
class FPLevel:
    """One FP group after width / resolution scaling."""

    mlp: tuple[int, ...]
    conv_channels: int | None
    conv_blocks: int
    resolution: int | None


@dataclass
class PointStructure:
    """Everything about a batch of fixed point clouds that PVCNN2 needs besides features.

    Attributes:
        xyz: per level l = 0..L, (B, N_l, 3) float positions; level 0 is the input cloud and
            level l + 1 the FPS centres chosen from level l.
        neighbors: per SA level, (B, N_{l+1}, K) int64 ball-query indices into level l.
        offsets: per SA level, (B, 3, N_{l+1}, K) float neighbour position minus centre.
        interp_idx / interp_weights: per level l = 0..L-1, (B, N_l, 3) three nearest level-(l+1)
            centres and their normalised 1/d^2 weights (used by the FP group that returns to l).
        grids: (level, resolution) -> VoxelGrid for every PVConv placement.
    """

    xyz: list[torch.Tensor]
    neighbors: list[torch.Tensor]
    offsets: list[torch.Tensor]
    interp_idx: list[torch.Tensor]
    interp_weights: list[torch.Tensor]
    grids: dict[tuple[int, int], VoxelGrid] = field(default_factory=dict)

    @property
    def batch_size(self) -> int:
        return int(self.xyz[0].shape[0])

    @property
    def num_points(self) -> int:
        return int(self.xyz[0].shape[1])

    @staticmethod
    def cat(structures: Sequence["PointStructure"]) -> "PointStructure":
        """Batch structures computed separately (e.g. cached per mesh); equal to computing them
        on the stacked clouds, since every entry is per sample."""
        if not structures:
            raise ValueError("PointStructure.cat: nothing to concatenate")
        if len(structures) == 1:
            return structures[0]
        if len({tuple(x.shape[1] for x in s.xyz) for s in structures}) != 1:
            raise ValueError("PointStructure.cat: structures of clouds with different point counts cannot be batched")
        cat = lambda name: [torch.cat(parts) for parts in zip(*(getattr(s, name) for s in structures))]  # noqa: E731
        grids = {}
        for key in structures[0].grids:
            gs = [s.grids[key] for s in structures]
            grids[key] = VoxelGrid(
                gs[0].resolution,
                *(
                    torch.cat(parts)
                    for parts in zip(*((g.norm_coords, g.voxel_idx, g.corner_idx, g.corner_weights) for g in gs))
                ),
            )
        return PointStructure(
            cat("xyz"), cat("neighbors"), cat("offsets"), cat("interp_idx"), cat("interp_weights"), grids
        )

    def to(self, device: torch.device | str) -> "PointStructure":
        return PointStructure(
            xyz=[x.to(device) for x in self.xyz],
            neighbors=[x.to(device) for x in self.neighbors],
            offsets=[x.to(device) for x in self.offsets],
            interp_idx=[x.to(device) for x in self.interp_idx],
            interp_weights=[x.to(device) for x in self.interp_weights],
            grids={k: g.to(device) for k, g in self.grids.items()},
        )


class PVCNN2(nn.Module):
    """PVD's PVCNN2 denoiser on point clouds.

    Args:
        extra_feature_channels: per-point input channels besides xyz (PVD: 0; Point-UV: 70).
        out_channels: per-point outputs (3 colours, 6 with learned variance).
        embed_dim: time-embedding width (PVD: 64).
        use_attention: voxel attention in SA group 1 and global attention (PVD: True).
        dropout: in every PVConv and before the classifier's last conv (PVD: 0.1).
        width_multiplier, voxel_resolution_multiplier: shrink the table for small configs.
        center_multiplier: scales every SA level's number of FPS centres (PVD: 1.0), for point
            clouds much smaller than PVD's; a level never takes more centres than its points.
        sa_blocks, fp_blocks: the layer table (default PVD's).
        level0_skip_channels: channels of the feature-propagation skip at level 0; None = PVD's
            skip, the input features without xyz (`extra_feature_channels`). A network that passes
            its own skip to `forward` (Point-UV's [xyz, normal, f_g]) gives its width here.
    """

    def __init__(
        self,
        extra_feature_channels: int = 0,
        out_channels: int = 3,
        embed_dim: int = 64,
        use_attention: bool = True,
        dropout: float = 0.1,
        width_multiplier: float = 1.0,
        voxel_resolution_multiplier: float = 1.0,
        center_multiplier: float = 1.0,
        sa_blocks=PVD_SA_BLOCKS,
        fp_blocks=PVD_FP_BLOCKS,
        level0_skip_channels: int | None = None,
    ):
        super().__init__()
        if extra_feature_channels < 0:
            raise SettingError(f"PVCNN2: extra_feature_channels={extra_feature_channels} must be >= 0")
        if embed_dim < 4:
            raise SettingError(f"PVCNN2: embed_dim={embed_dim} must be >= 4")
        w = lambda c: scaled_width(c, width_multiplier)  # noqa: E731
        vr = lambda r: max(1, int(voxel_resolution_multiplier * r))  # noqa: E731
        self.embed_dim = embed_dim
        self.in_channels = 3 + extra_feature_channels
        self.sa_levels = [
            SALevel(
                conv_channels=None if conv is None else w(conv[0]),
                conv_blocks=0 if conv is None else conv[1],
                resolution=None if conv is None else vr(conv[2]),
                num_centers=max(1, int(round(sa[0] * center_multiplier))),
                radius=float(sa[1]),
                num_neighbors=int(sa[2]),
                mlp=tuple(w(c) for c in sa[3]),
            )
            for conv, sa in sa_blocks
        ]
        self.fp_levels = [
            FPLevel(
                mlp=tuple(w(c) for c in mlp),
                conv_channels=None if conv is None else w(conv[0]),
                conv_blocks=0 if conv is None else conv[1],
                resolution=None if conv is None else vr(conv[2]),
            )
            for mlp, conv in fp_blocks
        ]
        if len(self.fp_levels) != len(self.sa_levels):
            raise ValueError("PVCNN2: the table needs one FP group per SA group")

        # SA groups, channel bookkeeping as PVD's create_pointnet2_sa_components.
        self.sa_convs = nn.ModuleList()
        self.sa_modules = nn.ModuleList()
        skip_channels = []
        channels = self.in_channels
        for i, lvl in enumerate(self.sa_levels):
            skip_channels.append(channels)
            with_temb = i > 0  # every group but the first sees [features, time embedding]
            convs = nn.ModuleList()
            if lvl.conv_channels is not None:
                # PVD's builder appends every block of group 0 but only the first block of later
                # groups (the others are skipped by its `elif k == 0`): 2 + 1 + 1 PVConvs.
                n_blocks = lvl.conv_blocks if i == 0 else min(1, lvl.conv_blocks)
                for p in range(n_blocks):
                    cin = channels + (embed_dim if with_temb and p == 0 else 0)
                    convs.append(
                        PVConv(
                            cin,
                            lvl.conv_channels,
                            lvl.resolution,
                            attention=use_attention and i % 2 == 1 and p == 0,
                            dropout=dropout,
                        )
                    )
                    channels = lvl.conv_channels
                with_temb = False
            self.sa_convs.append(convs)
            sa = SAModule(channels + (embed_dim if with_temb else 0), lvl.mlp)
            self.sa_modules.append(sa)
            channels = sa.out_channels
        self.global_attention = Attention(channels, 8, dim=1) if use_attention else None

        # FP groups: the skip at level 0 is the input without xyz (PVD: sa_in_channels[0] = extra)
        # unless the caller supplies its own.
        self.level0_skip_channels = extra_feature_channels if level0_skip_channels is None else level0_skip_channels
        skip_channels[0] = self.level0_skip_channels
        self.fp_mlps = nn.ModuleList()
        self.fp_convs = nn.ModuleList()
        for j, lvl in enumerate(self.fp_levels):
            level = len(self.sa_levels) - 1 - j
            mlp = SharedMLP(channels + embed_dim + skip_channels[level], lvl.mlp, dim=1)
            self.fp_mlps.append(mlp)
            channels = mlp.out_channels
            convs = nn.ModuleList()
            for _ in range(lvl.conv_blocks):
                convs.append(PVConv(channels, lvl.conv_channels, lvl.resolution, attention=False, dropout=dropout))
                channels = lvl.conv_channels
            self.fp_convs.append(convs)

        hidden = w(128)
        self.classifier = nn.Sequential(
            SharedMLP(channels, hidden, dim=1), nn.Dropout(dropout), nn.Conv1d(hidden, out_channels, 1)
        )
        self.embedf = nn.Sequential(
            nn.Linear(embed_dim, embed_dim), nn.LeakyReLU(0.1, inplace=True), nn.Linear(embed_dim, embed_dim)
        )

    # ------------------------------------------------------------------ geometry cache

    def placements(self) -> set[tuple[int, int]]:
        """(level, voxel resolution) of every PVConv: the voxel grids a structure must hold."""
        out = set()
        for i, convs in enumerate(self.sa_convs):
            out |= {(i, c.resolution) for c in convs}
        for j, convs in enumerate(self.fp_convs):
            out |= {(len(self.sa_levels) - 1 - j, c.resolution) for c in convs}
        return out

    @torch.no_grad()
    def structure(self, xyz: torch.Tensor) -> PointStructure:
        """Precompute every index and weight the network needs for point clouds `xyz`.

        Args:
            xyz: (B, N, 3) float positions (N the same for the whole batch).
        Returns:
            A `PointStructure` for `forward(..., structure=...)`; valid for any features and
            timesteps on these exact positions.
        """
        if xyz.dim() != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"PVCNN2.structure: xyz must be (B, N, 3), got {tuple(xyz.shape)}")
        xyz = xyz.detach()
        levels, neighbors, offsets, interp_idx, interp_w = [xyz], [], [], [], []
        for lvl in self.sa_levels:
            pts = levels[-1]
            centers = gather_points(pts, farthest_point_sample(pts, min(lvl.num_centers, pts.shape[1])))
            nb = ball_query(centers, pts, lvl.radius, lvl.num_neighbors)
            off = grouping(pts.transpose(1, 2).contiguous(), nb) - centers.transpose(1, 2)[..., None]
            d2, idx = three_nn(pts, centers)
            levels.append(centers)
            neighbors.append(nb)
            offsets.append(off)
            interp_idx.append(idx)
            interp_w.append(three_nn_weights(d2))
        grids = {(lv, r): VoxelGrid.build(levels[lv], r) for lv, r in sorted(self.placements())}
        return PointStructure(levels, neighbors, offsets, interp_idx, interp_w, grids)

    # ------------------------------------------------------------------ forward

    def time_embedding(self, t: torch.Tensor) -> torch.Tensor:
        """(B,) int64 timesteps -> (B, E) embedding (sinusoid, Linear, LeakyReLU(0.1), Linear)."""
        return self.embedf(timestep_embedding(t, self.embed_dim))

    def forward(
        self,
        xyz: torch.Tensor,
        features: torch.Tensor,
        t: torch.Tensor,
        emb: torch.Tensor | None = None,
        structure: PointStructure | None = None,
        level0_skip: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Denoise per-point features.

        Args:
            xyz: (B, N, 3) float positions (constant; never differentiated).
            features: (B, extra_feature_channels, N) float per-point inputs (e.g. noisy colours).
            t: (B,) int64 original diffusion timesteps.
            emb: optional (B, embed_dim) added to the time embedding (style, external conditions).
            structure: `self.structure(xyz)`, computed here if not given.
            level0_skip: (B, level0_skip_channels, N) float skip of the last FP group; None =
                `features` (PVD).
        Returns:
            (B, out_channels, N) float.
        """
        if structure is None:
            structure = self.structure(xyz)
        b, _, n = features.shape
        if structure.batch_size != b or structure.num_points != n:
            raise ValueError(
                f"PVCNN2: structure is for {structure.batch_size} x {structure.num_points} points, "
                f"features are {b} x {n}"
            )
        if features.shape[1] != self.in_channels - 3:
            raise ValueError(f"PVCNN2: expected {self.in_channels - 3} feature channels, got {features.shape[1]}")
        temb = self.time_embedding(t)
        if emb is not None:
            temb = temb + emb
        with_t = lambda x: torch.cat([x, temb[:, :, None].expand(-1, -1, x.shape[-1])], dim=1)  # noqa: E731

        x = torch.cat([xyz.transpose(1, 2).to(features.dtype), features], dim=1)
        skips = []
        for i, (convs, sa) in enumerate(zip(self.sa_convs, self.sa_modules)):
            skips.append(x)
            if i > 0:
                x = with_t(x)
            for conv in convs:
                x = conv(x, structure.grids[(i, conv.resolution)])
            x = sa(x, structure.offsets[i], structure.neighbors[i])
        if level0_skip is None:
            level0_skip = features
        if level0_skip.shape[1] != self.level0_skip_channels or level0_skip.shape[2] != n:
            raise ValueError(
                f"PVCNN2: level-0 skip must be (B, {self.level0_skip_channels}, {n}), got {tuple(level0_skip.shape)}"
            )
        skips[0] = level0_skip
        if self.global_attention is not None:
            x = self.global_attention(x)
        for j, (mlp, convs) in enumerate(zip(self.fp_mlps, self.fp_convs)):
            level = len(self.sa_levels) - 1 - j
            up = three_interpolate(x, structure.interp_idx[level], structure.interp_weights[level])
            x = mlp(torch.cat([with_t(up), skips[level]], dim=1))
            for conv in convs:
                x = conv(x, structure.grids[(level, conv.resolution)])
        return self.classifier(x)


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
