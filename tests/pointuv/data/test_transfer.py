"""GT texture transfer: exact direct transfer of known colour functions, back-projection agreement,
dilation."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pointuv.data.atlas import rasterize, texel_points, unwrap
from pointuv.data.maps import knn_interpolate_np
from pointuv.data.mesh import load_mesh
from pointuv.data.transfer import backproject_point_cloud, bilinear_sample, dilate, direct_transfer, gt_texture
from tests.mesh_fixtures import box_soup, textured_box, uv_gradient_png, vertex_color_box, write_mtl, write_obj

R = 32


def _prepare(source):
    atlas = unwrap(source.vertices, source.faces, R, 2)
    raster = rasterize(atlas.uv, atlas.faces, R)
    return atlas, raster, texel_points(atlas, raster)


def test_bilinear_sample_is_exact_on_linear_images_and_wraps():
    h, w = 8, 16
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    img = np.stack([jj * 1.0, ii * 1.0], -1)
    uv = np.array([[(3 + 0.5) / w, 1 - (2 + 0.5) / h], [(3.25 + 0.5) / w, 1 - (2.5 + 0.5) / h]])
    np.testing.assert_allclose(bilinear_sample(img, uv), [[3, 2], [3.25, 2.5]], atol=1e-6)
    # GL_REPEAT: u + 1 samples the same place; the seam blends the last and first column
    np.testing.assert_allclose(bilinear_sample(img, uv + 1.0), bilinear_sample(img, uv), atol=1e-5)
    np.testing.assert_allclose(bilinear_sample(img, np.array([[0.0, 1 - 0.5 / h]]))[0, 0], 0.5 * (w - 1), atol=1e-6)


def test_direct_transfer_of_vertex_colours_is_exact(tmp_path):
    # colour = xyz + 0.5 at the corners, so barycentric interpolation gives xyz + 0.5 everywhere
    source = load_mesh(vertex_color_box(tmp_path / "c.ply"))
    _, raster, pts = _prepare(source)
    np.testing.assert_allclose(direct_transfer(source, raster), pts + 0.5, atol=1e-6)


def test_direct_transfer_through_a_texture_is_exact(tmp_path):
    # texture (u, v, 0.5) is linear, UVs are planar in (x, y): colour = f(x, y) up to 8-bit rounding
    source = load_mesh(textured_box(tmp_path))
    _, raster, pts = _prepare(source)
    want = np.stack([0.1 + 0.8 * (pts[:, 0] + 0.5), 0.1 + 0.8 * (pts[:, 1] + 0.5), np.full(len(pts), 0.5)], 1)
    assert np.abs(direct_transfer(source, raster) - want).max() <= 0.5 / 255 + 1e-6


def test_material_colour_when_there_is_no_texture(tmp_path):
    v, f = box_soup()
    write_mtl(tmp_path / "k.mtl", {"teal": {"Kd": (0.1, 0.6, 0.5)}})
    source = load_mesh(write_obj(tmp_path / "k.obj", v, f, mtl="k.mtl", material="teal"))
    _, raster, _ = _prepare(source)
    np.testing.assert_allclose(
        direct_transfer(source, raster), np.tile([0.1, 0.6, 0.5], (len(raster.face), 1)), atol=1e-6
    )


def test_multiple_materials_each_keep_their_appearance(tmp_path):
    v, f = box_soup()
    uv_gradient_png(tmp_path / "g.png")
    write_mtl(tmp_path / "two.mtl", {"tex": {"map_Kd": "g.png"}, "red": {"Kd": (1.0, 0.0, 0.0)}})
    uv = np.stack([0.1 + 0.8 * (v[:, 0] + 0.5), 0.1 + 0.8 * (v[:, 1] + 0.5)], 1)
    lines = ["mtllib two.mtl"] + ["v %.9f %.9f %.9f" % tuple(p) for p in v] + ["vt %.9f %.9f" % tuple(t) for t in uv]
    for k, face in enumerate(f + 1):
        if k in (0, 6):
            lines.append("usemtl " + ("tex" if k == 0 else "red"))
        lines.append("f " + " ".join(f"{a}/{a}" for a in face))
    (tmp_path / "two.obj").write_text("\n".join(lines) + "\n")
    source = load_mesh(tmp_path / "two.obj")
    _, raster, pts = _prepare(source)
    colors = direct_transfer(source, raster)
    red = np.all(np.isclose(colors, [1, 0, 0], atol=1e-6), axis=1)
    textured = np.isclose(colors[:, 2], 0.5, atol=0.003)
    assert red.sum() > 0 and textured.sum() > 0 and (red | textured).all()
    want_u = 0.1 + 0.8 * (pts[textured, 0] + 0.5)
    assert np.abs(colors[textured, 0] - want_u).max() <= 0.5 / 255 + 1e-6


def test_backprojection_agrees_with_direct_on_visible_texels(tmp_path):
    source = load_mesh(textured_box(tmp_path))
    _, raster, pts = _prepare(source)
    direct = direct_transfer(source, raster)
    xyz, rgb = backproject_point_cloud(source, views=16, resolution=128)
    bp = knn_interpolate_np(rgb, xyz, pts, 3)
    visible = cKDTree(xyz).query(pts)[0] < 0.01  # ~ one pixel footprint at 128 px
    assert visible.mean() > 0.9  # a convex box is seen almost everywhere
    err = np.abs(bp - direct).max(axis=1)[visible]
    # expected: colour gradient (0.8 / unit) x neighbour spacing (~0.016) + 8-bit rounding + mip blur
    assert np.median(err) < 0.01 and np.percentile(err, 95) < 0.02, (np.median(err), np.percentile(err, 95))


def test_dilate_grows_exactly_n_rings_and_keeps_the_inside():
    mask = np.zeros((20, 20), bool)
    mask[8:12, 8:12] = True
    tex = np.zeros((20, 20, 3), np.float32)
    tex[mask] = [0.2, 0.4, 0.6]
    out = dilate(tex, mask, 3)
    np.testing.assert_array_equal(out[mask], tex[mask])
    filled = np.abs(out - [0.2, 0.4, 0.6]).max(-1) < 1e-6
    ii, jj = np.mgrid[:20, :20]
    cheb = np.maximum(np.maximum(8 - ii, ii - 11), np.maximum(8 - jj, jj - 11))
    np.testing.assert_array_equal(filled, cheb <= 3)
    assert (out[cheb > 3] == 0).all()


def test_dilated_ring_is_the_mean_of_its_filled_neighbours():
    mask = np.zeros((5, 5), bool)
    mask[2, 1] = mask[2, 3] = True
    tex = np.zeros((5, 5, 1), np.float32)
    tex[2, 1], tex[2, 3] = 1.0, 3.0
    out = dilate(tex, mask, 1)
    assert out[2, 2, 0] == pytest.approx(2.0) and out[1, 0, 0] == pytest.approx(1.0)


def test_gt_texture_rejects_unknown_methods(tmp_path):
    source = load_mesh(textured_box(tmp_path))
    _, raster, pts = _prepare(source)
    tex, colors = gt_texture(source, raster, pts, "direct", dilate_texels=2)
    assert tex.shape == (R, R, 3) and np.array_equal(tex[raster.mask], colors)
    with pytest.raises(ValueError, match=r"data\.gt_method must be one of"):
        gt_texture(source, raster, pts, "blender")
