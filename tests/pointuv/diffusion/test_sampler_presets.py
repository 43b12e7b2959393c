"""Sampler semantics presets (docs/samplers.md): the authors' sampler and ours, knob by knob.

Oracle denoisers (given the true x0 the sampler returns it), the authors' state renormalisation
and beta_tilde checked against a loop written out here, the coarse condition off the charts,
the mask + dilate finishing against cv2.dilate, determinism and batch-size independence.
"""

import dataclasses

import cv2
import numpy as np
import pytest
import torch

from pointuv.config import (
    CoarseConfig,
    CoarseSamplerConfig,
    ConfigError,
    DiffusionConfig,
    FineConfig,
    FineSamplerConfig,
    load_config,
)
from pointuv.diffusion.samplers import make_generators, sample_ancestral, sample_ddim
from pointuv.diffusion.schedule import Schedule, cosine_betas, respace, sampling_schedule
from pointuv.models.unet import build_fine_unet
from pointuv.render.deferred import mask_and_dilate
from pointuv.stages.fine import sample_fine
from pointuv.stages.sampling import (
    CoarseSampling,
    FineSampling,
    coarse_condition,
    coarse_sampling,
    fine_sampling,
)
from tests.fine_fixtures import RecordingModel, knn_conditions, plane_shape
from tests.locations import REPO
from tests.tolerances import EPS32, assert_float_close, layer_stats

ROOT = REPO
AUTHORS = FineSampling(
    variance="beta_tilde",
    clip_x0=False,
    renormalise="state",
    coarse_outside="minus_one",
    output="mask_dilate",
    coarse_png=True,
    levels="floor",
    schedule_dtype="float32",
)
OURS = FineSampling(variance="beta", clip_x0=True, renormalise="input", coarse_outside="zero", output="raw")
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
    diffusion=DiffusionConfig(steps=20, sample_steps=20),
    sampler=FineSamplerConfig(preset="authors"),
)


def brute_force_chain(f, shape, betas, seeds, *, variance, normalise_state, scale=1.0, clip=False, timesteps=None):
    """The reverse chain written out step by step in float64 (DDPM eqs. 6-7), noise drawn as the
    samplers draw it (float32, one generator per sample)."""
    betas = betas.double()
    abar = torch.cumprod(1 - betas, 0)
    abar_prev = torch.cat([torch.ones(1, dtype=torch.float64), abar[:-1]])
    c1 = betas * abar_prev.sqrt() / (1 - abar)
    c2 = (1 - abar_prev) * (1 - betas).sqrt() / (1 - abar)
    var = betas * (1 - abar_prev) / (1 - abar) if variance == "beta_tilde" else betas
    gens = make_generators(seeds)
    x = torch.stack([torch.randn(shape[1:], generator=g) for g in gens]).double()
    ts = torch.arange(len(betas)) if timesteps is None else timesteps
    for i in range(len(betas) - 1, -1, -1):
        if normalise_state:
            x = x / x.std(dim=tuple(range(1, x.dim())), keepdim=True)
        x0 = f(x.float(), ts[i].repeat(shape[0])).double()
        if clip:
            x0 = x0.clamp(-1, 1)
        mean = c1[i] * scale * x0 + c2[i] * x
        if i > 0:
            x = mean + var[i].sqrt() * torch.stack([torch.randn(shape[1:], generator=g) for g in gens]).double()
        else:
            x = mean
    return x / scale


def smooth_denoiser(x, t):
    """Not an oracle: depends on x_t and t, so the path a chain takes shows in its result."""
    return 1.4 * torch.tanh(1.5 * x) + 0.002 * t.view(-1, *[1] * (x.dim() - 1)).float()


# --------------------------------------------------------------------------- config


def test_presets_resolve_to_the_semantics_table():
    assert fine_sampling(FineConfig()) == OURS
    assert fine_sampling(FineConfig(sampler=FineSamplerConfig(preset="authors"))) == AUTHORS
    assert coarse_sampling(CoarseConfig()) == CoarseSampling(clip_x0=True)
    assert coarse_sampling(CoarseConfig(sampler=CoarseSamplerConfig(preset="authors"))) == CoarseSampling(False, False)
    # a knob that is set overrides its preset; the pointuv preset keeps fine.diffusion.variance
    mixed = FineConfig(sampler=FineSamplerConfig(preset="authors", clip_x0=True, output="raw"))
    assert fine_sampling(mixed) == dataclasses.replace(AUTHORS, clip_x0=True, output="raw")
    assert fine_sampling(FineConfig(diffusion=DiffusionConfig(variance="beta_tilde"))).variance == "beta_tilde"


def test_paper_configs_use_the_authors_preset_toy_and_micro_keep_ours():
    for cat in ("chair", "table", "car", "bench"):
        cfg = load_config(ROOT / "configs" / "paper" / f"{cat}.yaml")
        assert fine_sampling(cfg.fine) == AUTHORS and coarse_sampling(cfg.coarse) == CoarseSampling(False, False)
    for name in ("toy", "micro"):
        cfg = load_config(ROOT / "configs" / f"{name}.yaml")
        assert fine_sampling(cfg.fine) == OURS and coarse_sampling(cfg.coarse) == CoarseSampling(True)
    cfg = load_config(ROOT / "configs" / "paper" / "chair.yaml", ["fine.sampler.preset=pointuv"])
    assert fine_sampling(cfg.fine) == OURS


def test_sampler_config_errors_name_the_key_and_the_choices():
    with pytest.raises(ConfigError, match=r"fine\.sampler\.preset: expected one of 'pointuv', 'authors', got 'theirs'"):
        load_config(None, ["fine.sampler.preset=theirs"])
    with pytest.raises(ConfigError, match=r"fine\.sampler\.renormalise: expected one of 'input', 'state'"):
        load_config(None, ["fine.sampler.renormalise=output"])
    with pytest.raises(ConfigError, match=r"coarse\.sampler: unknown key\(s\) 'renormalise'"):
        load_config(None, ["coarse.sampler.renormalise=state"])


def test_sampler_semantics_are_not_part_of_the_stage_key():
    from harness.registry import get_method

    ours, theirs = (
        load_config(ROOT / "configs" / "micro.yaml"),
        load_config(ROOT / "configs" / "micro.yaml", ["fine.sampler.preset=authors", "coarse.sampler.preset=authors"]),
    )
    for stage in ("coarse", "fine"):
        assert get_method("pointuv", ours).stage_key(stage) == get_method("pointuv", theirs).stage_key(stage)


# --------------------------------------------------------------------------- samplers


@pytest.mark.parametrize("n", [20, 6])
@pytest.mark.parametrize("variance", ["beta_tilde", "beta"])
@pytest.mark.numeric
def test_state_renormalisation_matches_the_loop_written_out(n, variance):
    full = Schedule.from_betas(cosine_betas(20))
    sched = full if n == 20 else respace(full, n)
    shape, seeds = (2, 3, 6, 6), [5, 9]
    got = sample_ancestral(
        smooth_denoiser,
        shape,
        sched,
        generators=make_generators(seeds),
        variance=variance,
        clip_x0=False,
        normalize_state=True,
    )
    want = brute_force_chain(
        smooth_denoiser, shape, sched.betas, seeds, variance=variance, normalise_state=True, timesteps=sched.timesteps
    )
    # float32 chain against float64: per step a std over the 108 values of a sample and ~4 ops
    assert_float_close(got.double(), want, terms=108, depth=4 * n, eps=EPS32, what="renormalised chain")
    # each rule matters: beta vs beta_tilde, renormalising the state vs not
    other = brute_force_chain(
        smooth_denoiser,
        shape,
        sched.betas,
        seeds,
        timesteps=sched.timesteps,
        variance="beta" if variance == "beta_tilde" else "beta_tilde",
        normalise_state=True,
    )
    assert (other - want).abs().max() > 1e-2
    plain = brute_force_chain(
        smooth_denoiser, shape, sched.betas, seeds, variance=variance, normalise_state=False, timesteps=sched.timesteps
    )
    assert (plain - want).abs().max() > 1e-2


@pytest.mark.numeric
def test_ours_matches_the_loop_written_out_with_the_scaled_chain():
    sched = Schedule.from_betas(cosine_betas(12))
    shape, seeds = (1, 3, 5, 5), [3]
    f = lambda x, t: smooth_denoiser(x / x.std(), t)  # noqa: E731  (ours: the network sees x_t / std)
    got = sample_ancestral(f, shape, sched, generators=make_generators(seeds), variance="beta", clip_x0=True, scale=0.7)
    want = brute_force_chain(f, shape, sched.betas, seeds, variance="beta", normalise_state=False, scale=0.7, clip=True)
    assert_float_close(got.double(), want, terms=75, depth=4 * 12, eps=EPS32, what="scaled chain")


@pytest.mark.parametrize("sampler", [sample_ancestral, sample_ddim])
@pytest.mark.parametrize("n", [16, 5])
def test_oracle_returns_x0_unclamped(sampler, n):
    full = Schedule.from_betas(cosine_betas(16))
    sched = full if n == 16 else respace(full, n)
    x0 = torch.linspace(-1.3, 1.3, 2 * 3 * 8).reshape(2, 3, 8)  # beyond [-1, 1] on purpose
    kw = dict(generators=make_generators([0, 1]), variance="beta_tilde", normalize_state=True)
    out = sampler(lambda x, t: x0, x0.shape, sched, clip_x0=False, **kw)
    torch.testing.assert_close(out, x0, atol=1e-6, rtol=0)  # no clamp: returned as is
    clamped = sampler(lambda x, t: x0, x0.shape, sched, clip_x0=True, **kw)
    torch.testing.assert_close(clamped, x0.clamp(-1, 1), atol=1e-6, rtol=0)


def test_one_sampling_schedule_rule():
    d = DiffusionConfig(steps=50, sample_steps=50)
    full = Schedule.from_config(d)
    assert sampling_schedule(d) is not full and torch.equal(sampling_schedule(d).betas, full.betas)
    assert sampling_schedule(d, full=full) is full
    assert sampling_schedule(d, 7).timesteps.tolist() == respace(full, 7).timesteps.tolist()
    assert (
        sampling_schedule(dataclasses.replace(d, sample_steps=7)).timesteps.tolist()
        == respace(full, 7).timesteps.tolist()
    )
    with pytest.raises(ValueError, match=r"sample_steps=51 must be in \[1, 50\]"):
        sampling_schedule(d, 51)


# --------------------------------------------------------------------------- the texture rules


def _mask_and_texture(r=17, seed=0):
    rng = np.random.default_rng(seed)
    mask = np.zeros((r, r), bool)
    mask[3:9, 2:12] = True
    mask[11:15, 6:16] = True
    mask[0, 0] = True  # a chart touching the border
    return rng.random((r, r, 3)).astype(np.float32), mask


def test_mask_and_dilate_equals_cv2_dilate_outside_the_mask():
    tex, mask = _mask_and_texture()
    m = mask[..., None].astype(np.float32)
    img = tex * m
    ref = img * m + cv2.dilate(img, np.ones((3, 3), np.uint8), iterations=1) * (1 - m)
    got = mask_and_dilate(torch.from_numpy(tex).permute(2, 0, 1)[None], torch.from_numpy(mask)[None, None])
    np.testing.assert_array_equal(got[0].permute(1, 2, 0).numpy(), ref)
    # on 8-bit levels (the authors dilate their uint8 PNG) it commutes with quantisation
    q = (tex * 255).astype(np.uint8) * mask[..., None]
    ref8 = np.where(mask[..., None], q, cv2.dilate(q, np.ones((3, 3), np.uint8), iterations=1))
    got8 = mask_and_dilate(
        torch.from_numpy((tex * 255).astype(np.uint8).astype(np.float32)).permute(2, 0, 1)[None],
        torch.from_numpy(mask)[None, None],
    )
    np.testing.assert_array_equal(got8[0].permute(1, 2, 0).numpy().astype(np.uint8), ref8)
    again = mask_and_dilate(got, torch.from_numpy(mask)[None, None])
    assert torch.equal(again, got)  # idempotent


def test_coarse_condition_off_the_charts():
    tex, mask = _mask_and_texture()
    c = torch.from_numpy(tex).permute(2, 0, 1)[None]
    m = torch.from_numpy(mask)[None, None].float()
    theirs, ours = coarse_condition(c, m, "minus_one"), coarse_condition(c, m, "zero")
    assert torch.all(theirs[:, :, ~mask] == -1) and torch.all(ours[:, :, ~mask] == 0)
    torch.testing.assert_close(theirs[:, :, mask], c[:, :, mask] * 2 - 1)
    torch.testing.assert_close(ours[:, :, mask], c[:, :, mask] * 2 - 1)
    with pytest.raises(ValueError, match="coarse_outside='one'"):
        coarse_condition(c, m, "one")


# --------------------------------------------------------------------------- the fine stage


class OracleFine(torch.nn.Module):
    """Predicts the true x0 (the shapes' GT textures in [-1, 1]) whatever it is shown."""

    def __init__(self, x0):
        super().__init__()
        self.x0, self.dummy = x0, torch.nn.Parameter(torch.zeros(1))

    def forward(self, x_t, t, shape_map, coarse_map=None, smooth_map=None, cond=None):
        return self.x0[: x_t.shape[0]]


@pytest.mark.parametrize("steps", [20, 5])
@pytest.mark.parametrize("sampler", ["ancestral", "ddim"])
def test_fine_oracle_returns_the_gt_inside_and_the_dilated_gt_outside(steps, sampler):
    shapes = [plane_shape(), plane_shape(phase=1.0, shape_id="b")]
    coarse, smooth = zip(*[knn_conditions(s) for s in shapes])
    gt = torch.stack([s.texture_tensor() for s in shapes])
    mask = torch.stack([s.mask_tensor() for s in shapes])
    unfloored = dataclasses.replace(TINY, sampler=FineSamplerConfig(preset="authors", levels="round"))
    out = torch.stack(
        sample_fine(
            OracleFine(gt * 2 - 1), shapes, coarse, smooth, [0, 1], unfloored, sample_steps=steps, sampler=sampler
        )
    )
    torch.testing.assert_close(out, mask_and_dilate(gt, mask), atol=1e-6, rtol=0)
    # the authors' preset floors to 8-bit levels: every value k / 255, at most one level below
    floored = torch.stack(
        sample_fine(OracleFine(gt * 2 - 1), shapes, coarse, smooth, [0, 1], TINY, sample_steps=steps, sampler=sampler)
    )
    levels = floored * 255
    assert torch.equal(levels, levels.round()) and bool((levels <= out * 255 + 1e-3).all())
    assert bool((levels > out * 255 - 1 - 1e-3).all())
    ours = torch.stack(
        sample_fine(
            OracleFine(gt * 2 - 1),
            shapes,
            coarse,
            smooth,
            [0, 1],
            dataclasses.replace(TINY, sampler=FineSamplerConfig()),
            sample_steps=steps,
            sampler=sampler,
        )
    )
    torch.testing.assert_close(ours, gt, atol=1e-6, rtol=0)  # ours keeps the prediction off-chart


@pytest.mark.numeric
def test_fine_stage_runs_the_authors_chain_and_conditions():
    shape = plane_shape()
    coarse, smooth = knn_conditions(shape)
    model = RecordingModel()
    unfloored = dataclasses.replace(TINY, sampler=FineSamplerConfig(preset="authors", levels="round"))
    out = sample_fine(model, [shape], [coarse], [smooth], [7], unfloored, t_c=0.4)[0]
    mask = shape.mask_tensor()
    f = lambda x, t: 0.1 * x  # noqa: E731  (RecordingModel, bias 0)
    chain = brute_force_chain(
        f, (1, 3, 16, 16), Schedule.from_config(TINY.diffusion).betas, [7], variance="beta_tilde", normalise_state=True
    )
    want = mask_and_dilate(((chain.float() + 1) / 2).clamp(0, 1), mask[None])[0]
    assert_float_close(
        out, want, terms=3 * 16 * 16, depth=4 * len(Schedule.from_config(TINY.diffusion).betas), what="chain"
    )
    for c in model.calls:  # the network sees the state itself
        torch.testing.assert_close(c["x"].std(dim=(1, 2, 3)), torch.ones(1))
        torch.testing.assert_close(c["smooth"][0], (smooth * 2 - 1) * mask)
    on = [c for c in model.calls if torch.count_nonzero(c["coarse"])]
    assert len(on) == 8  # t >= 12 of 20
    for c in on:
        assert torch.all(c["coarse"][0][:, ~shape.mask] == -1)
        torch.testing.assert_close(c["coarse"][0][:, shape.mask], coarse[:, shape.mask] * 2 - 1)


@pytest.mark.numeric
def test_authors_preset_is_deterministic_and_batch_independent():
    shapes = [plane_shape(), plane_shape(phase=1.0, shape_id="b"), plane_shape(phase=2.0, shape_id="c")]
    coarse, smooth = zip(*[knn_conditions(s) for s in shapes])
    torch.manual_seed(0)
    model = build_fine_unet(TINY)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    out = sample_fine(model, shapes, coarse, smooth, [11, 12, 13], TINY, sample_steps=6)
    again = sample_fine(model, shapes, coarse, smooth, [11, 12, 13], TINY, sample_steps=6)
    assert all(torch.equal(a, b) for a, b in zip(out, again))
    alone = sample_fine(model, shapes[1:2], coarse[1:2], smooth[1:2], [12], TINY, sample_steps=6)
    fan_in, layers = layer_stats(model)  # six network calls of rounding
    assert_float_close(alone[0], out[1], terms=max(fan_in, 3 * 16 * 16), depth=6 * layers, what="chain")
    ours = sample_fine(
        model,
        shapes[1:2],
        coarse[1:2],
        smooth[1:2],
        [12],
        dataclasses.replace(TINY, sampler=FineSamplerConfig()),
        sample_steps=6,
    )
    assert (ours[0] - out[1]).abs().max() > 1e-3


# --------------------------------------------------------------------------- the coarse stage


def _coarse_net(predict):
    """A tiny CoarseNet whose forward is replaced by `predict(z_t, t)` plus zero variance channels."""
    from pointuv.models.coarse import CoarseNet
    from tests.shape_fixtures import tiny_cfg

    class Replaced(CoarseNet):
        def forward(self, z_t, t, inputs):
            return torch.cat([predict(z_t, t), torch.zeros_like(z_t)], dim=1)

    cfg = tiny_cfg(
        diffusion=DiffusionConfig(steps=16, variance="learned_range", sample_steps=16),
        sampler=CoarseSamplerConfig(preset="authors"),
    )
    return Replaced(cfg, num_styles=4), cfg


@pytest.mark.parametrize("steps", [16, 5])
def test_coarse_oracle_returns_the_gt_point_colours(steps):
    from pointuv.stages.coarse import point_colors_signed, sample_coarse
    from tests.shape_fixtures import toy_sphere_shape

    shapes = [toy_sphere_shape(shape_id="a"), toy_sphere_shape(shape_id="b", style_label=2)]
    z0 = point_colors_signed(shapes)
    model, cfg = _coarse_net(lambda z, t: z0[: z.shape[0]])
    out = sample_coarse(model, shapes, [1, 2], cfg, sample_steps=steps)
    for o, s in zip(out, shapes):
        torch.testing.assert_close(o, torch.from_numpy(s.point_colors), atol=1e-6, rtol=0)


def test_coarse_authors_preset_does_not_clamp():
    from pointuv.stages.coarse import sample_coarse
    from tests.shape_fixtures import toy_sphere_shape

    shapes = [toy_sphere_shape()]
    model, cfg = _coarse_net(smooth_denoiser)
    out = {
        p: sample_coarse(model, shapes, [4], dataclasses.replace(cfg, sampler=CoarseSamplerConfig(preset=p)))[0]
        for p in ("authors", "pointuv")
    }
    fn = lambda z, t: model(z, t, None)  # noqa: E731  (the replaced forward ignores the inputs)
    sched = sampling_schedule(cfg.diffusion)
    for preset, clip in (("authors", False), ("pointuv", True)):
        z = sample_ancestral(
            fn, (1, 3, 128), sched, generators=make_generators([4]), variance="learned_range", clip_x0=clip
        )
        colors = (z[0].T + 1) / 2  # the authors' colours are not clamped
        torch.testing.assert_close(out[preset], colors.clamp(0, 1) if clip else colors, atol=1e-6, rtol=0)
    assert (out["authors"] - out["pointuv"]).abs().max() > 1e-3
    assert out["authors"].min() < 0 or out["authors"].max() > 1
