"""The fine stage's network: a guided-diffusion U-Net in UV space (paper section 3.2, supp. Table).

`UNet` is the backbone of Dhariwal & Nichol 2021 ("guided diffusion"): residual blocks whose
GroupNorm output is modulated by the time embedding (scale-shift norm), multi-head
self-attention at chosen levels, strided-convolution downsampling, nearest + convolution
upsampling, and a skip connection from every encoder block to one decoder block.

`FineUNet` wraps it with the fine stage's inputs. Per texel it concatenates the noisy texture
x_t (3), the shape map x_shape = [normal, mask, coord] (7) or its per-texel encoding (the
authors' code encodes it to 32 channels with a PointNet-style stack of 1x1 convolutions), the
coarse map (3) and the smooth map (3); each condition can be switched off (`FineConfig.use_coarse`,
`use_smooth`), which is how the 2D UV-diffusion baseline is built. At the paper config the
input has 3 + 32 + 3 + 3 = 41 channels and the network predicts x0 (3 channels).

Layer table at the paper config (levels 0..4, 512 x 512 input):

    level  channels  encoder blocks  decoder blocks  dropout  attention  resolution
      0       32          1               2            0.0       no        512
      1       64          2               3            0.0       no        256
      2      128          2               3            0.0       no        128
      3      192          2               3            0.0       no         64
      4      384          4               5            0.2       yes        32

plus guided diffusion's middle block (ResBlock, attention, ResBlock) at level 4, GroupNorm with
16 groups everywhere (the authors' released network, 53,254,435 parameters). Every decoder
level has one block more than its encoder level, because it also consumes the skip from the
level's downsampling layer (or, at level 0, from the input convolution).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from pointuv.config import FineConfig
from pointuv.errors import SettingError
from pointuv.models.texel_pool import linear_per_sample, max_of_linear

SHAPE_MAP_CHANNELS = 7  # [normal (3), mask (1), coord (3)]
TEXTURE_CHANNELS = 3


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of integer timesteps (guided diffusion's order: cos, then sin).

    Args:
        t: (B,) int64 (or float) timesteps.
        dim: embedding width.

    Returns:
        (B, dim) float32.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = F.pad(emb, (0, 1))
    return emb


def group_norm(channels: int, groups: int) -> nn.GroupNorm:
    """GroupNorm with the group count clamped to the largest value <= `groups` dividing `channels`."""
    g = max(1, min(groups, channels))
    while channels % g:
        g -= 1
    return nn.GroupNorm(g, channels)


def zero_init(module: nn.Module) -> nn.Module:
    """Zero a module's parameters: residual branches start as the identity (guided diffusion)."""
    for p in module.parameters():
        nn.init.zeros_(p)
    return module


class ResBlock(nn.Module):
    """Residual block with scale-shift norm: h = GN(conv(x)) * (1 + scale(emb)) + shift(emb)."""

    def __init__(self, in_channels: int, out_channels: int, emb_dim: int, dropout: float, groups: int):
        super().__init__()
        self.in_layers = nn.Sequential(
            group_norm(in_channels, groups), nn.SiLU(), nn.Conv2d(in_channels, out_channels, 3, padding=1)
        )
        self.emb_layers = nn.Sequential(nn.SiLU(), nn.Linear(emb_dim, 2 * out_channels))
        self.out_norm = group_norm(out_channels, groups)
        self.out_layers = nn.Sequential(
            nn.SiLU(), nn.Dropout(dropout), zero_init(nn.Conv2d(out_channels, out_channels, 3, padding=1))
        )
        self.skip = nn.Identity() if in_channels == out_channels else nn.Conv2d(in_channels, out_channels, 1)

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        h = self.in_layers(x)
        scale, shift = self.emb_layers(emb)[..., None, None].chunk(2, dim=1)
        h = self.out_layers(self.out_norm(h) * (1 + scale) + shift)
        return self.skip(x) + h


class AttentionBlock(nn.Module):
    """Multi-head self-attention over all spatial positions, residual, zero-initialised output."""

    def __init__(self, channels: int, num_heads: int, groups: int):
        super().__init__()
        if channels % num_heads:
            raise SettingError(f"attention: {channels} channels do not split into {num_heads} heads")
        self.num_heads = num_heads
        self.norm = group_norm(channels, groups)
        self.qkv = nn.Conv1d(channels, 3 * channels, 1)
        self.proj_out = zero_init(nn.Conv1d(channels, channels, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        flat = x.reshape(b, c, h * w)
        q, k, v = self.qkv(self.norm(flat)).chunk(3, dim=1)
        heads = lambda y: y.reshape(b, self.num_heads, c // self.num_heads, h * w).transpose(-1, -2)  # noqa: E731
        a = F.scaled_dot_product_attention(heads(q), heads(k), heads(v))  # (B, heads, HW, C/heads)
        a = a.transpose(-1, -2).reshape(b, c, h * w)
        return (flat + self.proj_out(a)).reshape(b, c, h, w)


class Downsample(nn.Module):
    """3x3 convolution with stride 2 (guided diffusion, conv_resample=True)."""

    def __init__(self, channels: int):
        super().__init__()
        self.op = nn.Conv2d(channels, channels, 3, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.op(x)


class Upsample(nn.Module):
    """Nearest-neighbour x2, then a 3x3 convolution."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x, scale_factor=2, mode="nearest"))


class Stage(nn.Module):
    """One U-Net block: a ResBlock, optionally followed by attention and/or a resampler."""

    def __init__(self, res: ResBlock | None, attn: AttentionBlock | None = None, resample: nn.Module | None = None):
        super().__init__()
        self.res, self.attn, self.resample = res, attn, resample

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        if self.res is not None:
            x = self.res(x, emb)
        if self.attn is not None:
            x = self.attn(x)
        if self.resample is not None:
            x = self.resample(x)
        return x


class UNet(nn.Module):
    """Guided-diffusion U-Net (Dhariwal & Nichol 2021) with per-level blocks, dropout, attention.

    Args:
        in_channels / out_channels: input and output channels.
        channels: channels per level (paper: 32, 64, 128, 192, 384).
        encoder_blocks: ResBlocks per encoder level (paper: 1, 2, 2, 2, 4).
        decoder_blocks: ResBlocks per decoder level; must be encoder_blocks + 1 (paper: 2, 3, 3, 3, 5).
        attention_levels: 0-based levels with self-attention after every ResBlock (paper: [4]).
        dropout_levels: levels whose ResBlocks use `dropout` (paper: [4]); elsewhere 0.
        dropout: dropout probability inside ResBlocks of `dropout_levels` (paper: 0.2).
        num_heads: attention heads.
        norm_groups: GroupNorm groups, clamped per layer to divide the channels (authors: 16).
        cond_dim: width of an optional external embedding (e.g. CLIP), passed through an MLP and
            added to the time embedding; 0 = no such input.

    Spatial sides must be divisible by 2 ** (len(channels) - 1).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        channels: Sequence[int],
        encoder_blocks: Sequence[int],
        decoder_blocks: Sequence[int],
        attention_levels: Sequence[int] = (),
        dropout_levels: Sequence[int] = (),
        dropout: float = 0.0,
        num_heads: int = 1,
        norm_groups: int = 16,
        cond_dim: int = 0,
    ):
        super().__init__()
        channels, encoder_blocks, decoder_blocks = list(channels), list(encoder_blocks), list(decoder_blocks)
        levels = len(channels)
        if not (len(encoder_blocks) == len(decoder_blocks) == levels) or levels == 0:
            raise SettingError(
                f"U-Net: channels, encoder_blocks and decoder_blocks need one entry per level, got "
                f"{len(channels)}, {len(encoder_blocks)}, {len(decoder_blocks)}"
            )
        if any(d != e + 1 for e, d in zip(encoder_blocks, decoder_blocks)):
            raise SettingError(
                f"U-Net: decoder_blocks {decoder_blocks} must be encoder_blocks {encoder_blocks} + 1 per level "
                "(each decoder level also consumes the skip of its downsampling layer)"
            )
        for name, lv in (("attention_levels", attention_levels), ("dropout_levels", dropout_levels)):
            bad = [i for i in lv if not 0 <= i < levels]
            if bad:
                raise SettingError(f"U-Net: {name} {bad} out of range for {levels} levels")
        self.channels, self.levels, self.cond_dim = channels, levels, cond_dim
        attn_set, drop_set = set(attention_levels), set(dropout_levels)
        emb_dim = 4 * channels[0]
        drop = lambda lv: dropout if lv in drop_set else 0.0  # noqa: E731
        attn = lambda lv, ch: AttentionBlock(ch, num_heads, norm_groups) if lv in attn_set else None  # noqa: E731

        self.time_embed = nn.Sequential(nn.Linear(channels[0], emb_dim), nn.SiLU(), nn.Linear(emb_dim, emb_dim))
        self.cond_embed = (
            nn.Sequential(nn.Linear(cond_dim, emb_dim), nn.SiLU(), nn.Linear(emb_dim, emb_dim))
            if cond_dim > 0
            else None
        )

        self.input_conv = nn.Conv2d(in_channels, channels[0], 3, padding=1)
        skip_channels = [channels[0]]
        ch = channels[0]
        self.encoder = nn.ModuleList()
        for lv, (width, n) in enumerate(zip(channels, encoder_blocks)):
            for _ in range(n):
                self.encoder.append(Stage(ResBlock(ch, width, emb_dim, drop(lv), norm_groups), attn(lv, width)))
                ch = width
                skip_channels.append(ch)
            if lv < levels - 1:
                self.encoder.append(Stage(None, resample=Downsample(ch)))
                skip_channels.append(ch)

        last = levels - 1
        self.middle = nn.ModuleList(
            [
                Stage(ResBlock(ch, ch, emb_dim, drop(last), norm_groups), AttentionBlock(ch, num_heads, norm_groups)),
                Stage(ResBlock(ch, ch, emb_dim, drop(last), norm_groups)),
            ]
        )

        self.decoder = nn.ModuleList()
        for lv in reversed(range(levels)):
            width = channels[lv]
            for i in range(decoder_blocks[lv]):
                res = ResBlock(ch + skip_channels.pop(), width, emb_dim, drop(lv), norm_groups)
                ch = width
                up = Upsample(ch) if lv > 0 and i == decoder_blocks[lv] - 1 else None
                self.decoder.append(Stage(res, attn(lv, width), up))

        self.out = nn.Sequential(
            group_norm(ch, norm_groups), nn.SiLU(), zero_init(nn.Conv2d(ch, out_channels, 3, padding=1))
        )

    def embed(self, t: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        """Time embedding (+ the embedded external condition): (B, 4 * channels[0])."""
        emb = self.time_embed(timestep_embedding(t, self.channels[0]))
        if self.cond_embed is not None:
            if cond is None:
                raise ValueError(
                    f"U-Net was built with cond_dim={self.cond_dim}: pass a (B, {self.cond_dim}) condition"
                )
            emb = emb + self.cond_embed(cond.to(emb.dtype))
        elif cond is not None:
            raise ValueError("U-Net was built with cond_dim=0 and takes no external condition")
        return emb

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        """Args: x (B, in_channels, H, W) float; t (B,) int64 timesteps; cond (B, cond_dim) or None.

        Returns:
            (B, out_channels, H, W).
        """
        factor = 2 ** (self.levels - 1)
        if x.shape[-1] % factor or x.shape[-2] % factor:
            raise SettingError(f"U-Net: spatial size {tuple(x.shape[-2:])} must be divisible by {factor}")
        emb = self.embed(t, cond)
        h = self.input_conv(x)
        skips = [h]
        for stage in self.encoder:
            h = stage(h, emb)
            skips.append(h)
        for stage in self.middle:
            h = stage(h, emb)
        for stage in self.decoder:
            h = stage(torch.cat([h, skips.pop()], dim=1), emb)
        return self.out(h)


class ShapeEncoder(nn.Module):
    """Per-texel encoding of the shape map, as in the authors' code (PointNet segmentation style).

    Each texel's 7 shape channels go through 1x1 convolutions 7 -> 64 -> 128 -> 256; the 256-d
    features are max-pooled over all texels into a global code, which is concatenated to each
    texel's 128-d local feature and mapped to `out_channels` by a last 1x1 convolution. As in
    the authors' code the pool also covers texels outside the charts (their shape map is 0, so
    they contribute one constant feature vector).
    """

    def __init__(self, out_channels: int, in_channels: int = SHAPE_MAP_CHANNELS):
        super().__init__()
        self.local = nn.Sequential(nn.Conv2d(in_channels, 64, 1), nn.ReLU(), nn.Conv2d(64, 128, 1), nn.ReLU())
        self.glob = nn.Conv2d(128, 256, 1)
        self.head = nn.Conv2d(128 + 256, out_channels, 1)

    def forward(self, shape_map: torch.Tensor) -> torch.Tensor:
        """(B, 7, R, R) shape map -> (B, out_channels, R, R) per-texel features.

        Computed as head([local, code]) = W_local * local + (W_code code + b), with `glob`'s map
        only max-pooled (`models.texel_pool`): the same function and parameters as the direct
        form, without materialising the (B, 384, R, R) concatenation or the (B, 256, R, R) map.
        """
        local = self.local(shape_map)
        c = local.shape[1]
        code = max_of_linear(local.flatten(2), self.glob.weight, self.glob.bias)  # (B, 256)
        w = self.head.weight.flatten(1)  # (out, 128 + 256)
        per_texel = F.conv2d(local, w[:, :c, None, None], self.head.bias)
        return per_texel + linear_per_sample(code, w[:, c:])[:, :, None, None]


class FineUNet(nn.Module):
    """The fine-stage network G2: x0_hat = G2([x_shape, x_t, x_coarse, x_smooth], t).

    Args:
        unet: the backbone; its in_channels must equal `input_channels(...)`.
        shape_encoding_dim: channels of the per-texel shape encoding (0 = feed the raw 7 channels).
        use_coarse / use_smooth: whether the coarse / smooth map is an input.
    """

    def __init__(self, unet: UNet, shape_encoding_dim: int, use_coarse: bool, use_smooth: bool):
        super().__init__()
        self.unet = unet
        self.shape_encoder = ShapeEncoder(shape_encoding_dim) if shape_encoding_dim > 0 else None
        self.use_coarse, self.use_smooth = use_coarse, use_smooth

    @staticmethod
    def input_channels(shape_encoding_dim: int, use_coarse: bool, use_smooth: bool) -> int:
        """Channels entering the U-Net: 3 + (shape_encoding_dim or 7) + 3 * use_coarse + 3 * use_smooth."""
        shape = shape_encoding_dim if shape_encoding_dim > 0 else SHAPE_MAP_CHANNELS
        return TEXTURE_CHANNELS + shape + TEXTURE_CHANNELS * (int(use_coarse) + int(use_smooth))

    def encode_shape(self, shape_map: torch.Tensor) -> torch.Tensor:
        """(B, 7, R, R) shape map -> the U-Net's shape channels: (B, shape_encoding_dim, R, R), or
        the map itself when the network has no shape encoder."""
        return self.shape_encoder(shape_map) if self.shape_encoder is not None else shape_map

    def forward(
        self,
        x_t: torch.Tensor,
        t: torch.Tensor,
        shape_map: torch.Tensor,
        coarse_map: torch.Tensor | None = None,
        smooth_map: torch.Tensor | None = None,
        cond: torch.Tensor | None = None,
        shape_features: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Predict x0 from a noisy texture and its conditions.

        Args:
            x_t: (B, 3, R, R) float32, network input (the noise-scaled x_t, per-sample std 1).
            t: (B,) int64 original timesteps in [0, T).
            shape_map: (B, 7, R, R) float32 [normal, mask, coord] (eq. 1).
            coarse_map: (B, 3, R, R) float32 in [-1, 1], zeros where dropped; required iff use_coarse.
            smooth_map: (B, 3, R, R) float32 in [-1, 1]; required iff use_smooth.
            cond: (B, cond_dim) external embedding, iff the U-Net was built with cond_dim > 0.
            shape_features: `encode_shape(shape_map)` computed beforehand (a sampler reuses it
                over every step: it does not depend on x_t or t), or None to compute it here.

        Returns:
            (B, 3, R, R) float32, x0_hat (colours in [-1, 1], unclamped).
        """
        shape_feat = shape_features if shape_features is not None else self.encode_shape(shape_map)
        parts = [x_t, shape_feat]
        for name, use, m in (("coarse_map", self.use_coarse, coarse_map), ("smooth_map", self.use_smooth, smooth_map)):
            if use and m is None:
                raise ValueError(f"FineUNet was built with {name} as a condition: pass it")
            if not use and m is not None:
                raise ValueError(f"FineUNet was built without {name}: do not pass it")
            if use:
                parts.append(m)
        return self.unet(torch.cat(parts, dim=1), t, cond)


def build_fine_unet(cfg: FineConfig) -> FineUNet:
    """The fine-stage network at `cfg`'s size (paper config: 41 input channels, see module doc)."""
    in_ch = FineUNet.input_channels(cfg.shape_encoding_dim, cfg.use_coarse, cfg.use_smooth)
    unet = UNet(
        in_channels=in_ch,
        out_channels=TEXTURE_CHANNELS,
        channels=cfg.channels,
        encoder_blocks=cfg.encoder_blocks,
        decoder_blocks=cfg.decoder_blocks,
        attention_levels=cfg.attention_levels,
        dropout_levels=cfg.dropout_levels,
        dropout=cfg.dropout,
        num_heads=cfg.num_heads,
        norm_groups=cfg.norm_groups,
        cond_dim=cfg.cond_dim,
    )
    return FineUNet(unet, cfg.shape_encoding_dim, cfg.use_coarse, cfg.use_smooth)


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
