"""Point-UV diffusion (Yu et al., ICCV 2023) behind the `Method` interface, and its ablations.

Two stages, trained independently (paper section 3, supplement Algorithms 1-3):

- "coarse": PVCNN2 point diffusion of the K surface points' colours, conditioned on xyz,
  normals, a global shape code and a style label (`pointuv.stages.coarse`);
- "fine": a U-Net in UV space conditioned on the shape map, the coarse map and the smooth map
  (hybrid condition, p_hybrid) with a rendering loss (`pointuv.stages.fine`); its training
  coarse maps are simulated from the GT points, so it does not depend on the coarse stage.

Sampling cascades: coarse point colours -> coarse map (KNN into the atlas) + smooth map ->
fine texture with condition truncation t_c.

Ablation variants (paper Table 2) are registry lines over this class with config overrides:
`pointuv-no-fine` (the coarse map is the texture: `methods.<name>.fine_stage: false`),
`pointuv-coarse-cond` (fine stage with the coarse map only), `pointuv-phybrid1`
(p_hybrid = 1) and `pointuv-no-style` (no style guidance). Stage keys hash only what a stage
depends on, so e.g. `pointuv` and `pointuv-no-fine` share the coarse checkpoint and
`pointuv-phybrid1` shares it too, but not the fine one.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Sequence

import torch
from torch import nn

from pointuv.config import to_dict
from pointuv.data.shape import PreparedShape
from pointuv.diffusion.schedule import Schedule
from pointuv.errors import InputDataError, SettingError
from pointuv.methods.base import Method, train_recipe
from pointuv.models.coarse import CoarseNet, coarse_variance
from pointuv.models.unet import build_fine_unet
from pointuv.seeds import COARSE_NOISE, FINE_NOISE, STYLE_DRAW, derive_seed
from pointuv.stages.coarse import coarse_stage_maps, coarse_training_loss, sample_coarse
from pointuv.stages.fine import CONDITION_SOURCES, ConditionCache, fine_training_loss, sample_fine
from pointuv.stages.render_loss import RenderBank
from pointuv.stages.sampling import fine_sampling, texture_levels

# Config fields that only affect sampling: not part of a stage's checkpoint key.
SAMPLING_FIELDS = {
    "diffusion": ("sample_steps", "sampler", "ddim_eta"),
    "coarse": ("sampler",),
    "fine": ("t_c", "sampler"),
}


@dataclasses.dataclass
class PointUVOptions:
    """Options of the Point-UV method family (YAML: `methods.<variant>: {...}`)."""

    fine_stage: bool = True  # False: the coarse map is the texture ("w/o fine stage")


def _without_sampling(section: dict[str, Any], drop: Sequence[str]) -> dict[str, Any]:
    out = {k: v for k, v in section.items() if k not in drop}
    out["diffusion"] = {k: v for k, v in section["diffusion"].items() if k not in SAMPLING_FIELDS["diffusion"]}
    return out


class PointUV(Method):
    Config = PointUVOptions
    SAMPLING_KNOBS = ("t_c", "sample_steps", "style")

    def __init__(self, cfg, name: str | None = None):
        super().__init__(cfg, name)
        self._schedules: dict[str, Any] = {}
        self._conditions = None  # fine stage: training coarse / smooth maps per shape
        self._render_bank = None  # fine stage: rendering-loss patches per shape
        self._intermediates: dict[str, list[torch.Tensor]] = {}

    # -- stages -------------------------------------------------------------------

    def stages(self) -> list[str]:
        return ["coarse", "fine"] if self.options.fine_stage else ["coarse"]

    @property
    def num_styles(self) -> int:
        return int(self.cfg.data.style_clusters)

    def build_model(self, stage: str) -> nn.Module:
        self.check_stage(stage)
        if stage == "coarse":
            return CoarseNet(self.cfg.coarse, self.num_styles)

        return build_fine_unet(self.cfg.fine)

    def stage_config(self, stage: str) -> dict[str, Any]:
        """coarse: the coarse section (+ number of styles); fine: the fine section. Both without
        sampling-only fields, plus the training recipe."""
        self.check_stage(stage)
        if stage == "coarse":
            coarse = _without_sampling(to_dict(self.cfg.coarse), SAMPLING_FIELDS["coarse"])
            # the variance the network is built for (learn_variance decides), not the raw field
            coarse["diffusion"]["variance"] = coarse_variance(self.cfg.coarse)
            section = {"coarse": coarse, "num_styles": self.num_styles}
        else:
            section = {"fine": _without_sampling(to_dict(self.cfg.fine), SAMPLING_FIELDS["fine"])}
        return {"method_class": "PointUV", "stage": stage, **section, "train": train_recipe(self.cfg.train)}

    # -- training -----------------------------------------------------------------

    def _schedule(self, stage: str):
        if stage not in self._schedules:
            self._schedules[stage] = Schedule.from_config(getattr(self.cfg, stage).diffusion)
        return self._schedules[stage]

    def setup_training(self, stage: str, stage_dir: Path) -> None:
        if stage == "fine" and self.cfg.fine.render_loss_weight > 0:
            # G-buffers of the rendering loss never change: cache them beside the checkpoint
            self._render_bank = RenderBank.from_config(
                self.cfg.fine, seed=self.cfg.train.seed, cache_dir=Path(stage_dir) / "render_bank"
            )

    def training_loss(
        self, stage: str, model: nn.Module, batch: Sequence[PreparedShape], generators: Sequence[torch.Generator]
    ) -> dict[str, torch.Tensor]:
        self.check_stage(stage)
        if stage == "coarse":
            return coarse_training_loss(
                model,
                batch,
                self._schedule("coarse"),
                self.cfg.coarse,
                generators,
                cond=self.training_condition(batch, generators),
            )

        if self._conditions is None:
            self._conditions = ConditionCache(fn=CONDITION_SOURCES[self.cfg.fine.coarse_source])
        if self._render_bank is None and self.cfg.fine.render_loss_weight > 0:
            self._render_bank = RenderBank.from_config(self.cfg.fine, seed=self.cfg.train.seed)
        return fine_training_loss(
            model,
            batch,
            self._schedule("fine"),
            self.cfg.fine,
            generators,
            cond=self.training_condition(batch, generators),
            gbuffers=self._render_bank,
            conditions=self._conditions,
        )

    # -- external conditions (none here; pointuv.methods.conditional adds CLIP embeddings) --

    def training_condition(
        self, batch: Sequence[PreparedShape], generators: Sequence[torch.Generator]
    ) -> torch.Tensor | None:
        """(B, cond_dim) embedding each training sample is conditioned on, or None."""
        return None

    def sampling_condition(self, shapes: Sequence[PreparedShape], seeds: Sequence[int]) -> torch.Tensor | None:
        """(B, cond_dim) embedding each texture is conditioned on (a function of its shape and seed), or None."""
        return None

    # -- sampling -----------------------------------------------------------------

    def style_labels(self, seeds: Sequence[int], style: int | None = None) -> list[int] | None:
        """The style label of each texture: `style` for all, or drawn uniformly from its seed
        (paper: "at test time drawn uniformly"); None without style guidance."""
        if not self.cfg.coarse.style_guidance:
            return None
        if style is not None:
            if not 0 <= int(style) < self.num_styles:
                raise SettingError(f"style={style} outside [0, {self.num_styles}) (data.style_clusters)")
            return [int(style)] * len(seeds)
        return [
            int(
                torch.randint(
                    self.num_styles, (), generator=torch.Generator().manual_seed(derive_seed(int(s), STYLE_DRAW))
                )
            )
            for s in seeds
        ]

    @torch.no_grad()
    def sample(
        self,
        models: dict[str, nn.Module],
        shapes: Sequence[PreparedShape],
        seeds: Sequence[int],
        t_c: float | None = None,
        sample_steps: int | None = None,
        style: int | None = None,
        progress: bool = False,
    ) -> list[torch.Tensor]:
        """The cascade: coarse point colours -> coarse + smooth maps -> fine texture.

        Args:
            models: {"coarse": CoarseNet, "fine": FineUNet} (EMA weights); "fine" unused
                without the fine stage.
            shapes: B prepared shapes.
            seeds: B non-negative ints; texture i depends only on (shapes[i], seeds[i]).
            t_c: condition truncation of the fine stage (default fine.t_c; paper 0.4).
            sample_steps: reverse steps of both stages (default each stage's
                diffusion.sample_steps; fewer than T respaces the schedule).
            style: one style label for every texture (default: drawn per texture from its seed).

        Returns:
            B tensors (3, R_i, R_i) float32 in [0, 1]. `sample_intermediates()` then holds the
            coarse maps, smooth maps and coarse point colours of this call. The hand-off
            between the stages follows the samplers' knobs (docs/samplers.md): with the
            authors' (`clamp_points` off, `coarse_png` on) the unclipped point colours are
            spread, the coarse map is clamped and floored to 8 bits as their `<id>_ori.png`,
            and the smooth map is built from that quantised map.
        """
        if len(seeds) != len(shapes):
            raise SettingError(f"sample: {len(seeds)} seeds for {len(shapes)} shapes")
        coarse_seeds = [derive_seed(int(s), COARSE_NOISE) for s in seeds]
        cond = self.sampling_condition(shapes, seeds)
        point_colors = sample_coarse(
            self.network(models, "coarse"),
            shapes,
            coarse_seeds,
            self.cfg.coarse,
            cond=cond,
            style_labels=self.style_labels(seeds, style),
            sample_steps=sample_steps,
            progress=progress,
        )
        handoff = fine_sampling(self.cfg.fine)  # the authors': through their 8-bit PNG
        maps = [coarse_stage_maps(s, pc, png=handoff.coarse_png) for s, pc in zip(shapes, point_colors)]
        coarse_maps = [_chw(c, s.resolution) for (c, _), s in zip(maps, shapes)]
        smooth_maps = [_chw(m, s.resolution) for (_, m), s in zip(maps, shapes)]
        self._intermediates = {
            "coarse": coarse_maps,
            "smooth": smooth_maps,
            "point_colors": [torch.as_tensor(pc).float().cpu() for pc in point_colors],
        }
        if not self.options.fine_stage:
            return [texture_levels(c.clone(), handoff.levels) for c in coarse_maps]

        fine_cfg = self.cfg.fine
        return sample_fine(
            self.network(models, "fine"),
            shapes,
            coarse_maps if fine_cfg.use_coarse else None,
            smooth_maps if fine_cfg.use_smooth else None,
            [derive_seed(int(s), FINE_NOISE) for s in seeds],
            fine_cfg,
            t_c=t_c,
            sample_steps=sample_steps,
            progress=progress,
            cond=cond,
        )

    def knob_defaults(self) -> dict[str, Any]:
        """t_c is recorded with every sampling run (the t_c sweep varies it); the other knobs
        default to the stages' own diffusion settings."""
        return {"t_c": float(self.cfg.fine.t_c)} if "t_c" in self.SAMPLING_KNOBS else {}

    def sample_intermediates(self) -> dict[str, list[torch.Tensor]]:
        """Of the last `sample` call: "coarse" and "smooth" maps, (3, R, R) float32 in [0, 1],
        and "point_colors", (K, 3) float32 in [0, 1]."""
        return dict(self._intermediates)


def _chw(image, resolution: int) -> torch.Tensor:
    """(R, R, 3) or (3, R, R), numpy or torch -> (3, R, R) float32 CPU tensor."""
    x = torch.as_tensor(image).float().cpu()
    if x.shape == (resolution, resolution, 3):
        x = x.permute(2, 0, 1)
    if x.shape != (3, resolution, resolution):
        raise InputDataError(f"expected a (3, {resolution}, {resolution}) map, got {tuple(x.shape)}")
    return x.contiguous()
