"""Method registry: name -> (class, config overrides).

Variants (the paper's ablations) are the same class under config overrides, not copies.
Adding a method: write its file, add its config section, add one line here.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any

from pointuv.config import Config
from pointuv.errors import PointUVError
from pointuv.methods.base import Method, apply_overrides


@dataclass(frozen=True)
class MethodSpec:
    target: str                      # "module:Class"
    description: str
    overrides: dict[str, Any] = field(default_factory=dict)


# One line per method.
METHODS: dict[str, MethodSpec] = {
    "pointuv": MethodSpec("pointuv.methods.pointuv:PointUV", "Point-UV diffusion: coarse point diffusion, then fine UV diffusion (Yu et al. 2023)"),
    "pointuv-no-fine": MethodSpec("pointuv.methods.pointuv:PointUV", "ablation w/o fine stage: the coarse map is the texture", {"methods.pointuv-no-fine.fine_stage": False}),
    "pointuv-coarse-cond": MethodSpec("pointuv.methods.pointuv:PointUV", "ablation: fine stage trained and sampled with the coarse map only", {"fine.use_smooth": False, "fine.p_hybrid": 1.0, "fine.t_c": 1.0}),
    "pointuv-phybrid1": MethodSpec("pointuv.methods.pointuv:PointUV", "ablation: hybrid condition with p_hybrid = 1.0", {"fine.p_hybrid": 1.0}),
    "pointuv-no-style": MethodSpec("pointuv.methods.pointuv:PointUV", "ablation: coarse stage without style guidance", {"coarse.style_guidance": False}),
    "pvd-tex": MethodSpec("baselines.pvd_tex:PvdTex", "PVD-Tex: PVCNN2 point diffusion of every valid texel's colour"),
    "texture-fields": MethodSpec("baselines.texture_fields:TextureFields", "Texture Fields VAE (Oechsle et al. 2019)"),
    "uv-diffusion": MethodSpec("baselines.uv_diffusion:UVDiffusion", "2D UV diffusion: the fine-stage U-Net without coarse stage (paper's 2D diffusion, w/o coarse stage)"),
}


class UnknownMethodError(PointUVError, KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


def method_names() -> list[str]:
    return list(METHODS)


def get_method(name: str, cfg: Config) -> Method:
    """Instantiate method `name` with `cfg` plus the variant's overrides."""
    if name not in METHODS:
        raise UnknownMethodError(f"unknown method {name!r}; known methods: {', '.join(METHODS)}")
    spec = METHODS[name]
    module, cls_name = spec.target.split(":")
    cls = getattr(importlib.import_module(module), cls_name)
    return cls(apply_overrides(cfg, spec.overrides) if spec.overrides else cfg, name=name)
