"""The fine-stage U-Net: paper-config layout and size, toy forward, conditioning inputs, errors."""

import dataclasses
import math

import pytest
import torch
from torch import nn

from pointuv.config import FineConfig, load_config
from pointuv.models.unet import (
    AttentionBlock,
    FineUNet,
    ResBlock,
    ShapeEncoder,
    UNet,
    build_fine_unet,
    count_parameters,
    group_norm,
    timestep_embedding,
)
from tests.tolerances import assert_float_close, layer_stats

TOY = load_config("configs/toy.yaml").fine


@pytest.fixture(scope="module")
def paper_model():
    torch.manual_seed(0)
    return build_fine_unet(FineConfig())


def _randomise(module: nn.Module, seed: int = 0) -> nn.Module:
    """Overwrite the zero-initialised output layers so outputs depend on the inputs."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.05)
    return module


def _inputs(b=2, r=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(b, c, r, r, generator=g) for c in (3, 7, 3, 3)]


def test_paper_config_parameter_count_and_input_channels(paper_model):
    # The supplement says "about 53 M"; this is the authors' layout (guided diffusion with
    # channel_mult 1,2,4,6,12 over 32, num_res_blocks 1,2,2,2,4, a middle block, the
    # PointNet-style shape encoder to 32 channels).
    assert count_parameters(paper_model) == 53_254_435
    assert count_parameters(paper_model.shape_encoder) == 54_176
    assert paper_model.unet.input_conv.in_channels == 41  # 3 + 32 + 3 + 3
    assert paper_model.unet.input_conv.out_channels == 32
    assert paper_model.unet.out[-1].out_channels == 3


def test_paper_config_layout(paper_model):
    unet = paper_model.unet
    enc = [s for s in unet.encoder if s.res is not None]
    dec = [s for s in unet.decoder]
    assert [s.res.in_layers[-1].out_channels for s in enc] == [32] + [64] * 2 + [128] * 2 + [192] * 2 + [384] * 4
    assert [s.res.in_layers[-1].out_channels for s in dec] == [384] * 5 + [192] * 3 + [128] * 3 + [64] * 3 + [32] * 2
    assert sum(s.resample is not None for s in unet.encoder) == 4 and sum(s.resample is not None for s in dec) == 4
    # Attention only at the lowest level (encoder, middle, decoder), dropout 0.2 only there.
    attn = [s for s in list(unet.encoder) + list(unet.middle) + dec if s.attn is not None]
    assert len(attn) == 4 + 1 + 5 and all(s.attn.qkv.in_channels == 384 for s in attn)
    drops = {
        m.p
        for s in enc + dec
        if s.res.in_layers[-1].out_channels != 384
        for m in s.modules()
        if isinstance(m, nn.Dropout)
    }
    assert drops == {0.0}
    low = [
        m.p
        for s in enc + list(unet.middle) + dec
        if s.res.in_layers[-1].out_channels == 384
        for m in s.modules()
        if isinstance(m, nn.Dropout)
    ]
    assert low == [0.2] * (4 + 2 + 5)
    # GroupNorm(16) everywhere, as the authors' nn.py (with 32 their weights compute another function).
    assert {m.num_groups for m in paper_model.modules() if isinstance(m, nn.GroupNorm)} == {16}


@pytest.mark.parametrize(
    "encoding, coarse, smooth, expected",
    [(32, True, True, 41), (32, False, False, 35), (0, True, True, 16), (0, False, True, 13), (16, True, False, 22)],
)
def test_input_channels(encoding, coarse, smooth, expected):
    # (0, True, True) is the paper text's "x_input in R^{16 x 512 x 512}" (raw 7-channel shape map).
    assert FineUNet.input_channels(encoding, coarse, smooth) == expected
    cfg = dataclasses.replace(TOY, shape_encoding_dim=encoding, use_coarse=coarse, use_smooth=smooth)
    assert build_fine_unet(cfg).unet.input_conv.in_channels == expected


def test_toy_forward_shapes_and_zero_init_output():
    torch.manual_seed(0)
    model = build_fine_unet(TOY)
    x, shape_map, coarse, smooth = _inputs(r=32)
    t = torch.tensor([0, 1023])
    y = model(x, t, shape_map, coarse, smooth)
    assert y.shape == (2, 3, 32, 32) and y.dtype == torch.float32
    assert torch.count_nonzero(y) == 0  # zero-initialised last conv (guided diffusion)
    _randomise(model)
    y = model(x, t, shape_map, coarse, smooth)
    assert y.abs().mean() > 1e-3 and torch.isfinite(y).all()


def test_toy_output_depends_on_every_input_and_time():
    torch.manual_seed(0)
    model = _randomise(build_fine_unet(TOY)).eval()
    x, shape_map, coarse, smooth = _inputs(r=32)
    t = torch.tensor([10, 10])
    base = model(x, t, shape_map, coarse, smooth)
    for variant in (
        (x + 0.5, t, shape_map, coarse, smooth),
        (x, t + 500, shape_map, coarse, smooth),
        (x, t, shape_map + 0.5, coarse, smooth),
        (x, t, shape_map, torch.zeros_like(coarse), smooth),
        (x, t, shape_map, coarse, torch.zeros_like(smooth)),
    ):
        assert (model(*variant) - base).abs().max() > 1e-4


@pytest.mark.numeric
def test_batch_elements_are_independent_in_eval():
    torch.manual_seed(0)
    model = _randomise(build_fine_unet(TOY)).eval()
    x, shape_map, coarse, smooth = _inputs(b=3, r=32)
    t = torch.tensor([5, 300, 900])
    full = model(x, t, shape_map, coarse, smooth)
    one = model(x[1:2], t[1:2], shape_map[1:2], coarse[1:2], smooth[1:2])
    fan_in, layers = layer_stats(model)  # GroupNorm reduces over up to 32 x 32 texels a channel
    assert_float_close(one, full[1:2], terms=max(fan_in, 32 * 32), depth=layers, what="batch element")


def test_dropout_active_only_in_train_mode():
    torch.manual_seed(0)
    model = _randomise(build_fine_unet(TOY))
    x, shape_map, coarse, smooth = _inputs(r=32)
    t = torch.tensor([3, 3])
    model.train()
    a, b = model(x, t, shape_map, coarse, smooth), model(x, t, shape_map, coarse, smooth)
    assert (a - b).abs().max() > 1e-6
    model.eval()
    torch.testing.assert_close(model(x, t, shape_map, coarse, smooth), model(x, t, shape_map, coarse, smooth))


def test_timestep_embedding_golden():
    e = timestep_embedding(torch.tensor([0, 1]), 8)
    assert e.shape == (2, 8)
    torch.testing.assert_close(e[0], torch.tensor([1.0] * 4 + [0.0] * 4))
    freqs = torch.exp(-math.log(10000.0) * torch.arange(4) / 4)
    torch.testing.assert_close(e[1], torch.cat([torch.cos(freqs), torch.sin(freqs)]))
    assert timestep_embedding(torch.tensor([7]), 5).shape == (1, 5)


def test_group_norm_is_clamped_to_a_divisor():
    assert group_norm(48, 32).num_groups == 24
    assert group_norm(320, 32).num_groups == 32
    assert group_norm(6, 32).num_groups == 6
    assert group_norm(41, 8).num_groups == 1


@pytest.mark.numeric
def test_attention_matches_brute_force_multi_head_attention():
    torch.manual_seed(0)
    block = _randomise(AttentionBlock(16, num_heads=4, groups=4), seed=1)
    x = torch.randn(2, 16, 3, 5)
    flat = x.reshape(2, 16, 15)
    q, k, v = block.qkv(block.norm(flat)).chunk(3, dim=1)
    heads = []
    for h in range(4):
        sl = slice(4 * h, 4 * h + 4)
        w = torch.softmax(torch.einsum("bct,bcs->bts", q[:, sl], k[:, sl]) / math.sqrt(4), dim=-1)
        heads.append(torch.einsum("bts,bcs->bct", w, v[:, sl]))
    expected = (flat + block.proj_out(torch.cat(heads, dim=1))).reshape(x.shape)
    # the same norm and 1x1 convolutions; the attention sums 4 channels a head over 15 positions
    assert_float_close(block(x), expected, terms=16, depth=4, what="attention")


def test_resblock_scale_shift_norm():
    torch.manual_seed(0)
    block = _randomise(ResBlock(8, 8, emb_dim=6, dropout=0.0, groups=4))
    x, emb = torch.randn(1, 8, 4, 4), torch.randn(1, 6)
    h = block.in_layers(x)
    scale, shift = block.emb_layers(emb)[..., None, None].chunk(2, dim=1)
    expected = x + block.out_layers(block.out_norm(h) * (1 + scale) + shift)
    torch.testing.assert_close(block(x, emb), expected)


def test_shape_encoder_is_per_texel_plus_global_code():
    torch.manual_seed(0)
    enc = ShapeEncoder(5)
    x = torch.randn(1, 7, 6, 6)
    perm = torch.randperm(36)
    xp = x.reshape(1, 7, 36)[..., perm].reshape(1, 7, 6, 6)
    # A permutation of texels permutes the output: 1x1 convs and a global max only.
    torch.testing.assert_close(enc(xp).reshape(1, 5, 36), enc(x).reshape(1, 5, 36)[..., perm])
    # Texels far away still influence a texel through the global code.
    x2 = x.clone()
    x2[0, :, 5, 5] += 10.0
    assert (enc(x2)[0, :, 0, 0] - enc(x)[0, :, 0, 0]).abs().max() > 0


def test_external_condition_hook():
    cfg = dataclasses.replace(TOY, cond_dim=12)
    torch.manual_seed(0)
    model = _randomise(build_fine_unet(cfg)).eval()
    x, shape_map, coarse, smooth = _inputs(r=32)
    t = torch.tensor([1, 2])
    c = torch.randn(2, 12)
    assert (
        model(x, t, shape_map, coarse, smooth, c) - model(x, t, shape_map, coarse, smooth, c * 0)
    ).abs().max() > 1e-4
    with pytest.raises(ValueError, match="cond_dim=12"):
        model(x, t, shape_map, coarse, smooth)
    plain = build_fine_unet(TOY)
    with pytest.raises(ValueError, match="cond_dim=0"):
        plain(x, t, shape_map, coarse, smooth, c)


def test_documented_errors():
    with pytest.raises(ValueError, match="must be encoder_blocks"):
        UNet(3, 3, [8, 16], [1, 1], [2, 3])
    with pytest.raises(ValueError, match="one entry per level"):
        UNet(3, 3, [8, 16], [1], [2, 2])
    with pytest.raises(ValueError, match="attention_levels"):
        UNet(3, 3, [8, 16], [1, 1], [2, 2], attention_levels=[2])
    with pytest.raises(ValueError, match="heads"):
        AttentionBlock(10, num_heads=3, groups=1)
    model = build_fine_unet(TOY)
    x, shape_map, coarse, smooth = _inputs(r=24)
    with pytest.raises(ValueError, match="divisible by 16"):
        model(x, torch.tensor([1, 1]), shape_map, coarse, smooth)
    x, shape_map, coarse, smooth = _inputs(r=32)
    with pytest.raises(ValueError, match="coarse_map as a condition"):
        model(x, torch.tensor([1, 1]), shape_map, None, smooth)
    uv = build_fine_unet(dataclasses.replace(TOY, use_coarse=False, use_smooth=False))
    with pytest.raises(ValueError, match="without smooth_map"):
        uv(x, torch.tensor([1, 1]), shape_map, None, smooth)
