"""Noise schedules and respacing: golden values, caps, marginal preservation."""

import math

import pytest
import torch

from pointuv.config import DiffusionConfig
from pointuv.diffusion.schedule import Schedule, cosine_alpha_bar, cosine_betas, linear_betas, respace, space_timesteps


@pytest.fixture(scope="module")
def cosine():
    return Schedule.from_config(DiffusionConfig())


def test_cosine_golden_values(cosine):
    abar = cosine.alphas_cumprod
    assert cosine.num_steps == 1024 and abar.dtype == torch.float64
    # Entry i is the marginal after i + 1 steps: abar(0.5) / abar(0) at i = T/2 - 1.
    assert abar[511].item() == pytest.approx(0.4938435904406, abs=1e-12)
    assert abar[511].item() == pytest.approx((cosine_alpha_bar(0.5) / cosine_alpha_bar(0.0)).item(), rel=1e-12)
    # The last beta is capped at 0.999, so abar_T = abar_{T-1} * 1e-3.
    assert abar[-1].item() == pytest.approx(2.3162527066e-09, rel=1e-9)
    assert abar[-2].item() == pytest.approx(2.3162527066e-06, rel=1e-9)
    assert cosine.betas[0].item() == pytest.approx(4.0261e-05, rel=1e-4)


def test_cosine_betas_capped_and_increasing():
    b = cosine_betas(1024, 0.999)
    assert b.max().item() == 0.999
    assert int((b == 0.999).sum()) == 1  # only the final step hits the cap
    assert bool((b[1:] >= b[:-1]).all())
    assert cosine_betas(8, 0.5).max().item() == 0.5


def test_linear_schedule_golden():
    s = Schedule.from_config(DiffusionConfig(schedule="linear", steps=1000))
    assert s.betas[0].item() == pytest.approx(1e-4) and s.betas[-1].item() == pytest.approx(0.02)
    assert s.alphas_cumprod[-1].item() == pytest.approx(4.0358297653757e-05, rel=1e-9)
    assert torch.equal(linear_betas(1000), s.betas)


def test_derived_quantities(cosine):
    s = cosine
    assert torch.allclose(s.alphas_cumprod, torch.cumprod(1 - s.betas, 0))
    assert s.alphas_cumprod_prev[0].item() == 1.0
    assert s.posterior_variance[0].item() == pytest.approx(0.0, abs=1e-18)
    assert s.posterior_log_variance_clipped[0] == s.posterior_log_variance_clipped[1]
    assert bool(torch.isfinite(s.posterior_log_variance_clipped).all())
    assert bool((s.posterior_variance[1:] <= s.betas[1:]).all())
    assert torch.equal(s.timesteps, torch.arange(1024))


def test_bad_config_errors():
    with pytest.raises(ValueError, match="diffusion.schedule='quadratic'"):
        Schedule.from_config(DiffusionConfig(schedule="quadratic"))
    with pytest.raises(ValueError, match="max_beta"):
        cosine_betas(10, 1.0)
    with pytest.raises(ValueError, match="start <= end"):
        linear_betas(10, 0.1, 0.01)
    with pytest.raises(ValueError, match="T=0"):
        cosine_betas(0)
    with pytest.raises(ValueError, match="every beta must be in"):
        Schedule.from_betas(torch.tensor([0.1, 1.0]))


def test_space_timesteps_matches_improved_diffusion():
    assert space_timesteps(1024, 5) == [0, 256, 512, 767, 1023]  # Python round(): 511.5 -> 512
    assert space_timesteps(1024, 50)[:5] == [0, 21, 42, 63, 84]
    # Sections as in improved-diffusion's docstring: 300 steps, [10, 15, 20].
    kept = space_timesteps(300, [10, 15, 20])
    assert len(kept) == 45 and kept[0] == 0 and kept[9] == 99 and kept[10] == 100 and kept[-1] == 299
    assert space_timesteps(10, 1) == [0]
    with pytest.raises(ValueError, match="cannot take 11 steps"):
        space_timesteps(10, 11)
    with pytest.raises(ValueError, match="must be >= 1"):
        space_timesteps(10, 0)


def test_respace_preserves_marginals(cosine):
    r = respace(cosine, 50)
    assert r.num_steps == 50 and r.num_train_timesteps == 1024
    assert r.timesteps[0].item() == 0 and r.timesteps[-1].item() == 1023
    assert torch.equal(r.alphas_cumprod, cosine.alphas_cumprod[r.timesteps])
    # The new chain's own betas multiply up to the same marginals.
    assert torch.allclose(torch.cumprod(1 - r.betas, 0), r.alphas_cumprod, rtol=1e-10, atol=0)
    assert bool((r.betas < 1).all()) and r.betas.max().item() > 0.999


def test_respace_all_steps_is_identity(cosine):
    r = respace(cosine, 1024)
    for name in (
        "betas",
        "alphas_cumprod",
        "alphas_cumprod_prev",
        "posterior_variance",
        "posterior_log_variance_clipped",
        "posterior_mean_coef1",
        "posterior_mean_coef2",
        "timesteps",
    ):
        assert torch.equal(getattr(r, name), getattr(cosine, name)), name


def test_respace_composes(cosine):
    r = respace(respace(cosine, 100), 10)
    inner = respace(cosine, 100).timesteps
    assert torch.equal(r.timesteps, inner[torch.tensor(space_timesteps(100, 10))])
    assert torch.equal(r.alphas_cumprod, cosine.alphas_cumprod[r.timesteps])
    assert math.isclose(r.alphas_cumprod[-1].item(), cosine.alphas_cumprod[-1].item())
