"""Diagnostics of a texture against its mesh's own GT texture, over every covered texel (docs/diagnostics.md).

Any prepared shape has an atlas and a GT texture (ShapeNet, the authors' release, a folder of
meshes, the toy set), so these need no part labels. Per generated texture (R, R, 3) in the
shape's atlas, against the GT (R, R, 3) in the same atlas:

- **detail vs GT** (`detail_error`, lower is better, GT 0): two-sided, so blur and noise both
  count as worse. Per band b in `BANDS` (steps s = 1, 2 texels), the band-pass energy

      E_b(x) = sum_t || x(t) - (x(t - s e_r) + x(t + s e_r) + x(t - s e_c) + x(t + s e_c)) / 4 ||^2

  over the texels t whose four neighbours at distance s are covered and in t's chart (RGB in
  [0, 1]; a stencil never crosses a chart border or reads the gutter), and

      detail error = mean over the bands the GT has energy in of | ln clip(E_b(x) / E_b(GT), 1e-3, 1e3) |,

  a band counting when E_b(GT) / N_b > `MIN_BAND_ENERGY` (N_b its stencil texels: a band of the
  GT flat up to float rounding gives no ratio).

  Blur lowers both bands, noise raises them (the finer more), a flat colour empties them (the
  clip keeps it finite: at most ln 1000 = 6.9). Not defined when the GT has no energy in
  either band (a flat GT, or no texel with an interior stencil).
- **colour vs GT** (`colour_distance`, lower is better, GT 0): the sliced Wasserstein-1
  distance between the colours of the covered texels (at most `COLOUR_TEXELS`: every
  ceil(M / COLOUR_TEXELS)-th in row-major order, the same texels on both sides) of x and of the GT in CIELAB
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
from skimage.color import rgb2lab

from pointuv.errors import InputDataError

BANDS = (1, 2)  # stencil steps in texels
RATIO_CLIP = 1e3  # E(x) / E(GT) is clipped to [1 / RATIO_CLIP, RATIO_CLIP]
# a band the GT has energy in: its mean energy per stencil texel above (a quarter of an 8-bit step)^2;
# below that the band is flat up to float rounding (a ratio against 1e-14 means nothing)
MIN_BAND_ENERGY = (0.25 / 255) ** 2
COLOUR_DIRECTIONS = 64
COLOUR_SEED = 28_2023  # a constant: the directions never depend on a mesh, its rank or the set's order
# texels the colour row reads at most: every ceil(M / COLOUR_TEXELS)-th covered texel in row-major
# order (a 512^2 atlas has ~150,000; sorting 64 projections of all of them costs seconds a texture)
COLOUR_TEXELS = 16_384


@dataclass(frozen=True)
class TexelStencils:
    """The covered texels of an atlas and, per band, the texels whose stencil stays in one chart.

    Attributes:
        resolution: R.
        covered: (M,) int64 flat index (row * R + col) of every covered texel, row-major.
        colour: (C,) int64 flat index of the texels the colour row reads: every
            ceil(M / COLOUR_TEXELS)-th covered texel (all of them up to COLOUR_TEXELS).
        centre: per band (`BANDS`), (N_b,) int64 flat index of the texels with an interior stencil.
    """

    resolution: int
    covered: np.ndarray
    centre: tuple[np.ndarray, ...]
    colour: np.ndarray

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
        centres = []
        for s in BANDS:
            inside = np.ones(len(at), bool)
            for step in (-s * w, s * w, -s, s):
                inside &= chart_img[at + step] == chart
            centres.append(flat[inside])
        covered = np.sort(flat)
        stride = -(-len(covered) // COLOUR_TEXELS) if len(covered) else 1
        return cls(r, covered, tuple(centres), covered[::stride])


def _flat(texture: np.ndarray, resolution: int) -> np.ndarray:
    img = np.asarray(texture)
    if img.shape[:2] != (resolution, resolution) or img.ndim != 3 or img.shape[2] != 3:
        raise InputDataError(f"texture of shape {img.shape}, the atlas is {resolution} x {resolution} x 3")
    return img.reshape(resolution * resolution, 3)


def band_energies(stencils: TexelStencils, texture: np.ndarray) -> tuple[float, ...]:
    """E_b per band (`BANDS`) of an (R, R, 3) texture: the summed squared band-pass (the texel
    minus the mean of its four neighbours at distance s), RGB, over the interior stencils.

    The band-pass is taken over the whole image by shifted slices (a stencil's texels are all
    inside it and covered, so the zero border is never read at a stencil) and read at the
    stencils' centres: the same terms as a per-texel loop, a few milliseconds at 512 x 512."""
    img = np.asarray(_flat(texture, stencils.resolution), np.float64).reshape(stencils.resolution, -1, 3)
    out = []
    for s, c in zip(BANDS, stencils.centre):
        p = np.pad(img, ((s, s), (s, s), (0, 0)))
        up, down = p[: -2 * s, s:-s], p[2 * s :, s:-s]
        left, right = p[s:-s, : -2 * s], p[s:-s, 2 * s :]
        band = img - 0.25 * (((up + down) + left) + right)
        out.append(float((np.take(band.reshape(-1, 3), c, axis=0) ** 2).sum()))
    return tuple(out)


def detail_error(
    energies: tuple[float, ...], gt_energies: tuple[float, ...], stencils: tuple[int, ...] | None = None
) -> float | None:
    """Mean over the bands the GT has energy in (E_b(GT) / N_b > `MIN_BAND_ENERGY`, N_b = `stencils`
    per band; any E_b(GT) > 0 without them) of |ln clip(E_b / E_b(GT))|; None when it has none."""
    n = stencils if stencils is not None else (0,) * len(gt_energies)
    terms = [
        abs(float(np.log(np.clip(e / g, 1.0 / RATIO_CLIP, RATIO_CLIP))))
        for e, g, k in zip(energies, gt_energies, n)
        if g > 0 and (stencils is None or g > MIN_BAND_ENERGY * k)
    ]
    return float(np.mean(terms)) if terms else None


def colour_directions() -> np.ndarray:
    """(COLOUR_DIRECTIONS, 3) float64 unit directions in CIELAB, the same for every call."""
    d = np.random.default_rng(COLOUR_SEED).standard_normal((COLOUR_DIRECTIONS, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def lab_colours(stencils: TexelStencils, texture: np.ndarray) -> np.ndarray:
    """(C, 3) float64 CIELAB colours of the texels the colour row reads (`TexelStencils.colour`)
    of an (R, R, 3) sRGB texture in [0, 1]."""
    rgb = np.clip(np.take(_flat(texture, stencils.resolution), stencils.colour, axis=0).astype(np.float64), 0, 1)
    return rgb2lab(rgb[:, None, :])[:, 0, :]


def sorted_projections(lab: np.ndarray) -> np.ndarray:
    """(D, C) float64: the (C, 3) colours projected on each of the D `colour_directions`, sorted
    per direction (one contiguous row each)."""
    return np.sort(colour_directions() @ np.asarray(lab, np.float64).T, axis=1)


def colour_distance(projected: np.ndarray, gt_projected: np.ndarray) -> float | None:
    """Sliced W1 of two `sorted_projections` of the same texels: the mean over directions of the
    mean |sorted difference|; None for no texels."""
    if not gt_projected.shape[-1]:
        return None
    return float(np.abs(projected - gt_projected).mean(axis=1).mean())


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
            "gt_detail": detail_error(
                band_energies(self.stencils, texture), self.energies, tuple(len(c) for c in self.stencils.centre)
            ),
            "gt_colour": colour_distance(sorted_projections(lab_colours(self.stencils, texture)), self.projected),
        }
