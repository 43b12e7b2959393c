"""Diagnostics against the mesh's own GT (eval.gt_diagnostics): brute-force references (a per-texel
loop for the band energies, scipy's 1-D Wasserstein distance per projection for the colour row),
their properties (GT against itself 0; blur and noise both raise the detail row; a fade, a hue
shift, grey-scale raise the colour row), determinism and independence of mesh order."""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter
from scipy.stats import wasserstein_distance
from skimage.color import lab2rgb, rgb2lab

from eval.diagnostics import mesh_diagnostics, mesh_geometry
from eval.gt_diagnostics import (
    BANDS,
    RATIO_CLIP,
    GtReference,
    TexelStencils,
    band_energies,
    colour_directions,
    colour_distance,
    detail_error,
    lab_colours,
    sorted_projections,
)

R = 24


def two_chart_atlas():
    """Covered texels of two rectangular charts (ids 0 and 1) touching along a column, and a hole."""
    mask = np.zeros((R, R), bool)
    chart = np.full((R, R), -1, np.int64)
    mask[2:20, 2:11], chart[2:20, 2:11] = True, 0
    mask[4:22, 11:22], chart[4:22, 11:22] = True, 1
    mask[9:12, 5:8] = False  # a hole inside chart 0
    chart[9:12, 5:8] = -1
    texel = np.argwhere(mask)
    return texel, chart[mask], mask, chart


def patterned_gt(seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:R, 0:R] / R
    base = np.stack([0.5 + 0.3 * np.sin(9 * xx), 0.4 + 0.2 * np.cos(7 * yy), 0.3 + 0.1 * xx], -1)
    return np.clip(base + 0.05 * rng.standard_normal((R, R, 3)), 0, 1).astype(np.float32)


def brute_band_energy(texture, mask, chart, s):
    """Per-texel loop: sum over texels whose 4 neighbours at distance s are covered and in its chart."""
    total = 0.0
    for r in range(R):
        for c in range(R):
            if not mask[r, c]:
                continue
            nbs = [(r - s, c), (r + s, c), (r, c - s), (r, c + s)]
            if not all(0 <= a < R and 0 <= b < R and mask[a, b] and chart[a, b] == chart[r, c] for a, b in nbs):
                continue
            lap = texture[r, c].astype(np.float64) - 0.25 * sum(texture[a, b].astype(np.float64) for a, b in nbs)
            total += float((lap**2).sum())
    return total


def test_band_energies_match_a_per_texel_loop():
    texel, chart_of, mask, chart = two_chart_atlas()
    st = TexelStencils.of(texel, chart_of, R)
    tex = patterned_gt()
    got = band_energies(st, tex)
    want = [brute_band_energy(tex, mask, chart, s) for s in BANDS]
    # the same float64 terms summed in another order: relative error ~ n * eps(float64)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert all(w > 0 for w in want)


def test_colour_distance_matches_scipy_per_projection():
    texel, chart_of, _, _ = two_chart_atlas()
    st = TexelStencils.of(texel, chart_of, R)
    gt, other = patterned_gt(0), patterned_gt(1) * 0.8
    la, lb = lab_colours(st, other), lab_colours(st, gt)
    dirs = colour_directions()
    want = np.mean([wasserstein_distance(la @ d, lb @ d) for d in dirs])
    got = colour_distance(sorted_projections(la), sorted_projections(lb))
    np.testing.assert_allclose(got, want, rtol=1e-10)
    # the CIELAB colours are skimage's of exactly the covered texels
    rgb = other[texel[:, 0], texel[:, 1]].astype(np.float64)
    np.testing.assert_allclose(la, rgb2lab(rgb[:, None, :])[:, 0, :], rtol=0, atol=0)


def test_colour_row_reads_every_kth_texel_of_a_large_atlas():
    import eval.gt_diagnostics as g

    n = 50
    texel = np.argwhere(np.ones((n, n), bool))
    st = TexelStencils.of(texel, np.zeros(len(texel), np.int64), n)
    assert np.array_equal(st.colour, st.covered)  # 2,500 <= COLOUR_TEXELS: all of them
    old = g.COLOUR_TEXELS
    try:
        g.COLOUR_TEXELS = 1000
        st = TexelStencils.of(texel[::-1], np.zeros(len(texel), np.int64), n)  # listing order does not matter
        assert np.array_equal(st.colour, np.arange(0, n * n, 3))  # ceil(2500 / 1000) = 3
    finally:
        g.COLOUR_TEXELS = old


def test_directions_are_fixed_unit_vectors():
    d = colour_directions()
    assert d.shape == (64, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-12)
    assert np.array_equal(d, colour_directions())


def _measure(texture):
    texel, chart_of, _, _ = two_chart_atlas()
    ref = GtReference.of(TexelStencils.of(texel, chart_of, R), patterned_gt())
    return ref.measure(texture)


def hue_shift(rgb, degrees):
    lab = rgb2lab(rgb.astype(np.float64))
    a, b = lab[..., 1], lab[..., 2]
    t = np.radians(degrees)
    lab[..., 1], lab[..., 2] = a * np.cos(t) - b * np.sin(t), a * np.sin(t) + b * np.cos(t)
    return np.clip(lab2rgb(lab), 0, 1).astype(np.float32)


def test_gt_against_itself_is_zero():
    v = _measure(patterned_gt())
    assert v == {"gt_detail": 0.0, "gt_colour": 0.0}


def test_blur_and_noise_both_raise_the_detail_row():
    gt = patterned_gt()
    blur = np.stack([gaussian_filter(gt[..., c], 1.0) for c in range(3)], -1)
    noise = np.clip(gt + 0.05 * np.random.default_rng(3).standard_normal(gt.shape), 0, 1).astype(np.float32)
    vb, vn = _measure(blur)["gt_detail"], _measure(noise)["gt_detail"]
    assert vb > 0.3 and vn > 0.3
    # directions: blur lowers each band's energy, noise raises it
    texel, chart_of, _, _ = two_chart_atlas()
    st = TexelStencils.of(texel, chart_of, R)
    e_gt, e_b, e_n = band_energies(st, gt), band_energies(st, blur), band_energies(st, noise)
    assert all(b < g < n for b, g, n in zip(e_b, e_gt, e_n))


def test_flat_colour_is_the_clipped_maximum():
    gt = patterned_gt()
    flat = np.broadcast_to(gt.reshape(-1, 3).mean(0), gt.shape).astype(np.float32)
    np.testing.assert_allclose(_measure(flat)["gt_detail"], np.log(RATIO_CLIP), rtol=1e-12)


@pytest.mark.parametrize(
    "damage",
    [
        lambda t: 0.9 * t + 0.1 * t.reshape(-1, 3).mean(0),  # fade 10 %
        lambda t: 0.7 * t + 0.3 * t.reshape(-1, 3).mean(0),  # fade 30 %
        lambda t: hue_shift(t, 10.0),
        lambda t: np.repeat(t.mean(-1, keepdims=True), 3, -1),  # grey-scale
    ],
    ids=["fade10", "fade30", "hue10", "grey"],
)
def test_colour_changes_raise_the_colour_row(damage):
    v = _measure(np.asarray(damage(patterned_gt()), np.float32))["gt_colour"]
    assert v > 0.5  # CIELAB units; the GT's own is exactly 0


def test_undefined_on_a_flat_gt_and_an_empty_atlas():
    assert detail_error((0.0, 0.0), (0.0, 0.0)) is None
    assert detail_error((1.0, 5.0), (0.0, 2.0)) == pytest.approx(abs(np.log(2.5)))
    assert colour_distance(np.zeros((64, 0)), np.zeros((64, 0))) is None


def test_mesh_diagnostics_record_the_gt_rows_deterministically_and_order_free(toy_prepared):
    ds, _ = toy_prepared
    shapes = ds.shapes("test")
    rng = np.random.default_rng(5)
    tex = {s.shape_id: np.clip(s.texture + 0.1 * rng.standard_normal(s.texture.shape), 0, 1) for s in shapes}

    def run(order):
        out = {}
        for s in order:
            d = mesh_diagnostics(s, [tex[s.shape_id].transpose(2, 0, 1)], mesh_geometry(s))
            out[s.shape_id] = (d.values, d.gt)
        return out

    a, b = run(shapes), run(shapes[::-1])
    assert a == b and run(shapes) == a  # bit-identical, whatever the order
    for s in shapes:
        values, gt = a[s.shape_id]
        assert values["gt_detail"] > 0 and values["gt_colour"] > 0
        own = mesh_diagnostics(s, [s.texture_tensor()])
        assert own.values["gt_detail"] == 0.0 and own.values["gt_colour"] == 0.0
        # the GT's seam jump recorded beside the seam jump is the seam jump of the GT texture itself
        assert gt["seam_jump"] == own.values["seam_jump"]
