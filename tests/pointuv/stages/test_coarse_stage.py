"""Coarse stage: training loss, overfitting a toy shape, sampling, style guidance, maps."""

import numpy as np
import pytest
import torch

from pointuv.config import DiffusionConfig
from pointuv.data.maps import coarse_map, smooth_map
from pointuv.diffusion.samplers import make_generators
from pointuv.diffusion.schedule import Schedule, sampling_schedule
from pointuv.models.coarse import CoarseNet
from pointuv.stages.coarse import (
    StructureCache,
    coarse_inputs,
    coarse_stage_maps,
    coarse_training_loss,
    draw_style_labels,
    sample_coarse,
)
from tests.shape_fixtures import tiny_cfg, toy_sphere_shape
from tests.tolerances import assert_float_close, layer_stats


@pytest.mark.numeric
def test_training_loss_terms_and_determinism():
    torch.manual_seed(0)
    cfg = tiny_cfg()
    model = CoarseNet(cfg, num_styles=4)
    sched = Schedule.from_config(cfg.diffusion)
    shapes = [toy_sphere_shape(), toy_sphere_shape(style_label=3)]
    a = coarse_training_loss(model, shapes, sched, cfg, make_generators([5, 6]))
    b = coarse_training_loss(model, shapes, sched, cfg, make_generators([5, 6]))
    assert set(a) == {"loss", "mse", "vb"}
    assert all(v.shape == (2,) and torch.isfinite(v).all() for v in a.values())
    assert torch.equal(a["loss"], b["loss"])
    assert torch.allclose(a["loss"], a["mse"] + a["vb"])
    # Sample i depends only on generators[i] (dropout is 0 here).
    alone = coarse_training_loss(model, shapes[1:], sched, cfg, make_generators([6]))
    fan_in, layers = layer_stats(model)  # one network call, then a mean over the points
    assert_float_close(alone["loss"], a["loss"][1:], terms=max(fan_in, 128), depth=layers + 1, what="loss")
    with pytest.raises(ValueError, match="1 generators for 2 shapes"):
        coarse_training_loss(model, shapes, sched, cfg, make_generators([5]))
    a["loss"].mean().backward()
    assert model.shape_encoder.proj.weight.grad.abs().sum() > 0  # E_phi learns through f_g
    assert model.style_embed[0].weight.grad.abs().sum() > 0


def test_coarse_stage_overfits_one_shape():
    torch.manual_seed(0)
    cfg = tiny_cfg()
    model = CoarseNet(cfg, num_styles=4)
    sched = Schedule.from_config(cfg.diffusion)
    shapes = [toy_sphere_shape()]
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    cache = StructureCache()
    mses = []
    for step in range(30):
        terms = coarse_training_loss(model, shapes, sched, cfg, make_generators([step]), structures=cache)
        opt.zero_grad()
        terms["loss"].mean().backward()
        opt.step()
        mses.append(terms["mse"].mean().item())
    assert len(cache) == 1
    first, last = np.mean(mses[:5]), np.mean(mses[-5:])
    assert last < first / 10, (first, last)
    # The trained network colours the sphere: a short respaced chain lands near the GT colours.
    out = sample_coarse(model, shapes[:1], [0], cfg, sample_steps=16)[0]
    err = (out - torch.from_numpy(shapes[0].point_colors)).abs().mean().item()
    assert err < 0.1, err


@pytest.mark.numeric
def test_sample_coarse_contract():
    torch.manual_seed(0)
    cfg = tiny_cfg()
    model = CoarseNet(cfg, num_styles=4)
    shapes = [toy_sphere_shape(shape_id="a"), toy_sphere_shape(shape_id="b")]
    outs = sample_coarse(model, shapes, [3, 4], cfg)
    assert len(outs) == 2 and outs[0].shape == (128, 3) and outs[0].dtype == torch.float32
    assert all(float(o.min()) >= 0 and float(o.max()) <= 1 for o in outs)
    again = sample_coarse(model, shapes, [3, 4], cfg)
    assert all(torch.equal(x, y) for x, y in zip(outs, again))
    alone = sample_coarse(model, shapes[1:], [4], cfg)[0]
    # Batch-size independent up to float rounding of batched convolutions, once per network call
    # of the chain; the noise itself is per-sample.
    fan_in, layers = layer_stats(model)
    assert_float_close(alone, outs[1], terms=max(fan_in, 128), depth=layers * cfg.diffusion.sample_steps, what="chain")
    assert model.training  # the call restores the mode


def test_style_label_changes_the_output():
    torch.manual_seed(0)
    cfg = tiny_cfg()
    model = CoarseNet(cfg, num_styles=4).eval()
    shape = toy_sphere_shape()
    z = torch.randn(1, 3, 128, generator=torch.Generator().manual_seed(0))
    t = torch.tensor([500])
    outs = []
    for label in (0, 1, 2):
        inputs = coarse_inputs(model, [shape], style_labels=[label])
        outs.append(model(z, t, inputs))
    assert not torch.allclose(outs[0], outs[1]) and not torch.allclose(outs[1], outs[2])
    same = model(z, t, coarse_inputs(model, [shape], style_labels=[1]))
    assert torch.equal(same, outs[1])
    a = sample_coarse(model, [shape], [7], cfg, style_labels=[0])[0]
    b = sample_coarse(model, [shape], [7], cfg, style_labels=[3])[0]
    assert not torch.allclose(a, b)


def test_drawn_style_labels_are_uniform_and_seeded():
    labels = draw_style_labels(range(4000), 40)
    assert labels == draw_style_labels(range(4000), 40)
    counts = np.bincount(labels, minlength=40)
    assert counts.min() > 60 and counts.max() < 150  # expected 100 each


def test_neighbour_cache_reuse_gives_identical_outputs():
    torch.manual_seed(0)
    cfg = tiny_cfg()
    model = CoarseNet(cfg, num_styles=4).eval()
    shape = toy_sphere_shape()
    inputs = coarse_inputs(model, [shape], cache_shape_code=True)
    fresh = coarse_inputs(model, [shape])
    fresh.structure = None  # recomputed inside forward
    z = torch.randn(1, 3, 128, generator=torch.Generator().manual_seed(1))
    for t in (5, 900):
        tt = torch.tensor([t])
        assert torch.equal(model(z, tt, inputs), model(z, tt, fresh))
    # Per-shape cached structures, batched, equal the structure of the stacked clouds.
    shapes = [toy_sphere_shape(shape_id="a"), toy_sphere_shape(k=128, shape_id="b", style_label=2)]
    shapes[1] = type(shapes[1])(**{**shapes[1].__dict__, "points": shapes[1].points[::-1].copy()})
    cache = StructureCache(max_entries=1)
    cached = coarse_inputs(model, shapes, structures=cache)
    direct = coarse_inputs(model, shapes)
    for name in ("xyz", "neighbors", "offsets", "interp_idx", "interp_weights"):
        assert all(
            torch.equal(x, y) for x, y in zip(getattr(cached.structure, name), getattr(direct.structure, name))
        ), name
    for key, grid in direct.structure.grids.items():
        assert torch.equal(cached.structure.grids[key].corner_weights, grid.corner_weights)
        assert torch.equal(cached.structure.grids[key].voxel_idx, grid.voxel_idx)
    assert len(cache) == 1  # LRU bound
    z2 = torch.randn(2, 3, 128, generator=torch.Generator().manual_seed(2))
    assert torch.equal(model(z2, torch.tensor([7, 8]), cached), model(z2, torch.tensor([7, 8]), direct))


def test_cond_hook_and_errors():
    torch.manual_seed(0)
    cfg = tiny_cfg(cond_dim=8)
    model = CoarseNet(cfg, num_styles=4).eval()
    shape = toy_sphere_shape()
    z = torch.zeros(1, 3, 128)
    t = torch.tensor([100])
    c1 = model(z, t, coarse_inputs(model, [shape], cond=torch.zeros(1, 8)))
    c2 = model(z, t, coarse_inputs(model, [shape], cond=torch.ones(1, 8)))
    assert not torch.allclose(c1, c2)
    with pytest.raises(ValueError, match="coarse.cond_dim=8 needs a"):
        coarse_inputs(model, [shape])
    with pytest.raises(ValueError, match="style labels \\[7\\] outside"):
        coarse_inputs(model, [shape], style_labels=[7], cond=torch.zeros(1, 8))
    with pytest.raises(ValueError, match="style guidance needs style labels"):
        coarse_inputs(model, [toy_sphere_shape(style_label=None)], cond=torch.zeros(1, 8))
    with pytest.raises(ValueError, match="same number of points"):
        coarse_inputs(model, [shape, toy_sphere_shape(k=64)], cond=torch.zeros(2, 8))
    with pytest.raises(ValueError, match="needs coarse.learn_variance: true"):
        CoarseNet(tiny_cfg(learn_variance=False), 4)
    # learn_variance wins over a diffusion section that left variance at its default.
    assert CoarseNet(tiny_cfg(diffusion=DiffusionConfig(variance="beta")), 4).out_channels == 6
    with pytest.raises(ValueError, match="sample_steps=0"):
        sampling_schedule(cfg.diffusion, 0)
    with pytest.raises(ValueError, match="2 shapes but 1 seeds"):
        sample_coarse(model, [shape, shape], [0], cfg, cond=torch.zeros(2, 8))
    nostyle = CoarseNet(tiny_cfg(style_guidance=False), num_styles=0)
    assert nostyle.style_embed is None
    with pytest.raises(ValueError, match="no style guidance"):
        sample_coarse(nostyle, [shape], [0], tiny_cfg(style_guidance=False), style_labels=[1])


def test_fixed_variance_x0_config_samples():
    torch.manual_seed(0)
    cfg = tiny_cfg(learn_variance=False, diffusion=DiffusionConfig(variance="beta", sample_steps=5, sampler="ddim"))
    model = CoarseNet(cfg, num_styles=4)
    assert model.out_channels == 3
    out = sample_coarse(model, [toy_sphere_shape()], [0], cfg)[0]
    assert out.shape == (128, 3)
    loss = coarse_training_loss(
        model, [toy_sphere_shape()], Schedule.from_config(cfg.diffusion), cfg, make_generators([0])
    )
    assert set(loss) == {"loss", "mse"}


@pytest.mark.numeric
def test_coarse_stage_maps():
    shape = toy_sphere_shape()
    coarse, smooth = coarse_stage_maps(shape, torch.from_numpy(shape.point_colors))
    assert coarse.shape == smooth.shape == (3, 16, 16)
    ref = coarse_map(shape.points, shape.point_colors, shape.coord, shape.mask, 3)
    assert torch.allclose(coarse, torch.from_numpy(ref.transpose(2, 0, 1)))
    assert torch.allclose(smooth, torch.from_numpy(smooth_map(ref, shape.mask).transpose(2, 0, 1)))
    assert coarse[:, ~torch.from_numpy(shape.mask)].abs().max() == 0
    # The GT point colours spread to the texels approximate the GT texture.
    m = torch.from_numpy(shape.mask)
    gt = torch.from_numpy(shape.texture.transpose(2, 0, 1))
    assert (coarse - gt)[:, m].abs().mean() < 0.05
    # One chart region: the smooth map is a single colour, the mean of the coarse map.
    region_mean = coarse[:, m].mean(1, keepdim=True).expand(-1, int(m.sum()))
    assert_float_close(smooth[:, m], region_mean, terms=int(m.sum()), what="region mean")
    with pytest.raises(ValueError, match="sphere: point colours \\(5, 3\\) do not match its 128 points"):
        coarse_stage_maps(shape, np.zeros((5, 3)))
