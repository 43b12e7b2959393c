"""Diagnostics (eval.seams, eval.toy_diagnostics, eval.diagnostics) against hand-made cases with
known values: a two-chart cube, recoloured toy textures, shifted charts, blur."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter

from eval.diagnostics import mean_defined, mesh_diagnostics
from eval.seams import atlas_seam_jump, find_seams, mesh_seam_jump, seam_texels, seams_of_atlas
from eval.toy_diagnostics import (
    FAMILIES,
    ToyLayout,
    detail_energy,
    detail_energy_ratio,
    main_surface_family,
    main_surface_mask,
    part_colour_spread,
    style_coverage,
)
from pointuv.data.mesh import Material, SourceMesh
from pointuv.data.toy_parts import load_toy_parts
from pointuv.data.toyset import PALETTE

R = 32


def _corner_net(corner, u0, v0, s):
    """The three unit-cube faces around `corner` (0 or 1 per axis), unfolded into an L in UV:
    corner positions (6, 3, 3) and UVs (6, 3, 2), two triangles per face."""
    c = np.asarray(corner, float)
    flip = lambda q: np.where(c > 0, 1.0 - np.asarray(q, float), np.asarray(q, float))  # noqa: E731
    quads = []
    # face z' = 0 at (u0 + x s, v0 + y s); face y' = 0 at (u0 + x s, v0 - z s); face x' = 0 at (u0 - z s, v0 + y s)
    for pos, uv in (
        (lambda a, b: (a, b, 0), lambda a, b: (u0 + a * s, v0 + b * s)),
        (lambda a, b: (a, 0, b), lambda a, b: (u0 + a * s, v0 - b * s)),
        (lambda a, b: (0, a, b), lambda a, b: (u0 - b * s, v0 + a * s)),
    ):
        corners = [(0, 0), (1, 0), (1, 1), (0, 1)]
        p = np.array([flip(pos(a, b)) for a, b in corners])
        t = np.array([uv(a, b) for a, b in corners])
        for tri in ((0, 1, 2), (0, 2, 3)):
            quads.append((p[list(tri)], t[list(tri)]))
    return np.array([q[0] for q in quads]), np.array([q[1] for q in quads])


def two_chart_cube():
    """A unit cube in two charts (the corners (0,0,0) and (1,1,1) each with its three faces):
    6 seam edges between the charts and one cut inside each; chart A in u < 0.5, B in u > 0.5."""
    pa, ta = _corner_net((0, 0, 0), 8 / R, 8 / R, 6 / R)
    pb, tb = _corner_net((1, 1, 1), 24 / R, 24 / R, 6 / R)
    pos, uv = np.concatenate([pa, pb]), np.concatenate([ta, tb])
    vertices, inv = np.unique(np.concatenate([pos.reshape(-1, 3), uv.reshape(-1, 2)], 1), axis=0, return_inverse=True)
    faces = inv.reshape(-1, 3)
    return vertices[:, :3], faces, vertices[:, 3:]


def test_two_chart_cube_seam_jump_is_exact():
    vertices, faces, uv = two_chart_cube()
    assert seams_of_atlas(vertices, faces, uv, R).edges == 8  # 6 between the charts + 1 cut in each
    seams = seam_texels(vertices, faces, uv, R)
    a, b = np.array([0.9, 0.2, 0.1]), np.array([0.1, 0.3, 0.8])
    tex = np.zeros((R, R, 3), np.float32)
    tex[:, : R // 2], tex[:, R // 2 :] = a, b  # chart B recoloured
    # every seam edge has the same UV length, so 6 of 8 edges' samples see |a - b|, 2 see 0
    assert atlas_seam_jump(seams, tex) == pytest.approx(0.75 * np.linalg.norm(a - b), rel=1e-6)
    tex[:, R // 2 :] = a  # one colour: seamless
    assert atlas_seam_jump(seams, tex) == pytest.approx(0.0, abs=1e-7)


def test_seam_samples_are_the_same_surface_point():
    vertices, faces, uv = two_chart_cube()
    s = seams_of_atlas(vertices, faces, uv, R)
    pa = np.einsum("sk,skc->sc", s.bary_a, vertices[faces[s.face_a]])
    pb = np.einsum("sk,skc->sc", s.bary_b, vertices[faces[s.face_b]])
    np.testing.assert_allclose(pa, pb, atol=1e-12)
    assert s.n == 8 * 6  # one sample per texel of a 6-texel edge


def test_mesh_without_seams_is_not_defined():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = vertices[:, :2] * 0.5 + 0.25
    seams = seams_of_atlas(vertices, faces, uv, R)
    assert seams.n == 0 and seams.edges == 0
    assert atlas_seam_jump(seam_texels(vertices, faces, uv, R), np.zeros((R, R, 3))) is None


def test_mesh_seams_at_material_boundaries():
    """A textured mesh of `evaluate --meshes`: no UVs, two material colours on the two corners'
    faces: every seam is between the materials, the jump is their distance."""
    pa, _ = _corner_net((0, 0, 0), 0.25, 0.25, 0.2)
    pb, _ = _corner_net((1, 1, 1), 0.75, 0.75, 0.2)
    pos = np.concatenate([pa, pb])
    vertices, inv = np.unique(pos.reshape(-1, 3), axis=0, return_inverse=True)
    faces = inv.reshape(-1, 3)
    f = len(faces)
    ca, cb = np.array([1.0, 0.0, 0.0], np.float32), np.array([0.0, 0.0, 1.0], np.float32)
    src = SourceMesh(
        Path("cube.obj"),
        vertices,
        faces,
        np.repeat([0, 1], f // 2),
        np.full((f, 3, 2), np.nan, np.float32),
        np.full((f, 3, 3), np.nan, np.float32),
        [Material("a", ca), Material("b", cb)],
        np.zeros(3),
        1.0,
        f,
    )
    assert mesh_seam_jump(src) == pytest.approx(float(np.linalg.norm(ca - cb)), rel=1e-6)
    one = SourceMesh(
        Path("cube.obj"),
        vertices,
        faces,
        np.zeros(f, np.int64),
        np.full((f, 3, 2), np.nan, np.float32),
        np.full((f, 3, 3), np.nan, np.float32),
        [Material("a", ca)],
        np.zeros(3),
        1.0,
        f,
    )
    assert mesh_seam_jump(one) is None


def test_find_seams_on_a_welded_mesh_without_split_vertices():
    """Per-corner UVs on a welded mesh (how `load_mesh` gives them) find the same seams."""
    vertices, faces, uv = two_chart_cube()
    welded, inv = np.unique(vertices, axis=0, return_inverse=True)
    assert find_seams(welded, inv.reshape(-1)[faces], uv[faces], R).edges == 8


# --------------------------------------------------------------------------- toy set


@pytest.fixture(scope="module")
def toy(toy_prepared):
    ds, _ = toy_prepared
    shapes = ds.shapes()
    layouts = {
        s.shape_id: ToyLayout.of(s.uv, s.faces, s.resolution, load_toy_parts(s.root, len(s.faces))) for s in shapes
    }
    return ds, shapes, layouts


def test_prepare_keeps_the_toy_parts(toy):
    ds, shapes, _ = toy
    manifest = json.loads((Path(ds.root).parent / "src" / "toyset.json").read_text())["shapes"]
    for s in shapes:
        parts = load_toy_parts(s.root, len(s.faces))
        entry = manifest[s.shape_id]
        assert parts.style == entry["style"] and parts.scheme == entry["scheme"]
        assert [p["name"] for p in parts.parts] == [p["name"] for p in entry["parts"]]
        faces_per_part = np.bincount(parts.face_part, minlength=len(parts.parts))
        assert faces_per_part.tolist() == [p["faces"] for p in entry["parts"]]


def _base_layer(layout, texture):
    """Every part's texels set to the part's mean colour (a texture with exactly consistent parts)."""
    out = np.array(texture, np.float64)
    c = layout.colours(texture)
    for p in np.unique(layout.part):
        sel = layout.part == p
        out[layout.texel[sel, 0], layout.texel[sel, 1]] = c[sel].mean(0)
    return out


def test_part_colour_zero_on_consistent_parts_and_exact_for_one_shifted_chart(toy):
    _, shapes, layouts = toy
    checked = 0
    for s in shapes:
        lay = layouts[s.shape_id]
        base = _base_layer(lay, s.texture)
        multi = [p for p in np.unique(lay.part) if len(np.unique(lay.chart[lay.part == p])) >= 2]
        if not multi:
            assert part_colour_spread(lay, base) is None
            continue
        assert part_colour_spread(lay, base) == pytest.approx(0.0, abs=1e-12)
        # shift one chart of the first multi-chart part by delta: that part's spread is
        # 2 n0 (N - n0) |delta| / N^2; the other parts stay 0
        p = multi[0]
        sel = lay.part == p
        c0 = lay.chart[sel][0]
        n0, n = int(np.sum(lay.chart[sel] == c0)), int(sel.sum())
        delta = np.array([0.1, -0.05, 0.02])
        shifted = base.copy()
        t = lay.texel[sel & (lay.chart == c0)]
        shifted[t[:, 0], t[:, 1]] += delta
        total = sum(int(np.sum(lay.part == q)) for q in multi)
        want = n * (2 * n0 * (n - n0) * np.linalg.norm(delta) / n**2) / total
        assert part_colour_spread(lay, shifted) == pytest.approx(want, rel=1e-9)
        checked += 1
    assert checked >= 3


def test_detail_energy_is_one_on_the_gt_and_small_after_blur(toy):
    _, shapes, layouts = toy
    for s in shapes:
        lay = layouts[s.shape_id]
        e = detail_energy(lay, s.texture)
        if e == 0:  # every part plain: not defined
            assert detail_energy_ratio(lay, s.texture, e) is None
            continue
        assert detail_energy_ratio(lay, s.texture, e) == 1.0
        r1 = detail_energy_ratio(lay, gaussian_filter(s.texture, (1, 1, 0)), e)
        r2 = detail_energy_ratio(lay, gaussian_filter(s.texture, (2, 2, 0)), e)
        # blur removes energy (2 texels is not always below 1: it mixes colours across chart
        # edges into the interior texels)
        assert r1 < 1.0 and r2 < 1.0
        assert detail_energy_ratio(lay, _base_layer(lay, s.texture), e) == pytest.approx(0.0, abs=1e-12)


def test_style_of_textures_recoloured_to_known_families(toy):
    _, shapes, layouts = toy
    for s in shapes:
        lay = layouts[s.shape_id]
        assert main_surface_family(lay, s.texture) == lay.parts.style  # the GT's own family
        for fam in FAMILIES:
            tex = np.array(s.texture, np.float64)
            t = lay.texel[main_surface_mask(lay)]
            surface = tex[t[:, 0], t[:, 1]]
            # the pattern kept, its median moved onto the family's palette colour
            tex[t[:, 0], t[:, 1]] = surface - np.median(surface, 0) + np.asarray(PALETTE[fam][0])
            assert main_surface_family(lay, tex) == fam


def test_style_coverage_against_hand_counts():
    cov = style_coverage(["white", "white", "red", "wood"], ["white", "wood", "wood", "blue", "grey"])
    assert cov.histogram["white"] == 0.5 and cov.training["wood"] == 0.4
    # |0.5-0.2| + |0.25-0.4| + |0.25-0| + |0-0.2| + |0-0.2| = 1.1 -> 0.55
    assert cov.tv == pytest.approx(0.55)
    assert cov.rare_recall == pytest.approx(0.25 / 0.2)
    assert style_coverage(["white"], ["white", "wood"]).rare_recall is None  # no rare training shape
    assert style_coverage([], ["white"]) is None


def test_mesh_diagnostics_of_gt_and_of_a_shape_without_toy_parts(toy, tmp_path):
    _, shapes, _ = toy
    s = shapes[0]
    d = mesh_diagnostics(s, [s.texture_tensor(), s.texture_tensor()])
    assert d.values["style_match"] == 1.0 and len(d.families) == 2
    assert d.values["detail_energy"] in (1.0, None)
    assert d.values["seam_jump"] is not None and 0 <= d.values["seam_jump"] < 0.2
    import dataclasses

    plain = dataclasses.replace(s, root=tmp_path)  # no toy.json: toy diagnostics not defined
    d = mesh_diagnostics(plain, [s.texture_tensor()])
    assert d.values["part_colour"] is None and d.values["style_match"] is None and d.families == []
    assert d.values["seam_jump"] is not None


def test_mean_defined_of_one_mesh_and_of_none():
    assert mean_defined({"a": 0.5}) == (0.5, 1)
    assert mean_defined({"a": None, "b": 0.25, "c": 0.75}) == (0.5, 2)
    assert mean_defined({"a": None}) == (None, 0)


def test_recoloured_chart_raises_the_seam_jump(toy):
    """On a real atlas: a texture painted per chart (each chart its own colour) jumps at every
    seam between charts; the GT barely does."""
    from eval.seams import face_charts

    _, shapes, _ = toy
    s = shapes[0]
    seams = seam_texels(s.vertices, s.faces, s.uv, s.resolution)
    gt = atlas_seam_jump(seams, s.texture)
    lay_chart = face_charts(s.faces, len(s.uv))
    rng = np.random.default_rng(0)
    colours = rng.random((lay_chart.max() + 1, 3))
    from pointuv.data.atlas import rasterize
    from pointuv.data.transfer import dilate

    raster = rasterize(s.uv, s.faces, s.resolution)
    tex = dilate(raster.scatter(colours[lay_chart[raster.face]].astype(np.float32)), raster.mask, 4)
    assert atlas_seam_jump(seams, tex) > 5 * gt + 0.1
    assert torch.is_tensor(s.texture_tensor())


# --------------------------------------------------------------------------- edges of the measures


def test_seam_samples_lie_at_texel_centres_along_the_edge():
    """n samples per seam edge at (j + 1/2) / n, symmetric about its midpoint, none on a vertex."""
    vertices, faces, uv = two_chart_cube()
    s = seams_of_atlas(vertices, faces, uv, R)
    per_edge = s.n // s.edges
    t = np.sort(np.max(s.bary_a, axis=1))  # the weight of the nearer end: max(t, 1 - t)
    j = np.arange(per_edge)
    want = np.maximum((j + 0.5) / per_edge, 1 - (j + 0.5) / per_edge)
    np.testing.assert_allclose(t, np.sort(np.tile(want, s.edges)), atol=1e-12)
    assert t.max() < 1.0


def test_the_window_search_is_never_sure_of_a_texel_the_tree_would_not_pick():
    """A hand-made raster: the covered texel nearest the point lies just outside the search window
    (3 rows down), a farther one inside it (the window's corner): the window must defer."""
    from types import SimpleNamespace

    from eval.seams import WINDOW, _nearest_by_tree, _nearest_in_window

    r, row0, col0 = 16, 7, 7
    texel = np.array([[row0 - WINDOW, col0 - WINDOW], [row0 + WINDOW + 1, col0]], np.int64)
    raster = SimpleNamespace(resolution=r, texel=texel, face=np.zeros(2, np.int64))
    chart = np.zeros(2, np.int64)
    p = np.array([[(col0 + 0.5) / r, 1.0 - (row0 + 0.45 + 0.5) / r]])  # 0.45 texel below its texel's centre
    want = np.zeros(1, np.int64)
    tree = _nearest_by_tree(p, want, raster, chart)
    assert tree.tolist() == [1]  # the one outside the window is nearer
    pick, unsure = _nearest_in_window(p, want, raster, chart)
    assert pick.tolist() in ([-1], [1]) and (pick[0] == 1 or unsure.tolist() == [0])


def test_a_mesh_seam_is_read_inside_each_face_not_in_the_gutter():
    """A two-chart cube textured one colour on its charts (dilated by a texel, as preparation does)
    with a black gutter: seamless, so the jump is 0; a bilinear read on the seam itself would mix
    in the black."""
    from scipy.ndimage import binary_dilation

    pa, ta = _corner_net((0, 0, 0), 8.3 / R, 8.6 / R, 6 / R)
    pb, tb = _corner_net((1, 1, 1), 24 / R, 23.7 / R, 6 / R)
    pos, uv = np.concatenate([pa, pb]), np.concatenate([ta, tb])
    vertices, inv = np.unique(pos.reshape(-1, 3), axis=0, return_inverse=True)
    faces = inv.reshape(-1, 3)
    centres = (np.arange(R) + 0.5) / R
    grid = np.stack(np.meshgrid(centres, 1.0 - centres), -1).reshape(-1, 2)
    covered = np.zeros(len(grid), bool)
    for a, b, c in uv:
        lam = np.linalg.solve(np.array([b - a, c - a]).T, (grid - a).T).T
        covered |= (lam >= -1e-9).all(1) & (lam.sum(1) <= 1 + 1e-9)
    img = np.zeros((R * R, 3), np.float32)
    img[binary_dilation(covered.reshape(R, R)).reshape(-1)] = [0.8, 0.6, 0.2]
    f = len(faces)
    src = SourceMesh(
        Path("cube.obj"),
        vertices,
        faces,
        np.zeros(f, np.int64),
        uv.astype(np.float32),
        np.full((f, 3, 3), np.nan, np.float32),
        [Material("t", np.zeros(3, np.float32), img.reshape(R, R, 3))],
        np.zeros(3),
        1.0,
        f,
    )
    assert mesh_seam_jump(src, R) == pytest.approx(0.0, abs=1e-6)


def _layout(part, chart, style_part=(True,), patterned=(True,)):
    from pointuv.data.toy_parts import ToyParts

    n = len(part)
    texel = np.stack([np.arange(n) // 8, np.arange(n) % 8], 1).astype(np.int64)
    parts = [
        {"name": f"p{i}", "group": "surface", "appearance": 0, "color": "white", "pattern": "checker"}
        for i in range(max(part) + 1)
    ]
    return ToyLayout(
        ToyParts("white", "one", parts, np.zeros(0, np.int64)),
        texel,
        np.asarray(part, np.int64),
        np.asarray(chart, np.int64),
        np.ones(n, bool),
        np.zeros((n, 4, 2), np.int64),
        np.array(style_part * (max(part) + 1))[: max(part) + 1],
        np.array(patterned * (max(part) + 1))[: max(part) + 1],
    )


def test_parts_of_one_chart_do_not_count_in_the_part_colour():
    rng = np.random.default_rng(0)
    tex = rng.random((8, 8, 3))
    assert part_colour_spread(_layout([0] * 16, [0] * 16), tex) is None  # no part has two charts
    # part 0: one chart (any colour, never counted); part 1: charts 1 and 2 of 8 texels each
    lay = _layout([0] * 16 + [1] * 16, [0] * 16 + [1] * 8 + [2] * 8)
    c = tex.reshape(-1, 3)[16:32]
    m1, m2 = c[:8].mean(0), c[8:].mean(0)
    want = np.linalg.norm(m1 - (m1 + m2) / 2)  # both charts are half the part: each at half the gap
    assert part_colour_spread(lay, tex) == pytest.approx(want, rel=1e-12)


def test_a_linear_ramp_has_no_detail(toy):
    _, shapes, layouts = toy
    for s in shapes[:2]:
        lay = layouts[s.shape_id]
        rows, cols = np.meshgrid(np.arange(s.resolution), np.arange(s.resolution), indexing="ij")
        ramp = np.stack([0.01 * rows + 0.02 * cols, 0.03 * cols, 0.5 - 0.01 * rows], -1)
        assert detail_energy(lay, s.texture) > 0  # the GT has detail there
        assert detail_energy(lay, ramp) == pytest.approx(0.0, abs=1e-20)


def test_the_main_surface_colour_is_the_median_not_the_mean(toy):
    """60 % of the main surface in one family, 40 % in a far one: the median is the first family,
    whereas the mean would lie in another."""
    from eval.toy_diagnostics import nearest_family

    _, shapes, layouts = toy
    rgb = {f: np.asarray(PALETTE[f][0], np.float64) for f in FAMILIES}
    a, b = next((a, b) for a in FAMILIES for b in FAMILIES if nearest_family(0.6 * rgb[a] + 0.4 * rgb[b]) not in (a,))
    s = shapes[0]
    lay = layouts[s.shape_id]
    t = lay.texel[main_surface_mask(lay)]
    tex = np.array(s.texture, np.float64)
    k = int(np.ceil(0.6 * len(t)))
    tex[t[:k, 0], t[:k, 1]] = rgb[a]
    tex[t[k:, 0], t[k:, 1]] = rgb[b]
    assert main_surface_family(lay, tex) == a
