"""Sampler semantics of the two Point-UV stages: the named presets, their resolution from a
stage config, and the pure functions that differ between them (docs/samplers.md).

The paper leaves several details of sampling open, and the authors' released code settles
them differently from our first reading. Each detail is one knob; a preset fixes all of them:

    knob              stage   pointuv (ours)                 authors (their code)
    variance          fine    fine.diffusion.variance (beta)  beta_tilde (posterior variance)
    clip_x0           both    clamp x0_hat to [-1, 1]         no clamp
    renormalise       fine    network input x_t / std(x_t)    chain state x_t <- x_t / std(x_t)
    coarse_outside    fine    coarse condition 0 off-chart    -1 off-chart (black PNG texel)
    output            fine    raw prediction everywhere       x mask, then one 3 x 3 dilation
    clamp_points      coarse  clamp colours, then spread      spread unclipped colours, clamp map
    coarse_png        fine    float coarse / smooth maps      coarse map as 8-bit PNG (floor levels),
                                                              smooth map from the quantised map
    levels            fine    texture to nearest 8-bit level  floor (img * 255 -> uint8)
    schedule_dtype    fine    float64 constants               float32 constants

(The coarse stage's variance is learned in both: `pointuv.models.coarse.coarse_variance`.)
A config names a preset (`coarse.sampler.preset`, `fine.sampler.preset`) and may override any
knob; `coarse_sampling` / `fine_sampling` resolve the two into concrete values.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pointuv.config import CoarseConfig, FineConfig
from pointuv.errors import SettingError

# Each preset's row of the semantics table; None = defer to the stage's own config
# (the pointuv preset keeps `fine.diffusion.variance`, beta = the paper's sigma_t^2 = beta_t).
PRESETS: dict[str, dict[str, dict[str, object]]] = {
    "pointuv": {
        "coarse": {"clip_x0": True, "clamp_points": True},
        "fine": {
            "variance": None,
            "clip_x0": True,
            "renormalise": "input",
            "coarse_outside": "zero",
            "output": "raw",
            "coarse_png": False,
            "levels": "round",
            "schedule_dtype": "float64",
        },
    },
    "authors": {
        "coarse": {"clip_x0": False, "clamp_points": False},
        "fine": {
            "variance": "beta_tilde",
            "clip_x0": False,
            "renormalise": "state",
            "coarse_outside": "minus_one",
            "output": "mask_dilate",
            "coarse_png": True,
            "levels": "floor",
            "schedule_dtype": "float32",
        },
    },
}


@dataclass(frozen=True)
class CoarseSampling:
    """Resolved coarse-stage semantics.

    Attributes:
        clip_x0: clamp x0_hat to [-1, 1] at every step.
        clamp_points: clamp the sampled point colours to [0, 1] before they are spread to the
            texels (False: spread the unclipped colours and clamp the coarse map; their order).
    """

    clip_x0: bool
    clamp_points: bool = True


@dataclass(frozen=True)
class FineSampling:
    """Resolved fine-stage semantics (one row of docs/samplers.md's table).

    Attributes:
        variance: "beta" (sigma_t^2 = beta_t) | "beta_tilde" (the posterior variance).
        clip_x0: clamp x0_hat to [-1, 1] before the posterior.
        renormalise: "input" (the chain runs on noise_scale * x0, the network sees
            x_t / std(x_t)) | "state" (the chain state is replaced by x_t / std(x_t) before
            every step and the posterior uses the unscaled x0_hat).
        coarse_outside: "zero" | "minus_one": the coarse condition's value off the charts.
        output: "raw" | "mask_dilate" (`mask_and_dilate` applied to the sampled texture).
        coarse_png: hand the coarse map over as the authors do, through an 8-bit PNG
            (`floor_levels`), and build the smooth map from the quantised map.
        levels: "round" | "floor": the 8-bit levels the finished texture is written at
            (`texture_levels`).
        schedule_dtype: "float64" | "float32": the precision the chain's constants are held in
            (`pointuv.diffusion.schedule.Schedule.to_dtype`).
    """

    variance: str
    clip_x0: bool
    renormalise: str
    coarse_outside: str
    output: str
    coarse_png: bool = False
    levels: str = "round"
    schedule_dtype: str = "float64"


def _resolve(preset: str, stage: str, section: object) -> dict[str, object]:
    row = PRESETS[preset][stage]
    return {k: (row[k] if getattr(section, k) is None else getattr(section, k)) for k in row}


def coarse_sampling(cfg: CoarseConfig) -> CoarseSampling:
    """The coarse stage's semantics: `cfg.sampler.preset`'s row, overridden by the knobs set."""
    return CoarseSampling(**_resolve(cfg.sampler.preset, "coarse", cfg.sampler))


def fine_sampling(cfg: FineConfig) -> FineSampling:
    """The fine stage's semantics: `cfg.sampler.preset`'s row, overridden by the knobs set."""
    values = _resolve(cfg.sampler.preset, "fine", cfg.sampler)
    if values["variance"] is None:
        values["variance"] = cfg.diffusion.variance
    return FineSampling(**values)


def coarse_condition(coarse01: torch.Tensor, mask: torch.Tensor, outside: str) -> torch.Tensor:
    """The coarse map as the fine network's condition, in [-1, 1].

    Args:
        coarse01: (B, 3, R, R) float coarse map in [0, 1] (its off-chart texels are ignored).
        mask: (B, 1, R, R) float 0/1 chart mask.
        outside: "zero" (2c - 1 on the charts, 0 off them) | "minus_one" (the authors read the
            coarse map from a PNG that is black off the charts, so -1 there).

    Returns:
        (B, 3, R, R) float.
    """
    if outside == "zero":
        return (coarse01 * 2.0 - 1.0) * mask
    if outside == "minus_one":
        return coarse01 * mask * 2.0 - 1.0
    raise SettingError(f"coarse_outside={outside!r}: expected 'zero' or 'minus_one'")


def floor_levels(image01: torch.Tensor) -> torch.Tensor:
    """The authors' 8-bit write, `(img * 255).astype(uint8)`, as values: floor(255 x) / 255.

    Args:
        image01: float in [0, 1] (clamp first; the product is taken in float32, as their
            float32 images are).

    Returns:
        float32 of the same shape, each value k / 255 for an integer k in 0..255, so writing it
        with `pointuv.io.save_png` (nearest level) gives exactly their bytes.
    """
    return torch.floor(image01.float() * 255.0).clamp(0.0, 255.0) / 255.0


def texture_levels(texture01: torch.Tensor, levels: str) -> torch.Tensor:
    """A finished texture in [0, 1] at the 8-bit levels it is written at.

    "round": unchanged (`pointuv.io.save_png` writes the nearest level); "floor": `floor_levels`
    (the authors' evaluator floors when it writes its PNGs).
    """
    if levels == "round":
        return texture01
    if levels == "floor":
        return floor_levels(texture01)
    raise SettingError(f"levels={levels!r}: expected 'round' or 'floor'")
