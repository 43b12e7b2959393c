"""PVD-Tex: point-voxel diffusion (PVD, Zhou et al. 2021) of the colours of the atlas texels.

The paper's baseline (Table 1, supplement "Training Configurations"): one point per valid
texel of the atlas, at the texel's surface position (`PreparedShape.coord`), and PVD's
PVCNN2 (`pointuv.models.pvcnn`, the network of the coarse stage) learns to denoise the RGB of
those points; the sampled colours are written straight back into their texels, so the
texture needs no interpolation. Texels outside the chart mask have no surface point and
are excluded (the generated texture is dilated there as the GT is, `data.dilate` rings).

What PVD-Tex keeps from PVD, all options of this method (`methods.pvd-tex`):
- diffusion: linear betas 1e-4 .. 0.02 over T = 1000, epsilon prediction, MSE, posterior
  variance beta_tilde (PVD's "fixedsmall"); PVD samples with all 1000 ancestral steps;
- network: PVCNN2 with PVD's layer table, embedding 64, dropout 0.1, attention.
- input: [xyz, noisy rgb] per point (PVD denoises its xyz input; here the xyz are clean
  and the colours are the diffused features). Normals are NOT given by default
  (`use_normals`): PVD conditions on positions only, and the normals, shape code and style
  label are what Point-UV's coarse stage adds; PVD-Tex is the unmodified backbone.

Every index and weight PVCNN2 derives from the positions (FPS centres, ball queries, voxel
cells, interpolation weights) is a `PointStructure`, computed once per point set and kept in
an LRU cache: with `train_points = 0` (every valid texel, the paper) a mesh's structure is
reused at every step and every sampling timestep.

Deviations: the paper trains PVD-Tex with "the same training scheme as PVD" (Adam, beta1
0.5, lr 2e-4 decayed 0.998 per epoch, no EMA); here the generic loop trains every method
alike (AdamW at `train.lr`, cyclic cosine schedule, EMA). `train_points > 0` trains on a
random subset of the valid texels per step (a memory knob; sampling always uses all), and
`clip_x0` (default on) clamps the predicted colours to [-1, 1] in every reverse step, which
PVD disables because point coordinates are unbounded, while colours are not.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from baselines.texels import texels_to_atlas, valid_texels
from pointuv.config import Config, ConfigError, DiffusionConfig, to_dict
from pointuv.data.shape import PreparedShape
from pointuv.diffusion.gaussian import q_sample, split_learned_range, vb_terms_bpd
from pointuv.diffusion.samplers import make_generators, sample_ancestral, sample_ddim
from pointuv.diffusion.schedule import Schedule, sampling_schedule
from pointuv.errors import SettingError
from pointuv.io import sha1_array
from pointuv.methods.base import Method, train_recipe
from pointuv.models.pvcnn import PVCNN2, PointStructure
from pointuv.ops.voxel import VoxelGrid
from pointuv.train.distributed import unwrap

STAGE = "points"
SAMPLERS = ("ancestral", "ddim")


def pvd_diffusion() -> DiffusionConfig:
    """PVD's diffusion: linear betas 1e-4 .. 0.02, T = 1000, eps prediction, fixed-small variance."""
    return DiffusionConfig(
        steps=1000,
        schedule="linear",
        beta_start=1e-4,
        beta_end=0.02,
        parameterization="eps",
        variance="beta_tilde",
        sample_steps=1000,
        sampler="ancestral",
    )


@dataclasses.dataclass
class PvdTexConfig:
    """Options of `pvd-tex` (YAML `methods: {pvd-tex: {...}}`); defaults = PVD's generation setup.

    A partial `diffusion` mapping is completed from PVD's diffusion (`pvd_diffusion`, this
    field's default), not from `DiffusionConfig`'s defaults (Point-UV's cosine schedule).
    """

    width_multiplier: float = 1.0  # PVCNN2 channel widths (1.0 = PVD's table)
    voxel_resolution_multiplier: float = 1.0
    center_multiplier: float = 1.0  # FPS centres per SA level (1.0 = 1024/256/64/16)
    embed_dim: int = 64
    dropout: float = 0.1
    attention: bool = True
    use_normals: bool = False  # add per-point normals to the input (PVD: no)
    train_points: int = 0  # texels per shape per training step; 0 = every valid texel
    clip_x0: bool = True  # clamp predicted colours to [-1, 1] while sampling
    structure_cache: int = 64  # point structures kept (LRU); execution only
    diffusion: DiffusionConfig = dataclasses.field(default_factory=pvd_diffusion)

    def __post_init__(self) -> None:
        where = "methods.pvd-tex"
        if self.train_points < 0 or self.structure_cache < 0:
            raise ConfigError(f"{where}: train_points and structure_cache must be >= 0")
        Schedule.from_config(self.diffusion)  # validates schedule and betas early


# Options that change how a run executes or samples, not what the network learns.
SAMPLING_OPTIONS = ("clip_x0", "structure_cache")
SAMPLING_DIFFUSION = ("sample_steps", "sampler", "ddim_eta")


class PvdTexNet(nn.Module):
    """PVCNN2 denoising the colours of point clouds, in groups of equal size.

    `forward` takes a list of groups so that a batch of atlases with different numbers of
    valid texels is one call (one DDP forward). Clouds of equal size share a group; every
    PVCNN2 operation is per sample (GroupNorm, attention, voxels), so grouping changes
    nothing but speed.
    """

    def __init__(self, opt: PvdTexConfig):
        super().__init__()
        self.use_normals = opt.use_normals
        variance_channels = 3 if opt.diffusion.variance == "learned_range" else 0
        self.pvcnn = PVCNN2(
            extra_feature_channels=6 if opt.use_normals else 3,
            out_channels=3 + variance_channels,
            embed_dim=opt.embed_dim,
            use_attention=opt.attention,
            dropout=opt.dropout,
            width_multiplier=opt.width_multiplier,
            voxel_resolution_multiplier=opt.voxel_resolution_multiplier,
            center_multiplier=opt.center_multiplier,
        )

    def denoise(
        self,
        x_t: torch.Tensor,
        t: torch.Tensor,
        xyz: torch.Tensor,
        normals: torch.Tensor | None,
        structure: PointStructure,
    ) -> torch.Tensor:
        """x_t: (B, 3, N) noisy colours in the chain's space; t: (B,) int64 original timesteps;
        xyz, normals: (B, N, 3); structure: of xyz. Returns (B, 3, N), or (B, 6, N) with a
        learned variance."""
        features = torch.cat([x_t, normals.transpose(1, 2)], dim=1) if self.use_normals else x_t
        return self.pvcnn(xyz, features, t, structure=structure)

    def forward(self, groups: Sequence[tuple]) -> list[torch.Tensor]:
        """groups: (x_t, t, xyz, normals, structure) tuples as `denoise` takes them; one output each."""
        return [self.denoise(*g) for g in groups]


def cat_structures(structures: Sequence[PointStructure]) -> PointStructure:
    """Batch the `PointStructure`s of equal-size clouds along the batch axis."""
    if len(structures) == 1:
        return structures[0]
    cat = lambda xs: torch.cat(list(xs), dim=0)  # noqa: E731
    first = structures[0]
    grids = {
        k: VoxelGrid(
            g.resolution,
            *(
                cat(getattr(s.grids[k], f) for s in structures)
                for f in ("norm_coords", "voxel_idx", "corner_idx", "corner_weights")
            ),
        )
        for k, g in first.grids.items()
    }
    fields = ("xyz", "neighbors", "offsets", "interp_idx", "interp_weights")
    lists = {f: [cat(level) for level in zip(*(getattr(s, f) for s in structures))] for f in fields}
    return PointStructure(**lists, grids=grids)


@dataclasses.dataclass(frozen=True)
class TexelCloud:
    """The points of one shape: its valid texels (or a subset), positions, normals, GT colours.

    Attributes:
        texels: (N,) int64 flat row-major texel indices into the R x R atlas.
        xyz, normal: (N, 3) float32 surface position and normal of each texel.
        color: (N, 3) float32 GT colour in [0, 1].
    """

    texels: np.ndarray
    xyz: np.ndarray
    normal: np.ndarray
    color: np.ndarray

    @staticmethod
    def of(shape: PreparedShape, texels: np.ndarray | None = None) -> "TexelCloud":
        valid = valid_texels(shape) if texels is None else texels
        return TexelCloud(
            texels=valid,
            xyz=shape.coord.reshape(-1, 3)[valid].astype(np.float32),
            normal=shape.normal.reshape(-1, 3)[valid].astype(np.float32),
            color=shape.texture.reshape(-1, 3)[valid].astype(np.float32),
        )


class PvdTex(Method):
    Config = PvdTexConfig
    SAMPLING_KNOBS = ("sample_steps", "sampler")

    def __init__(self, cfg: Config, name: str | None = None):
        super().__init__(cfg, name)
        self.schedule = Schedule.from_config(self.options.diffusion)
        self._structures: OrderedDict[tuple[str, int, str, str], PointStructure] = OrderedDict()

    def stages(self) -> list[str]:
        return [STAGE]

    def build_model(self, stage: str) -> nn.Module:
        self.check_stage(stage)
        return PvdTexNet(self.options)

    def stage_config(self, stage: str) -> dict[str, Any]:
        options = to_dict(self.options)
        for k in SAMPLING_OPTIONS:
            options.pop(k)
        for k in SAMPLING_DIFFUSION:
            options["diffusion"].pop(k)
        return {"method_class": type(self).__name__, "train": train_recipe(self.cfg.train), "options": options}

    # ------------------------------------------------------------------ point structures

    def structure(
        self, net: PvdTexNet, shape: PreparedShape, cloud: TexelCloud, device: torch.device
    ) -> PointStructure:
        """PVCNN2's `PointStructure` of a shape's cloud on `device`, cached (LRU) by
        (shape id, exact positions, device): a mesh's structure serves every step."""
        key = (shape.shape_id, len(cloud.texels), sha1_array(cloud.xyz), str(device))
        if key in self._structures:
            self._structures.move_to_end(key)
            return self._structures[key]
        s = net.pvcnn.structure(torch.from_numpy(cloud.xyz)[None].to(device))
        if self.options.structure_cache > 0:
            self._structures[key] = s
            while len(self._structures) > self.options.structure_cache:
                self._structures.popitem(last=False)
        return s

    # ------------------------------------------------------------------ training

    def training_clouds(
        self, batch: Sequence[PreparedShape], generators: Sequence[torch.Generator]
    ) -> list[TexelCloud]:
        """The texels each sample trains on: all valid ones, or `train_points` drawn from its generator."""
        k = self.options.train_points
        clouds = []
        for shape, g in zip(batch, generators):
            full = TexelCloud.of(shape)
            if k == 0:
                clouds.append(full)
                continue
            m = len(full.texels)
            pick = torch.randperm(m, generator=g)[:k] if m >= k else torch.randint(m, (k,), generator=g)
            clouds.append(TexelCloud.of(shape, full.texels[np.sort(pick.numpy())]))
        return clouds

    def training_loss(
        self, stage: str, model: nn.Module, batch: Sequence[PreparedShape], generators: Sequence[torch.Generator]
    ) -> dict[str, torch.Tensor]:
        """Per-sample (B,) terms: "loss" and "mse" (of the eps prediction), plus "vb" for a learned variance.

        Sample i draws, from generators[i] alone: its texel subset (if `train_points`), its
        timestep, its noise.
        """
        self.check_stage(stage)
        if len(generators) != len(batch):
            raise ValueError(f"{self.variant}: {len(generators)} generators for {len(batch)} shapes")
        device = next(model.parameters()).device
        d = self.options.diffusion
        clouds = self.training_clouds(batch, generators)
        t = torch.cat([torch.randint(0, self.schedule.num_steps, (1,), generator=g) for g in generators]).to(device)
        eps = [torch.randn(1, 3, len(c.texels), generator=g).to(device) for c, g in zip(clouds, generators)]
        x0 = [torch.from_numpy(c.color.T.copy())[None].to(device) * 2.0 - 1.0 for c in clouds]
        x_t = [q_sample(x, t[i : i + 1], e, self.schedule) for i, (x, e) in enumerate(zip(x0, eps))]
        outputs = self._predict(model, batch, clouds, x_t, self.schedule.timesteps.to(device)[t])

        mse, vb = [], []
        for i, out in enumerate(outputs):
            pred, v = split_learned_range(out) if d.variance == "learned_range" else (out, None)
            target = eps[i] if d.parameterization == "eps" else x0[i]
            mse.append(((target - pred) ** 2).mean())
            if v is not None:
                # As improved DDPM: the VB term trains only the variance, rescaled by T / 1000.
                frozen = torch.cat([pred.detach(), v], dim=1)
                ti = t[i : i + 1]
                vb.append(
                    vb_terms_bpd(frozen, x0[i], x_t[i], ti, self.schedule, d.parameterization, d.variance)[0]
                    * (self.schedule.num_steps / 1000.0)
                )
        terms = {"loss": torch.stack(mse), "mse": torch.stack(mse).detach()}
        if vb:
            terms["vb"] = torch.stack(vb).detach()
            terms["loss"] = terms["loss"] + torch.stack(vb)
        return terms

    def _predict(
        self,
        model: nn.Module,
        batch: Sequence[PreparedShape],
        clouds: Sequence[TexelCloud],
        x_t: Sequence[torch.Tensor],
        ts: torch.Tensor,
    ) -> list[torch.Tensor]:
        """One network call for the whole batch; clouds of equal size are stacked into a group.

        Full clouds (every valid texel) use the cached per-mesh structures; random subsets
        get a structure computed for the step.
        """
        net = unwrap(model)
        device = ts.device
        groups: OrderedDict[int, list[int]] = OrderedDict()
        for i, c in enumerate(clouds):
            groups.setdefault(len(c.texels), []).append(i)
        packed = []
        for idx in groups.values():
            xyz = torch.cat([torch.from_numpy(clouds[i].xyz)[None] for i in idx]).to(device)
            normals = (
                torch.cat([torch.from_numpy(clouds[i].normal)[None] for i in idx]).to(device)
                if net.use_normals
                else None
            )
            if self.options.train_points == 0:
                structure = cat_structures([self.structure(net, batch[i], clouds[i], device) for i in idx])
            else:
                structure = net.pvcnn.structure(xyz)
            packed.append((torch.cat([x_t[i] for i in idx]), ts[idx], xyz, normals, structure))
        outputs: list[torch.Tensor] = [torch.empty(0)] * len(clouds)
        for idx, out in zip(groups.values(), model(packed)):
            for k, i in enumerate(idx):
                outputs[i] = out[k : k + 1]
        return outputs

    # ------------------------------------------------------------------ sampling

    @torch.no_grad()
    def sample(
        self,
        models: dict[str, nn.Module],
        shapes: Sequence[PreparedShape],
        seeds: Sequence[int],
        progress: bool = False,
        sample_steps: int | None = None,
        sampler: str | None = None,
    ) -> list[torch.Tensor]:
        """Denoise the colours of every valid texel of each shape; one texture per (shape, seed).

        Args:
            sample_steps: reverse steps (default `diffusion.sample_steps`; fewer respaces the chain).
            sampler: "ancestral" (PVD) or "ddim" (eta = `diffusion.ddim_eta`).

        Returns:
            B tensors (3, R_i, R_i) float32 in [0, 1] on the CPU; the sampled colours at the
            valid texels, dilated `data.dilate` rings beyond the mask as the GT texture is.
        """
        net = self._model(models)
        if len(shapes) != len(seeds):
            raise SettingError(f"{self.variant}: {len(shapes)} shapes but {len(seeds)} seeds")
        d = self.options.diffusion
        sampler = sampler or d.sampler
        if sampler not in SAMPLERS:
            raise SettingError(f"sampler={sampler!r}: expected one of {', '.join(SAMPLERS)}")
        schedule = sampling_schedule(self.options.diffusion, sample_steps, full=self.schedule)
        device = next(net.parameters()).device
        out = []
        with self.eval_mode(net):
            for shape, seed in zip(shapes, seeds):
                cloud = TexelCloud.of(shape)
                xyz = torch.from_numpy(cloud.xyz)[None].to(device)
                normals = torch.from_numpy(cloud.normal)[None].to(device) if net.use_normals else None
                structure = self.structure(net, shape, cloud, device)
                fn = lambda x, ts: net.denoise(x, ts, xyz, normals, structure)  # noqa: E731
                common = dict(
                    generators=make_generators([seed]),
                    parameterization=d.parameterization,
                    variance=d.variance,
                    clip_x0=self.options.clip_x0,
                    progress=progress,
                    device=device,
                )
                shape_ = (1, 3, len(cloud.texels))
                if sampler == "ddim":
                    x = sample_ddim(fn, shape_, schedule, eta=d.ddim_eta, **common)
                else:
                    x = sample_ancestral(fn, shape_, schedule, **common)
                rgb = ((x[0].T.float().cpu() + 1.0) / 2.0).clamp(0.0, 1.0).numpy()
                out.append(texels_to_atlas(rgb, cloud.texels, shape.mask, self.cfg.data.dilate))
        return out

    def _model(self, models: dict[str, nn.Module]) -> PvdTexNet:
        return self.network(models, STAGE, PvdTexNet)
