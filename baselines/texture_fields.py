"""Texture Fields (Oechsle et al., ICCV 2019) as an unconditional texture VAE.

The baseline the paper compares against in Table 1 ("Texture Fields"). Three networks, one
trainable stage ("field"):

- shape encoder: a PointNet over the K surface points and their normals -> shape code c
  (512-d; Texture Fields' `SimplePointnet`: leaky ReLU, average pooling, pooled features
  concatenated back to every point);
- VAE encoder: the same PointNet over the GT-coloured points [xyz, normal, rgb], with c
  added after its first layer -> (mu, log sigma) of q(z | texture, shape), z 512-d;
- texture field t(p; c, z): pointwise ResNet blocks on the raw 3D position p, with a linear
  map of [c, z] added before every block, sigmoid RGB (Texture Fields' `DecoderEachLayerC`).

Training maximises the ELBO as Texture Fields does:
``loss = loss_weight * (MSE(t(p), rgb_gt(p)) + kl_weight * KL(q(z) || N(0, I)))``, with the
MSE averaged over query points and the KL summed over z and normalised like Texture Fields'
(which divides by the 3 * 128 * 128 values of one rendered view). Sampling draws
z ~ N(0, I) from the sample's seed and evaluates the field at every valid texel's surface
position (`PreparedShape.coord`), which fills the atlas directly.

Why surface colours instead of rendered views: Texture Fields supervises the field at the 3D
points that the pixels of rendered GT views see. Our renderer is unlit: a rendered pixel is
the bilinear lookup of the texture at the pixel's atlas coordinate, i.e. a fixed convex mix
of at most four texels whose colours are the GT texture at those texels' surface positions.
A per-pixel loss over views is therefore a loss on the same surface colours, weighted by how
often and how large each surface patch is seen (and blind to occluded ones); the per-texel
loss here weights the surface by atlas area (xatlas charts are near-isometric) and sees all
of it. Both are minimised by the same field (the GT colour at every surface point), so
training on texels changes the weighting, not the target, and saves rendering.

Deviations from Texture Fields, all configurable: the VAE encoder reads coloured points, not
a rendered 128 x 128 image (our GT lives on the surface; a view shows only part of it); the
shape encoder sees the K FPS points of the prepared shape (Texture Fields: 2048 random
points); the query set is `query_points` random valid texels per shape per step (Texture
Fields: the pixels of one 128 x 128 view).

Optimiser: Texture Fields trains with RMSprop at lr 1e-4 and no EMA; here the generic loop
(`pointuv.train.loop`) trains every method alike, with AdamW at `train.lr`, the cyclic cosine
schedule and EMA weights for sampling.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Iterable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from baselines.texels import texels_to_atlas, valid_texels
from pointuv.config import ConfigError
from pointuv.data.shape import PreparedShape
from pointuv.errors import InputDataError, SettingError
from pointuv.methods.base import Method

STAGE = "field"
QUERY_CHUNK = 65536  # texels per field evaluation at sampling time (bounds memory at R = 512)


@dataclasses.dataclass
class TextureFieldsConfig:
    """Options of `texture-fields` (YAML `methods: {texture-fields: {...}}`); defaults = Texture Fields' VAE."""

    c_dim: int = 512  # shape code (Texture Fields `c_dim`)
    z_dim: int = 512  # latent (Texture Fields VAE `z_dim`)
    hidden_size: int = 128  # width of the field's ResNet blocks
    num_blocks: int = 5  # ResNet blocks in the field, [c, z] injected before each
    encoder_hidden: int = 128  # PointNet width (shape and VAE encoders)
    query_points: int = 16384  # texels supervised per shape per step (= one 128 x 128 view)
    loss_weight: float = 10.0  # Texture Fields `weight_vaeloss`
    kl_weight: float = 1.0 / (3 * 128 * 128)  # KL normaliser: values of one 128 x 128 RGB view

    def __post_init__(self) -> None:
        where = "methods.texture-fields"
        for name in ("c_dim", "z_dim", "hidden_size", "num_blocks", "encoder_hidden", "query_points"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{where}.{name}={getattr(self, name)}: must be >= 1")
        if self.loss_weight <= 0 or self.kl_weight < 0:
            raise ConfigError(f"{where}: loss_weight must be > 0 and kl_weight >= 0")


# --------------------------------------------------------------------------- networks


def _leaky(x: torch.Tensor) -> torch.Tensor:
    return F.leaky_relu(x, 0.2)


class PointNetEncoder(nn.Module):
    """Texture Fields' `SimplePointnet`: per-point MLP with average-pooled context, pooled to a code.

    Args:
        in_dim: channels per point (6 for [xyz, normal], 9 with rgb).
        out_dim: code width.
        hidden: hidden width.
        cond_dim: width of a global condition added after the first layer (0 = none).
        heads: number of output codes (2 for a VAE's mean and log-std).
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: int = 128, cond_dim: int = 0, heads: int = 1):
        super().__init__()
        self.conv_p = nn.Conv1d(in_dim, 2 * hidden, 1)
        self.convs = nn.ModuleList([nn.Conv1d(2 * hidden, hidden, 1) for _ in range(4)])
        self.fc_cond = nn.Linear(cond_dim, 2 * hidden) if cond_dim > 0 else None
        self.heads = nn.ModuleList([nn.Linear(hidden, out_dim) for _ in range(heads)])

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> list[torch.Tensor]:
        """x: (B, in_dim, N) float; cond: (B, cond_dim) or None. Returns `heads` tensors (B, out_dim)."""
        net = self.conv_p(x)
        if self.fc_cond is not None:
            net = net + self.fc_cond(cond)[:, :, None]
        for i, conv in enumerate(self.convs):
            net = conv(_leaky(net))
            if i < len(self.convs) - 1:
                net = torch.cat([net, net.mean(dim=2, keepdim=True).expand_as(net)], dim=1)
        pooled = _leaky(net.mean(dim=2))
        return [head(pooled) for head in self.heads]


class ResnetBlockPointwise(nn.Module):
    """Pre-activation pointwise ResNet block; the residual branch starts at zero (identity at init)."""

    def __init__(self, width: int):
        super().__init__()
        self.conv_0 = nn.Conv1d(width, width, 1)
        self.conv_1 = nn.Conv1d(width, width, 1)
        nn.init.zeros_(self.conv_1.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv_1(_leaky(self.conv_0(_leaky(x))))


class TextureField(nn.Module):
    """t(p; c, z) -> rgb: pointwise ResNet on raw xyz with [c, z] injected before every block."""

    def __init__(self, c_dim: int, z_dim: int, hidden: int = 128, num_blocks: int = 5):
        super().__init__()
        self.conv_p = nn.Conv1d(3, hidden, 1)
        self.fc_cz = nn.ModuleList([nn.Linear(c_dim + z_dim, hidden) for _ in range(num_blocks)])
        self.blocks = nn.ModuleList([ResnetBlockPointwise(hidden) for _ in range(num_blocks)])
        self.conv_out = nn.Conv1d(hidden, 3, 1)
        nn.init.zeros_(self.conv_out.weight)

    def forward(self, p: torch.Tensor, c: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """p: (B, 3, N) positions in [-0.5, 0.5]; c: (B, c_dim); z: (B, z_dim). Returns (B, 3, N) in (0, 1)."""
        cz = torch.cat([c, z], dim=1)
        net = self.conv_p(p)
        for fc, block in zip(self.fc_cz, self.blocks):
            net = block(net + fc(cz)[:, :, None])
        return torch.sigmoid(self.conv_out(_leaky(net)))


class TextureFieldsNet(nn.Module):
    """The whole Texture Fields VAE: shape encoder, VAE encoder, texture field."""

    def __init__(self, opt: TextureFieldsConfig):
        super().__init__()
        self.c_dim, self.z_dim = opt.c_dim, opt.z_dim
        self.shape_encoder = PointNetEncoder(6, opt.c_dim, opt.encoder_hidden)
        self.vae_encoder = PointNetEncoder(9, opt.z_dim, opt.encoder_hidden, cond_dim=opt.c_dim, heads=2)
        self.field = TextureField(opt.c_dim, opt.z_dim, opt.hidden_size, opt.num_blocks)

    def encode_shape(self, points: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        """points, normals: (B, N, 3). Returns the shape code c (B, c_dim)."""
        return self.shape_encoder(torch.cat([points, normals], dim=2).transpose(1, 2))[0]

    def encode_texture(
        self, points: torch.Tensor, normals: torch.Tensor, colors: torch.Tensor, c: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """GT-coloured points (B, N, 3) x 3 and c (B, c_dim) -> (mu, log_sigma), each (B, z_dim)."""
        x = torch.cat([points, normals, colors * 2.0 - 1.0], dim=2).transpose(1, 2)
        mu, log_sigma = self.vae_encoder(x, c)
        return mu, log_sigma

    def forward(
        self,
        query: torch.Tensor,
        points: torch.Tensor,
        normals: torch.Tensor,
        colors: torch.Tensor | None = None,
        eps: torch.Tensor | None = None,
        z: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Colours at query positions; one call, so DDP sees every parameter used.

        Args:
            query: (B, Q, 3) float positions in [-0.5, 0.5].
            points, normals: (B, K, 3) float surface samples of each shape.
            colors: (B, K, 3) float GT colours in [0, 1] at `points` (training: encode q(z)).
            eps: (B, z_dim) standard normal draws for the reparameterised z (with `colors`).
            z: (B, z_dim) latent to decode instead (sampling: z ~ N(0, I)).

        Returns:
            rgb (B, Q, 3) in (0, 1), and (mu, log_sigma) (B, z_dim) each when `colors` is given,
            else (None, None).
        """
        c = self.encode_shape(points, normals)
        mu = log_sigma = None
        if colors is not None:
            mu, log_sigma = self.encode_texture(points, normals, colors, c)
            z = mu + torch.exp(log_sigma) * eps
        if z is None:
            raise ValueError("TextureFieldsNet: give either colors and eps (training) or z (sampling)")
        rgb = self.field(query.transpose(1, 2), c, z).transpose(1, 2)
        return rgb, mu, log_sigma


def kl_standard_normal(mu: torch.Tensor, log_sigma: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, sigma^2) || N(0, I)) summed over the last dim: (B, D) -> (B,)."""
    return 0.5 * (mu**2 + torch.exp(2.0 * log_sigma) - 1.0 - 2.0 * log_sigma).sum(dim=-1)


# --------------------------------------------------------------------------- method


def _points(shapes: Sequence[PreparedShape], device: torch.device) -> tuple[torch.Tensor, ...]:
    """Stack the shapes' K points, normals and colours: three (B, K, 3) float32 tensors."""
    counts = {len(s.points) for s in shapes}
    if len(counts) != 1:
        raise InputDataError(
            f"texture-fields: shapes in a batch must have the same number of points, got {sorted(counts)}"
        )
    return tuple(
        torch.from_numpy(np.stack([getattr(s, k) for s in shapes])).float().to(device)
        for k in ("points", "point_normals", "point_colors")
    )


class TextureFields(Method):
    Config = TextureFieldsConfig
    SAMPLING_KNOBS = ()

    def stages(self) -> list[str]:
        return [STAGE]

    def build_model(self, stage: str) -> nn.Module:
        self.check_stage(stage)
        return TextureFieldsNet(self.options)

    def training_loss(
        self, stage: str, model: nn.Module, batch: Sequence[PreparedShape], generators: Sequence[torch.Generator]
    ) -> dict[str, torch.Tensor]:
        """Per-sample ELBO terms, each (B,): "loss", "recon" (MSE on [0, 1] colours), "kl" (nats).

        Sample i's query texels and reparameterisation noise come from generators[i] alone.
        """
        self.check_stage(stage)
        device = next(model.parameters()).device
        opt = self.options
        query, target = zip(*(self._queries(s, g) for s, g in zip(batch, generators)))
        eps = torch.stack([torch.randn(opt.z_dim, generator=g) for g in generators])
        points, normals, colors = _points(batch, device)
        rgb, mu, log_sigma = model(torch.stack(query).to(device), points, normals, colors, eps=eps.to(device))
        recon = ((rgb - torch.stack(target).to(device)) ** 2).mean(dim=(1, 2))
        kl = kl_standard_normal(mu, log_sigma)
        loss = opt.loss_weight * (recon + opt.kl_weight * kl)
        return {"loss": loss, "recon": recon.detach(), "kl": kl.detach()}

    def _queries(self, shape: PreparedShape, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """`query_points` random valid texels of one shape: positions and GT colours, (Q, 3) each.

        Without replacement when the atlas has enough valid texels, with replacement otherwise,
        so every shape contributes the same number of queries.
        """
        q = self.options.query_points
        valid = torch.from_numpy(valid_texels(shape))
        m = valid.numel()
        pick = torch.randperm(m, generator=generator)[:q] if m >= q else torch.randint(m, (q,), generator=generator)
        flat = valid[pick]
        return torch.from_numpy(shape.coord.reshape(-1, 3))[flat].float(), torch.from_numpy(
            shape.texture.reshape(-1, 3)
        )[flat].float()

    @torch.no_grad()
    def sample(
        self,
        models: dict[str, nn.Module],
        shapes: Sequence[PreparedShape],
        seeds: Sequence[int],
        progress: bool = False,
    ) -> list[torch.Tensor]:
        """One texture per (shape, seed): z ~ N(0, I) from `seed`, the field at every valid texel.

        Returns (3, R, R) float32 in [0, 1]: the field's colours at the valid texels, dilated
        `data.dilate` rings beyond the mask as the GT texture is.
        """
        net = self._model(models)
        if len(shapes) != len(seeds):
            raise SettingError(f"texture-fields: {len(shapes)} shapes but {len(seeds)} seeds")
        device = next(net.parameters()).device
        out = []
        with self.eval_mode(net):
            for shape, seed in _progress(zip(shapes, seeds), len(shapes), progress, self.variant):
                valid = valid_texels(shape)
                z = torch.randn(1, net.z_dim, generator=torch.Generator().manual_seed(int(seed))).to(device)
                points, normals, _ = _points([shape], device)
                coord = torch.from_numpy(shape.coord.reshape(-1, 3)[valid]).float()
                chunks = [coord[None, i : i + QUERY_CHUNK].to(device) for i in range(0, len(coord), QUERY_CHUNK)]
                rgb = torch.cat([net(q, points, normals, z=z)[0][0].cpu() for q in chunks])
                out.append(texels_to_atlas(rgb, valid, shape.mask, self.cfg.data.dilate))
        return out

    def _model(self, models: dict[str, nn.Module]) -> TextureFieldsNet:
        return self.network(models, STAGE, TextureFieldsNet)


# --------------------------------------------------------------------------- helpers


def _progress(it: Iterable[Any], total: int, enabled: bool, desc: str) -> Iterable[Any]:
    if not enabled:
        return it

    return tqdm(it, total=total, desc=desc, unit="shape")
