"""PVCNN2 (PVD's layer table) and the Point-UV coarse network: structure, sizes, forward/backward."""

import math

import pytest
import torch

from pointuv.config import CoarseConfig
from pointuv.models.coarse import CoarseNet, ShapeEncoder
from pointuv.models.pvcnn import PVCNN2, Attention, PVConv, count_parameters, scaled_width, timestep_embedding
from tests.tolerances import assert_float_close, layer_stats


def test_pvd_parameter_count_and_layout():
    with torch.device("meta"):
        net = PVCNN2()  # PVD's generation network: xyz only, 3 outputs
    assert count_parameters(net) == 27_649_987  # PVD reports ~27.65 M
    pvconvs = [m for m in net.modules() if isinstance(m, PVConv)]
    assert len(pvconvs) == 14
    assert [len(c) for c in net.sa_convs] == [2, 1, 1, 0]
    assert [len(c) for c in net.fp_convs] == [3, 3, 2, 2]
    with_att = [i for i, m in enumerate(pvconvs) if isinstance(m.voxel_layers[6], Attention)]
    assert with_att == [2]  # the PVConv of SA group 1 only
    assert net.global_attention is not None
    assert [c.resolution for c in pvconvs] == [32, 32, 16, 8, 8, 8, 8, 8, 8, 8, 16, 16, 32, 32]
    assert [lvl.num_centers for lvl in net.sa_levels] == [1024, 256, 64, 16]
    for m in net.modules():
        if isinstance(m, torch.nn.GroupNorm):
            assert m.num_groups == 8 and m.num_channels % 8 == 0


def test_coarse_net_parameter_count_at_paper_config():
    net = CoarseNet(CoarseConfig(), num_styles=40)  # on the CPU: meta-device nn.Embedding init is slow
    assert count_parameters(net) == 27_799_302  # the authors' label_shape_cond_pvcnn_generation.Net
    assert count_parameters(net.shape_encoder) == 74_688
    assert count_parameters(net.style_embed) == 40 * 64  # the embedding alone
    assert net.backbone.in_channels == 3 + 3 + 3 + 64
    assert net.backbone.level0_skip_channels == 3 + 3 + 64
    assert net.out_channels == 6
    acts = [type(m).__name__ for m in net.shape_encoder.texel_mlp]
    assert acts == ["Conv2d", "ReLU", "Conv2d", "ReLU", "Conv2d"]  # ReLU, ReLU, no activation
    assert {m.p for m in net.modules() if isinstance(m, torch.nn.Dropout)} == {0.2}


def test_coarse_net_named_options_of_the_earlier_wiring():
    cfg = CoarseConfig(style_projection=True, shape_encoder_activation="silu", level0_skip="z_t")
    net = CoarseNet(cfg, num_styles=40)
    assert count_parameters(net) == 27_799_302 + 64 * 64 + 64
    assert [type(m).__name__ for m in net.shape_encoder.texel_mlp][1::2] == ["SiLU"] * 3
    clip = CoarseNet(CoarseConfig(style_guidance=False, cond_dim=768), num_styles=40)
    assert count_parameters(clip) == 28_010_054  # the authors' text_shape_cond_pvcnn_generation.Condition_Net
    assert [tuple(m.weight.shape) for m in clip.cond_mlp if isinstance(m, torch.nn.Linear)] == [(256, 768), (64, 256)]
    with pytest.raises(ValueError, match="coarse.level0_skip='noisy': expected one of xyz, z_t"):
        CoarseNet(CoarseConfig(level0_skip="noisy"), num_styles=4)
    with pytest.raises(ValueError, match="coarse.shape_encoder_activation='gelu'"):
        ShapeEncoder(64, activation="gelu")


def _level0_skip_seen(net: CoarseNet, z_t, t, inputs) -> torch.Tensor:
    """The input of the last FP group's MLP, captured by a hook."""
    seen = []
    hook = net.backbone.fp_mlps[-1].register_forward_hook(lambda m, args, out: seen.append(args[0]))
    net(z_t, t, inputs)
    hook.remove()
    return seen[0]


@pytest.mark.parametrize("skip", ["xyz", "z_t"])
def test_level0_skip_carries_the_configured_features(skip):
    torch.manual_seed(0)
    cfg = CoarseConfig(
        width_multiplier=0.25, voxel_resolution_multiplier=0.25, center_multiplier=0.05, level0_skip=skip
    )
    net = CoarseNet(cfg, num_styles=3).eval()
    g = torch.Generator().manual_seed(1)
    xyz, normals = torch.rand(2, 60, 3, generator=g) - 0.5, torch.randn(2, 60, 3, generator=g)
    z_t = torch.randn(2, 3, 60, generator=g)
    inputs = net.prepare(
        xyz,
        normals,
        [torch.randn(7, 8, 8, generator=g) for _ in range(2)],
        style_label=torch.tensor([0, 2]),
        cache_shape_code=True,
    )
    with torch.no_grad():
        x = _level0_skip_seen(net, z_t, torch.tensor([5, 900]), inputs)
    tail = x[:, -70:]  # [interpolated features, time embedding, skip]
    code = inputs.shape_code[:, :, None].expand(-1, -1, 60)
    first = xyz.transpose(1, 2) if skip == "xyz" else normals.transpose(1, 2)
    second = normals.transpose(1, 2) if skip == "xyz" else z_t
    assert torch.equal(tail, torch.cat([first, second, code], dim=1))


def test_scaled_width_and_embedding():
    assert [scaled_width(c, 1.0) for c in (32, 64, 512)] == [32, 64, 512]
    assert [scaled_width(c, 0.25) for c in (32, 64, 128, 512)] == [8, 16, 32, 128]
    assert scaled_width(32, 0.1) == 8 and scaled_width(100, 1.0) == 104
    e = timestep_embedding(torch.tensor([0, 1, 1000]), 64)
    assert e.shape == (3, 64)
    assert torch.equal(e[0], torch.cat([torch.zeros(32), torch.ones(32)]))
    assert e[1, 0].item() == pytest.approx(math.sin(1.0)) and e[1, 31].item() == pytest.approx(math.sin(1e-4), rel=1e-4)
    assert timestep_embedding(torch.tensor([3]), 7).shape == (1, 7)


@pytest.mark.numeric
def test_quarter_width_forward_backward_and_structure():
    torch.manual_seed(0)
    net = PVCNN2(
        extra_feature_channels=5,
        out_channels=6,
        width_multiplier=0.25,
        voxel_resolution_multiplier=0.5,
        center_multiplier=0.5,
    )
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(2, 1024, 3, generator=g) - 0.5
    feats = torch.randn(2, 5, 1024, generator=g, requires_grad=True)
    t = torch.tensor([3, 700])
    s = net.structure(xyz)
    assert [x.shape[1] for x in s.xyz] == [1024, 512, 128, 32, 8]
    assert s.neighbors[0].shape == (2, 512, 32) and s.interp_idx[0].shape == (2, 1024, 3)
    assert set(s.grids) == {(0, 16), (1, 8), (2, 4), (3, 4)}
    out = net(xyz, feats, t, structure=s)
    assert out.shape == (2, 6, 1024) and torch.isfinite(out).all()
    out.square().mean().backward()
    assert feats.grad.abs().sum() > 0
    assert all(p.grad is not None for p in net.parameters())
    net.eval()
    with torch.no_grad():
        assert torch.equal(net(xyz, feats, t, structure=s), net(xyz, feats, t))  # cache == recompute
        one = net(xyz[1:], feats[1:], t[1:])
        fan_in, layers = layer_stats(net)
        assert_float_close(
            one, net(xyz, feats, t, structure=s)[1:], terms=max(fan_in, 1024), depth=layers, what="per-sample"
        )


def test_small_clouds_keep_all_points_as_centres():
    net = PVCNN2(width_multiplier=0.25, voxel_resolution_multiplier=0.25).eval()
    xyz = torch.rand(1, 300, 3) - 0.5
    s = net.structure(xyz)
    assert [x.shape[1] for x in s.xyz] == [300, 300, 256, 64, 16]  # level 1 asks for 1024
    with torch.no_grad():
        assert net(xyz, torch.zeros(1, 0, 300), torch.tensor([5]), structure=s).shape == (1, 3, 300)


def test_forward_errors():
    net = PVCNN2(
        extra_feature_channels=2, width_multiplier=0.25, voxel_resolution_multiplier=0.25, center_multiplier=0.1
    )
    xyz = torch.rand(1, 200, 3)
    with pytest.raises(ValueError, match="expected 2 feature channels, got 3"):
        net(xyz, torch.zeros(1, 3, 200), torch.tensor([1]))
    s = net.structure(xyz)
    with pytest.raises(ValueError, match="structure is for 1 x 200 points, features are 1 x 100"):
        net(xyz[:, :100], torch.zeros(1, 2, 100), torch.tensor([1]), structure=s)
    with pytest.raises(ValueError, match="xyz must be \\(B, N, 3\\)"):
        net.structure(torch.zeros(200, 3))


@pytest.mark.numeric
def test_shape_encoder_pools_over_texels():
    torch.manual_seed(0)
    enc = ShapeEncoder(64)
    x = torch.randn(2, 7, 8, 8)
    f = enc(x)
    assert f.shape == (2, 64)
    perm = torch.randperm(64)
    shuffled = x.flatten(2)[:, :, perm].view(2, 7, 8, 8)
    fan_in, layers = layer_stats(enc)  # a per-texel MLP + global pools over 64 texels: order-free
    assert_float_close(enc(shuffled), f, terms=max(fan_in, 64), depth=layers, what="texel order")
    assert_float_close(enc(x[1:]), f[1:], terms=max(fan_in, 64), depth=layers, what="alone")


def test_identical_initialisation_under_seed():
    cfg = CoarseConfig(width_multiplier=0.25)
    torch.manual_seed(3)
    a = CoarseNet(cfg, 4)
    torch.manual_seed(3)
    b = CoarseNet(cfg, 4)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
