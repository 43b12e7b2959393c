"""Render PNGs of a toy run for the SWD's tests (`harness.swd_sets`, the gate's SWD row): a
striped, noisy disc per view on white, written where a bench run keeps its renders."""

import numpy as np
from scipy.ndimage import gaussian_filter

from harness.swd_sets import render_paths
from pointuv.io import save_png

VIEWS, SIZE = 2, 64
IDS = [f"chair/m{i}" for i in range(4)]


def striped_views(seed: int, blur: float = 0.0) -> np.ndarray:
    """(V, H, W, 3) uint8: a striped, noisy disc on white."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:SIZE, :SIZE] / SIZE
    out = np.full((VIEWS, SIZE, SIZE, 3), 255, np.uint8)
    for v in range(VIEWS):
        disc = (xx - 0.5) ** 2 + (yy - 0.5) ** 2 < 0.09
        tex = 0.4 + 0.2 * (np.sin(2 * np.pi * rng.uniform(6, 10) * (xx + 0.3 * yy)) > 0)
        tex = np.clip(tex[..., None] + 0.05 * rng.standard_normal((SIZE, SIZE, 3)), 0, 1)
        if blur:
            tex = gaussian_filter(tex, (blur, blur, 0))
        out[v][disc] = np.round(tex[disc] * 255).astype(np.uint8)
    return out


def write_renders(run, set_name, seed0, blur=0.0, real=False):
    for i, sid in enumerate(IDS):
        for p, img in zip(render_paths(run, set_name, sid, VIEWS, None if real else 0), striped_views(seed0 + i, blur)):
            p.parent.mkdir(parents=True, exist_ok=True)
            save_png(p, img)


def toy_run(folder):
    """`folder` as a run whose renders/ hold a real set, a "pointuv" set and a "blurry" one (the
    pointuv set's views blurred)."""
    write_renders(folder, "real", 0, real=True)
    write_renders(folder, "pointuv", 10)
    write_renders(folder, "blurry", 10, blur=1.5)
    return folder
