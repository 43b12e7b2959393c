"""The fine stage's rendering loss: dilation, crops in the object's box, the patch bank, L1."""

import pytest
import torch

from pointuv.render.camera import Camera
from pointuv.render.deferred import dilate_outside_mask
from pointuv.seeds import render_bank_seed
from pointuv.stages.render_loss import (
    RenderBank,
    crop_origins,
    random_cameras,
    rendering_loss,
)
from tests.fine_fixtures import fake_gbuffer, plane_shape


class CountingRenderer:
    def __init__(self):
        self.views = 0

    def __call__(self, vertices, faces, uv, cameras, resolution):
        self.views += len(cameras)
        return fake_gbuffer(vertices, faces, uv, cameras, resolution)


def test_dilate_outside_mask_golden():
    tex = torch.zeros(1, 3, 5, 5)
    tex[0, :, 2, 2] = 1.0
    mask = torch.zeros(1, 1, 5, 5)
    mask[0, 0, 2, 1:4] = 1.0  # a 1 x 3 chart; its middle texel is bright
    out = dilate_outside_mask(tex, mask)
    expected = torch.zeros(1, 3, 5, 5)
    expected[0, :, 1:4, 1:4] = 1.0  # outside texels next to the bright one
    expected[0, :, 2, 1] = expected[0, :, 2, 3] = 0.0  # inside the chart: unchanged
    expected[0, :, 2, 2] = 1.0
    torch.testing.assert_close(out, expected)


def test_random_cameras_ranges():
    cams = random_cameras(500, torch.Generator().manual_seed(0))
    az = torch.tensor([c.azimuth for c in cams])
    el = torch.tensor([c.elevation for c in cams])
    assert 0 <= az.min() and az.max() < 360 and az.max() > 340 and az.min() < 20
    assert 0 <= el.min() and el.max() < 30 and el.max() > 28
    assert all(c.radius == Camera(0, 0).radius and c.fovy == Camera(0, 0).fovy for c in cams)


def _mask(h, rows, cols):
    m = torch.zeros(h, h, dtype=torch.bool)
    m[rows[0] : rows[1], cols[0] : cols[1]] = True
    return m


def test_crop_origins_golden():
    assert crop_origins(_mask(64, (10, 30), (5, 45)), 8) == ((10, 22), (5, 37))  # box >= crop: inside it
    assert crop_origins(_mask(64, (30, 34), (10, 12)), 8) == ((26, 30), (4, 10))  # box < crop: covers it
    assert crop_origins(_mask(64, (0, 4), (60, 64)), 8) == ((0, 0), (56, 56))  # clamped to the image
    assert crop_origins(torch.zeros(64, 64, dtype=torch.bool), 8) == ((0, 56), (0, 56))
    with pytest.raises(ValueError, match="exceeds the render resolution"):
        crop_origins(_mask(16, (0, 4), (0, 4)), 32)


def test_bank_patches_lie_in_the_object_box_and_are_seeded_per_shape():
    shape = plane_shape()
    renderer = CountingRenderer()
    bank = RenderBank(views=3, crops=2, resolution=40, crop=12, seed=7, gbuffer_fn=renderer)
    p = bank.patches(shape)
    assert p.uv.shape == (6, 12, 12, 2) and p.mask.shape == (6, 12, 12) and renderer.views == 3
    # fake_gbuffer's object box is pixels [8, 32) on both axes: every 12-pixel crop lies in it.
    assert bool(p.mask.all())
    assert bank.patches(shape) is p and renderer.views == 3  # cached
    other = RenderBank(views=3, crops=2, resolution=40, crop=12, seed=7, gbuffer_fn=CountingRenderer())
    other.patches(plane_shape(shape_id="zzz"))  # query order does not matter
    for k in ("uv", "mask", "depth", "normal", "face_id"):
        assert torch.equal(getattr(other.patches(shape), k), getattr(p, k))
    moved = RenderBank(views=3, crops=2, resolution=40, crop=12, seed=7, gbuffer_fn=CountingRenderer())
    assert not torch.equal(moved.patches(plane_shape(shape_id="zzz")).uv, p.uv)
    assert render_bank_seed("plane", 7) != render_bank_seed("plane", 8)


def test_bank_draw_distinct_patches_and_errors():
    bank = RenderBank(views=4, crops=2, resolution=40, crop=12, gbuffer_fn=CountingRenderer())
    shape = plane_shape()
    drawn = bank.draw(shape, 4, torch.Generator().manual_seed(0))
    assert drawn.uv.shape == (4, 12, 12, 2)
    full = bank.patches(shape).uv.reshape(8, -1)
    rows = [int(torch.nonzero((full == d.reshape(1, -1)).all(1))[0]) for d in drawn.uv]
    assert len(set(rows)) == 4
    same = bank.draw(shape, 4, torch.Generator().manual_seed(0))
    assert torch.equal(same.uv, drawn.uv)
    with pytest.raises(ValueError, match="cannot draw 9 distinct patches from a bank of 8"):
        bank.draw(shape, 9, torch.Generator())
    with pytest.raises(ValueError, match="crop 50 must be in"):
        RenderBank(views=1, crops=1, resolution=40, crop=50)
    with pytest.raises(ValueError, match="views >= 0 and crops >= 1"):
        RenderBank(views=1, crops=0, resolution=40, crop=8)


def test_fresh_view_mode_casts_every_draw():
    renderer = CountingRenderer()
    bank = RenderBank(views=0, crops=1, resolution=40, crop=12, gbuffer_fn=renderer)
    g = torch.Generator().manual_seed(0)
    a = bank.draw(plane_shape(), 4, g)
    b = bank.draw(plane_shape(), 4, g)
    assert renderer.views == 8 and a.uv.shape == (4, 12, 12, 2) and not torch.equal(a.uv, b.uv)
    with pytest.raises(ValueError, match="keeps no patches"):
        bank.patches(plane_shape())


def test_bank_disk_cache_and_lru(tmp_path):
    shape = plane_shape()
    first = RenderBank(views=2, crops=2, resolution=40, crop=12, cache_dir=tmp_path, gbuffer_fn=CountingRenderer())
    p = first.patches(shape)
    assert len(list(tmp_path.glob("*.npz"))) == 1
    renderer = CountingRenderer()
    second = RenderBank(views=2, crops=2, resolution=40, crop=12, cache_dir=tmp_path, gbuffer_fn=renderer)
    q = second.patches(shape)
    assert renderer.views == 0
    for k in ("uv", "mask", "depth", "normal", "face_id"):
        assert torch.equal(getattr(p, k), getattr(q, k))
    RenderBank(views=2, crops=2, resolution=40, crop=10, cache_dir=tmp_path, gbuffer_fn=renderer).patches(shape)
    assert len(list(tmp_path.glob("*.npz"))) == 2 and renderer.views == 2  # another key, cast anew
    lru_renderer = CountingRenderer()
    lru = RenderBank(views=1, crops=1, resolution=40, crop=12, max_shapes=1, gbuffer_fn=lru_renderer)
    for sid in ("a", "b", "a"):
        lru.patches(plane_shape(shape_id=sid))
    assert lru_renderer.views == 3


def test_rendering_loss_zero_at_gt_golden_and_gradient():
    shape = plane_shape()
    bank = RenderBank(views=2, crops=2, resolution=40, crop=12, gbuffer_fn=CountingRenderer())
    patches = [bank.patches(shape)]
    x0 = shape.texture_tensor()[None] * 2 - 1
    mask = shape.mask_tensor()[None]
    assert float(rendering_loss(x0, x0, mask, patches)[0]) == 0.0
    # Constant textures: every pixel that sees the mesh differs by |c1 - c2| in every channel.
    pred = torch.full_like(x0, 0.5).requires_grad_(True)
    gt = torch.full_like(x0, -0.5)
    loss = rendering_loss(pred, gt, mask, patches)
    seen = float(patches[0].mask.float().mean())
    assert float(loss[0].detach()) == pytest.approx(0.5 * seen, rel=1e-6)
    loss.sum().backward()
    assert pred.grad.abs().sum() > 0
    assert float(pred.grad[0, :, 0, 0].abs().sum()) == 0.0  # a texel no patch sees
    two = rendering_loss(torch.cat([x0, pred.detach()]), torch.cat([x0, gt]), torch.cat([mask, mask]), patches * 2)
    torch.testing.assert_close(two, torch.stack([torch.zeros(()), loss[0].detach()]))
    with pytest.raises(ValueError, match="1 patch sets for a batch of 2"):
        rendering_loss(torch.cat([x0, x0]), torch.cat([x0, x0]), torch.cat([mask, mask]), patches)


def test_bank_with_the_ray_cast_gbuffer():
    # The plane's atlas is (u, v) = (x + 0.5, y + 0.5): every pixel that sees it must look up
    # a uv inside the chart, and the GT renders identically through both textures.
    shape = plane_shape(32)
    bank = RenderBank(views=2, crops=2, resolution=48, crop=16, seed=3)
    p = bank.patches(shape)
    assert p.uv.shape == (4, 16, 16, 2) and bool(p.mask.any())
    uv = p.uv[p.mask]
    assert float(uv.min()) >= 0.125 - 1e-5 and float(uv.max()) <= 0.875 + 1e-5
    x0 = shape.texture_tensor()[None] * 2 - 1
    mask = shape.mask_tensor()[None]
    assert float(rendering_loss(x0, x0, mask, [p])[0]) == 0.0
    assert float(rendering_loss(-x0, x0, mask, [p])[0]) > 0.0
