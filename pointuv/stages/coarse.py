"""The coarse stage of Point-UV: point-colour diffusion on K surface points (paper section 3.1).

Training (supplement Algorithm 1): z_0 = GT point colours in [-1, 1], t ~ U{0..T-1},
z_t = sqrt(abar) z_0 + sqrt(1 - abar) eps, loss = ||z_0 - G^1(z_t, t, x_shape, z_coord, z_style)||^2,
plus the variational term when the variance is learned (the authors' code; improved DDPM hybrid;
`CoarseConfig.vb_terms` chooses improved DDPM's T/1000-rescaled term or the authors' unscaled
one without the t = 0 term).

Sampling: ancestral over all T steps (the authors') or a respaced / DDIM chain, one seeded
noise stream per sample, with the semantics of `CoarseConfig.sampler` (the "pointuv" preset
clamps x0_hat to [-1, 1] at every step, the "authors" preset does not; docs/samplers.md).
The style label is the shape's own at training time and drawn uniformly at test time
(paper: "we uniformly sample style labels"). The sampled point colours become the coarse map
(k-NN into every valid texel) and the smooth map (mean per 4-connected chart region), the
fine stage's conditions.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Sequence

import numpy as np
import torch

from pointuv.config import CoarseConfig
from pointuv.data.maps import coarse_map, smooth_map
from pointuv.data.shape import PreparedShape
from pointuv.diffusion.gaussian import training_loss
from pointuv.diffusion.samplers import make_generators, sample_ancestral, sample_ddim
from pointuv.diffusion.schedule import Schedule, sampling_schedule
from pointuv.errors import InputDataError, SettingError
from pointuv.io import sha1_array
from pointuv.models.coarse import CoarseInputs, CoarseNet, coarse_variance
from pointuv.models.pvcnn import PointStructure
from pointuv.seeds import COARSE_STYLE_DRAW, derive_seed
from pointuv.stages.sampling import coarse_sampling, floor_levels
from pointuv.train.distributed import unwrap

SAMPLERS = ("ancestral", "ddim")


def _device(model: torch.nn.Module) -> torch.device:
    return next(model.parameters()).device


class StructureCache:
    """PVCNN2 `PointStructure`s per shape, least recently used first out.

    A shape's points never change, so FPS, ball queries, voxel placements and interpolation
    weights are computed once per (shape, network table, device) and reused every epoch and
    every sampling step. Keys include a hash of the points, so an edited shape is recomputed.
    """

    def __init__(self, max_entries: int = 256):
        self.max_entries = max_entries
        self._entries: OrderedDict[tuple, PointStructure] = OrderedDict()

    def __len__(self) -> int:
        return len(self._entries)

    def batch(self, net: CoarseNet, shapes: Sequence[PreparedShape], xyz: torch.Tensor) -> PointStructure:
        """The structure of xyz (B, K, 3) (the shapes' points on the network's device)."""
        backbone = net.backbone
        table = (tuple(backbone.sa_levels), tuple(sorted(backbone.placements())))
        parts = []
        for i, shape in enumerate(shapes):
            key = (shape.shape_id, sha1_array(shape.points), str(xyz.device), table)
            if key in self._entries:
                self._entries.move_to_end(key)
            else:
                self._entries[key] = backbone.structure(xyz[i : i + 1])
                while len(self._entries) > self.max_entries:
                    self._entries.popitem(last=False)
            parts.append(self._entries[key])
        return PointStructure.cat(parts)


def coarse_inputs(
    model: CoarseNet,
    shapes: Sequence[PreparedShape],
    style_labels: Sequence[int] | None = None,
    cond: torch.Tensor | None = None,
    cache_shape_code: bool = False,
    structures: StructureCache | None = None,
) -> CoarseInputs:
    """Stack the shapes' points, normals and shape maps on the model's device and prepare them.

    Args:
        model: the coarse network (or its DDP wrapper).
        shapes: B prepared shapes with the same number of points K.
        style_labels: B labels; default each shape's own `style_label` (needed when the model
            uses style guidance).
        cond: optional (B, cond_dim) external conditioning embedding.
        cache_shape_code: compute f_g now, without gradients (sampling).
        structures: optional per-shape cache of the PVCNN2 neighbourhood structures.
    """
    net: CoarseNet = unwrap(model)
    if not shapes:
        raise ValueError("coarse stage: empty batch of shapes")
    counts = {len(s.points) for s in shapes}
    if len(counts) != 1:
        raise InputDataError(
            f"coarse stage: all shapes in a batch need the same number of points, got {sorted(counts)}"
        )
    dev = _device(net)
    if style_labels is None and net.style_embed is not None:
        missing = [s.shape_id for s in shapes if s.style_label is None]
        if missing:
            raise InputDataError(
                f"coarse stage: style guidance needs style labels, none for {missing} "
                "(run style labelling in `pointuv prepare`)"
            )
        style_labels = [int(s.style_label) for s in shapes]
    xyz = torch.from_numpy(np.stack([s.points for s in shapes])).float().to(dev)
    normals = torch.from_numpy(np.stack([s.point_normals for s in shapes])).float().to(dev)
    maps = [s.shape_map(net.cfg.shape_map).to(dev) for s in shapes]
    labels = None if style_labels is None else torch.tensor(list(style_labels), dtype=torch.long, device=dev)
    structure = None if structures is None else structures.batch(net, shapes, xyz)
    return net.prepare(
        xyz,
        normals,
        maps,
        labels,
        None if cond is None else cond.to(dev),
        cache_shape_code=cache_shape_code,
        structure=structure,
    )


def point_colors_signed(shapes: Sequence[PreparedShape]) -> torch.Tensor:
    """GT point colours as z_0: (B, 3, K) float32 in [-1, 1]."""
    c = torch.from_numpy(np.stack([s.point_colors for s in shapes])).float()
    return (c * 2.0 - 1.0).transpose(1, 2).contiguous()


def coarse_training_loss(
    model: CoarseNet,
    shapes: Sequence[PreparedShape],
    schedule: Schedule,
    cfg: CoarseConfig,
    generators: Sequence[torch.Generator],
    cond: torch.Tensor | None = None,
    structures: StructureCache | None = None,
) -> dict[str, torch.Tensor]:
    """Per-sample coarse-stage loss of one batch (supplement L_coarse; hybrid loss if learned variance).

    Args:
        model: the coarse network, possibly DDP-wrapped, in train mode (its dropout draws from
            the global torch RNG, which the training loop seeds per step).
        shapes: B prepared shapes (each with a style label when style guidance is on).
        schedule: the training schedule (`Schedule.from_config(cfg.diffusion)`).
        generators: B CPU generators; generators[i] is the only randomness of sample i, drawn
            in this order: timestep, noise (3, K).
        cond: optional (B, cond_dim) external conditioning embedding.
        structures: optional per-shape cache of PVCNN2 structures (saves FPS / ball queries).

    Returns:
        (B,) tensors: "loss" (minimised, differentiable), "mse", and "vb" when the variance is learned.
    """
    b = len(shapes)
    if len(generators) != b:
        raise ValueError(f"coarse_training_loss: {len(generators)} generators for {b} shapes")
    dev = _device(model)
    x0 = point_colors_signed(shapes).to(dev)
    t = torch.cat([torch.randint(0, schedule.num_steps, (1,), generator=g) for g in generators]).to(dev)
    eps = torch.stack([torch.randn(x0.shape[1:], generator=g) for g in generators]).to(dev)
    inputs = coarse_inputs(model, shapes, cond=cond, structures=structures)
    terms = training_loss(
        lambda x, ts: model(x, ts, inputs),
        x0,
        t,
        eps,
        schedule,
        cfg.diffusion.parameterization,
        coarse_variance(cfg),
        vb_terms=cfg.vb_terms,
    )
    return {k: (v if k == "loss" else v.detach()) for k, v in terms.items()}


def draw_style_labels(seeds: Sequence[int], num_styles: int) -> list[int]:
    """A uniform style label per seed, from a stream independent of that seed's noise."""
    return [
        int(
            torch.randint(
                num_styles, (1,), generator=torch.Generator().manual_seed(derive_seed(int(s), COARSE_STYLE_DRAW))
            )
        )
        for s in seeds
    ]


@torch.no_grad()
def sample_coarse(
    model: CoarseNet,
    shapes: Sequence[PreparedShape],
    seeds: Sequence[int],
    cfg: CoarseConfig,
    *,
    style_labels: Sequence[int] | None = None,
    sample_steps: int | None = None,
    cond: torch.Tensor | None = None,
    structures: StructureCache | None = None,
    progress: bool = False,
) -> list[torch.Tensor]:
    """Generate point colours for each (shape, seed).

    Args:
        model: trained coarse network (EMA weights); put in eval mode for the call.
        shapes: B prepared shapes with equal K.
        seeds: B integer seeds; sample i depends only on (shapes[i], seeds[i]) (and its style label).
        cfg: the coarse config (schedule, parameterization, `coarse_variance`, sampler, ddim_eta,
            and the sampler semantics `cfg.sampler`).
        style_labels: B labels; default drawn uniformly per seed (`draw_style_labels`).
            Must be None when the model has no style guidance.
        sample_steps: reverse steps (default cfg.diffusion.sample_steps; T = the authors' full chain).
        cond: optional (B, cond_dim) conditioning embedding.
        structures: optional per-shape cache of PVCNN2 structures.

    Returns:
        B tensors (K, 3) float32 on the CPU, in each shape's point order: clamped to [0, 1],
        or, with `cfg.sampler`'s `clamp_points` off (the authors'), unclipped (x0 + 1) / 2, which
        `coarse_stage_maps` spreads before it clamps.
    """
    if len(seeds) != len(shapes):
        raise SettingError(f"sample_coarse: {len(shapes)} shapes but {len(seeds)} seeds")
    if cfg.diffusion.sampler not in SAMPLERS:
        raise SettingError(f"coarse.diffusion.sampler={cfg.diffusion.sampler!r}: expected one of {', '.join(SAMPLERS)}")
    net: CoarseNet = unwrap(model)
    if net.style_embed is None:
        if style_labels is not None:
            raise SettingError(
                "sample_coarse: style labels given but the model has no style guidance (coarse.style_guidance)"
            )
    elif style_labels is None:
        style_labels = draw_style_labels(seeds, net.num_styles)
    elif len(style_labels) != len(shapes):
        raise SettingError(f"sample_coarse: {len(shapes)} shapes but {len(style_labels)} style labels")
    was_training = model.training
    model.eval()
    try:
        inputs = coarse_inputs(model, shapes, style_labels, cond, cache_shape_code=True, structures=structures)
        schedule = sampling_schedule(cfg.diffusion, sample_steps)
        dev = _device(model)
        shape = (len(shapes), 3, len(shapes[0].points))
        kw = dict(
            generators=make_generators(seeds),
            parameterization=cfg.diffusion.parameterization,
            variance=coarse_variance(cfg),
            clip_x0=coarse_sampling(cfg).clip_x0,
            progress=progress,
            device=dev,
        )
        fn = lambda x, ts: model(x, ts, inputs)  # noqa: E731
        if cfg.diffusion.sampler == "ddim":
            z0 = sample_ddim(fn, shape, schedule, eta=cfg.diffusion.ddim_eta, **kw)
        else:
            z0 = sample_ancestral(fn, shape, schedule, **kw)
    finally:
        model.train(was_training)
    colors = (z0.float().cpu() + 1.0) / 2.0
    if coarse_sampling(cfg).clamp_points:
        colors = colors.clamp(0.0, 1.0)
    return [c.transpose(0, 1).contiguous() for c in colors]


def coarse_stage_maps(
    shape: PreparedShape, point_colors: torch.Tensor | np.ndarray, k: int = 3, png: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """x_coarse and x_smooth of a shape from its (sampled or GT) point colours.

    The colours are spread to the texels as given and the coarse map is clamped to [0, 1]
    afterwards (for colours already in [0, 1] the clamp changes nothing).

    Args:
        shape: the prepared shape whose points the colours belong to.
        point_colors: (K, 3) float, in [0, 1] or (the authors' order) unclipped.
        k: neighbours of the k-NN spread (paper: 3).
        png: the authors' hand-off: the coarse map goes through their 8-bit PNG (clamped, then
            `floor_levels`) and the smooth map is built from that quantised map.

    Returns:
        (coarse (3, R, R), smooth (3, R, R)) float32 tensors in [0, 1], zero outside the mask.
    """
    colors = point_colors.detach().cpu().numpy() if isinstance(point_colors, torch.Tensor) else np.asarray(point_colors)
    if colors.shape != (len(shape.points), 3):
        raise ValueError(
            f"coarse_stage_maps: {shape.shape_id}: point colours {colors.shape} "
            f"do not match its {len(shape.points)} points"
        )
    coarse = coarse_map(shape.points, colors, shape.coord, shape.mask, k)
    to_t = lambda a: torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1))).float().clamp(0.0, 1.0)  # noqa: E731
    if png:
        coarse_t = floor_levels(to_t(coarse))
        smooth = smooth_map(coarse_t.permute(1, 2, 0).numpy(), shape.mask)
        return coarse_t, to_t(smooth)
    smooth = smooth_map(coarse, shape.mask)
    return to_t(coarse), to_t(smooth)
