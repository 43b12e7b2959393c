"""Sliced Wasserstein distance between Laplacian-pyramid patch distributions (ProGAN's SWD).

Karras et al. 2018 ("Progressive Growing of GANs", section 5 and appendix D) compare the local
image structure of two image sets at several scales: each image becomes a Laplacian pyramid
(5 x 5 binomial filter [1, 4, 6, 4, 1]^2 / 256, as `cv2.pyrDown` / `cv2.pyrUp`), 7 x 7 patches
(neighbourhoods) are drawn at random positions of every level, each patch is a 3 x 7 x 7 = 147-d
descriptor standardised per colour channel, and the sliced Wasserstein distance (Wasserstein-1
of the two sets' 1-d projections on random unit directions, averaged over the directions) is
taken per level. This module owns that computation, for protocol renders of meshes:

    descs = {sid: patch_descriptors(renders[sid], sid, covered=masks[sid]) for sid in ids}
    result = swd(real_descs, fake_descs, projections=512, seed=0)   # SWDResult(per_level, mean)
    test = sign_flip_swd(real_descs, a_descs, b_descs, n_perm=1000)   # eval.bootstrap.SignFlip

Choices, and why:

  * Patches are drawn per (mesh id, view index, level) from
    `default_rng(derive_seed(SWD_PATCHES, string_key(mesh id), view, level))`, so they depend on
    neither the order meshes are listed in nor which other meshes are evaluated; with paired
    cameras a mesh's real and generated views get patches at the same positions.
  * Only positions whose 7 x 7 window sees the surface are drawn (`covered`: the G-buffer's
    coverage mask, `pointuv.render.gbuffer.GBuffer.mask`; by default every pixel that is not
    exactly the background value in some channel). Renders have a white background over most
    of each view; background-only patches are the same constant descriptor in both sets, so
    they only dilute the distance and spend the patch budget on nothing.
  * Descriptors are standardised per level and colour channel with the mean and standard
    deviation of the real set's descriptors (ProGAN standardises each set by its own
    statistics, which hides a global colour shift). The real set's statistics keep the shift,
    put every method compared with one real set on the same scale, and do not change when
    whole meshes are swapped between two generated sets in a paired test.
  * Directions: `projections` unit vectors from `default_rng(seed)` (normal, normalised), the
    same for every level; a fixed seed gives the same bytes. ProGAN uses 4 x 128 = 512.
  * Wasserstein-1 of two empirical distributions of any sizes n, m is computed exactly from
    their quantile functions on the common grid of breakpoints {i / n} U {j / m}
    (`wasserstein_1d`); for n = m it is mean |sorted(a) - sorted(b)|, ProGAN's formula.
  * Numbers are unscaled; ProGAN prints SWD x 10^3.

One concept, the SWD of patch sets; it is over 500 lines because the pyramid, the patch draw, the
exact distance and the binned permutation test each need their own exactness rules, stated here
beside the code (the run side, reading a bench run's renders, is `harness.swd_sets`).

Descriptors are kept per mesh (`Mapping[mesh id, list of (n, 147) arrays per level]`) so the
permutation test can swap whole meshes between two generated sets. The test (`sign_flip_swd`)
needs the distance for hundreds of swap patterns; it uses the SWD computed on binned CDFs
(`binned_swd`: each projection's CDFs at `BINS` + 1 quantiles of the real set's projections,
W1 as the trapezoid integral of |F_real - F_fake| over them), which is linear in each mesh's
CDF, so every pattern's distance is one matrix product. Its p-value is exact for that
statistic; the reported value stays the exact SWD. The statistic's counts jump where a
projection crosses a CDF edge, so the test projects in exact arithmetic (`exact_projections`):
its value and null are the same bits for any thread count and any batching of the descriptors.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.ndimage import convolve1d

from eval.bootstrap import SharedPatterns, SignFlip, patterns_for
from pointuv.errors import PointUVError
from pointuv.io import read_image
from pointuv.seeds import derive_seed, string_key

# seed domain of the patch positions (apart from pointuv.seeds' tags 1-5 and
# eval.calibration's 101-102; benchmarks/gate_power.py uses 103)
SWD_PATCHES = 104
PATCH = 7  # ProGAN's neighbourhood side
MIN_LEVEL_SIZE = 16  # ProGAN's coarsest level: 16 x 16
PATCHES_PER_VIEW = 128  # ProGAN's neighbourhoods per image and level
PROJECTIONS = 512  # ProGAN: 4 repeats x 128 directions
BINS = 64  # quantile bins of the permutation test's CDFs (`binned_swd`)
TEST_PROJECTIONS = 128  # directions of the permutation test's statistic (every pattern costs P x BINS)
_BINOMIAL = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0


class SWDInputError(PointUVError, ValueError):
    """Renders or descriptors the SWD cannot use (the message names the mesh and the problem)."""


# --------------------------------------------------------------------------- pyramid


def pyr_down(images: np.ndarray) -> np.ndarray:
    """(..., H, W) float64 -> (..., H/2, W/2): binomial 5 x 5 blur (mirror border), every 2nd pixel.

    The columns are subsampled between the two separable passes (the vertical pass never
    mixes columns), so the second pass runs on half the pixels."""
    rows = convolve1d(images, _BINOMIAL, axis=-1, mode="mirror")[..., ::2]
    return convolve1d(rows, _BINOMIAL, axis=-2, mode="mirror")[..., ::2, :]


def _up_axis(x: np.ndarray, axis: int) -> np.ndarray:
    """Doubles `axis`: zeros between samples, then the binomial filter x 2 with mirror border,
    computed per output phase (even outputs (x[i-1] + 6 x[i] + x[i+1]) / 8, odd outputs
    (x[i] + x[i+1]) / 2; the zero-stuffed signal's mirror gives x[-1] = x[1] and x[n] = x[n-1])."""
    x = np.moveaxis(x, axis, -1)
    n = x.shape[-1]
    left = x[..., 1:2] if n > 1 else x[..., :1]
    prev = np.concatenate([left, x[..., :-1]], axis=-1)
    nxt = np.concatenate([x[..., 1:], x[..., -1:]], axis=-1)
    out = np.empty(x.shape[:-1] + (2 * n,), np.float64)
    out[..., 0::2] = 0.125 * prev + 0.75 * x + 0.125 * nxt
    out[..., 1::2] = 0.5 * (x + nxt)
    return np.moveaxis(out, -1, axis)


def pyr_up(images: np.ndarray) -> np.ndarray:
    """(..., h, w) float64 -> (..., 2h, 2w): zeros between pixels, binomial blur x 4 (mirror border)
    (separable, per output phase: `_up_axis` along each axis)."""
    return _up_axis(_up_axis(np.asarray(images, np.float64), -1), -2)


def default_levels(size: int) -> int:
    """ProGAN's level count: from `size` down to 16 x 16 (512 -> 6, 128 -> 4), at least 1."""
    return max(1, int(np.floor(np.log2(max(size, 1) / MIN_LEVEL_SIZE))) + 1)


def laplacian_pyramid(images: np.ndarray, levels: int) -> list[np.ndarray]:
    """(..., H, W) images -> `levels` float64 arrays: band-pass levels (image - pyr_up(pyr_down(image)))
    from full resolution down, the last level the low-pass residual (the coarsest Gaussian level)."""
    pyramid = [np.asarray(images, np.float64)]
    for _ in range(1, levels):
        pyramid.append(pyr_down(pyramid[-1]))
        pyramid[-2] = pyramid[-2] - pyr_up(pyramid[-1])
    return pyramid


# --------------------------------------------------------------------------- patches


def _level_masks(covered: np.ndarray, levels: int) -> list[np.ndarray]:
    """(V, H, W) bool -> per level: a level pixel is covered when any pixel of its footprint is."""
    masks = [covered]
    for _ in range(1, levels):
        m = masks[-1]
        masks.append(m[:, 0::2, 0::2] | m[:, 1::2, 0::2] | m[:, 0::2, 1::2] | m[:, 1::2, 1::2])
    return masks


def _window_candidates(mask: np.ndarray) -> list[np.ndarray]:
    """(V, h, w) bool -> per view the (K,) flat indices (y * (w - 6) + x) of top-left corners whose
    7 x 7 window holds a covered pixel, in raster order."""
    h, w = mask.shape[-2:]
    rows = mask[..., : w - PATCH + 1].copy()  # any over the 7 columns of each window, then its 7 rows
    for d in range(1, PATCH):
        rows |= mask[..., d : w - PATCH + 1 + d]
    win = rows[..., : h - PATCH + 1, :].copy()
    for d in range(1, PATCH):
        win |= rows[..., d : h - PATCH + 1 + d, :]
    return [np.flatnonzero(x) for x in win]


def _draw_positions(
    shape_id: str, view: int, level: int, shape: tuple[int, int], cand: np.ndarray, n: int
) -> np.ndarray:
    """`patch_positions` on a level of `shape` (h, w) from its candidate windows `cand`
    (`_window_candidates`)."""
    if len(cand) == 0:
        raise SWDInputError(f"mesh {shape_id!r} view {view}: no covered pixel (the view does not see the mesh)")
    rng = np.random.default_rng(derive_seed(SWD_PATCHES, string_key(shape_id), int(view), int(level)))
    flat = cand[rng.integers(0, len(cand), n)]
    return np.stack([flat // (shape[1] - PATCH + 1), flat % (shape[1] - PATCH + 1)], axis=1)


def patch_positions(shape_id: str, view: int, level: int, mask: np.ndarray, n: int) -> np.ndarray:
    """(n, 2) int64 (y, x) top-left corners of 7 x 7 windows on one level of one view, drawn
    uniformly with replacement among the windows that see the surface, from
    `default_rng(derive_seed(SWD_PATCHES, string_key(shape_id), view, level))`.

    Args:
        mask: (h, w) bool coverage of the level; n: patches to draw.

    Raises:
        SWDInputError: the level is smaller than 7 x 7, or no window sees the surface.
    """
    h, w = mask.shape
    if h < PATCH or w < PATCH:
        raise SWDInputError(
            f"mesh {shape_id!r} view {view}: pyramid level {level} is {h} x {w}, smaller than "
            f"the {PATCH} x {PATCH} patch; use fewer levels"
        )
    return _draw_positions(shape_id, view, level, mask.shape, _window_candidates(mask[None])[0], n)


def _as_numpy(x, what: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def patch_descriptors(
    renders: np.ndarray | torch.Tensor,
    shape_id: str,
    *,
    covered: np.ndarray | torch.Tensor | None = None,
    levels: int | None = None,
    patches_per_level: int = PATCHES_PER_VIEW,
    background: float = 1.0,
) -> list[np.ndarray]:
    """Raw (unstandardised) 7 x 7 Laplacian-pyramid patch descriptors of one mesh's renders.

    Args:
        renders: (V, 3, H, W) float in [0, 1] (computed in float32), the mesh's protocol renders
            (`eval.renders.render_views`
            of one texture; several textures of a mesh: concatenate their views, since positions
            depend on (mesh id, view index) only, use distinct view indices per texture only
            when the cameras differ).
        shape_id: the mesh id (seeds the patch positions).
        covered: (V, H, W) bool, pixels that see the surface (the G-buffer's mask); None = pixels
            that differ from `background` in some channel.
        levels: pyramid levels (None = `default_levels(H)`); H and W must be divisible by
            2^(levels - 1).
        patches_per_level: patches per view and level (ProGAN: 128).
        background: the protocol's background value (only used when `covered` is None).

    Returns:
        `levels` float32 arrays (V * patches_per_level, 147), view-major, channel-major within a
        descriptor (3 x 7 x 7); level 0 is the finest band.

    Raises:
        SWDInputError: wrong shapes, non-finite values, sizes the pyramid cannot halve, a view
            that does not see the mesh.
    """
    # the pyramid runs in float32, on C-contiguous (V, 3, H, W) (a transposed (V, H, W, 3) view is
    # several times slower in every step below)
    img = np.ascontiguousarray(_as_numpy(renders, "renders"), dtype=np.float32)
    if img.ndim != 4 or img.shape[1] != 3:
        raise SWDInputError(f"mesh {shape_id!r}: renders must be (V, 3, H, W), got {img.shape}")
    if not np.isfinite(img).all():
        raise SWDInputError(f"mesh {shape_id!r}: renders have NaN or infinite values")
    v, _, h, w = img.shape
    levels = default_levels(min(h, w)) if levels is None else int(levels)
    if levels < 1 or h % 2 ** (levels - 1) or w % 2 ** (levels - 1):
        raise SWDInputError(f"mesh {shape_id!r}: {h} x {w} renders cannot be halved {levels - 1} times")
    if patches_per_level < 1:
        raise SWDInputError(f"patches_per_level must be >= 1, got {patches_per_level}")
    if min(h, w) // 2 ** (levels - 1) < PATCH:
        raise SWDInputError(
            f"mesh {shape_id!r}: the coarsest of {levels} pyramid levels of {h} x {w} renders is "
            f"smaller than the {PATCH} x {PATCH} patch; use fewer levels"
        )
    if covered is None:
        cov = (img != background).any(axis=1)
    else:
        cov = _as_numpy(covered, "covered").astype(bool)
        if cov.shape != (v, h, w):
            raise SWDInputError(f"mesh {shape_id!r}: coverage mask must be {(v, h, w)}, got {cov.shape}")
    gauss = _gaussian_pyramid(img, levels)
    masks = _level_masks(cov, levels)
    out = []
    for lev, mask in enumerate(masks):
        cands = _window_candidates(mask)
        pos = np.concatenate(
            [_draw_positions(shape_id, view, lev, mask.shape[1:], cands[view], patches_per_level) for view in range(v)]
        )
        nxt = gauss[lev + 1] if lev + 1 < levels else None
        out.append(
            _band_windows(gauss[lev], nxt, np.repeat(np.arange(v), patches_per_level), pos).reshape(len(pos), -1)
        )
    return out


def _gaussian_pyramid(img: np.ndarray, levels: int) -> list[np.ndarray]:
    """(V, 3, H, W) float32 -> `levels` Gaussian levels (V, 3, H / 2^k, W / 2^k) float32, level 0
    `img` itself; the views side by side in threads (`_down32` is numpy's, which releases the GIL),
    each view's levels computed alone (the same values as all views at once)."""
    v, c, h, w = img.shape
    gauss = [img] + [np.empty((v, c, h >> k, w >> k), np.float32) for k in range(1, levels)]

    def one(view: int) -> None:
        g = img[view]
        for k in range(1, levels):
            g = _down32(g)
            gauss[k][view] = g

    _side_by_side(one, range(v))
    return gauss


def _side_by_side(fn, items) -> list:
    """[fn(x) for x in items] in up to `torch.get_num_threads()` threads (for numpy and PIL work,
    which releases the GIL), in order; a call's exception is raised here."""
    items = list(items)
    with ThreadPoolExecutor(max(1, min(len(items), torch.get_num_threads()))) as pool:
        return list(pool.map(fn, items))


def _down32(x: np.ndarray) -> np.ndarray:
    """`pyr_down` in float32 by strided taps (the same filter and mirror border)."""
    p = np.pad(x, [(0, 0)] * (x.ndim - 1) + [(2, 2)], mode="reflect")
    r = (p[..., 0:-4:2] + p[..., 4::2]) * np.float32(1 / 16)
    r += (p[..., 1:-3:2] + p[..., 3:-1:2]) * np.float32(4 / 16)
    r += p[..., 2:-2:2] * np.float32(6 / 16)
    p = np.pad(r, [(0, 0)] * (x.ndim - 2) + [(2, 2), (0, 0)], mode="reflect")
    out = (p[..., 0:-4:2, :] + p[..., 4::2, :]) * np.float32(1 / 16)
    out += (p[..., 1:-3:2, :] + p[..., 3:-1:2, :]) * np.float32(4 / 16)
    out += p[..., 2:-2:2, :] * np.float32(6 / 16)
    return out


def _up_taps(idx: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Output indices of `_up_axis` (any shape) on an axis of n samples -> (..., 3) source indices
    and float32 weights: even 2i from (i - 1, i, i + 1) x (1, 6, 1) / 8, odd 2i + 1 from (i, i + 1)
    x (1, 1) / 2, with x[-1] = x[1] and x[n] = x[n - 1] (the zero-stuffed signal's mirror)."""
    i = idx // 2
    even = (idx % 2 == 0)[..., None]
    prev = np.where(i > 0, i - 1, min(1, n - 1))
    nxt = np.minimum(i + 1, n - 1)
    src = np.where(even, np.stack([prev, i, nxt], -1), np.stack([i, nxt, i], -1))
    w = np.where(even, np.float32([0.125, 0.75, 0.125]), np.float32([0.5, 0.5, 0.0]))
    return src, w.astype(np.float32)


def _up_matrix(idx: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """`_up_axis` restricted to windows: (m, 7) output indices of each window on an axis of n
    samples -> (m,) first source index b and (m, 7, 6) float32 weights W, so that the upsampled
    values at the window are W @ x[b : b + 6] (a window of 7 outputs reads at most 6 inputs)."""
    src, w = _up_taps(idx, n)
    base = np.clip(idx[:, 0] // 2 - 1, 0, max(n - 6, 0))
    mat = np.zeros((len(idx), PATCH, 6), np.float32)
    rows = np.broadcast_to(np.arange(PATCH)[None, :, None], src.shape)
    win = np.broadcast_to(np.arange(len(idx))[:, None, None], src.shape)
    np.add.at(mat, (win, rows, src - base[:, None, None]), w)
    return base, mat


@functools.lru_cache(maxsize=64)
def _up_table(size: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """`_up_matrix` of every 7-pixel window of an axis of `size` outputs upsampled from n samples,
    by the window's first output index: (size - 6,) first source indices and (size - 6, 7, 6)
    float32 weights (read-only; one table per level size, kept for the process)."""
    base, mat = _up_matrix(np.arange(size - PATCH + 1)[:, None] + np.arange(PATCH), n)
    base.setflags(write=False)
    mat.setflags(write=False)
    return base, mat


def _gather(g: np.ndarray, view: np.ndarray, y: np.ndarray, x: np.ndarray, side: int) -> np.ndarray:
    """(V, 3, h, w) C-contiguous, (n,) views and window corners -> (3, n, side, side): the
    side x side windows at (y, x) of each view's three channels (one `np.take` on the flat array)."""
    _, c, h, w = g.shape
    k = np.arange(side)
    start = (view * (c * h) + y) * w + x  # (n,) flat index of each window's corner in channel 0
    idx = (np.arange(c) * (h * w))[:, None, None, None] + start[None, :, None, None] + (k * w)[:, None] + k
    return np.take(g.reshape(-1), idx)


def _band_windows(g: np.ndarray, g_next: np.ndarray | None, view: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """The Laplacian band g - pyr_up(g_next) (g_next None: the low-pass residual g) on the 7 x 7
    windows at `pos` of views `view` only: (V, 3, h, w) and (V, 3, h/2, w/2) C-contiguous float32,
    (n,) view indices and (n, 2) corners -> (n, 3, 7, 7) float32."""
    win = _gather(g, view, pos[:, 0], pos[:, 1], PATCH).transpose(1, 0, 2, 3)  # (n, 3, 7, 7)
    if g_next is None:
        return win
    (by, wy), (bx, wx) = (_up_table(g.shape[a], g_next.shape[a]) for a in (-2, -1))
    block = _gather(g_next, view, by[pos[:, 0]], bx[pos[:, 1]], 6)  # (3, n, 6, 6)
    up = np.einsum("nra,cnab,nsb->ncrs", wy[pos[:, 0]], block, wx[pos[:, 1]], optimize=True)
    return win - up


def png_descriptors(
    paths: Sequence[str | Path],
    shape_id: str,
    *,
    background: float = 1.0,
    levels: int | None = None,
    patches_per_level: int = PATCHES_PER_VIEW,
) -> list[np.ndarray]:
    """`patch_descriptors` of one mesh's protocol renders read from 8-bit PNG files (view index
    = position in `paths`; coverage: the pixels that are not the background in some channel).

    Raises:
        pointuv.io.ImageReadError: a file is missing or unreadable (names it).
        SWDInputError: see `patch_descriptors`; views of different sizes.
    """

    # 8-bit levels k / 255, alpha on white; decoded and laid out (V, 3, H, W) side by side in
    # threads (PIL and numpy release the GIL)
    def read(p):
        im = read_image(p, dtype=np.float32)[0]
        return np.ascontiguousarray(im.transpose(2, 0, 1))

    imgs = _side_by_side(read, paths)
    if len({im.shape for im in imgs}) != 1:
        raise SWDInputError(f"mesh {shape_id!r}: renders of different sizes ({', '.join(map(str, paths))})")
    x = np.stack(imgs)
    return patch_descriptors(x, shape_id, levels=levels, patches_per_level=patches_per_level, background=background)


# --------------------------------------------------------------------------- distances


def wasserstein_1d(a_sorted: np.ndarray, b_sorted: np.ndarray) -> np.ndarray:
    """Exact Wasserstein-1 between empirical 1-d distributions, many at once.

    Args:
        a_sorted: (P, n), b_sorted: (P, m) float, each row sorted ascending (P projections).

    Returns:
        (P,) float64: integral over t in (0, 1] of |F_a^-1(t) - F_b^-1(t)|, on the breakpoints
        {i / n} U {j / m} (integers on the grid 1 .. lcm(n, m), so no rounding of t).
    """
    n, m = a_sorted.shape[1], b_sorted.shape[1]
    if n == m:
        return np.abs(a_sorted.astype(np.float64) - b_sorted).mean(axis=1)
    lcm = np.lcm(n, m)
    u = np.union1d(np.arange(1, n + 1, dtype=np.int64) * (lcm // n), np.arange(1, m + 1, dtype=np.int64) * (lcm // m))
    width = np.diff(u, prepend=0) / lcm
    ia = (u * n + lcm - 1) // lcm - 1  # quantile index of t = u / lcm: ceil(t n) - 1
    ib = (u * m + lcm - 1) // lcm - 1
    return (np.abs(a_sorted[:, ia].astype(np.float64) - b_sorted[:, ib]) * width).sum(axis=1)


def random_directions(dim: int, projections: int, seed: int) -> np.ndarray:
    """(dim, P) float64 unit columns from `default_rng(seed)` (normal draws, normalised)."""
    d = np.random.default_rng(seed).standard_normal((dim, projections))
    return d / np.linalg.norm(d, axis=0, keepdims=True)


# Projections in exact arithmetic. A float32 (or float64) matrix product rounds each sum in an
# order set by the BLAS's blocking, which follows the thread count and the matrix's shape (a
# descriptor projected among 1,000 others or among 37 gets different last bits): a descriptor
# tied with a real one (the same patch in both renders) then lands on either side of a CDF edge,
# and the binned statistic of the paired test moves by 1/n per such patch. So both factors are
# put on integer grids small enough that every partial sum of the product is an integer below
# 2^53, which float64 holds exactly: the product is then the same number in any summation order,
# on any thread count, and is scaled back by powers of two (exact) and rounded to float32 once.
_ROW_BITS = 24  # a descriptor's entries on the grid 2^(e - 24), 2^e above its largest entry (|integer| <= 2^24)
_WEIGHT_BITS = 27  # every direction's integers sum in magnitude to at most 2^27 + dim / 2
_ROWS_PER_PRODUCT = 8192  # descriptors per matrix product (bounds the float64 temporaries)


def _integer_directions(directions: np.ndarray) -> tuple[np.ndarray, float]:
    """(dim, P) float64 directions -> ((P, dim) float64 integers W, a power of two s): W * s is
    the directions with each entry rounded to 2^(k - 28), 2^k the power of two at or above the
    largest L1 norm of a direction (unit vectors of 147 values: 8 < L1 <= 16), so a direction's
    integers sum in magnitude to at most 2^27 + dim / 2 and, with descriptors' integers of at
    most 2^24 (`exact_projections`), every partial sum of a product stays below 2^52."""
    if directions.shape[0] > 2**26:
        raise SWDInputError(f"descriptors of {directions.shape[0]} values are too long for exact projections")
    e = _WEIGHT_BITS - int(np.ceil(np.log2(np.abs(directions).sum(axis=0).max())))
    return np.ascontiguousarray(np.rint(np.ldexp(directions, e)).T), float(np.ldexp(1.0, -e))


def exact_projections(x: np.ndarray, weights: np.ndarray, weight_scale: float) -> np.ndarray:
    """(N, dim) float32 standardised descriptors -> (P, N) float32 projections on the directions
    (`_integer_directions`), each a function of its descriptor alone, to the bit.

    A descriptor's entries go on the integer grid of 2^-24 of the power of two above its
    largest entry (entries within a factor 2 of the largest keep all their float32 bits; the
    others are rounded by at most 2^-25 of it, as float32 arithmetic would round them), the
    integer products are summed in float64, exactly (every partial sum is an integer below
    2^53), and the exact sum is scaled back by powers of two and rounded to float32 once. So
    the bytes are the same whatever the BLAS, its thread count and the other descriptors of
    the product, and identical descriptors project identically.
    """
    n = len(x)
    out = np.empty((len(weights), n), np.float32)
    for lo in range(0, n, _ROWS_PER_PRODUCT):
        rows = x[lo : lo + _ROWS_PER_PRODUCT]
        _, e = np.frexp(np.maximum(rows.max(axis=1), -rows.min(axis=1)))  # |entries| < 2^e (0 for a zero row)
        ints = rows * np.ldexp(1.0, _ROW_BITS - e)[:, None]  # float64, exact (a power of two)
        np.rint(ints, out=ints)
        exact = weights @ ints.T  # (P, rows): integers below 2^53 in any summation order
        # times a power of two (exact in float64), rounded to float32 on the way out
        scale = weight_scale * np.ldexp(1.0, e - _ROW_BITS)
        np.multiply(exact, scale, out=out[:, lo : lo + len(rows)], casting="same_kind")
    return out


@dataclass(frozen=True)
class SWDResult:
    """SWD of two patch sets (unscaled; ProGAN prints x 10^3).

    Attributes:
        per_level: (L,) distance per pyramid level, finest first.
        mean: their mean over levels.
        n_real, n_fake: descriptors per level in each set.
    """

    per_level: tuple[float, ...]
    mean: float
    n_real: int
    n_fake: int

    def to_json(self) -> dict:
        return {"per_level": list(self.per_level), "mean": self.mean, "n_real": self.n_real, "n_fake": self.n_fake}


Descriptors = Mapping[str, Sequence[np.ndarray]]


def _levels_of(sets: Sequence[Descriptors]) -> int:
    counts = {len(d) for s in sets for d in s.values()}
    if not counts:
        raise SWDInputError("SWD needs at least one mesh per set")
    if len(counts) != 1:
        raise SWDInputError(f"meshes have different numbers of pyramid levels: {sorted(counts)}")
    return counts.pop()


class SlicedProjector:
    """Standardisation and directions shared by every SWD against one real set.

    Built from the real set's descriptors (per level and channel mean and std, computed over
    its meshes in sorted id order, so the listing order does not matter); `project` gives each
    mesh's sorted projections, which `distance` merges for any choice of meshes. Precompute
    once, then evaluate many generated sets and mesh selections (permutation tests) against it.

    Two ways to project. By default one float32 matrix product per level (147 terms, relative
    error ~1e-6): its last bits follow the BLAS's blocking, so the thread count and the other
    descriptors of the product, which moves the exact SWD (continuous in the projections) by
    ~1e-9 of its value. `exact=True` projects by `exact_projections`: each descriptor's
    projections are a function of it alone, to the bit, at 2 to 4 times the cost. The binned
    statistic of the paired test needs that: its CDF counts jump where a projection crosses an
    edge, and edges are real projections that generated patches often equal exactly (the same
    patch in both renders), so a last-bit change moves a patch across an edge and the
    statistic by 1/n.

    Args:
        reference: the real set's descriptors (mesh id -> per level (n_i, 147)).
        projections: directions P; seed: their seed; exact: project by `exact_projections`.
    """

    def __init__(self, reference: Descriptors, projections: int = PROJECTIONS, seed: int = 0, *, exact: bool = False):
        if projections < 1:
            raise SWDInputError(f"projections must be >= 1, got {projections}")
        self.levels = _levels_of([reference])
        dims = {np.shape(d[lev])[1] for d in reference.values() for lev in range(self.levels)}
        if len(dims) != 1 or (dims.pop() % 3):
            raise SWDInputError("descriptors must all have the same length, a multiple of 3 (channels)")
        self.mean, self.std = [], []
        for lev in range(self.levels):
            x = np.concatenate([np.asarray(reference[k][lev], np.float64) for k in sorted(reference)])
            x = x.reshape(len(x), 3, -1)
            mu, sd = x.mean(axis=(0, 2)), x.std(axis=(0, 2))
            self.mean.append(mu)
            self.std.append(np.where(sd > 0, sd, 1.0))  # a constant channel: centred, not scaled
        self.dim = x.shape[1] * x.shape[2]
        self.directions = random_directions(self.dim, int(projections), int(seed))
        self.exact = bool(exact)
        if self.exact:
            self._weights, self._weight_scale = _integer_directions(self.directions)
        else:
            self._rows32 = np.ascontiguousarray(self.directions.T, np.float32)  # (P, dim): what `project` multiplies by
        self.projections, self.seed = int(projections), int(seed)
        self._reference, self._reference_sorted = reference, None

    def reference_sorted(self) -> list[np.ndarray]:
        """`pooled` of the real set the projector was built from (computed once)."""
        if self._reference_sorted is None:
            self._reference_sorted = self.pooled(self._reference)
        return self._reference_sorted

    def _products(self, descs: Descriptors, ids: Sequence[str], lev: int) -> tuple[np.ndarray, list[int]]:
        """(P, sum n_i) float32 projections of level `lev` of the meshes `ids` (in that order,
        side by side) and their counts n_i."""
        sizes = [len(descs[k][lev]) for k in ids]
        x = np.concatenate([np.asarray(descs[k][lev], np.float32) for k in ids]).reshape(sum(sizes), 3, -1)
        mu, sd = self.mean[lev].astype(np.float32), self.std[lev].astype(np.float32)
        x = ((x - mu[None, :, None]) / sd[None, :, None]).reshape(len(x), -1)
        if self.exact:
            return exact_projections(x, self._weights, self._weight_scale), sizes
        return self._rows32 @ x.T, sizes  # (P, N), rows contiguous

    def _check_levels(self, descs: Descriptors, ids: Sequence[str]) -> None:
        for k in ids:
            if len(descs[k]) != self.levels:
                raise SWDInputError(f"mesh {k!r}: {len(descs[k])} pyramid levels, expected {self.levels}")

    def pooled(self, descs: Descriptors) -> list[np.ndarray]:
        """Per level (P, sum n_i) sorted projections of all meshes of `descs` pooled: the values
        of `merged(project(descs), sorted(descs))`, by one product and one sort per level (no
        sort per mesh), for a set's distance alone."""
        ids = sorted(descs)
        if not ids:
            raise SWDInputError("SWD needs at least one mesh per set")
        self._check_levels(descs, ids)
        out = []
        for lev in range(self.levels):
            p, _ = self._products(descs, ids, lev)
            p.sort(axis=1)
            out.append(p)
        return out

    def project(self, descs: Descriptors) -> dict[str, list[np.ndarray]]:
        """mesh id -> per level (P, n_i) float32 projections of the standardised descriptors,
        each row sorted (one matrix product per level over all meshes; with `exact`, a mesh's
        bytes are those of projecting it alone)."""
        ids = sorted(descs)
        self._check_levels(descs, ids)
        out: dict[str, list[np.ndarray]] = {k: [] for k in ids}
        for lev in range(self.levels):
            p, sizes = self._products(descs, ids, lev)
            for k, lo, hi in zip(ids, np.cumsum([0] + sizes[:-1]), np.cumsum(sizes)):
                block = p[:, lo:hi].copy()
                block.sort(axis=1)
                out[k].append(block)
        return out

    def merged(self, projected: Mapping[str, list[np.ndarray]], ids: Sequence[str]) -> list[np.ndarray]:
        """Per level (P, sum n_i) sorted projections of the meshes `ids` pooled."""
        if not ids:
            raise SWDInputError("SWD needs at least one mesh per set")
        out = []
        for lev in range(self.levels):
            m = np.concatenate([projected[i][lev] for i in ids], axis=1)
            m.sort(axis=1)  # values only: the order among equal values does not matter
            out.append(m)
        return out

    def distance(self, real_sorted: list[np.ndarray], fake_sorted: list[np.ndarray]) -> SWDResult:
        """SWD from pooled sorted projections (`pooled`, or `merged` for a choice of meshes)."""
        per = tuple(float(wasserstein_1d(r, f).mean()) for r, f in zip(real_sorted, fake_sorted))
        return SWDResult(per, float(np.mean(per)), int(real_sorted[0].shape[1]), int(fake_sorted[0].shape[1]))


def swd(real: Descriptors, fake: Descriptors, *, projections: int = PROJECTIONS, seed: int = 0) -> SWDResult:
    """Multi-scale sliced Wasserstein distance between two sets of meshes' patch descriptors.

    Args:
        real, fake: mesh id -> per level (n_i, 147) descriptors (`patch_descriptors`); the two
            sets may hold different meshes and different counts.
        projections: random directions per level; seed: their seed (same seed, same bytes).

    Returns:
        `SWDResult` (unscaled). Standardisation uses the real set's descriptors.
    """
    proj = SlicedProjector(real, projections, seed)
    return proj.distance(proj.pooled(real), proj.pooled(fake))


def _order_keys(x: np.ndarray) -> np.ndarray:
    """float32 -> int64 of the same shape, in the values' order and equal exactly where the
    values are (-0 = +0): the IEEE bits, negated magnitude for negative values; |key| < 2^31."""
    if x.dtype != np.float32:
        raise TypeError(f"order keys need float32 values, got {x.dtype}")
    bits = np.ascontiguousarray(x).view(np.int32).astype(np.int64)
    return np.where(bits < 0, -(bits & 0x7FFFFFFF), bits)


def _counts_at(sorted_rows: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(P, n) float32 rows sorted ascending, (P, E) float32 edges sorted per row -> (P, E)
    float64: per row, how many values are <= each edge, exactly (one `searchsorted` over the
    rows' integer order keys laid end to end, row j offset by j * 2^32)."""
    p, n = sorted_rows.shape
    off = np.arange(p, dtype=np.int64)[:, None] << 32
    idx = np.searchsorted((_order_keys(sorted_rows) + off).ravel(), (_order_keys(edges) + off).ravel(), side="right")
    return (idx.reshape(p, -1) - np.arange(p)[:, None] * n).astype(np.float64)


def _binned_edges(real_sorted: np.ndarray, others: Sequence[np.ndarray], bins: int) -> np.ndarray:
    """(P, bins + 3) per projection: the pooled minimum, `bins` + 1 quantiles of the real
    projections (order statistics at evenly spaced ranks, their minimum to their maximum) and the
    pooled maximum."""
    n = real_sorted.shape[1]
    q = real_sorted[:, np.round(np.linspace(0, n - 1, bins + 1)).astype(np.int64)]
    lo = np.minimum.reduce([real_sorted[:, :1]] + [o[:, :1] for o in others])
    hi = np.maximum.reduce([real_sorted[:, -1:]] + [o[:, -1:] for o in others])
    return np.concatenate([lo, q, hi], axis=1)


def _edge_widths(edges: np.ndarray) -> np.ndarray:
    """(P, E) float32 edges -> (P, E) float64 trapezoid weights (w_e-1 + w_e) / 2 of each edge,
    w the gaps between consecutive edges (in float64: exact for float32 edges)."""
    w = np.diff(edges.astype(np.float64), axis=1)
    return 0.5 * (np.pad(w, ((0, 0), (1, 0))) + np.pad(w, ((0, 0), (0, 1))))


def _trapezoid_w1(f_real: np.ndarray, f_fake: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(..., P, E) CDFs at the edges, (P, E) edge weights (`_edge_widths`) -> (...,) mean over P
    of the trapezoid integral of |F_real - F_fake|."""
    # sum_b (d_b + d_b+1) / 2 * w_b = sum_e d_e * (w_e-1 + w_e) / 2: one weighted sum per row
    d = f_fake - f_real
    np.abs(d, out=d)
    return np.einsum("...pe,pe->...", d, weights) / weights.shape[0]


def binned_swd(
    real: Descriptors,
    fakes: Sequence[Descriptors],
    *,
    projections: int = PROJECTIONS,
    seed: int = 0,
    bins: int = BINS,
) -> list[float]:
    """SWD on binned CDFs (the permutation test's statistic, `sign_flip_swd`) of each of `fakes`
    against `real`: per level and projection, the trapezoid integral of |F_real - F_fake| over
    the edges (the minimum over real and all `fakes`, `bins` + 1 quantiles of the real
    projections, the maximum), mean over projections, then over levels. The integrand is exact
    at every edge; between edges it is interpolated, so the value approaches `swd` as `bins` grows.
    Projections by `exact_projections` (`SlicedProjector(exact=True)`), so the value is the same
    for any thread count and any other sets evaluated beside (the edges' extremes aside)."""
    proj = SlicedProjector(real, projections, seed, exact=True)
    r = proj.reference_sorted()
    merged = [proj.pooled(f) for f in fakes]
    out = np.zeros(len(fakes))
    for lev in range(proj.levels):
        e = _binned_edges(r[lev], [m[lev] for m in merged], bins)
        fr, weights = _counts_at(r[lev], e) / r[lev].shape[1], _edge_widths(e)
        for i, m in enumerate(merged):
            out[i] += _trapezoid_w1(fr, _counts_at(m[lev], e) / m[lev].shape[1], weights)
    return [float(v) for v in out / proj.levels]


_CHUNK = 64  # swap patterns per matrix product


def sign_flip_swd(
    real: Descriptors,
    fake_a: Descriptors,
    fake_b: Descriptors,
    *,
    n_perm: int = 1000,
    seed: int = 0,
    projections: int = TEST_PROJECTIONS,
    projection_seed: int = 0,
    bins: int = BINS,
    patterns: SharedPatterns | None = None,
) -> SignFlip:
    """Sign-flip permutation test of SWD(real, A) - SWD(real, B) over meshes, on binned CDFs.

    Each pattern gives a swapped mesh's A descriptors to B and B's to A. The statistic is
    `binned_swd`'s (mean over levels; by default on `TEST_PROJECTIONS` directions and `BINS`
    bins, so a thousand patterns cost about one exact SWD): with the real set's standardisation,
    directions and CDF edges fixed (edges from the real projections and the pooled extremes of
    real, A and B, all unchanged by swaps), a set's CDF is the patch-weighted mean of its
    meshes' CDFs, so the distances of every pattern come from one matrix product of the patterns
    with the meshes' CDF differences. Patterns as `eval.bootstrap.sign_flip_fid_kid` (all 2^M
    when 2^M <= n_perm, else `n_perm` from `default_rng(seed)`; or the columns of these meshes
    of shared `patterns`, `eval.bootstrap.SharedPatterns`).

    Every step is exact or a fixed sequence of roundings: projections by `exact_projections`,
    CDF counts as integers, each pattern's counts by a 0/1 product of integer counts. So the
    value and the null are the same bits for any thread count, any process count of the run
    that made the descriptors, and any listing order of the meshes or of a mesh's patches.

    Returns:
        `eval.bootstrap.SignFlip` of the binned SWD difference A - B (unscaled).

    Raises:
        SWDInputError: A and B do not hold the same meshes, or fewer than 2 meshes, or a mesh
            with different patch counts in A and B.
    """
    _paired_ids(fake_a, fake_b, n_perm)
    proj = SlicedProjector(real, projections, projection_seed, exact=True)
    return sign_flip_swd_projected(
        proj, proj.project(fake_a), proj.project(fake_b), n_perm=n_perm, seed=seed, bins=bins, patterns=patterns
    )


def _paired_ids(fake_a: Mapping, fake_b: Mapping, n_perm: int) -> list[str]:
    """The sorted meshes of a paired test of A against B (`sign_flip_swd`), checked."""
    if set(fake_a) != set(fake_b):
        diff = sorted(set(fake_a) ^ set(fake_b))
        raise SWDInputError(f"SWD sets are not paired: {len(diff)} mesh(es) in only one set (e.g. {diff[0]})")
    ids = sorted(fake_a)
    if len(ids) < 2:
        raise SWDInputError(f"a permutation test over meshes needs at least 2 meshes, got {len(ids)}")
    if n_perm < 1:
        raise SWDInputError(f"a permutation test needs n_perm >= 1, got {n_perm}")
    return ids


def sign_flip_swd_projected(
    proj: SlicedProjector,
    projected_a: Mapping[str, list[np.ndarray]],
    projected_b: Mapping[str, list[np.ndarray]],
    *,
    n_perm: int = 1000,
    seed: int = 0,
    bins: int = BINS,
    patterns: SharedPatterns | None = None,
) -> SignFlip:
    """`sign_flip_swd` from the sets' projections (`proj.project`, `proj` built with
    `exact=True`), so that a set tested against several others is projected once: with exact
    projections a mesh's bytes do not depend on the meshes projected beside it, so any subset
    of a projected set is what projecting that subset gives.

    Raises:
        SWDInputError: as `sign_flip_swd`; a projector without `exact`.
    """
    if not proj.exact:
        raise SWDInputError("the paired SWD test needs a SlicedProjector(exact=True)")
    ids = _paired_ids(projected_a, projected_b, n_perm)
    pa, pb = projected_a, projected_b
    for k in ids:
        if [x.shape[1] for x in pa[k]] != [x.shape[1] for x in pb[k]]:
            raise SWDInputError(f"mesh {k!r}: different patch counts in the two generated sets")
    drawn, exact = patterns_for(ids, n_perm, seed, patterns)
    flips = np.concatenate([np.zeros((1, len(ids)), np.float64), drawn.astype(np.float64)])
    real_sorted = proj.reference_sorted()
    delta = np.zeros(len(flips))
    for lev in range(proj.levels):
        r = real_sorted[lev]
        e = _binned_edges(r, [pa[k][lev] for k in ids] + [pb[k][lev] for k in ids], bins)
        weights = _edge_widths(e)
        f_real = _counts_at(r, e) / r.shape[1]
        ca = np.stack([_counts_at(pa[k][lev], e) for k in ids])  # (M, P, E) patch counts <= edge
        cb = np.stack([_counts_at(pb[k][lev], e) for k in ids])
        total = float(sum(pa[k][lev].shape[1] for k in ids))
        na, nb = ca.sum(axis=0), cb.sum(axis=0)
        # swapping mesh i moves cb_i - ca_i patches <= each edge into A; counts are integers, so
        # every pattern's counts (a 0/1 product) are exact in any summation order, then divided once
        d = (cb - ca).reshape(len(ids), -1)
        for s in range(0, len(flips), _CHUNK):
            x = (flips[s : s + _CHUNK] @ d).reshape(-1, *na.shape)
            fa, fb = np.add(na, x, out=x.copy()), np.subtract(nb, x, out=x)
            fa /= total
            fb /= total
            delta[s : s + _CHUNK] += _trapezoid_w1(f_real, fa, weights) - _trapezoid_w1(f_real, fb, weights)
    delta /= proj.levels
    return SignFlip(float(delta[0]), delta[1:], exact)
