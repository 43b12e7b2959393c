"""The toy set's own diagnostics: what its generator put in, measured per texture (docs/diagnostics.md).

The toy set (docs/toyset.md) carries three failure modes; its prepared shapes keep which face
belongs to which part and each part's colour and pattern family (`toy.json`,
`pointuv.data.toy_parts`). Per generated texture (3, R, R) in a toy shape's atlas:

- **part colour** (`part_colour_spread`, lower is better, GT ~0): every part's mean colour on
  each of its charts against its mean over the part, ||m_chart - m_part||_2 (RGB in [0, 1]),
  averaged over the part's texels, then over the parts with at least two charts (texel
  weighted). The generator gives a part one base colour on every chart and zero-mean detail,
  so the GT's spread is what detail leaves in small charts; a method that colours charts
  independently (plain UV diffusion) spreads them.
- **detail energy** (`detail_energy_ratio`, lower is worse, GT = 1): the high-frequency energy
  of the texture on the parts whose pattern family has detail (not "plain"), relative to the
  GT's on the same parts: sum_p E_p(texture) / sum_p E_p(GT), E_p the summed squared discrete
  Laplacian (texel minus the mean of its 4 neighbours, RGB) over texels of part p whose 4
  neighbours lie in the same chart. Blur (a coarse stage alone, a smooth colour field) drives
  it towards 0; added noise above 1.
- **style** (`main_surface_family`): the colour family (`pointuv.data.toyset.PALETTE`, nearest
  in RGB) of the per-channel median colour of the main surface (the parts in the style's
  appearance: seat, table top, back). Per mesh `style match` is the share of its samples in
  the GT's family; over a set, the family histogram against the training shapes' (total
  variation distance) and the rare styles' recall (`style_coverage`).

Shapes without `toy.json` (not from the toy generator) have none of these: None.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eval.seams import face_charts
from pointuv.data.atlas import rasterize
from pointuv.data.toy_parts import ToyParts
from pointuv.data.toyset import PALETTE, RARE_COLORS

FAMILIES = tuple(PALETTE)
FAMILY_RGB = np.array([PALETTE[f][0] for f in FAMILIES], np.float64)


@dataclass(frozen=True)
class ToyLayout:
    """Which texel of a toy shape's atlas belongs to which part and chart.

    Attributes:
        texel: (M, 2) int64 (row, col) of the covered texels (`pointuv.data.atlas.Raster`).
        part, chart: (M,) int64 part index (`ToyParts.parts`) and chart id of each texel.
        interior: (M,) bool texels whose 4 neighbours are covered and in the same chart.
        neighbours: (M, 4, 2) int64 (row, col) of the 4 neighbours.
        style_part: (P,) bool parts in the style's appearance (the main surface).
        patterned: (P,) bool parts whose pattern family has detail.
    """

    parts: ToyParts
    texel: np.ndarray
    part: np.ndarray
    chart: np.ndarray
    interior: np.ndarray
    neighbours: np.ndarray
    style_part: np.ndarray
    patterned: np.ndarray

    @classmethod
    def of(
        cls,
        uv: np.ndarray,
        faces: np.ndarray,
        resolution: int,
        parts: ToyParts,
        raster=None,
        charts: np.ndarray | None = None,
    ) -> "ToyLayout":
        """The layout of an atlas (`raster`: its `pointuv.data.atlas.rasterize`, `charts`: its (F,)
        int64 `eval.seams.face_charts`, when the caller has them)."""
        r = int(resolution)
        raster = rasterize(uv, faces, r) if raster is None else raster
        chart_of_face = face_charts(faces, len(uv)) if charts is None else np.asarray(charts, np.int64)
        part = parts.face_part[raster.face]
        chart = chart_of_face[raster.face]
        row, col = raster.texel[:, 0], raster.texel[:, 1]
        # chart per texel with a border of -1 (outside the image), flat: neighbours at -w, +w, -1, +1
        w = r + 2
        chart_img = np.full(w * w, -1, np.int64)
        at = (row + 1) * w + (col + 1)
        chart_img[at] = chart
        interior = chart_img[at - w] == chart
        for step in (w, -1, 1):
            interior &= chart_img[at + step] == chart
        nb = np.empty((len(row), 4, 2), np.int64)  # up, down, left, right, clipped to the image
        nb[:, 0, 0], nb[:, 1, 0] = np.maximum(row - 1, 0), np.minimum(row + 1, r - 1)
        nb[:, 2:, 0] = row[:, None]
        nb[:, :2, 1] = col[:, None]
        nb[:, 2, 1], nb[:, 3, 1] = np.maximum(col - 1, 0), np.minimum(col + 1, r - 1)
        style_app = next(
            (p["appearance"] for p in parts.parts if p["group"] == "surface"), parts.parts[0]["appearance"]
        )
        style_part = np.array([p["appearance"] == style_app for p in parts.parts])
        patterned = np.array([p["pattern"] != "plain" for p in parts.parts])
        return cls(parts, raster.texel, part, chart, interior, nb, style_part, patterned)

    def colours(self, texture: np.ndarray) -> np.ndarray:
        """(M, 3) float64 colours of the covered texels of an (R, R, 3) texture."""
        return _read(texture, self.texel)


def _flat(texture: np.ndarray, texel: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """An (H, W, C) image as (H W, C), the flat index (N,) int64 of (N, 2) int64 (row, col)
    texels in it, and W; IndexError for a texel outside the image."""
    img = np.asarray(texture)
    h, w = img.shape[:2]
    if len(texel) and (texel.min() < 0 or texel[:, 0].max() >= h or texel[:, 1].max() >= w):
        raise IndexError(f"texels outside the {h} x {w} image")
    return img.reshape(h * w, -1), texel[:, 0] * w + texel[:, 1], w


def _read(texture: np.ndarray, texel: np.ndarray) -> np.ndarray:
    """(N, C) float64 values of an (H, W, C) image at (N, 2) int64 (row, col) texels."""
    flat, at, _ = _flat(texture, texel)
    return np.take(flat, at, axis=0).astype(np.float64)


def part_colour_spread(layout: ToyLayout, texture: np.ndarray) -> float | None:
    """Texel-weighted mean over parts with >= 2 charts of the per-chart mean colour's distance to
    the part's mean colour; None when no part has two charts."""
    c = layout.colours(texture)
    if not len(c):
        return None
    # per (part, chart) the texel count and the colours summed in texel order
    n_charts = int(layout.chart.max()) + 1
    key = layout.part * n_charts + layout.chart
    size = (int(layout.part.max()) + 1) * n_charts
    count = np.bincount(key, minlength=size).reshape(-1, n_charts)
    sums = np.stack([np.bincount(key, weights=c[:, k], minlength=size) for k in range(3)], 1).reshape(-1, n_charts, 3)
    total, weight = 0.0, 0
    for p in np.flatnonzero(count.sum(1)):
        charts = np.flatnonzero(count[p])
        if len(charts) < 2:
            continue
        n = count[p, charts]
        means = sums[p, charts]
        means /= n[:, None]
        part_mean = (n[:, None] * means).sum(0) / n.sum()
        total += float((n * np.linalg.norm(means - part_mean, axis=1)).sum())
        weight += int(n.sum())
    return total / weight if weight else None


def detail_energy(layout: ToyLayout, texture: np.ndarray) -> float:
    """Summed squared discrete Laplacian (RGB) over the interior texels of patterned parts."""
    sel = np.flatnonzero(layout.interior & layout.patterned[layout.part])
    flat, at, w = _flat(texture, layout.texel[sel])
    # the texel and its 4 neighbours (all inside the image: interior), up, down, left, right
    offsets = np.array([0, -w, w, -1, 1])[:, None]
    c, up, down, left, right = np.take(flat, at + offsets, axis=0).astype(np.float64)  # (N, 3) each
    lap = c - 0.25 * (up + down + left + right)
    return float((lap**2).sum())


def detail_energy_ratio(layout: ToyLayout, texture: np.ndarray, gt_energy: float) -> float | None:
    """`detail_energy` of `texture` over the GT's (`gt_energy`); None when the GT has none
    (every part plain, or no interior texel)."""
    if not gt_energy > 0:
        return None
    return detail_energy(layout, texture) / gt_energy


def nearest_family(rgb: np.ndarray) -> str:
    """The `PALETTE` family nearest (RGB distance) to a colour."""
    return FAMILIES[int(np.argmin(np.linalg.norm(FAMILY_RGB - np.asarray(rgb, np.float64), axis=1)))]


def main_surface_mask(layout: ToyLayout) -> np.ndarray:
    """(M,) bool covered texels of the main surface (the style's appearance)."""
    return layout.style_part[layout.part]


def main_surface_family(layout: ToyLayout, texture: np.ndarray) -> str:
    """Colour family of the per-channel median colour of the main surface."""
    return nearest_family(np.median(_read(texture, layout.texel[main_surface_mask(layout)]), axis=0))


@dataclass(frozen=True)
class StyleCoverage:
    """Colour families of a set's textures against the training distribution.

    Attributes:
        histogram: family -> share of the set's textures (sums to 1).
        training: family -> share of the training shapes.
        tv: total variation distance 0.5 * sum |histogram - training| (0: same distribution).
        rare_recall: share of textures in a rare family (`RARE_COLORS`) over the training share
            (1: rare styles as frequent as in training, 0: never); None without rare training shapes.
        n: textures.
    """

    histogram: dict[str, float]
    training: dict[str, float]
    tv: float
    rare_recall: float | None
    n: int


def family_shares(families) -> dict[str, float]:
    """family -> share (every `FAMILIES` entry, in that order)."""
    families = list(families)
    n = max(len(families), 1)
    return {f: families.count(f) / n for f in FAMILIES}


def style_coverage(families, training_families) -> StyleCoverage | None:
    """`StyleCoverage` of a set's main-surface families; None for an empty set or training set."""
    families, training_families = list(families), list(training_families)
    if not families or not training_families:
        return None
    h, t = family_shares(families), family_shares(training_families)
    tv = 0.5 * sum(abs(h[f] - t[f]) for f in FAMILIES)
    rare_t = sum(t[f] for f in RARE_COLORS)
    rare = sum(h[f] for f in RARE_COLORS) / rare_t if rare_t > 0 else None
    return StyleCoverage(h, t, float(tv), rare, len(families))
