"""Method registry: one `MethodSpec` per method, the single source of what a method is called
and where it goes.

A spec gives a method's class (`target`, imported here by name and checked to be a
`pointuv.methods.base.Method`), its one-line description, report label and role, the config
overrides of a variant, whether `pointuv bench` runs it when `bench.methods` is not set
(`bench`), and whether the bench measures its LPIPS diversity, which puts it in Table 3, when
`bench.lpips_methods` is not set (`table3`). The class carries none of these: `get_method`
gives the instance its registry name. Adding a benchmarked method is its file, one `register`
line here, its config section(s) and one test (docs/extending.md).

Variants (the paper's ablations) are the same class under config overrides, not copies.
Roles:

    role "comparison": a method of the paper's Table 1 (comparison with existing works);
    role "ablation":   a variant of the paper's Table 2 (ablation studies);
    role "reference":  a row with the paper's numbers only, no implementation (`REFERENCES`).

A comparison method that is also one of the paper's ablation rows (Point-UV itself as "ours",
plain UV diffusion as "w/o coarse stage") names its Table 2 label in `ablation_label`. An
ablation that removes one component of another method names both (`ablation_of`, `ablates`),
which is how the style-guidance figures find their pair.

`load_run_config` is how commands that run methods read a config: `pointuv.config.load_config`
(which knows no method), then every `methods:` section checked against the registry and the
bench's method lists filled from it (`resolve_bench`), so the config saved beside a run names
the methods it ran.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from baselines.pvd_tex import PvdTex
from baselines.texture_fields import TextureFields
from baselines.uv_diffusion import UVDiffusion
from pointuv.config import Config, ConfigError, apply_overrides, load_config
from pointuv.errors import PointUVError
from pointuv.methods.base import Method
from pointuv.methods.conditional import ConditionalPointUV
from pointuv.methods.pointuv import PointUV

Role = Literal["comparison", "ablation", "reference"]
ROLES: tuple[Role, ...] = ("comparison", "ablation", "reference")
# a registry name: lower-case words joined by "-" ("@" and "=" mark the t_c sweep's sample sets)
NAME = re.compile(r"[a-z0-9]+(-[a-z0-9]+)*")


class RegistryError(PointUVError, ValueError):
    """A registry line that is inconsistent, or a target that is not a `Method`."""


class UnknownMethodError(PointUVError, KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


@dataclass(frozen=True)
class MethodSpec:
    target: type[Method] | None  # the method's class; None for a reference row
    description: str  # one line: `pointuv methods`, the report's footnotes, metrics.json
    label: str = ""  # row label in tables and figures ("" = the registry name)
    role: Role = "comparison"
    overrides: dict[str, Any] = field(default_factory=dict)
    ablation_label: str | None = None  # a comparison method's row label in the ablation table
    ablation_of: str | None = None  # the method this ablation removes a component of
    ablates: str | None = None  # that component, e.g. "style guidance"
    bench: bool = False  # run by `pointuv bench` when bench.methods is not set
    table3: bool = False  # LPIPS diversity measured (Table 3) when bench.lpips_methods is not set

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise RegistryError(f"method role {self.role!r}: expected one of {', '.join(ROLES)}")
        if (self.target is None) != (self.role == "reference"):
            raise RegistryError("a reference row has no target and every other method has one")
        if self.target is not None and not (isinstance(self.target, type) and issubclass(self.target, Method)):
            raise RegistryError(f"target {self.target!r} is not a pointuv.methods.base.Method")
        if not self.description.strip():
            raise RegistryError("a method needs a one-line description")
        if (self.bench or self.table3) and self.target is None:
            raise RegistryError("a reference row has no implementation to benchmark")
        if self.table3 and not self.bench:
            raise RegistryError("table3 without bench: the bench measures LPIPS only of methods it runs")
        if (self.ablation_of is None) != (self.ablates is None):
            raise RegistryError(
                "an ablation names both the method it ablates (ablation_of) and the component (ablates)"
            )


METHODS: dict[str, MethodSpec] = {}
# Rows of the paper's tables that have no implementation here: the paper's numbers only.
REFERENCES: dict[str, MethodSpec] = {}


def register(name: str, spec: MethodSpec) -> MethodSpec:
    """Add one method (or, with role "reference", one paper-only row) to the registry.

    Raises:
        RegistryError: a malformed or taken name, or an ablation of a method not registered yet.
    """
    if not NAME.fullmatch(name):
        raise RegistryError(f"method name {name!r}: expected lower-case words joined by '-'")
    if name in METHODS or name in REFERENCES:
        raise RegistryError(f"method name {name!r} is registered already")
    if spec.ablation_of is not None and spec.ablation_of not in METHODS:
        raise RegistryError(f"{name}: ablation_of {spec.ablation_of!r} is not a registered method")
    (REFERENCES if spec.role == "reference" else METHODS)[name] = spec
    return spec


_PUV = PointUV
_COND = ConditionalPointUV
# Conditional generation (paper section 5.3): the 768-d CLIP embedding replaces style guidance.
_CLIP = {"coarse.style_guidance": False, "coarse.cond_dim": 768, "fine.cond_dim": 768}
# The component whose ablation Fig. 8 and the style-samples figure compare against (`ablates`).
STYLE_GUIDANCE = "style guidance"

# One line per method, in the order the bench runs and records them.
register(
    "pointuv",
    MethodSpec(
        _PUV,
        "Point-UV diffusion: coarse point diffusion, then fine UV diffusion (Yu et al. 2023)",
        "Point-UV (ours)",
        ablation_label="ours",
        bench=True,
        table3=True,
    ),
)
register(
    "pvd-tex",
    MethodSpec(
        PvdTex,
        "PVD-Tex: PVCNN2 point diffusion of every valid texel's colour",
        "PVD-Tex",
        bench=True,
        table3=True,
    ),
)
register(
    "texture-fields",
    MethodSpec(
        TextureFields,
        "Texture Fields VAE (Oechsle et al. 2019)",
        "Texture Fields",
        bench=True,
        table3=True,
    ),
)
register(
    "uv-diffusion",
    MethodSpec(
        UVDiffusion,
        "2D UV diffusion: the fine-stage U-Net without coarse stage (paper's 2D diffusion, w/o coarse stage)",
        "UV diffusion",
        ablation_label="w/o coarse stage",
        bench=True,
    ),
)
register(
    "pointuv-no-fine",
    MethodSpec(
        _PUV,
        "ablation w/o fine stage: the coarse map is the texture",
        "w/o fine stage",
        "ablation",
        {"methods.pointuv-no-fine.fine_stage": False},
        ablation_of="pointuv",
        ablates="fine stage",
        bench=True,
    ),
)
register(
    "pointuv-coarse-cond",
    MethodSpec(
        _PUV,
        "ablation: fine stage trained and sampled with the coarse map only",
        "coarse condition",
        "ablation",
        {"fine.use_smooth": False, "fine.p_hybrid": 1.0, "fine.t_c": 1.0},
        ablation_of="pointuv",
        ablates="hybrid condition",
        bench=True,
    ),
)
register(
    "pointuv-phybrid1",
    MethodSpec(
        _PUV,
        "ablation: hybrid condition with p_hybrid = 1.0",
        "p_hybrid = 1.0",
        "ablation",
        {"fine.p_hybrid": 1.0},
        ablation_of="pointuv",
        ablates="p_hybrid < 1",
        bench=True,
    ),
)
register(
    "pointuv-no-style",
    MethodSpec(
        _PUV,
        "ablation: coarse stage without style guidance",
        "w/o style guidance",
        "ablation",
        {"coarse.style_guidance": False},
        ablation_of="pointuv",
        ablates=STYLE_GUIDANCE,
        bench=True,
        table3=True,
    ),
)
register(
    "pointuv-text",
    MethodSpec(
        _COND,
        "Point-UV conditioned on CLIP text embeddings (clip_text.npy; paper section 5.3)",
        "Point-UV (text)",
        "comparison",
        {"methods.pointuv-text.embedding": "text", **_CLIP},
    ),
)
register(
    "pointuv-image",
    MethodSpec(
        _COND,
        "Point-UV conditioned on CLIP image embeddings (clip_image.npy; paper section 5.3)",
        "Point-UV (image)",
        "comparison",
        {"methods.pointuv-image.embedding": "image", **_CLIP},
    ),
)
register(
    "texturify",
    MethodSpec(
        None, "Texturify (Siddiqui et al. 2022): GAN on the mesh surface; not implemented", "Texturify", "reference"
    ),
)


# --------------------------------------------------------------------------- lookups


def method_names() -> list[str]:
    return list(METHODS)


def bench_methods() -> list[str]:
    """What `pointuv bench` runs when `bench.methods` is not set: the `bench` lines, in registry order."""
    return [n for n, s in METHODS.items() if s.bench]


def table3_methods() -> list[str]:
    """Whose LPIPS diversity the bench measures when `bench.lpips_methods` is not set (sorted:
    the list is a set of names; only membership matters)."""
    return sorted(n for n, s in METHODS.items() if s.table3)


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


# --------------------------------------------------------------------------- instances


def method_class(name: str) -> type[Method]:
    """The class a registry line names.

    Raises:
        UnknownMethodError: `name` is not registered (names the registered ones).
    """
    if name not in METHODS:
        raise UnknownMethodError(f"unknown method {name!r}; known methods: {', '.join(METHODS)}")
    return METHODS[name].target


def get_method(name: str, cfg: Config) -> Method:
    """Instantiate method `name` with `cfg` plus the variant's overrides."""
    cls = method_class(name)
    spec = METHODS[name]
    return cls(apply_overrides(cfg, spec.overrides) if spec.overrides else cfg, name=name)


# --------------------------------------------------------------------------- configs


def check_method_sections(cfg: Config, where: str = "config") -> None:
    """Refuse `methods:` sections that name no registered method (a typo would be ignored).

    Raises:
        ConfigError: naming `where`, the unknown sections and the registered methods.
    """
    unknown = sorted(set(cfg.methods) - set(METHODS))
    if unknown:
        raise ConfigError(
            f"{where}: methods: unknown method section(s) {', '.join(map(repr, unknown))}; "
            f"registered methods: {', '.join(METHODS)}"
        )


def resolve_bench(cfg: Config) -> Config:
    """`cfg` with `bench.methods` / `bench.lpips_methods` that are not set (None) filled from
    the registry (`bench_methods`, `table3_methods`); a config that sets them is returned as is."""
    b = cfg.bench
    if b.methods is not None and b.lpips_methods is not None:
        return cfg
    bench = dataclasses.replace(
        b,
        methods=bench_methods() if b.methods is None else b.methods,
        lpips_methods=table3_methods() if b.lpips_methods is None else b.lpips_methods,
    )
    return dataclasses.replace(cfg, bench=bench)


def load_run_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """`pointuv.config.load_config`, then `check_method_sections` and `resolve_bench`: how every
    command that runs methods (train, sample, bench, import-checkpoint) reads its config."""
    cfg = load_config(path, overrides)
    check_method_sections(cfg, str(path) if path else "config")
    return resolve_bench(cfg)
