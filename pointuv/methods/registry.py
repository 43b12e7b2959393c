"""Method registry: every method's name, class, config overrides, report label and role.

Variants (the paper's ablations) are the same class under config overrides, not copies.
The report, its figures and the t_c sweep read a method's label and role here, so adding a
method is its file, its config section and one line in `METHODS` (docs/extending.md):

    role "comparison": a method of the paper's Table 1 (comparison with existing works);
    role "ablation":   a variant of the paper's Table 2 (ablation studies);
    role "reference":  a row with the paper's numbers only, no implementation (`REFERENCES`).

A comparison method that is also one of the paper's ablation rows (Point-UV itself as "ours",
plain UV diffusion as "w/o coarse stage") names its Table 2 label in `ablation_label`. An
ablation that removes one component of another method names both (`ablation_of`, `ablates`),
which is how the style-guidance figures find their pair.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pointuv.config import Config, ConfigError, apply_overrides, load_config
from pointuv.errors import PointUVError
from pointuv.methods.base import Method

Role = Literal["comparison", "ablation", "reference"]
ROLES: tuple[Role, ...] = ("comparison", "ablation", "reference")


@dataclass(frozen=True)
class MethodSpec:
    target: str | None               # "module:Class"; None for a reference row
    description: str
    label: str = ""                  # row label in tables and figures ("" = the registry name)
    role: Role = "comparison"
    overrides: dict[str, Any] = field(default_factory=dict)
    ablation_label: str | None = None  # a comparison method's row label in the ablation table
    ablation_of: str | None = None   # the method this ablation removes a component of
    ablates: str | None = None       # that component, e.g. "style guidance"

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"method role {self.role!r}: expected one of {', '.join(ROLES)}")
        if (self.target is None) != (self.role == "reference"):
            raise ValueError("a reference row has no target and every other method has one")


_PUV = "pointuv.methods.pointuv:PointUV"
_COND = "pointuv.methods.conditional:ConditionalPointUV"
# The component whose ablation Fig. 8 and the style-samples figure compare against (`ablates`).
STYLE_GUIDANCE = "style guidance"
# Conditional generation (paper section 5.3): the 768-d CLIP embedding replaces style guidance.
_CLIP = {"coarse.style_guidance": False, "coarse.cond_dim": 768, "fine.cond_dim": 768}

# One line per method.
METHODS: dict[str, MethodSpec] = {
    "pointuv": MethodSpec(_PUV, "Point-UV diffusion: coarse point diffusion, then fine UV diffusion (Yu et al. 2023)", "Point-UV (ours)", ablation_label="ours"),
    "pointuv-no-fine": MethodSpec(_PUV, "ablation w/o fine stage: the coarse map is the texture", "w/o fine stage", "ablation", {"methods.pointuv-no-fine.fine_stage": False}, ablation_of="pointuv", ablates="fine stage"),
    "pointuv-coarse-cond": MethodSpec(_PUV, "ablation: fine stage trained and sampled with the coarse map only", "coarse condition", "ablation", {"fine.use_smooth": False, "fine.p_hybrid": 1.0, "fine.t_c": 1.0}, ablation_of="pointuv", ablates="hybrid condition"),
    "pointuv-phybrid1": MethodSpec(_PUV, "ablation: hybrid condition with p_hybrid = 1.0", "p_hybrid = 1.0", "ablation", {"fine.p_hybrid": 1.0}, ablation_of="pointuv", ablates="p_hybrid < 1"),
    "pointuv-no-style": MethodSpec(_PUV, "ablation: coarse stage without style guidance", "w/o style guidance", "ablation", {"coarse.style_guidance": False}, ablation_of="pointuv", ablates=STYLE_GUIDANCE),
    "pvd-tex": MethodSpec("baselines.pvd_tex:PvdTex", "PVD-Tex: PVCNN2 point diffusion of every valid texel's colour", "PVD-Tex"),
    "texture-fields": MethodSpec("baselines.texture_fields:TextureFields", "Texture Fields VAE (Oechsle et al. 2019)", "Texture Fields"),
    "uv-diffusion": MethodSpec("baselines.uv_diffusion:UVDiffusion", "2D UV diffusion: the fine-stage U-Net without coarse stage (paper's 2D diffusion, w/o coarse stage)", "UV diffusion", ablation_label="w/o coarse stage"),
    "pointuv-text": MethodSpec(_COND, "Point-UV conditioned on CLIP text embeddings (clip_text.npy; paper section 5.3)", "Point-UV (text)", "comparison", {"methods.pointuv-text.embedding": "text", **_CLIP}),
    "pointuv-image": MethodSpec(_COND, "Point-UV conditioned on CLIP image embeddings (clip_image.npy; paper section 5.3)", "Point-UV (image)", "comparison", {"methods.pointuv-image.embedding": "image", **_CLIP}),
}

# Rows of the paper's tables that have no implementation here: the paper's numbers only.
REFERENCES: dict[str, MethodSpec] = {
    "texturify": MethodSpec(None, "Texturify (Siddiqui et al. 2022): GAN on the mesh surface; not implemented", "Texturify", "reference"),
}


class UnknownMethodError(PointUVError, KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


def method_names() -> list[str]:
    return list(METHODS)


def spec_of(name: str) -> MethodSpec | None:
    """The registry line of a method or reference row; None for a name the registry lacks."""
    return METHODS.get(name) or REFERENCES.get(name)


def label_of(name: str, table: Literal["comparison", "ablation"] = "comparison") -> str:
    """A method's row label (its ablation-table label with table="ablation"); unknown names as is."""
    spec = spec_of(name)
    if spec is None:
        return name
    label = spec.label or name
    return (spec.ablation_label or label) if table == "ablation" else label


def role_of(name: str) -> Role:
    """A method's role; a name the registry lacks (e.g. from an older run) counts as a comparison."""
    spec = spec_of(name)
    return spec.role if spec else "comparison"


def in_ablation_table(name: str) -> bool:
    """Whether a method is a row of the ablation table: an ablation, or a comparison method that
    is also one of the paper's ablation rows (`ablation_label`)."""
    spec = spec_of(name)
    return spec is not None and (spec.role == "ablation" or spec.ablation_label is not None)


def ablation_pairs(component: str) -> list[tuple[str, str]]:
    """(method, its variant without `component`) for every registered ablation of `component`."""
    return [(s.ablation_of, n) for n, s in METHODS.items() if s.ablates == component and s.ablation_of]


def get_method(name: str, cfg: Config) -> Method:
    """Instantiate method `name` with `cfg` plus the variant's overrides."""
    if name not in METHODS:
        raise UnknownMethodError(f"unknown method {name!r}; known methods: {', '.join(METHODS)}")
    spec = METHODS[name]
    module, cls_name = spec.target.split(":")
    cls = getattr(importlib.import_module(module), cls_name)
    return cls(apply_overrides(cfg, spec.overrides) if spec.overrides else cfg, name=name)


def check_method_sections(cfg: Config, where: str = "config") -> None:
    """Refuse `methods:` sections that name no registered method (a typo would be ignored).

    Raises:
        ConfigError: naming `where`, the unknown sections and the registered methods.
    """
    unknown = sorted(set(cfg.methods) - set(METHODS))
    if unknown:
        raise ConfigError(f"{where}: methods: unknown method section(s) {', '.join(map(repr, unknown))}; "
                          f"registered methods: {', '.join(METHODS)}")


def load_run_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """`pointuv.config.load_config`, then `check_method_sections`: how every command that runs
    methods (train, sample, bench, import-checkpoint) reads its config."""
    cfg = load_config(path, overrides)
    check_method_sections(cfg, str(path) if path else "config")
    return cfg
