"""Diagnostics of a texture against its mesh's own GT texture, over every covered texel (docs/diagnostics.md).

Any prepared shape has an atlas and a GT texture (ShapeNet, the authors' release, a folder of
meshes, the toy set), so these need no part labels. Per generated texture (R, R, 3) in the
shape's atlas, against the GT (R, R, 3) in the same atlas:

- **detail vs GT** (`detail_error`, lower is better, GT 0): two-sided, so blur and noise both
  count as worse. Per band b in `BANDS` (steps s = 1, 2 texels), the band-pass energy

      E_b(x) = sum_t || x(t) - (x(t - s e_r) + x(t + s e_r) + x(t - s e_c) + x(t + s e_c)) / 4 ||^2

  over the texels t whose four neighbours at distance s are covered and in t's chart (RGB in
  [0, 1]; a stencil never crosses a chart border or reads the gutter), and

      detail error = mean over the bands with E_b(GT) > 0 of | ln clip(E_b(x) / E_b(GT), 1e-3, 1e3) |.

  Blur lowers both bands, noise raises them (the finer more), a flat colour empties them (the
  clip keeps it finite: at most ln 1000 = 6.9). Not defined when the GT has no energy in
  either band (a flat GT, or no texel with an interior stencil).
- **colour vs GT** (`colour_distance`, lower is better, GT 0): the sliced Wasserstein-1
  distance between the colours of the covered texels of x and of the GT in CIELAB
  (`skimage.color.rgb2lab`, D65, sRGB in [0, 1] clipped), over `COLOUR_DIRECTIONS` unit
  directions drawn once from `COLOUR_SEED` (a constant: the same directions for every mesh,
  set and process); both sides hold the same texels, so each direction's W1 is the mean
  absolute difference of the two sorted projections. Fades, hue shifts, grey-scale and a
  flat colour move it; where the colours sit does not (that is the detail and seam rows').
  In CIELAB units (about one unit per just-noticeable difference). Not defined for an atlas
  without covered texels.

Both are functions of the one mesh's atlas and its two textures, so a set's values do not depend
on which other meshes are measured or in what order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BANDS = (1, 2)  # stencil steps in texels
RATIO_CLIP = 1e3  # E(x) / E(GT) is clipped to [1 / RATIO_CLIP, RATIO_CLIP]
COLOUR_DIRECTIONS = 64
COLOUR_SEED = 28_2023  # a constant: the directions never depend on a mesh, its rank or the set's order


@dataclass(frozen=True)
class TexelStencils:
    """The covered texels of an atlas and, per band, the texels whose stencil stays in one chart.

    Attributes:
        resolution: R.
        covered: (M,) int64 flat index (row * R + col) of every covered texel, row-major.
        centre: per band (`BANDS`), (N_b,) int64 flat index of the texels with an interior stencil.
        neighbours: per band, (N_b, 4) int64 flat index of their four neighbours at distance s.
    """

    resolution: int
    covered: np.ndarray
    centre: tuple[np.ndarray, ...]
    neighbours: tuple[np.ndarray, ...]

    @classmethod
    def of(cls, texel: np.ndarray, chart: np.ndarray, resolution: int) -> "TexelStencils":
        """From the (M, 2) int64 (row, col) covered texels and their (M,) int64 chart ids."""
        r = int(resolution)
        texel = np.asarray(texel, np.int64)
        chart = np.asarray(chart, np.int64)
        row, col = texel[:, 0], texel[:, 1]
        pad = max(BANDS)
        w = r + 2 * pad
        chart_img = np.full(w * w, -1, np.int64)  # -1: not covered, or outside the image
        at = (row + pad) * w + (col + pad)
        chart_img[at] = chart
        flat = row * r + col
        centres, neighbours = [], []
        for s in BANDS:
            inside = np.ones(len(at), bool)
            for step in (-s * w, s * w, -s, s):
                inside &= chart_img[at + step] == chart
            c = flat[inside]
            centres.append(c)
            neighbours.append(c[:, None] + np.array([-s * r, s * r, -s, s], np.int64)[None, :])
        order = np.argsort(flat, kind="stable")
        return cls(r, flat[order], tuple(centres), tuple(neighbours))


def _flat(texture: np.ndarray, resolution: int) -> np.ndarray:
    img = np.asarray(texture)
    if img.shape[:2] != (resolution, resolution) or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"texture of shape {img.shape}, the atlas is {resolution} x {resolution} x 3")
    return img.reshape(resolution * resolution, 3)


def band_energies(stencils: TexelStencils, texture: np.ndarray) -> tuple[float, ...]:
    """E_b per band (`BANDS`) of an (R, R, 3) texture: the summed squared band-pass (the texel
    minus the mean of its four neighbours at distance s), RGB, over the interior stencils."""
    flat = _flat(texture, stencils.resolution)
    out = []
    for c, nb in zip(stencils.centre, stencils.neighbours):
        centre = np.take(flat, c, axis=0).astype(np.float64)
        around = np.take(flat, nb.reshape(-1), axis=0).astype(np.float64).reshape(len(c), 4, 3).sum(1)
        out.append(float(((centre - 0.25 * around) ** 2).sum()))
    return tuple(out)


def detail_error(energies: tuple[float, ...], gt_energies: tuple[float, ...]) -> float | None:
    """Mean over the bands the GT has energy in of |ln clip(E_b / E_b(GT))|; None when it has none."""
    terms = [
        abs(float(np.log(np.clip(e / g, 1.0 / RATIO_CLIP, RATIO_CLIP)))) for e, g in zip(energies, gt_energies) if g > 0
    ]
    return float(np.mean(terms)) if terms else None


def colour_directions() -> np.ndarray:
    """(COLOUR_DIRECTIONS, 3) float64 unit directions in CIELAB, the same for every call."""
    d = np.random.default_rng(COLOUR_SEED).standard_normal((COLOUR_DIRECTIONS, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def lab_colours(stencils: TexelStencils, texture: np.ndarray) -> np.ndarray:
    """(M, 3) float64 CIELAB colours of the covered texels of an (R, R, 3) sRGB texture in [0, 1]."""
    from skimage.color import rgb2lab

    rgb = np.clip(np.take(_flat(texture, stencils.resolution), stencils.covered, axis=0).astype(np.float64), 0, 1)
    return rgb2lab(rgb[:, None, :])[:, 0, :]


def sorted_projections(lab: np.ndarray) -> np.ndarray:
    """(M, D) float64: the (M, 3) colours projected on each of `colour_directions`, sorted per direction."""
    return np.sort(lab @ colour_directions().T, axis=0)


def colour_distance(projected: np.ndarray, gt_projected: np.ndarray) -> float | None:
    """Sliced W1 of two `sorted_projections` of the same texels: the mean over directions of the
    mean |sorted difference|; None for no texels."""
    if not len(gt_projected):
        return None
    return float(np.abs(projected - gt_projected).mean(axis=0).mean())


@dataclass(frozen=True)
class GtReference:
    """What a shape's GT gives every texture's comparison: the stencils, the GT's band energies and
    its sorted CIELAB projections (computed once per shape)."""

    stencils: TexelStencils
    energies: tuple[float, ...]
    projected: np.ndarray

    @classmethod
    def of(cls, stencils: TexelStencils, gt_texture: np.ndarray) -> "GtReference":
        return cls(stencils, band_energies(stencils, gt_texture), sorted_projections(lab_colours(stencils, gt_texture)))

    def measure(self, texture: np.ndarray) -> dict[str, float | None]:
        """{"gt_detail": detail error, "gt_colour": colour distance} of an (R, R, 3) texture."""
        return {
            "gt_detail": detail_error(band_energies(self.stencils, texture), self.energies),
            "gt_colour": colour_distance(sorted_projections(lab_colours(self.stencils, texture)), self.projected),
        }
