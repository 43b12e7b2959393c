"""The Point-UV coarse network G^1 (paper section 3.1, supplement "Network Architecture").

    f_g   = E_phi(x_shape)                                  global shape code (64-d)
    z0hat = G^1([z_coord, z_t, f_g, t, z_style])            per-point colours

E_phi runs per-texel 1x1 convolutions 7 -> 64 (ReLU) -> 128 (ReLU) -> 256 (no activation) over
the shape map, max- and average-pools over the texels and projects the pooled 512 values to 64.
The denoiser is PVD's PVCNN2 whose per-point input is [xyz | normal, z_t, f_g broadcast]
(3 + 3 + 3 + 64 channels; xyz also places the points) and whose level-0 feature-propagation
skip is [xyz, normal, f_g]. The style label goes through nn.Embedding and is added to the time
embedding (style guidance); an optional external embedding (CLIP text / image, paper section
5.3) goes through an MLP cond_dim -> 256 -> 64 (SiLU) and is added there too.

That is the authors' released network, weight for weight (docs/authors.md lists the mapping).
Three earlier choices stay available as named options for training from scratch:
`coarse.shape_encoder_activation: silu` (SiLU after every encoder layer),
`coarse.level0_skip: z_t` (the skip carries [normal, z_t, f_g], so the noisy colour reaches the
output head directly) and `coarse.style_projection: true` (a Linear after the style embedding).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import torch
from torch import nn

from pointuv.config import CoarseConfig
from pointuv.errors import SettingError
from pointuv.models.pvcnn import PVCNN2, PointStructure
from pointuv.models.texel_pool import linear_per_sample, max_of_linear, mean_of_linear

SHAPE_MAP_CHANNELS = 7  # [normal (3), mask (1), coord (3)]


def coarse_variance(cfg: CoarseConfig) -> str:
    """The reverse-process variance of the coarse stage.

    "learned_range" when `coarse.learn_variance` (the authors' code; it takes precedence, so a
    YAML that only changes e.g. coarse.diffusion.sample_steps keeps it), else
    `coarse.diffusion.variance` ("beta" = the paper's sigma_t^2 = beta_t).

    Raises:
        SettingError: learn_variance is false but diffusion.variance asks for a learned one.
    """
    if cfg.learn_variance:
        return "learned_range"
    if cfg.diffusion.variance == "learned_range":
        raise SettingError("coarse.diffusion.variance='learned_range' needs coarse.learn_variance: true")
    return cfg.diffusion.variance


ENCODER_ACTIVATIONS = ("relu", "silu")
LEVEL0_SKIPS = ("xyz", "z_t")


class ShapeEncoder(nn.Module):
    """E_phi: per-texel MLP over the shape map, global max + average pooling, linear to `out_dim`.

    activation "relu": ReLU after every layer but the last, which has none (the authors');
    "silu": SiLU after every layer.
    """

    def __init__(
        self,
        out_dim: int = 64,
        widths: Sequence[int] = (64, 128, 256),
        in_channels: int = SHAPE_MAP_CHANNELS,
        activation: str = "relu",
    ):
        super().__init__()
        if activation not in ENCODER_ACTIVATIONS:
            raise SettingError(
                f"coarse.shape_encoder_activation={activation!r}: expected one of {', '.join(ENCODER_ACTIVATIONS)}"
            )
        layers: list[nn.Module] = []
        c = in_channels
        for i, w in enumerate(widths):
            layers.append(nn.Conv2d(c, w, 1))
            if activation == "silu":
                layers.append(nn.SiLU())
            elif i < len(widths) - 1:
                layers.append(nn.ReLU())
            c = w
        self.texel_mlp = nn.Sequential(*layers)
        self.proj = nn.Linear(2 * c, out_dim)

    def forward(self, shape_map: torch.Tensor) -> torch.Tensor:
        """(B, 7, R, R) float shape maps -> (B, out_dim) shape codes f_g.

        With "relu" the last layer is linear and only pooled: both pools are taken from its
        input (`models.texel_pool`), the same values and gradients without its (B, 256, R, R) map.
        A shape's code does not depend on the other shapes in the batch.
        """
        last = self.texel_mlp[-1]
        if isinstance(last, nn.Conv2d):
            h = self.texel_mlp[:-1](shape_map).flatten(2)
            pooled = [max_of_linear(h, last.weight, last.bias), mean_of_linear(h, last.weight, last.bias)]
        else:
            h = self.texel_mlp(shape_map).flatten(2)
            pooled = [h.amax(dim=2), h.mean(dim=2)]
        return linear_per_sample(torch.cat(pooled, dim=1), self.proj.weight, self.proj.bias)  # = self.proj, per sample


@dataclass
class CoarseInputs:
    """Everything the coarse network conditions on, for a batch of B shapes with K points each.

    Attributes:
        xyz: (B, K, 3) float point positions in [-0.5, 0.5].
        normals: (B, K, 3) float unit normals at the points.
        shape_maps: B tensors (7, R_i, R_i) float, x_shape = [normal, mask, coord] (R may differ
            per shape); unused once `shape_code` is set.
        shape_code: (B, shape_code_dim) f_g, or None to compute it (with gradients) in forward.
        style_label: (B,) int64 style labels in [0, num_styles), or None without style guidance.
        cond: (B, cond_dim) float external conditioning embedding, or None.
        structure: the PVCNN2 neighbourhood cache for `xyz`, or None to compute it in forward.
    """

    xyz: torch.Tensor
    normals: torch.Tensor
    shape_maps: list[torch.Tensor]
    shape_code: torch.Tensor | None = None
    style_label: torch.Tensor | None = None
    cond: torch.Tensor | None = None
    structure: PointStructure | None = None

    @property
    def batch_size(self) -> int:
        return int(self.xyz.shape[0])


class CoarseNet(nn.Module):
    """G^1 with its shape encoder E_phi.

    Args:
        cfg: the coarse-stage config (widths, embedding sizes, style guidance, cond_dim,
            and whether the variance is learned, `coarse_variance(cfg)`).
        num_styles: number of style labels (data.style_clusters; paper 40).
    """

    def __init__(self, cfg: CoarseConfig, num_styles: int):
        super().__init__()
        learned = coarse_variance(cfg) == "learned_range"
        if cfg.style_guidance and num_styles < 1:
            raise SettingError(
                f"coarse.style_guidance needs at least one style label, "
                f"got num_styles={num_styles} (data.style_clusters)"
            )
        if cfg.level0_skip not in LEVEL0_SKIPS:
            raise SettingError(f"coarse.level0_skip={cfg.level0_skip!r}: expected one of {', '.join(LEVEL0_SKIPS)}")
        self.cfg = cfg
        self.num_styles = num_styles if cfg.style_guidance else 0
        self.out_channels = 6 if learned else 3
        e = cfg.embed_dim
        self.shape_encoder = ShapeEncoder(cfg.shape_code_dim, activation=cfg.shape_encoder_activation)
        self.backbone = PVCNN2(
            extra_feature_channels=3 + 3 + cfg.shape_code_dim,
            level0_skip_channels=3 + 3 + cfg.shape_code_dim,  # [xyz, normal, f_g] or [normal, z_t, f_g]
            out_channels=self.out_channels,
            embed_dim=e,
            use_attention=cfg.attention,
            dropout=cfg.dropout,
            width_multiplier=cfg.width_multiplier,
            voxel_resolution_multiplier=cfg.voxel_resolution_multiplier,
            center_multiplier=cfg.center_multiplier,
        )
        projection = [nn.Linear(e, e)] if cfg.style_projection else []
        self.style_embed = nn.Sequential(nn.Embedding(num_styles, e), *projection) if cfg.style_guidance else None
        h = cfg.cond_hidden
        self.cond_mlp = (
            nn.Sequential(nn.Linear(cfg.cond_dim, h), nn.SiLU(), nn.Linear(h, e)) if cfg.cond_dim > 0 else None
        )

    # ------------------------------------------------------------------ conditioning

    def encode_shapes(self, shape_maps: Sequence[torch.Tensor]) -> torch.Tensor:
        """f_g for each shape map (7, R_i, R_i) -> (B, shape_code_dim); maps of equal size run batched."""
        if len({tuple(m.shape) for m in shape_maps}) == 1:
            return self.shape_encoder(torch.stack(list(shape_maps)))
        return torch.cat([self.shape_encoder(m[None]) for m in shape_maps])

    def prepare(
        self,
        xyz: torch.Tensor,
        normals: torch.Tensor,
        shape_maps: Sequence[torch.Tensor],
        style_label: torch.Tensor | None = None,
        cond: torch.Tensor | None = None,
        cache_shape_code: bool = False,
        structure: PointStructure | None = None,
    ) -> CoarseInputs:
        """Validate the conditions and precompute what does not change over timesteps.

        The PVCNN2 neighbourhood structure is always precomputed (it depends on xyz only)
        unless given (e.g. from a per-shape cache). With `cache_shape_code` (sampling), f_g is
        computed once without gradients too.
        """
        b = xyz.shape[0]
        if xyz.dim() != 3 or xyz.shape[-1] != 3 or normals.shape != xyz.shape:
            raise ValueError(
                f"CoarseNet: xyz and normals must both be (B, K, 3), got {tuple(xyz.shape)} and {tuple(normals.shape)}"
            )
        if len(shape_maps) != b or any(m.dim() != 3 or m.shape[0] != SHAPE_MAP_CHANNELS for m in shape_maps):
            raise ValueError(f"CoarseNet: need {b} shape maps of shape (7, R, R)")
        if self.style_embed is not None:
            if style_label is None:
                raise ValueError(
                    "CoarseNet: style guidance is on (coarse.style_guidance) but no style labels were given"
                )
            style_label = torch.as_tensor(style_label, dtype=torch.long, device=xyz.device).reshape(b)
            if bool(((style_label < 0) | (style_label >= self.num_styles)).any()):
                raise ValueError(f"CoarseNet: style labels {style_label.tolist()} outside [0, {self.num_styles})")
        else:
            style_label = None
        if self.cond_mlp is not None:
            if cond is None or tuple(cond.shape) != (b, self.cfg.cond_dim):
                raise ValueError(
                    f"CoarseNet: coarse.cond_dim={self.cfg.cond_dim} needs a ({b}, {self.cfg.cond_dim}) "
                    "conditioning embedding"
                )
        elif cond is not None:
            raise ValueError("CoarseNet: a conditioning embedding was given but coarse.cond_dim is 0")
        inputs = CoarseInputs(
            xyz=xyz,
            normals=normals,
            shape_maps=list(shape_maps),
            style_label=style_label,
            cond=cond,
            structure=self.backbone.structure(xyz) if structure is None else structure,
        )
        if cache_shape_code:
            with torch.no_grad():
                inputs = replace(inputs, shape_code=self.encode_shapes(inputs.shape_maps))
        return inputs

    def condition_embedding(self, inputs: CoarseInputs) -> torch.Tensor | None:
        """(B, embed_dim) added to the time embedding: style embedding + conditioning MLP, or None."""
        emb = None
        if self.style_embed is not None:
            emb = self.style_embed(inputs.style_label)
        if self.cond_mlp is not None:
            c = self.cond_mlp(inputs.cond)
            emb = c if emb is None else emb + c
        return emb

    # ------------------------------------------------------------------ forward

    def forward(self, z_t: torch.Tensor, t: torch.Tensor, inputs: CoarseInputs) -> torch.Tensor:
        """Predict clean colours (and variance channels).

        Args:
            z_t: (B, 3, K) float noisy point colours.
            t: (B,) int64 original timesteps.
            inputs: from `prepare`.
        Returns:
            (B, 3, K) x0 prediction in [-1, 1] scale, or (B, 6, K) [x0, v] with learned variance.
        """
        f_g = inputs.shape_code if inputs.shape_code is not None else self.encode_shapes(inputs.shape_maps)
        k = z_t.shape[-1]
        normals = inputs.normals.transpose(1, 2).to(z_t.dtype)
        code = f_g[:, :, None].expand(-1, -1, k)
        feats = torch.cat([normals, z_t, code], dim=1)
        # The authors' skip leaves the noisy colour out (their input is [z_t, xyz, normal, f_g] and
        # PVD's skip drops its first three channels); "z_t" is PVD's skip of our input order.
        skip = (
            torch.cat([inputs.xyz.transpose(1, 2).to(z_t.dtype), normals, code], dim=1)
            if self.cfg.level0_skip == "xyz"
            else feats
        )
        return self.backbone(
            inputs.xyz, feats, t, emb=self.condition_embedding(inputs), structure=inputs.structure, level0_skip=skip
        )
