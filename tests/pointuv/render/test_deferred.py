"""Deferred lookup: texel centres map exactly, background is white, gradients reach the texture."""

import torch

from pointuv.render.deferred import GBuffer, render_texture


def _gbuffer(uv, mask):
    v, h, w = mask.shape
    return GBuffer(
        uv=uv, mask=mask, depth=torch.zeros(v, h, w), normal=torch.zeros(v, h, w, 3), face_id=torch.where(mask, 0, -1)
    )


def test_texel_centres_are_exact_and_background_white():
    r = 8
    tex = torch.rand(2, 3, r, r)
    rows, cols = torch.meshgrid(torch.arange(r), torch.arange(r), indexing="ij")
    uv = torch.stack([(cols + 0.5) / r, 1 - (rows + 0.5) / r], -1)[None].float()
    mask = torch.ones(1, r, r, dtype=torch.bool)
    mask[0, 0, 0] = False
    out = render_texture(tex, _gbuffer(uv, mask))
    assert out.shape == (2, 1, 3, r, r)
    assert torch.allclose(out[:, 0, :, 1:, :], tex[:, :, 1:, :], atol=1e-6)
    assert torch.all(out[:, 0, :, 0, 0] == 1.0)


def test_bilinear_midpoint_and_gradient():
    tex = torch.zeros(1, 3, 1, 2, requires_grad=True)
    with torch.no_grad():
        tex[0, :, 0, 1] = 1.0
    uv = torch.tensor([[[[0.5, 0.5]]]])  # halfway between the two texel centres
    out = render_texture(tex, _gbuffer(uv, torch.ones(1, 1, 1, dtype=torch.bool)))
    assert torch.allclose(out, torch.full_like(out, 0.5))
    out.sum().backward()
    assert torch.allclose(tex.grad, torch.full_like(tex.grad, 0.5))
