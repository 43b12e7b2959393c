"""G-buffers: golden values on a quad, both backends agree, GL's own textured render agrees with
the deferred lookup off the silhouette, cache round trip, errors."""

import math

import numpy as np
import pytest
import torch
import trimesh
import xatlas
from scipy.ndimage import binary_erosion

from eval.resize import quantize
from pointuv.render import pyrender_backend
from pointuv.render.camera import Camera
from pointuv.render.deferred import render_texture
from pointuv.render.gbuffer import (
    compute_gbuffer,
    gbuffer_key,
    mesh_hash,
    pixel_hits,
    pixel_rays,
    ray_triangle,
)

QUAD_V = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])
QUAD_F = np.array([[0, 1, 2], [0, 2, 3]])
QUAD_UV = QUAD_V[:, :2] + 0.5


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.45)
    vmap, f, uv = xatlas.parametrize(m.vertices, m.faces)
    return m.vertices[vmap], f.astype(np.int64), uv


@pytest.mark.parametrize("backend", ["raycast", "pyrender"])
def test_quad_facing_the_camera_golden(backend):
    res = 64
    gb = compute_gbuffer(QUAD_V, QUAD_F, QUAD_UV, [Camera(0.0, 0.0)], res, backend)
    t = math.tan(math.radians(Camera(0.0, 0.0).fovy) / 2.0)
    centres = (np.arange(res) + 0.5) / res * 2.0 - 1.0
    x = centres[None, :] * t * 1.2  # world x of each column's ray at z = 0
    y = -centres[:, None] * t * 1.2  # world y of each row (row 0 = top)
    inside = (np.abs(x) < 0.5) & (np.abs(y) < 0.5)
    assert torch.equal(gb.mask[0], torch.from_numpy(inside))
    m = gb.mask[0].numpy()
    uv = gb.uv[0].numpy()
    np.testing.assert_allclose(uv[..., 0][m], np.broadcast_to(x + 0.5, m.shape)[m], atol=2e-7)
    np.testing.assert_allclose(uv[..., 1][m], np.broadcast_to(y + 0.5, m.shape)[m], atol=2e-7)
    np.testing.assert_allclose(gb.depth[0].numpy()[m], 1.2, atol=1e-6)
    n = gb.normal[0].numpy()[m]
    np.testing.assert_allclose(n, np.broadcast_to([0.0, 0.0, 1.0], n.shape), atol=1e-7)
    assert set(np.unique(gb.face_id[0].numpy()[m])) == {0, 1}
    assert (gb.face_id[0].numpy()[~m] == -1).all() and (gb.depth[0].numpy()[~m] == 0).all()


def test_backends_agree_except_on_triangle_edges(sphere):
    v, f, uv = sphere
    cams = [Camera(30.0, 20.0), Camera(250.0, 3.0)]
    a = compute_gbuffer(v, f, uv, cams, 96, "raycast")
    b = compute_gbuffer(v, f, uv, cams, 96, "pyrender")
    same = a.face_id == b.face_id
    assert same.float().mean() > 0.999  # edge pixels only (measured 0.9997 at 512)
    assert (a.mask == b.mask).float().mean() > 0.9999
    hit = same & a.mask
    assert torch.equal(a.uv[hit], b.uv[hit]) and torch.equal(a.depth[hit], b.depth[hit])
    # outward normals on a sphere seen from outside
    pts = a.normal[a.mask].double()
    assert (pts.norm(dim=1) - 1).abs().max() < 1e-6


def test_pixel_rays_are_camera_rays():
    cam = Camera(123.0, 17.0)
    _, d = cam.rays(16)
    np.testing.assert_allclose(pixel_rays(cam, 16), d, atol=1e-14)
    pix = np.array([0, 5, 255])
    np.testing.assert_allclose(pixel_rays(cam, 16, pix), d[pix], atol=1e-14)


def test_ray_triangle_golden_and_clipping():
    tri = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]] * 2)
    origin = np.array([0.25, 0.5, 2.0])
    dirs = np.array([[0.0, 0.0, -1.0], [0.5, 0.0, -2.0]])
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    bary, t = ray_triangle(origin, dirs, tri)
    np.testing.assert_allclose(bary[0], [0.25, 0.25, 0.5], atol=1e-15)
    assert t[0] == pytest.approx(2.0)
    # second ray lands at (0.75, 0.5): outside the triangle, clipped back onto it
    assert (bary[1] >= 0).all() and bary[1].sum() == pytest.approx(1.0)


def test_gl_textured_render_matches_deferred_lookup_off_the_silhouette(sphere):
    """pyrender draws the textured mesh itself (unlit, linear, no mipmaps, single sample); the
    G-buffer lookup must give the same 8-bit image on every pixel not on the silhouette.

    Tolerance: 1/255 per channel (GL's 8-bit texture filtering vs float bilinear), on the pixels
    whose 3x3 neighbourhood is all mesh (about 95% of the mesh pixels here); background exact.
    """
    v, f, uv = sphere
    r = 64
    tex8 = np.random.default_rng(0).integers(0, 256, (r, r, 3)).astype(np.uint8)
    cams = [Camera(30.0, 20.0), Camera(200.0, 5.0)]
    gl = pyrender_backend.render_textured(v, f, uv, tex8, cams, 128)
    gb = compute_gbuffer(v, f, uv, cams, 128, "raycast")
    tex = torch.from_numpy(tex8.transpose(2, 0, 1).astype(np.float32) / 255.0)[None]
    ours = quantize(render_texture(tex, gb))[0].permute(0, 2, 3, 1).numpy()
    mask = gb.mask.numpy()
    inner = np.stack([binary_erosion(m, np.ones((3, 3))) for m in mask])
    assert inner.sum() / mask.sum() > 0.9
    diff = np.abs(gl.astype(int) - ours.astype(int)).max(-1)
    assert diff[inner].max() <= 1
    assert diff[inner].mean() < 0.75
    assert (gl[~mask] == 255).all() and (ours[~mask] == 255).all()


def test_pixel_hits_barycentrics_reproduce_the_surface_point(sphere):
    v, f, _ = sphere
    cam = Camera(80.0, 10.0)
    (h,) = pixel_hits(v, f, [cam], 32)
    p = np.einsum("nk,nkc->nc", h.bary, v[f[h.face]])
    forward = -cam.cam_to_world()[:3, 2]
    np.testing.assert_allclose((p - cam.position) @ forward, h.depth, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 0.45, atol=0.02)  # on the (faceted) sphere


def test_cache_round_trip_and_recompute_of_a_broken_entry(sphere, tmp_path):
    v, f, uv = sphere
    cams = [Camera(10.0, 5.0), Camera(190.0, 25.0)]
    a = compute_gbuffer(v, f, uv, cams, 48, "raycast", cache_dir=tmp_path)
    files = list((tmp_path / "gbuffer").rglob("*.npz"))
    assert len(files) == 1
    b = compute_gbuffer(v, f, uv, cams, 48, "raycast", cache_dir=tmp_path)
    assert len(list((tmp_path / "gbuffer").rglob("*.npz"))) == 1
    for k in ("uv", "mask", "depth", "normal", "face_id"):
        assert torch.equal(getattr(a, k), getattr(b, k)), k
    files[0].write_bytes(b"not an npz")
    c = compute_gbuffer(v, f, uv, cams, 48, "raycast", cache_dir=tmp_path)
    assert torch.equal(a.uv, c.uv)
    h = mesh_hash(v, f, uv)
    v32 = v.astype(np.float32)
    assert mesh_hash(v32, f, uv) == mesh_hash(v32.astype(np.float64), f.astype(np.int32), uv) != h
    keys = {
        gbuffer_key(h, cams, 48, "raycast"),
        gbuffer_key(h, cams[:1], 48, "raycast"),
        gbuffer_key(h, cams, 64, "raycast"),
        gbuffer_key(h, cams, 48, "pyrender"),
    }
    assert len(keys) == 4


def test_bad_input_errors(sphere):
    v, f, uv = sphere
    cams = [Camera(0.0, 0.0)]
    with pytest.raises(ValueError, match="unknown G-buffer backend"):
        compute_gbuffer(v, f, uv, cams, 8, "nvdiffrast")
    with pytest.raises(ValueError, match=r"expected uv \(V, 2\)"):
        compute_gbuffer(v, f, uv[:-1], cams, 8)
    with pytest.raises(ValueError, match="face indices outside"):
        compute_gbuffer(v, f + len(v), uv, cams, 8)
    with pytest.raises(ValueError, match="at least one camera"):
        compute_gbuffer(v, f, uv, [], 8)
    with pytest.raises(ValueError, match=r"vertices \(V, 3\)"):
        compute_gbuffer(v[:, :2], f, uv, cams, 8)
