"""The rasterised exact G-buffer: the same triangle and surface point as casting every pixel's
ray, on analytic, real-file and toy meshes and on surfaces built to fool a rasteriser; one
warning and the ray cast without GL; the per-pixel intersection against Moller-Trumbore."""

import warnings

import numpy as np
import pytest
import torch
import trimesh
import xatlas

from pointuv.data.toyset import generate_toy
from pointuv.render import gbuffer, gl_visibility
from pointuv.render.camera import Camera
from pointuv.render.gbuffer import ViewGeometry, compute_gbuffer, pixel_hits, pixel_rays, ray_triangle
from tests.mesh_fixtures import box_soup, disjoint_triangles

CAMS = [Camera(30.0, 20.0), Camera(250.0, 3.0), Camera(123.0, 29.0)]


def _normalised(v):
    lo, hi = v.min(0), v.max(0)
    return ((v - (lo + hi) / 2) / (hi - lo).max()).astype(np.float32)


def _fooling_surfaces():
    """Surfaces where a rasteriser's choice is fragile: two coplanar overlapping squares
    (z-fighting), two squares crossing each other, a sliver far thinner than a pixel in front of
    a square, a triangle of zero area, and a fan of needles meeting at one vertex."""
    quad = np.array([[-0.3, -0.3, 0.0], [0.3, -0.3, 0.0], [0.3, 0.3, 0.0], [-0.3, 0.3, 0.0]])
    qf = np.array([[0, 1, 2], [0, 2, 3]])
    parts = [
        quad,
        quad + [0.1, 0.05, 0.0],  # coplanar overlap
        quad @ trimesh.transformations.rotation_matrix(0.3, [0, 1, 0])[:3, :3].T + [0, 0, 0.02],
    ]  # crossing
    sliver = np.array([[-0.4, -0.1, 0.1], [0.4, -0.1 + 1e-4, 0.1], [0.4, -0.1 + 2e-4, 0.1]])
    fan_angles = np.linspace(0, 2 * np.pi, 61)[:-1]
    fan = np.concatenate(
        [[[0.0, 0.2, 0.15]], np.stack([0.3 * np.cos(fan_angles), 0.2 + 0.3 * np.sin(fan_angles), np.full(60, 0.15)], 1)]
    )
    fan_f = np.stack([np.zeros(60, int), 1 + np.arange(60), 1 + (np.arange(60) + 1) % 60], 1)
    v, f = [], []
    for p in parts:
        f.append(qf + sum(len(x) for x in v))
        v.append(p)
    f.append(np.array([[0, 1, 2]]) + sum(len(x) for x in v))
    v.append(sliver)
    flat = np.array([[-0.2, 0.0, 0.2], [0.0, 0.1, 0.2], [0.2, 0.2, 0.2]])  # zero area: only ever a rival
    f.append(np.array([[0, 1, 2]]) + sum(len(x) for x in v))
    v.append(flat)
    f.append(fan_f + sum(len(x) for x in v))
    v.append(fan)
    return np.concatenate(v), np.concatenate(f)


def _meshes():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.45)
    chair, table = generate_toy("chair", 0, 0).mesh, generate_toy("table", 3, 0).mesh
    yield "icosphere", sphere.vertices, sphere.faces
    yield "box_soup", *box_soup()
    yield "disjoint_triangles", *disjoint_triangles(60)
    yield "toy_chair", _normalised(chair.vertices), chair.faces
    yield "toy_table", _normalised(table.vertices), table.faces
    yield "fooling", *_fooling_surfaces()


@pytest.mark.parametrize("name,vertices,faces", list(_meshes()), ids=[m[0] for m in _meshes()])
def test_rasterised_equals_ray_cast_of_every_pixel(name, vertices, faces):
    uv = np.asarray(vertices)[:, :2] + 0.5
    fast = compute_gbuffer(vertices, faces, uv, CAMS, 96)
    ref = compute_gbuffer(vertices, faces, uv, CAMS, 96, rasterize=False)
    # the same triangle everywhere, then the same intersection code: bit-identical
    for k in ("face_id", "mask", "uv", "depth", "normal"):
        assert torch.equal(getattr(fast, k), getattr(ref, k)), k
    casts = [h.cast for h in pixel_hits(vertices, faces, CAMS, 96)]
    assert sum(casts) > 0 and max(casts) < 96 * 96 / 4  # the rasteriser decided most pixels


def test_rasteriser_decides_nearly_every_pixel_and_is_deterministic():
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.45)
    vmap, f, uv = xatlas.parametrize(m.vertices, m.faces)
    v = m.vertices[vmap]
    a = pixel_hits(v, f, CAMS, 128)
    b = pixel_hits(v, f, CAMS, 128)
    for x, y in zip(a, b):
        assert x.cast == y.cast and np.array_equal(x.face, y.face) and np.array_equal(x.bary, y.bary)
        # pixels cast: those within 4 snaps of a triangle edge, a few percent at 5k faces in view
        assert 0 < x.cast < 0.05 * len(x.pix)


def test_rasteriser_survives_a_pyrender_renderer_deleted_in_the_same_process():
    """pyrender's OffscreenRenderer.delete terminates the process's shared EGL display, under our
    context too: the next G-buffer builds a new context instead of ray casting every pixel."""
    pyrender = pytest.importorskip("pyrender")
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.45)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    before = [h.cast for h in pixel_hits(v, f, CAMS, 96)]
    renderer = pyrender.OffscreenRenderer(32, 32)
    renderer.delete()
    after = [h.cast for h in pixel_hits(v, f, CAMS, 96)]
    assert after == before and max(after) < 96 * 96 / 4


def test_camera_inside_the_mesh_bounds_casts_every_pixel_of_that_view():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.45)
    cams = [Camera(0.0, 10.0), Camera(40.0, 0.0, radius=0.2)]  # the second sits inside the sphere
    hits = pixel_hits(m.vertices, m.faces, cams, 48)
    ref = pixel_hits(m.vertices, m.faces, cams, 48, rasterize=False)
    assert hits[0].cast < 48 * 48 and hits[1].cast == 48 * 48
    for x, y in zip(hits, ref):
        assert np.array_equal(x.face, y.face) and np.array_equal(x.bary, y.bary)


def test_no_gl_context_falls_back_to_the_ray_cast_with_one_warning(monkeypatch):
    def no_egl(self):
        raise gl_visibility.GLUnavailable("no offscreen GL context (EGL missing)")

    monkeypatch.setattr(gl_visibility._Context, "__init__", no_egl)
    monkeypatch.setattr(gl_visibility, "_context", None)
    monkeypatch.setattr(gbuffer, "_gl_warned", False)
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.45)
    uv = m.vertices[:, :2] + 0.5
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        a = compute_gbuffer(m.vertices, m.faces, uv, CAMS[:2], 32)
        b = compute_gbuffer(m.vertices, m.faces, uv, CAMS[:2], 32)
    messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(messages) == 1 and "EGL missing" in messages[0] and "ray-casting every pixel" in messages[0]
    ref = compute_gbuffer(m.vertices, m.faces, uv, CAMS[:2], 32, rasterize=False)
    assert torch.equal(a.uv, ref.uv) and torch.equal(b.face_id, ref.face_id)
    assert all(h.cast == 32 * 32 for h in pixel_hits(m.vertices, m.faces, CAMS[:2], 32))


def test_view_geometry_resolve_matches_moller_trumbore():
    """Both float64; the per-pixel products differ in rounding only. Tolerance 1e-9: far below
    the float32 the G-buffer stores (ulp 6e-8 at 1) and above the 1e-11 seen on small triangles
    far from the camera, where either formula cancels ~1e4-fold."""
    m = trimesh.creation.icosphere(subdivisions=3, radius=0.45)
    v, f = m.vertices, m.faces
    cam = Camera(77.0, 12.0)
    ids = gbuffer.face_ids(v, f, [cam], 64, rasterize=False)[0]
    pix = np.flatnonzero(ids >= 0)
    bary, depth, inside = ViewGeometry(v, f, cam, 64).resolve(pix, ids[pix], edges=True)
    d = pixel_rays(cam, 64, pix)
    ref_bary, t = ray_triangle(cam.position, d, v[f[ids[pix]]])
    np.testing.assert_allclose(bary, ref_bary, atol=1e-9)
    np.testing.assert_allclose(depth, t * (d @ -cam.cam_to_world()[:3, 2]), rtol=1e-12)
    # signed edge distance in pixels: positive inside, and at most half the triangle's image size
    assert (inside > -1e-9).all() and inside.max() < 64


def test_edge_distance_golden():
    """A triangle facing the camera: the distance of a pixel centre from the image of an edge,
    in pixels, is the world distance divided by the world size of a pixel at that depth."""
    cam = Camera(0.0, 0.0)  # at z = 1.2 looking down -z
    r = 64
    tri = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, 0.5, 0.0]])
    pixel_world = 2.0 * 1.2 * np.tan(np.radians(cam.fovy) / 2.0) / r
    row, col = 20, 37
    t = np.tan(np.radians(cam.fovy) / 2.0)
    x = ((col + 0.5) / r * 2.0 - 1.0) * t * 1.2  # world (x, y) where the ray meets z = 0
    y = (1.0 - (row + 0.5) / r * 2.0) * t * 1.2
    _, depth, inside = ViewGeometry(tri, np.array([[0, 1, 2]]), cam, r).resolve(
        np.array([row * r + col]), np.array([0]), edges=True
    )
    expected = min(y + 0.5, x + 0.5, (0.0 - x - y) / np.sqrt(2.0)) / pixel_world
    assert abs(expected) > 1.0  # a pixel well off every edge
    assert depth[0] == pytest.approx(1.2, abs=1e-12)
    assert inside[0] == pytest.approx(expected, rel=1e-9)
