"""The paper's constants, defined once: categories, table row orders, KID scale, published numbers.

Which methods exist, their labels and roles live in the method registry
(`harness.registry`); this module only says how the paper lays its tables out. A
method the orders below do not list (a new one) is shown after the listed ones, in the order
the run measured it, so adding a method never edits this file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from eval.schema import KID_TABLE_SCALE

# ShapeNetCore v2 categories the paper reports (Table 1); other data are never "comparable".
PAPER_CATEGORIES = ("chair", "car", "table", "bench")
# The paper prints KID x 10^2; metrics files store KID unscaled and say so (`eval.schema.Conventions`).
KID_SCALE = KID_TABLE_SCALE
PUBLISHED_FILE = Path(__file__).resolve().parent.parent / "configs" / "paper" / "published.yaml"
# Row orders of the paper's tables (registry names).
TABLE1_ORDER = ("texture-fields", "texturify", "pvd-tex", "uv-diffusion", "pointuv")
TABLE2_ORDER = (
    "pointuv-no-fine",
    "uv-diffusion",
    "pointuv-coarse-cond",
    "pointuv-phybrid1",
    "pointuv-no-style",
    "pointuv",
)
TABLE3_ORDER = ("pointuv", "texturify", "pvd-tex", "texture-fields", "uv-diffusion")
# The paper's chosen condition truncation (section 3.2, Fig. 7).
PAPER_T_C = 0.4
# The paper's own method: every other is paired with it in the tables' "vs Point-UV" columns.
VS_METHOD = "pointuv"
NOT_MEASURABLE = "not measurable (user study)"


def load_published(path: str | Path | None = None) -> dict[str, Any]:
    """The paper's numbers (`configs/paper/published.yaml`), KID x 10^2 as printed.

    Raises:
        FileNotFoundError: the file is missing.
        ValueError: a table mapping is missing, or `kid_scale` disagrees with `KID_SCALE`.
    """
    p = Path(path) if path else PUBLISHED_FILE
    if not p.is_file():
        raise FileNotFoundError(f"{p}: published-numbers file missing")
    data = yaml.safe_load(p.read_text())
    for key in ("table1", "table2", "table3"):
        if not isinstance(data.get(key), dict):
            raise ValueError(f"{p}: missing mapping {key!r}")
    if float(data.get("kid_scale", KID_SCALE)) != KID_SCALE:
        raise ValueError(f"{p}: kid_scale {data['kid_scale']} but reports print KID x {KID_SCALE:g}")
    return data


def paper_category(category: str) -> bool:
    """Whether the paper reports numbers for `category`."""
    return category in PAPER_CATEGORIES


def ordered(methods: list[str], order: tuple[str, ...]) -> list[str]:
    """`methods` in the paper's `order`; names it does not list follow in their given order."""
    return [k for k in order if k in methods] + [k for k in methods if k not in order]


def figure_order(methods: list[str]) -> list[str]:
    """Methods in figure order (gallery columns): Table 1's rows, then Table 2's, then others."""
    return ordered(methods, TABLE1_ORDER + tuple(k for k in TABLE2_ORDER if k not in TABLE1_ORDER))
