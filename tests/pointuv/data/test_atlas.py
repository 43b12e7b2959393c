"""Atlas and geometry maps: square packing, texel-centre convention, cube maps, coverage."""

import numpy as np
import pytest
import trimesh

from pointuv.data.atlas import AtlasError, rasterize, surface_maps, texel_points, unwrap
from pointuv.data.maps import region_labels
from tests.mesh_fixtures import disjoint_triangles

R = 64


@pytest.fixture(scope="module")
def cube():
    m = trimesh.creation.box()
    v, f = np.asarray(m.vertices), np.asarray(m.faces, np.int64)
    atlas = unwrap(v, f, R, 2)
    return v, f, atlas, rasterize(atlas.uv, atlas.faces, R)


def test_atlas_is_one_square_atlas_with_input_faces(cube):
    v, f, atlas, _ = cube
    assert atlas.resolution == R and atlas.chart_count == 6
    assert np.array_equal(atlas.vmapping[atlas.faces], f)  # face order and corners preserved
    np.testing.assert_allclose(atlas.vertices, v[atlas.vmapping])
    assert atlas.uv.min() >= 0.0 and atlas.uv.max() <= 1.0


def test_texel_centres_follow_the_contract(cube):
    _, _, atlas, raster = cube
    uv = np.einsum("mk,mkc->mc", raster.bary, atlas.uv[atlas.faces[raster.face]])
    i, j = raster.texel[:, 0], raster.texel[:, 1]
    np.testing.assert_allclose(uv[:, 0], (j + 0.5) / R, atol=1e-9)
    np.testing.assert_allclose(uv[:, 1], 1.0 - (i + 0.5) / R, atol=1e-9)


def test_cube_coord_and_normal_maps_are_exact(cube):
    v, f, atlas, raster = cube
    for normals in ("face", "smooth"):
        coord, normal, mask = surface_maps(v, f, atlas, raster, normals)
        c, n = coord[mask], normal[mask]
        # every texel lies on the cube surface, on the face its normal says
        axis = np.abs(n).argmax(1)
        np.testing.assert_array_equal(np.abs(n).max(1), 1.0)
        np.testing.assert_array_equal(np.abs(n).sum(1), 1.0)
        np.testing.assert_allclose(c[np.arange(len(c)), axis], 0.5 * n[np.arange(len(c)), axis], atol=1e-6)
        assert np.abs(c).max() <= 0.5 + 1e-6
        assert (coord[~mask] == 0).all() and (normal[~mask] == 0).all()
    # the map is the affine image of the atlas: a texel's 3D point maps back to its own centre
    pts = texel_points(atlas, raster)
    tri = atlas.vertices[atlas.faces[raster.face]]
    np.testing.assert_allclose(pts, np.einsum("mk,mkc->mc", raster.bary, tri), atol=1e-12)


def test_each_chart_is_one_region_separated_by_the_gutter(cube):
    _, _, atlas, raster = cube
    assert region_labels(raster.mask).max() == atlas.chart_count


def _boundary_length_texels(atlas):
    e = np.sort(np.concatenate([atlas.faces[:, [0, 1]], atlas.faces[:, [1, 2]], atlas.faces[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    b = uniq[counts == 1]
    return float(np.linalg.norm((atlas.uv[b[:, 0]] - atlas.uv[b[:, 1]]) * atlas.resolution, axis=1).sum())


@pytest.mark.parametrize("mesh", ["cube", "sphere", "torus"])
def test_mask_area_matches_chart_area(mesh):
    m = {
        "cube": trimesh.creation.box(),
        "sphere": trimesh.creation.icosphere(2),
        "torus": trimesh.creation.torus(0.35, 0.12, major_sections=24, minor_sections=12),
    }[mesh]
    atlas = unwrap(m.vertices, np.asarray(m.faces, np.int64), R, 2)
    mask = rasterize(atlas.uv, atlas.faces, R).mask
    area, perim = atlas.uv_area_texels(), _boundary_length_texels(atlas)
    # texel centres inside the charts: area, plus at most the half-texel band along chart boundaries
    # (centres exactly on an edge count as inside) and one texel per chart corner
    assert abs(mask.sum() - area) <= 0.5 * perim + 4 * atlas.chart_count
    assert mask.sum() > 0.5 * area


def test_rasterisation_does_not_depend_on_face_order(cube):
    v, f, atlas, raster = cube
    perm = np.random.default_rng(0).permutation(len(atlas.faces))
    r2 = rasterize(atlas.uv, atlas.faces[perm], R)
    assert np.array_equal(r2.mask, raster.mask)
    tri = atlas.vertices[atlas.faces[perm][r2.face]]
    np.testing.assert_allclose(np.einsum("mk,mkc->mc", r2.bary, tri), texel_points(atlas, raster), atol=1e-12)


def test_smooth_normals_on_a_sphere_are_radial():
    s = trimesh.creation.icosphere(3, radius=0.5)
    atlas = unwrap(s.vertices, np.asarray(s.faces, np.int64), R, 2)
    raster = rasterize(atlas.uv, atlas.faces, R)
    c, n, m = surface_maps(s.vertices, s.faces, atlas, raster, "smooth", crease_angle=60)
    radial = c[m] / np.linalg.norm(c[m], axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip((n[m] * radial).sum(1), -1, 1))).max() < 1.0
    np.testing.assert_allclose(np.linalg.norm(n[m], axis=1), 1.0, atol=1e-6)


def test_charts_that_cannot_fit_raise():
    v, f = disjoint_triangles(300)
    with pytest.raises(AtlasError, match=r"300 charts do not fit one 16x16 atlas with gutter 2"):
        unwrap(v, f, 16, 2)
