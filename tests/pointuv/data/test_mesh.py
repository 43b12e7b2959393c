"""Source-mesh loading: normalisation, welding, appearance, and every refused input."""

import numpy as np
import pytest
import trimesh

from pointuv.data.mesh import MeshError, UnsupportedMeshError, corner_normals, face_normals, load_mesh, source_files
from tests.mesh_fixtures import box_soup, textured_box, vertex_color_box, write_mtl, write_obj


def test_normalised_into_unit_cube_centred(tmp_path):
    v, f = box_soup(extents=(4.0, 2.0, 1.0), center=(10.0, -3.0, 2.0))
    m = load_mesh(write_obj(tmp_path / "b.obj", v, f))
    lo, hi = m.vertices.min(0), m.vertices.max(0)
    np.testing.assert_allclose(hi - lo, [1.0, 0.5, 0.25], atol=1e-12)
    np.testing.assert_allclose((hi + lo) / 2, 0.0, atol=1e-12)
    np.testing.assert_allclose(m.center, [10.0, -3.0, 2.0], atol=1e-12)
    assert m.scale == pytest.approx(0.25)


def test_soup_is_welded_and_appearance_stays_per_corner(tmp_path):
    m = load_mesh(textured_box(tmp_path))
    assert m.vertices.shape == (8, 3) and m.num_faces == 12
    # corner UVs are still the planar function of each corner's own position
    pos = m.vertices[m.faces]
    np.testing.assert_allclose(m.corner_uv[..., 0], 0.1 + 0.8 * (pos[..., 0] + 0.5), atol=1e-6)
    assert m.materials[0].image is not None and m.materials[0].image.shape == (64, 64, 3)
    assert np.isnan(m.corner_color).all()


def test_vertex_colours_read_from_ply(tmp_path):
    m = load_mesh(vertex_color_box(tmp_path / "c.ply"))
    pos = m.vertices[m.faces]
    np.testing.assert_allclose(m.corner_color, pos + 0.5, atol=1e-6)


def test_scene_transforms_are_applied(tmp_path):
    a = trimesh.creation.box(extents=(1, 1, 1))
    scene = trimesh.Scene()
    scene.add_geometry(a, node_name="left", transform=trimesh.transformations.translation_matrix((-1.5, 0, 0)))
    scene.add_geometry(a, node_name="right", transform=trimesh.transformations.translation_matrix((1.5, 0, 0)))
    path = tmp_path / "two.glb"
    scene.export(path)
    m = load_mesh(path)
    assert m.num_faces == 24
    np.testing.assert_allclose(m.vertices.max(0) - m.vertices.min(0), [1.0, 0.25, 0.25], atol=1e-6)


def test_material_colour_and_missing_texture_fallback(tmp_path):
    v, f = box_soup()
    write_mtl(tmp_path / "m.mtl", {"red": {"Kd": (0.8, 0.1, 0.2), "map_Kd": "gone.png"}})
    path = write_obj(tmp_path / "m.obj", v, f, uv=np.zeros((len(v), 2)), mtl="m.mtl", material="red")
    m = load_mesh(path)
    assert m.materials[0].image is None
    np.testing.assert_allclose(m.materials[0].color, [0.8, 0.1, 0.2], atol=1e-6)
    assert any("gone.png" in w and "missing" in w for w in m.warnings)
    with pytest.raises(MeshError, match=r"m\.obj: texture image gone\.png of material 'red' is missing"):
        load_mesh(path, on_missing_texture="fail")
    assert tmp_path / "gone.png" in source_files(path)


def test_no_material_uses_default_colour(tmp_path):
    v, f = box_soup()
    m = load_mesh(write_obj(tmp_path / "plain.obj", v, f))
    np.testing.assert_allclose(m.materials[0].color, [0.8, 0.8, 0.8], atol=1e-6)


def test_degenerate_faces_dropped_with_warning(tmp_path):
    v, f = box_soup()
    v = np.concatenate([v, [[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]]])  # collinear -> zero area
    f = np.concatenate([f, [[36, 37, 38], [0, 0, 1]]])
    m = load_mesh(write_obj(tmp_path / "d.obj", v, f))
    assert m.num_faces == 12 and m.num_degenerate == 2
    assert any("dropped 2 degenerate faces" in w for w in m.warnings)


@pytest.mark.parametrize(
    "name, content, pattern",
    [
        ("empty.obj", b"", r"empty\.obj: empty file"),
        ("garbage.obj", bytes(range(256)) * 8, r"garbage\.obj: (no faces|unreadable)"),
        ("garbage.glb", b"\x00\xffnot a glb at all" * 50, r"garbage\.glb: unreadable mesh file"),
        ("garbage.ply", b"ply\nformat nonsense\n", r"garbage\.ply: (unreadable mesh file|no faces)"),
        ("points.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", r"points\.obj: no faces"),
        ("nan.obj", b"v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", r"nan\.obj: 1 of 3 vertices are NaN or infinite"),
        ("inf.obj", b"v 0 0 0\nv inf 0 0\nv 0 1 0\nf 1 2 3\n", r"inf\.obj: 1 of 3 vertices are NaN or infinite"),
        ("flat.obj", b"v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", r"flat\.obj: all 1 faces are degenerate"),
        ("point.obj", b"v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n", r"point\.obj: all 1 faces are degenerate"),
    ],
)
def test_bad_files_are_refused_with_a_message_naming_them(tmp_path, name, content, pattern):
    p = tmp_path / name
    p.write_bytes(content)
    with pytest.raises(MeshError, match=pattern):
        load_mesh(p)


def test_too_many_faces_and_unsupported_and_missing(tmp_path):
    v, f = box_soup()
    path = write_obj(tmp_path / "big.obj", v, f)
    with pytest.raises(MeshError, match=r"big\.obj: 12 faces exceeds data\.max_faces=10"):
        load_mesh(path, max_faces=10)
    (tmp_path / "x.stl").write_bytes(b"solid x")
    with pytest.raises(UnsupportedMeshError, match=r"x\.stl: unsupported extension '\.stl'"):
        load_mesh(tmp_path / "x.stl")
    with pytest.raises(MeshError, match=r"nope\.obj: file not found"):
        load_mesh(tmp_path / "nope.obj")


def test_corner_normals_keep_cube_edges_sharp_and_smooth_spheres():
    cube = trimesh.creation.box()
    cn = corner_normals(cube.vertices, cube.faces, 30.0)
    np.testing.assert_allclose(cn, np.repeat(face_normals(cube.vertices, cube.faces)[:, None], 3, 1), atol=1e-12)
    s = trimesh.creation.icosphere(subdivisions=3)
    cn = corner_normals(s.vertices, s.faces, 60.0)
    radial = s.vertices[s.faces] / np.linalg.norm(s.vertices[s.faces], axis=-1, keepdims=True)
    fn = face_normals(s.vertices, s.faces)
    err_smooth = np.degrees(np.arccos(np.clip((cn * radial).sum(-1), -1, 1))).max()
    err_flat = np.degrees(np.arccos(np.clip((fn[:, None] * radial).sum(-1), -1, 1))).max()
    assert err_smooth < 1.0 < err_flat
