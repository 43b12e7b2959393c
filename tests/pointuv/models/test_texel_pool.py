"""Pooled linear layers (`pointuv.models.texel_pool`) against the direct computation.

The direct form is what the shape encoders computed before: the full 1x1-convolution map, then
`amax` / `mean` over texels, all through autograd. Values and every parameter's gradient must
agree, including shape maps whose outside-chart texels are all 0 (exact ties in the max).
"""

import pytest
import torch
import torch.nn.functional as F

from pointuv.models import coarse as coarse_models
from pointuv.models import unet as unet_models
from pointuv.models.texel_pool import max_of_linear, mean_of_linear
from tests.tolerances import assert_float_close, layer_stats


def _shape_maps(b: int = 2, r: int = 16, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    maps = torch.randn(b, 7, r, r, generator=g)
    outside = torch.rand(b, 1, r, r, generator=g) < 0.4
    return maps.masked_fill(outside, 0.0)  # shape maps are 0 outside the charts


def _grads(module: torch.nn.Module, out: torch.Tensor, seed: int = 1) -> dict[str, torch.Tensor]:
    module.zero_grad(set_to_none=True)
    w = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed))
    (out * w).sum().backward()
    return {n: p.grad.clone() for n, p in module.named_parameters()}


@pytest.mark.numeric
def test_pools_match_direct_values_and_gradients():
    g = torch.Generator().manual_seed(3)
    h0 = torch.randn(3, 12, 50, generator=g)
    h0[:, :, 30:] = h0[:, :, 30:31]  # 20 identical texels: ties
    weight = torch.randn(9, 12, generator=g, requires_grad=True)
    bias = torch.randn(9, generator=g, requires_grad=True)
    for fast, direct in ((max_of_linear, lambda m: m.amax(dim=2)), (mean_of_linear, lambda m: m.mean(dim=2))):
        h = h0.clone().requires_grad_(True)
        got = fast(h, weight, bias)
        want_h = h0.clone().requires_grad_(True)
        want = direct(F.conv1d(want_h, weight[:, :, None], bias))
        # values: 12 products a texel, then a mean over 50 texels; weight and bias gradients sum
        # over all 3 x 50 texels, input gradients over the 9 outputs (a tie group over its 20)
        assert_float_close(got, want, terms=50, depth=2, what=f"{fast.__name__} values")
        up = torch.randn(got.shape, generator=g)
        gw, gb, gh = torch.autograd.grad((got * up).sum(), [weight, bias, h])
        ww, wb, wh = torch.autograd.grad((want * up).sum(), [weight, bias, want_h])
        assert_float_close(gw, ww, terms=150, depth=2, what=f"{fast.__name__} weight grad")
        assert_float_close(gb, wb, terms=150, depth=2, what=f"{fast.__name__} bias grad")
        # per-texel input gradients differ only in how a tie's share is split; their sum per
        # group of identical texels (what any earlier layer sees) is the same
        # on the scale of the summed |up_o * W_oi| (/ 50 for the mean), which cancel in the sum
        terms_scale = float((up.abs() @ weight.detach().abs()).max()) / (50 if fast is mean_of_linear else 1)
        assert_float_close(
            gh[:, :, :30], wh[:, :, :30], terms=9, depth=2, scale=terms_scale, what=f"{fast.__name__} input grad"
        )
        group_scale = terms_scale * (20 if fast is mean_of_linear else 1)  # a mean gives each of the 20 a share
        assert_float_close(
            gh[:, :, 30:].sum(2),
            wh[:, :, 30:].sum(2),
            terms=9 * 20,
            depth=2,
            scale=group_scale,
            what=f"{fast.__name__} tie-group grad",
        )


def _fine_direct(enc: unet_models.ShapeEncoder, shape_map: torch.Tensor) -> torch.Tensor:
    local = enc.local(shape_map)
    code = enc.glob(local).amax(dim=(2, 3), keepdim=True)
    return enc.head(torch.cat([local, code.expand(-1, -1, *local.shape[2:])], dim=1))


def _coarse_direct(enc: coarse_models.ShapeEncoder, shape_map: torch.Tensor) -> torch.Tensor:
    h = enc.texel_mlp(shape_map).flatten(2)
    return enc.proj(torch.cat([h.amax(dim=2), h.mean(dim=2)], dim=1))


@pytest.mark.numeric
def test_fine_shape_encoder_matches_direct_form():
    torch.manual_seed(0)
    enc = unet_models.ShapeEncoder(16)
    maps = _shape_maps()
    got, want = enc(maps), _fine_direct(enc, maps)
    assert got.shape == (2, 16, 16, 16)
    fan_in, layers = layer_stats(enc)  # values pool over 16 x 16 texels, gradients over both maps'
    assert_float_close(got, want, terms=max(fan_in, 16 * 16), depth=layers, what="values")
    g_got, g_want = _grads(enc, got), _grads(enc, _fine_direct(enc, maps))
    for name in g_want:
        assert_float_close(g_got[name], g_want[name], terms=max(fan_in, 2 * 16 * 16), depth=2 * layers, what=name)


@pytest.mark.numeric
def test_coarse_shape_encoder_matches_direct_form_both_activations():
    for activation in ("relu", "silu"):
        torch.manual_seed(0)
        enc = coarse_models.ShapeEncoder(64, activation=activation)
        maps = _shape_maps(seed=5)
        got, want = enc(maps), _coarse_direct(enc, maps)
        fan_in, layers = layer_stats(enc)
        assert_float_close(got, want, terms=max(fan_in, 16 * 16), depth=layers, what=f"{activation} values")
        g_got, g_want = _grads(enc, got), _grads(enc, _coarse_direct(enc, maps))
        for name in g_want:
            assert_float_close(
                g_got[name], g_want[name], terms=max(fan_in, 2 * 16 * 16), depth=2 * layers, what=f"{activation} {name}"
            )


def test_fine_unet_reuses_given_shape_features():
    from pointuv.config import FineConfig

    torch.manual_seed(0)
    cfg = FineConfig(
        channels=[8, 16],
        encoder_blocks=[1, 1],
        decoder_blocks=[2, 2],
        attention_levels=[],
        dropout_levels=[],
        norm_groups=4,
        shape_encoding_dim=8,
    )
    net = unet_models.build_fine_unet(cfg).eval()
    maps = _shape_maps(r=8)
    x = torch.randn(2, 3, 8, 8)
    coarse, smooth = torch.rand(2, 3, 8, 8), torch.rand(2, 3, 8, 8)
    t = torch.tensor([3, 700])
    with torch.no_grad():
        feats = net.encode_shape(maps)
        assert feats.shape == (2, 8, 8, 8)
        direct = net(x, t, maps, coarse, smooth)
        reused = net(x, t, maps, coarse, smooth, shape_features=feats)
    assert torch.equal(direct, reused)


@pytest.mark.numeric
def test_shape_codes_do_not_depend_on_the_batch():
    """A shape sampled alone or with others gets the same encoding, bit for bit."""
    torch.manual_seed(0)
    maps = _shape_maps(b=5, r=32, seed=7)
    for enc in (
        unet_models.ShapeEncoder(16),
        coarse_models.ShapeEncoder(64),
        coarse_models.ShapeEncoder(64, activation="silu"),
    ):
        with torch.no_grad():
            batched = enc(maps)
            for i in range(len(maps)):
                assert torch.equal(batched[i : i + 1], enc(maps[i : i + 1])), (type(enc).__module__, i)
