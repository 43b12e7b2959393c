"""Samplers: oracles, respacing, per-sample seeding, DDIM determinism, analytic data."""

import math

import pytest
import torch

from pointuv.config import DiffusionConfig
from pointuv.diffusion.samplers import make_generators, randn_like_per_sample, sample_ancestral, sample_ddim
from pointuv.diffusion.schedule import Schedule, respace
from tests.tolerances import assert_float_close


@pytest.fixture(scope="module")
def sched():
    return Schedule.from_config(DiffusionConfig())


def dummy_model(x, t):
    """Analytic stand-in (diffusers style): depends on x and the original timestep."""
    tt = t.to(x.dtype).view(-1, *([1] * (x.dim() - 1)))
    return torch.tanh(x * (tt + 1) / (tt + 2))


def _x0(shape=(3, 3, 16)):
    g = torch.Generator().manual_seed(0)
    return torch.rand(shape, generator=g) * 1.6 - 0.8


def _eps_oracle(x0, sched):
    """Returns the true eps given x_t and the ORIGINAL timestep (via the full schedule)."""

    def fn(x, t):
        abar = sched.alphas_cumprod[t].to(x.dtype).view(-1, 1, 1)
        return (x - abar.sqrt() * x0) / (1 - abar).sqrt()

    return fn


@pytest.mark.parametrize("n", [1024, 37])
@pytest.mark.numeric
def test_x0_oracle_reproduces_x0(sched, n):
    x0 = _x0()
    out = sample_ancestral(lambda x, t: x0, x0.shape, respace(sched, n), generators=make_generators([1, 2, 3]))
    # exact in real arithmetic; ~4 elementwise roundings a step
    assert_float_close(out, x0, terms=1, depth=4 * n, what="x0 oracle")


@pytest.mark.parametrize("n", [1024, 50])
@pytest.mark.numeric
def test_eps_oracle_reproduces_x0(sched, n):
    x0 = _x0()
    out = sample_ancestral(
        _eps_oracle(x0, sched),
        x0.shape,
        respace(sched, n),
        generators=make_generators([4, 5, 6]),
        parameterization="eps",
        clip_x0=False,
    )
    # exact in real arithmetic; x0 = (x_t - sqrt(1 - abar) eps) / sqrt(abar) magnifies x_t's rounding
    # at large t, but the posterior mean weighs that x0 by ~sqrt(abar): ~4 roundings a step again
    assert_float_close(out, x0, terms=1, depth=4 * n, what="eps oracle, ancestral")
    ddim = sample_ddim(
        _eps_oracle(x0, sched),
        x0.shape,
        respace(sched, n),
        generators=make_generators([4, 5, 6]),
        parameterization="eps",
        clip_x0=False,
    )
    assert_float_close(ddim, x0, terms=1, depth=4 * n, what="eps oracle, ddim")


@pytest.mark.numeric
def test_scaled_chain_returns_unscaled_x0(sched):
    x0 = _x0()
    out = sample_ancestral(
        lambda x, t: x0, x0.shape, respace(sched, 20), generators=make_generators([0, 1, 2]), scale=0.7
    )
    assert_float_close(out, x0, terms=1, depth=4 * 20, what="scaled x0 oracle")


def test_respaced_all_steps_equals_full(sched):
    shape = (2, 3, 8)
    kw = dict(variance="beta", generators=None)
    full = sample_ancestral(dummy_model, shape, sched, **{**kw, "generators": make_generators([7, 8])})
    resp = sample_ancestral(dummy_model, shape, respace(sched, 1024), **{**kw, "generators": make_generators([7, 8])})
    assert torch.equal(full, resp)


@pytest.mark.parametrize("sampler", ["ancestral", "ddim"])
@pytest.mark.numeric
def test_batch_size_independence(sched, sampler):
    shape = (3, 3, 10)
    seeds = [11, 12, 13]
    r = respace(sched, 25)
    fn = sample_ancestral if sampler == "ancestral" else sample_ddim
    extra = {} if sampler == "ancestral" else {"eta": 1.0}
    together = fn(dummy_model, shape, r, generators=make_generators(seeds), **extra)
    for b, s in enumerate(seeds):
        alone = fn(dummy_model, (1, *shape[1:]), r, generators=make_generators([s]), **extra)
        assert torch.equal(alone[0], together[b])
    other = fn(dummy_model, shape, r, generators=make_generators([11, 99, 13]), **extra)
    assert torch.equal(other[0], together[0]) and not torch.equal(other[1], together[1])


def test_ddim_eta0_is_deterministic_given_x_T(sched):
    r = respace(sched, 20)
    x_T = torch.randn(2, 3, 6, generator=torch.Generator().manual_seed(3))
    a = sample_ddim(dummy_model, x_T.shape, r, generators=make_generators([1, 2]), eta=0.0, x_T=x_T)
    b = sample_ddim(dummy_model, x_T.shape, r, generators=make_generators([50, 60]), eta=0.0, x_T=x_T)
    assert torch.equal(a, b)
    c = sample_ddim(dummy_model, x_T.shape, r, generators=make_generators([50, 60]), eta=1.0, x_T=x_T)
    assert not torch.allclose(a, c)


def test_gaussian_data_recovered_with_optimal_denoiser(sched):
    """Data x0 ~ N(mu, s^2) per element: E[x0 | x_t] is analytic, samples must follow N(mu, s^2)."""
    mu, s = 0.3, 0.2

    def denoiser(x, t):
        abar = sched.alphas_cumprod[t].to(torch.float64).view(-1, 1, 1)
        x = x.to(torch.float64)
        var_t = abar * s**2 + 1 - abar
        return (mu + abar.sqrt() * s**2 / var_t * (x - abar.sqrt() * mu)).float()

    n = 20000
    anc = sample_ancestral(denoiser, (1, 1, n), sched, generators=make_generators([0]), variance="beta_tilde")
    assert anc.mean().item() == pytest.approx(mu, abs=0.01)
    assert anc.std().item() == pytest.approx(s, rel=0.03)
    large = sample_ancestral(denoiser, (1, 1, n), sched, generators=make_generators([1]), variance="beta")
    assert large.std().item() == pytest.approx(s, rel=0.03)
    # DDIM's ODE discretisation shrinks the spread at few steps (0.188 at 50); 200 steps gives 0.1975.
    ddim = sample_ddim(denoiser, (1, 1, n), respace(sched, 200), generators=make_generators([0]), eta=0.0)
    assert ddim.mean().item() == pytest.approx(mu, abs=0.01)
    assert ddim.std().item() == pytest.approx(s, rel=0.03)


def test_callback_and_timesteps(sched):
    r = respace(sched, 6)
    seen_model, seen_cb = [], []
    sample_ancestral(
        lambda x, t: seen_model.append(t.tolist()) or torch.zeros_like(x),
        (2, 3, 4),
        r,
        generators=make_generators([0, 1]),
        callback=lambda d: seen_cb.append((d["i"], d["n"], d["t"].tolist())),
    )
    expected = r.timesteps.flip(0).tolist()
    assert [t[0] for t in seen_model] == expected and all(t[0] == t[1] for t in seen_model)
    assert [c[0] for c in seen_cb] == [5, 4, 3, 2, 1, 0] and all(c[1] == 6 for c in seen_cb)
    assert expected[0] == 1023 and expected[-1] == 0


def test_learned_range_sampling_runs(sched):
    def fn(x, t):
        return torch.cat([torch.zeros_like(x), torch.zeros_like(x)], 1)

    out = sample_ancestral(
        fn, (2, 3, 5), respace(sched, 10), generators=make_generators([0, 1]), variance="learned_range"
    )
    assert out.shape == (2, 3, 5) and torch.isfinite(out).all()


def test_generator_errors():
    with pytest.raises(ValueError, match="one generator per sample: got 1 for batch 2"):
        randn_like_per_sample(torch.zeros(2, 3), make_generators([0]))
    with pytest.raises(ValueError, match="x_T has shape"):
        sample_ddim(
            dummy_model,
            (2, 3, 4),
            respace(Schedule.from_config(DiffusionConfig()), 4),
            generators=make_generators([0, 1]),
            x_T=torch.zeros(2, 3, 5),
        )
    a = randn_like_per_sample(torch.zeros(2, 4, dtype=torch.float64), make_generators([5, 6]))
    assert a.dtype == torch.float64
    assert torch.equal(a[0].float(), torch.randn(4, generator=torch.Generator().manual_seed(5)))
    assert not math.isclose(a[0, 0].item(), a[1, 0].item())


@pytest.mark.numeric
def test_ddim_with_eta_one_is_the_ancestral_chain_with_the_posterior_variance(sched):
    """DDIM's sigma_t at eta = 1 is sqrt(beta_tilde_t) (DDIM eq. 16), which makes each of its steps
    the DDPM posterior: the same seeds give the ancestral chain with variance beta_tilde."""
    r = respace(sched, 20)
    shape = (2, 3, 10)
    kw = dict(generators=make_generators([3, 4]), dtype=torch.float64)
    anc = sample_ancestral(dummy_model, shape, r, variance="beta_tilde", **kw)
    ddim = sample_ddim(dummy_model, shape, r, eta=1.0, **{**kw, "generators": make_generators([3, 4])})
    # Two formulas of one step, ~6 elementwise roundings each, 20 steps; in float64, because DDIM's
    # sqrt(1 - abar_prev - sigma^2) cancels to ~1 - abar_0 at the last step, magnifying the rounding
    # of abar by 1 / (1 - abar_0) (~2.5e4 here), which the safety factor takes on.
    gain = 1.0 / (1.0 - float(r.alphas_cumprod[0]))
    assert_float_close(ddim, anc, terms=1, depth=6 * 20, safety=8 * gain, what="eta=1 vs posterior")
    half = sample_ddim(dummy_model, shape, r, eta=0.5, **{**kw, "generators": make_generators([3, 4])})
    assert (half - anc).abs().max() > 1e-2
