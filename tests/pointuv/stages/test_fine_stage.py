"""Fine stage: noise scaling, hybrid condition, condition truncation, loss, overfitting, sampling."""

import dataclasses

import pytest
import torch

from pointuv.config import DiffusionConfig, FineConfig
from pointuv.diffusion.schedule import Schedule, respace, sampling_schedule
from pointuv.models.unet import build_fine_unet
from pointuv.stages.fine import (
    ConditionCache,
    coarse_active,
    fine_training_loss,
    hybrid_keep,
    sample_fine,
    scale_input,
)
from pointuv.stages.render_loss import RenderBank
from tests.fine_fixtures import RecordingModel, fake_gbuffer, knn_conditions, plane_shape
from tests.tolerances import assert_float_close, layer_stats

TINY = FineConfig(
    channels=[8, 16],
    encoder_blocks=[1, 1],
    decoder_blocks=[2, 2],
    attention_levels=[1],
    dropout_levels=[1],
    dropout=0.0,
    num_heads=2,
    norm_groups=4,
    shape_encoding_dim=8,
    render_resolution=32,
    render_crop=16,
    render_bank_views=4,
    render_bank_crops=2,
    diffusion=DiffusionConfig(steps=20, sample_steps=20),
)


def gens(seeds):
    return [torch.Generator().manual_seed(s) for s in seeds]


def bank(cfg=TINY):
    return RenderBank.from_config(cfg, gbuffer_fn=fake_gbuffer)


def maps_of(shapes):
    pairs = [knn_conditions(s) for s in shapes]
    return [p[0] for p in pairs], [p[1] for p in pairs]


# --------------------------------------------------------------------------- training


@pytest.mark.numeric
def test_noise_scaling_network_input_in_training():
    shapes = [plane_shape(phase=p, shape_id=f"s{p}") for p in (0.0, 1.0, 2.0)]
    model = RecordingModel()
    sched = Schedule.from_config(TINY.diffusion)
    fine_training_loss(model, shapes, sched, TINY, gens([1, 2, 3]), bank(), ConditionCache(fn=knn_conditions))
    x_in = model.calls[0]["x"]
    torch.testing.assert_close(x_in.std(dim=(1, 2, 3)), torch.ones(3))
    # Recompute x_t = sqrt(abar) * 0.7 * x0 + sqrt(1 - abar) * eps from the same per-sample draws.
    for b, (s, g) in enumerate(zip(shapes, gens([1, 2, 3]))):
        t = int(torch.randint(0, sched.num_steps, (1,), generator=g))
        eps = torch.randn(3, 16, 16, generator=g)
        abar = float(sched.alphas_cumprod[t])
        x_t = abar**0.5 * 0.7 * (s.texture_tensor() * 2 - 1) + (1 - abar) ** 0.5 * eps
        # a std over the map's 3 x 16 x 16 values, then a division
        assert_float_close(x_in[b], x_t / x_t.std(), terms=x_t.numel(), depth=2, what="x_t / std")
        assert int(model.calls[0]["t"][b]) == t


def test_scale_input_unit_std_per_sample():
    x = torch.randn(4, 3, 8, 8) * torch.tensor([0.1, 1.0, 3.0, 10.0])[:, None, None, None] + 2.0
    torch.testing.assert_close(scale_input(x).std(dim=(1, 2, 3)), torch.ones(4))


def test_target_is_unscaled_x0():
    # A model that outputs the GT exactly (in [-1, 1]) has zero MSE and zero rendering loss.
    shape = plane_shape()
    x0 = shape.texture_tensor()[None] * 2 - 1

    class Oracle(RecordingModel):
        def forward(self, *args, **kw):
            return x0 + 0 * self.bias[None, :, None, None]

    out = fine_training_loss(
        Oracle(),
        [shape],
        Schedule.from_config(TINY.diffusion),
        TINY,
        gens([0]),
        bank(),
        ConditionCache(fn=knn_conditions),
    )
    assert float(out["mse"][0]) == 0.0 and float(out["render"][0]) == 0.0


def test_hybrid_keep_frequency():
    keep = [hybrid_keep(0.3, g) for g in gens(range(4000))]
    p = sum(keep) / len(keep)
    assert abs(p - 0.3) < 4 * (0.3 * 0.7 / 4000) ** 0.5
    assert not any(hybrid_keep(0.0, g) for g in gens(range(50)))
    assert all(hybrid_keep(1.0, g) for g in gens(range(50)))
    with pytest.raises(ValueError, match="p_hybrid"):
        hybrid_keep(1.5, torch.Generator())


def test_hybrid_condition_in_the_loss_coarse_kept_or_zeroed_smooth_always():
    shape = plane_shape()
    coarse, smooth = knn_conditions(shape)
    mask = shape.mask_tensor()
    model = RecordingModel()
    n = 600
    cfg = dataclasses.replace(TINY, render_loss_weight=0.0)
    fine_training_loss(
        model,
        [shape] * n,
        Schedule.from_config(cfg.diffusion),
        cfg,
        gens(range(n)),
        conditions=ConditionCache(fn=knn_conditions),
    )
    seen = model.calls[0]
    expected_coarse = (coarse * 2 - 1) * mask
    kept = 0
    for b in range(n):
        c = seen["coarse"][b]
        if torch.count_nonzero(c) == 0:
            continue
        torch.testing.assert_close(c, expected_coarse)
        kept += 1
    assert abs(kept / n - 0.3) < 4 * (0.21 / n) ** 0.5
    torch.testing.assert_close(seen["smooth"], ((smooth * 2 - 1) * mask).expand(n, -1, -1, -1))
    # Sample b's keep/drop comes from its own generator, after its timestep and noise draws.
    keep = []
    for g in gens(range(n)):
        torch.randint(0, 20, (1,), generator=g), torch.randn(3, 16, 16, generator=g)
        keep.append(hybrid_keep(0.3, g))
    assert [bool(torch.count_nonzero(c)) for c in seen["coarse"]] == keep


@pytest.mark.numeric
def test_training_loss_is_deterministic_and_per_sample():
    shapes = [plane_shape(phase=p, shape_id=f"s{p}") for p in (0.0, 1.0)]
    torch.manual_seed(0)
    model = build_fine_unet(dataclasses.replace(TINY, dropout=0.0)).eval()
    sched = Schedule.from_config(TINY.diffusion)
    cache, rb = ConditionCache(fn=knn_conditions), bank()
    a = fine_training_loss(model, shapes, sched, TINY, gens([5, 6]), rb, cache)
    b = fine_training_loss(model, shapes, sched, TINY, gens([5, 6]), rb, cache)
    assert set(a) == {"loss", "mse", "render"} and a["loss"].shape == (2,)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    single = fine_training_loss(model, shapes[1:], sched, TINY, gens([6]), rb, cache)
    fan_in, layers = layer_stats(model)  # one network call, then means over the texels
    assert_float_close(single["loss"], a["loss"][1:], terms=max(fan_in, 3 * 16 * 16), depth=layers + 1, what="loss")
    c = fine_training_loss(model, shapes, sched, TINY, gens([7, 8]), rb, cache)
    assert not torch.equal(c["loss"], a["loss"])
    torch.testing.assert_close(a["loss"], a["mse"] + TINY.render_loss_weight * a["render"])


def test_masked_mse_option():
    shape = plane_shape()
    x0 = shape.texture_tensor()[None] * 2 - 1
    inside = shape.mask_tensor()[None].bool()

    class WrongOutside(RecordingModel):
        def forward(self, *args, **kw):
            return torch.where(inside, x0, x0 + 1.0) + 0 * self.bias[None, :, None, None]

    sched = Schedule.from_config(TINY.diffusion)
    cfg = dataclasses.replace(TINY, render_loss_weight=0.0)
    full = fine_training_loss(
        WrongOutside(), [shape], sched, cfg, gens([0]), conditions=ConditionCache(fn=knn_conditions)
    )
    masked = fine_training_loss(
        WrongOutside(),
        [shape],
        sched,
        dataclasses.replace(cfg, loss_mask=True),
        gens([0]),
        conditions=ConditionCache(fn=knn_conditions),
    )
    outside_fraction = 1 - shape.mask.mean()
    assert float(full["mse"][0]) == pytest.approx(outside_fraction, rel=1e-5)
    assert float(masked["mse"][0]) == 0.0


def test_uv_diffusion_variant_has_no_conditions():
    cfg = dataclasses.replace(TINY, use_coarse=False, use_smooth=False, render_loss_weight=0.0)
    model = RecordingModel()
    called = []
    fine_training_loss(
        model,
        [plane_shape()],
        Schedule.from_config(cfg.diffusion),
        cfg,
        gens([0]),
        conditions=ConditionCache(fn=lambda s: called.append(s) or knn_conditions(s)),
    )
    assert model.calls[0]["coarse"] is None and model.calls[0]["smooth"] is None and not called


def test_condition_cache_computes_once_per_shape():
    calls = []
    cache = ConditionCache(max_shapes=2, fn=lambda s: calls.append(s.shape_id) or knn_conditions(s))
    a, b, c = (plane_shape(shape_id=k) for k in "abc")
    for s in (a, b, a, b, a):
        cache(s)
    assert calls == ["a", "b"]
    cache(c)  # evicts b (least recently used)
    cache(a)
    cache(b)
    assert calls == ["a", "b", "c", "b"]


def test_training_errors():
    sched = Schedule.from_config(TINY.diffusion)
    model = RecordingModel()
    with pytest.raises(ValueError, match="2 generators for 1 shapes"):
        fine_training_loss(model, [plane_shape()], sched, TINY, gens([0, 1]))
    with pytest.raises(ValueError, match="one atlas resolution"):
        fine_training_loss(
            model,
            [plane_shape(16), plane_shape(32)],
            sched,
            TINY,
            gens([0, 1]),
            conditions=ConditionCache(fn=knn_conditions),
        )
    eps_cfg = dataclasses.replace(TINY, diffusion=DiffusionConfig(steps=20, parameterization="eps"))
    with pytest.raises(ValueError, match="predicts x0"):
        fine_training_loss(model, [plane_shape()], sched, eps_cfg, gens([0]))
    lr_cfg = dataclasses.replace(TINY, diffusion=DiffusionConfig(steps=20, variance="learned_range"))
    with pytest.raises(ValueError, match="no variance channels"):
        fine_training_loss(model, [plane_shape()], sched, lr_cfg, gens([0]))


def test_fine_stage_overfits_one_shape():
    shape = plane_shape()
    cfg = TINY
    torch.manual_seed(0)
    model = build_fine_unet(cfg)
    sched = Schedule.from_config(cfg.diffusion)
    cache, rb = ConditionCache(), bank(cfg)  # the real training coarse / smooth maps
    eval_gens = lambda: gens(range(1000, 1008))  # noqa: E731

    def evaluate():
        model.eval()
        with torch.no_grad():
            out = fine_training_loss(model, [shape] * 8, sched, cfg, eval_gens(), rb, cache)
        model.train()
        return float(out["loss"].mean())

    before = evaluate()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for step in range(80):
        loss = fine_training_loss(model, [shape] * 2, sched, cfg, gens([2 * step, 2 * step + 1]), rb, cache)[
            "loss"
        ].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = evaluate()
    assert after < before / 10, (before, after)


# --------------------------------------------------------------------------- sampling


def test_coarse_active_golden():
    t = torch.arange(1024)
    assert int(coarse_active(t, 1024, 0.4).sum()) == 409  # t >= 614.4
    assert int(coarse_active(t, 1024, 0.5).sum()) == 512
    assert int(coarse_active(t, 1024, 0.0).sum()) == 0
    assert int(coarse_active(t, 1024, 1.0).sum()) == 1024
    assert bool(coarse_active(torch.tensor([1023]), 1024, 0.01)) and not bool(
        coarse_active(torch.tensor([1012]), 1024, 0.01)
    )
    with pytest.raises(ValueError, match="t_c"):
        coarse_active(t, 1024, 1.2)


@pytest.mark.parametrize("t_c, expected_on", [(0.0, 0), (0.4, 8), (0.5, 10), (1.0, 20)])
def test_truncation_zeroes_coarse_exactly_after_t_c(t_c, expected_on):
    shapes = [plane_shape(), plane_shape(phase=1.0, shape_id="b")]
    coarse, smooth = maps_of(shapes)
    model = RecordingModel()
    sample_fine(model, shapes, coarse, smooth, [0, 1], TINY, t_c=t_c)
    assert len(model.calls) == 20
    on = [torch.count_nonzero(c["coarse"]) > 0 for c in model.calls]
    assert on == [True] * expected_on + [False] * (20 - expected_on)  # first (noisiest) steps only
    assert [int(c["t"][0]) for c in model.calls] == list(range(19, -1, -1))
    mask = torch.stack([s.mask_tensor() for s in shapes])
    for c in model.calls[:expected_on]:
        torch.testing.assert_close(c["coarse"], (torch.stack(coarse) * 2 - 1) * mask)
    for c in model.calls[expected_on:]:
        assert torch.count_nonzero(c["coarse"]) == 0
    for c in model.calls:  # the smooth map conditions every step
        torch.testing.assert_close(c["smooth"], (torch.stack(smooth) * 2 - 1) * mask)


def test_truncation_on_a_respaced_schedule_uses_original_timesteps():
    cfg = dataclasses.replace(TINY, diffusion=DiffusionConfig(steps=100, sample_steps=100))
    coarse, smooth = maps_of([plane_shape()])
    model = RecordingModel()
    sample_fine(model, [plane_shape()], coarse, smooth, [0], cfg, t_c=0.4, sample_steps=10)
    ts = [int(c["t"][0]) for c in model.calls]
    assert ts == respace(Schedule.from_config(cfg.diffusion), 10).timesteps.flip(0).tolist()
    on = [torch.count_nonzero(c["coarse"]) > 0 for c in model.calls]
    assert on == [t >= 60 for t in ts]


def test_noise_scaling_network_input_in_sampling():
    coarse, smooth = maps_of([plane_shape()])
    model = RecordingModel()
    sample_fine(model, [plane_shape()], coarse, smooth, [3], TINY, sample_steps=5)
    for c in model.calls:
        torch.testing.assert_close(c["x"].std(dim=(1, 2, 3)), torch.ones(1))


@pytest.mark.numeric
def test_sampling_deterministic_and_batch_independent():
    shapes = [plane_shape(), plane_shape(phase=1.0, shape_id="b"), plane_shape(32, shape_id="big")]
    coarse, smooth = maps_of(shapes)
    torch.manual_seed(0)
    model = build_fine_unet(TINY)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    out = sample_fine(model, shapes, coarse, smooth, [11, 12, 13], TINY, sample_steps=6)
    assert [tuple(x.shape) for x in out] == [(3, 16, 16), (3, 16, 16), (3, 32, 32)]
    assert all(float(x.min()) >= 0 and float(x.max()) <= 1 for x in out)
    again = sample_fine(model, shapes, coarse, smooth, [11, 12, 13], TINY, sample_steps=6)
    for a, b in zip(out, again):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    alone = sample_fine(model, shapes[1:2], coarse[1:2], smooth[1:2], [12], TINY, sample_steps=6)
    fan_in, layers = layer_stats(model)  # six network calls of rounding
    assert_float_close(alone[0], out[1], terms=max(fan_in, 3 * 16 * 16), depth=6 * layers, what="chain")
    other = sample_fine(model, shapes[1:2], coarse[1:2], smooth[1:2], [99], TINY, sample_steps=6)
    assert (other[0] - out[1]).abs().max() > 1e-3
    assert model.training  # mode restored


def test_sampling_with_ddim_and_channel_last_maps():
    shape = plane_shape()
    coarse, smooth = maps_of([shape])
    model = RecordingModel()
    out = sample_fine(
        model,
        [shape],
        [coarse[0].permute(1, 2, 0).numpy()],
        [smooth[0].permute(1, 2, 0)],
        [0],
        TINY,
        sampler="ddim",
        sample_steps=4,
    )
    assert len(model.calls) == 4 and out[0].shape == (3, 16, 16)


def test_sampling_schedule_and_callback():
    assert sampling_schedule(TINY.diffusion).num_steps == 20
    assert (
        sampling_schedule(TINY.diffusion, 5).timesteps.tolist()
        == respace(Schedule.from_config(TINY.diffusion), 5).timesteps.tolist()
    )
    seen = []
    coarse, smooth = maps_of([plane_shape()])
    sample_fine(RecordingModel(), [plane_shape()], coarse, smooth, [0], TINY, t_c=0.5, callback=seen.append)
    assert [bool(s["coarse_on"][0]) for s in seen] == [True] * 10 + [False] * 10
    assert seen[0]["group"] == [0] and seen[-1]["i"] == 0


def test_sampling_errors():
    shape = plane_shape()
    coarse, smooth = maps_of([shape])
    model = RecordingModel()
    with pytest.raises(ValueError, match="2 seeds for 1 shapes"):
        sample_fine(model, [shape], coarse, smooth, [0, 1], TINY)
    with pytest.raises(ValueError, match="one coarse map per shape"):
        sample_fine(model, [shape], None, smooth, [0], TINY)
    with pytest.raises(ValueError, match="sampler="):
        sample_fine(model, [shape], coarse, smooth, [0], TINY, sampler="euler")
    with pytest.raises(ValueError, match="t_c="):
        sample_fine(model, [shape], coarse, smooth, [0], TINY, t_c=-0.1)
    with pytest.raises(ValueError, match="sample_steps=30"):
        sample_fine(model, [shape], coarse, smooth, [0], TINY, sample_steps=30)
    with pytest.raises(ValueError, match=r"coarse map: expected \(3, 16, 16\)"):
        sample_fine(model, [shape], [torch.zeros(3, 8, 8)], smooth, [0], TINY)


@pytest.mark.numeric
def test_training_conditions_from_the_prepared_points():
    from pointuv.stages.fine import training_conditions

    shape = plane_shape(32, num_points=64)
    coarse, smooth = training_conditions(shape)
    mask = torch.from_numpy(shape.mask)
    assert coarse.shape == smooth.shape == (3, 32, 32)
    assert torch.count_nonzero(coarse[:, ~mask]) == 0 and torch.count_nonzero(smooth[:, ~mask]) == 0
    rows, cols = torch.from_numpy(shape.point_texels).T
    # inverse-distance weights of the 3 nearest points, one of them the point itself
    assert_float_close(
        coarse[:, rows, cols].T, torch.from_numpy(shape.point_colors), terms=3, depth=2, what="at points"
    )
    # One 4-connected chart: the smooth map is its mean coarse colour everywhere on it.
    torch.testing.assert_close(smooth[:, mask], coarse[:, mask].mean(1, keepdim=True).expand(-1, int(mask.sum())))


def test_uv_diffusion_variant_samples_without_maps():
    cfg = dataclasses.replace(TINY, use_coarse=False, use_smooth=False)
    model = RecordingModel()
    out = sample_fine(model, [plane_shape()], None, None, [0], cfg, sample_steps=3)
    assert out[0].shape == (3, 16, 16) and len(model.calls) == 3
    assert all(c["coarse"] is None and c["smooth"] is None for c in model.calls)
