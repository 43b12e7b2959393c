"""Forward process, posteriors, likelihood terms and the training loss, against brute force."""

import math

import pytest
import torch

from pointuv.config import DiffusionConfig
from pointuv.diffusion.gaussian import (
    discretized_gaussian_log_likelihood,
    interpret_output,
    normal_kl,
    predict_eps_from_x0,
    predict_x0_from_eps,
    q_posterior,
    q_sample,
    training_loss,
    vb_terms_bpd,
)
from pointuv.diffusion.schedule import Schedule, respace
from tests.tolerances import assert_float_close


@pytest.fixture(scope="module")
def sched():
    return Schedule.from_config(DiffusionConfig())


def _bayes_posterior(x0, xt, t, s):
    """q(x_{t-1} | x_t, x_0) by Bayes' rule on q(x_{t-1} | x_0) q(x_t | x_{t-1}), float64."""
    a_prev = s.alphas_cumprod[t - 1] if t > 0 else torch.tensor(1.0, dtype=torch.float64)
    beta = s.betas[t]
    prior_var = 1 - a_prev
    prec = 1 / prior_var + (1 - beta) / beta
    var = 1 / prec
    mean = var * (a_prev.sqrt() * x0 / prior_var + (1 - beta).sqrt() * xt / beta)
    return mean, var


def test_q_posterior_matches_bayes(sched):
    g = torch.Generator().manual_seed(0)
    x0 = torch.rand(4, 3, 5, generator=g, dtype=torch.float64) * 2 - 1
    for t_val in (1, 7, 300, 511, 1000, 1023):
        t = torch.full((4,), t_val)
        xt = q_sample(x0, t, torch.randn(x0.shape, generator=g, dtype=torch.float64), sched)
        mean, var, log_var = q_posterior(x0, xt, t, sched)
        ref_mean, ref_var = _bayes_posterior(x0, xt, t_val, sched)
        assert torch.allclose(mean, ref_mean, rtol=1e-9, atol=1e-12)
        assert torch.allclose(var, ref_var.expand_as(var), rtol=1e-9)
        assert torch.allclose(log_var, var.log(), rtol=1e-9)


def test_q_posterior_matches_numerical_integration(sched):
    """Posterior moments of a scalar chain from a dense grid over x_{t-1}."""
    t_val, x0, xt = 400, 0.3, -0.2
    a_prev = sched.alphas_cumprod[t_val - 1].item()
    beta = sched.betas[t_val].item()
    grid = torch.linspace(-4, 4, 400001, dtype=torch.float64)
    logp = -((grid - math.sqrt(a_prev) * x0) ** 2) / (2 * (1 - a_prev)) - (xt - math.sqrt(1 - beta) * grid) ** 2 / (
        2 * beta
    )
    w = torch.softmax(logp, 0)
    num_mean = (w * grid).sum()
    num_var = (w * (grid - num_mean) ** 2).sum()
    mean, var, _ = q_posterior(
        torch.tensor([[x0]], dtype=torch.float64),
        torch.tensor([[xt]], dtype=torch.float64),
        torch.tensor([t_val]),
        sched,
    )
    assert mean.item() == pytest.approx(num_mean.item(), abs=1e-6)
    assert var.item() == pytest.approx(num_var.item(), rel=1e-4)


def test_x0_eps_round_trip(sched):
    g = torch.Generator().manual_seed(1)
    x0 = torch.rand(3, 3, 8, generator=g, dtype=torch.float64)
    eps = torch.randn(x0.shape, generator=g, dtype=torch.float64)
    t = torch.tensor([0, 500, 1023])
    xt = q_sample(x0, t, eps, sched, scale=0.7)
    assert torch.allclose(predict_x0_from_eps(xt, t, eps, sched), 0.7 * x0, atol=1e-6)
    assert torch.allclose(predict_eps_from_x0(xt, t, 0.7 * x0, sched), eps, atol=1e-9)
    abar = sched.alphas_cumprod[t].view(3, 1, 1)
    assert torch.allclose(xt, abar.sqrt() * 0.7 * x0 + (1 - abar).sqrt() * eps)


def test_learned_range_endpoints(sched):
    xt = torch.zeros(2, 3, 4)
    t = torch.tensor([10, 800])
    hi = interpret_output(torch.cat([xt, torch.ones_like(xt)], 1), xt, t, sched, "x0", "learned_range")
    lo = interpret_output(torch.cat([xt, -torch.ones_like(xt)], 1), xt, t, sched, "x0", "learned_range")
    assert torch.allclose(hi.log_var[:, 0, 0], sched.betas[t].log().float())
    assert torch.allclose(lo.log_var[:, 0, 0], sched.posterior_log_variance_clipped[t].float())
    fixed = interpret_output(xt, xt, t, sched, "x0", "beta")
    assert torch.allclose(fixed.var[:, 0, 0], sched.betas[t].float())


def test_interpret_output_clips_and_validates(sched):
    xt = torch.zeros(1, 3, 2)
    t = torch.tensor([5])
    out = interpret_output(torch.full_like(xt, 3.0), xt, t, sched, "x0", "beta", clip_x0=True)
    assert out.pred_x0.max().item() == 1.0
    with pytest.raises(ValueError, match="parameterization='v'"):
        interpret_output(xt, xt, t, sched, "v", "beta")
    with pytest.raises(ValueError, match="variance='fixed'"):
        interpret_output(xt, xt, t, sched, "x0", "fixed")
    with pytest.raises(ValueError, match="2C output channels"):
        interpret_output(torch.zeros(1, 5, 2), xt, t, sched, "x0", "learned_range")
    with pytest.raises(ValueError, match="does not match x_t"):
        interpret_output(torch.zeros(1, 4, 2), xt, t, sched, "x0", "beta")


@pytest.mark.numeric
def test_normal_kl_matches_torch_distributions():
    g = torch.Generator().manual_seed(2)
    m1, m2 = torch.randn(10, generator=g), torch.randn(10, generator=g)
    lv1, lv2 = torch.randn(10, generator=g), torch.randn(10, generator=g)
    ref = torch.distributions.kl_divergence(
        torch.distributions.Normal(m1, (0.5 * lv1).exp()), torch.distributions.Normal(m2, (0.5 * lv2).exp())
    )
    # elementwise, another formula: a handful of roundings, exp(lv) up to e^2 against terms of 1
    assert_float_close(normal_kl(m1, lv1, m2, lv2), ref, terms=8, depth=4, what="KL")


def test_discretized_likelihood_is_a_distribution():
    bins = torch.linspace(-1, 1, 256, dtype=torch.float64)
    for mean, log_scale in ((0.1, math.log(0.05)), (-0.9, math.log(0.3)), (0.0, math.log(2.0))):
        lp = discretized_gaussian_log_likelihood(
            bins, torch.tensor(mean, dtype=torch.float64), torch.tensor(log_scale, dtype=torch.float64)
        )
        assert lp.exp().sum().item() == pytest.approx(1.0, abs=1e-9)


def _tiny_case(sched, seed=3):
    g = torch.Generator().manual_seed(seed)
    x0 = torch.rand(3, 3, 4, generator=g, dtype=torch.float64) * 2 - 1
    eps = torch.randn(x0.shape, generator=g, dtype=torch.float64)
    return x0, eps


def test_oracle_losses_are_zero(sched):
    x0, eps = _tiny_case(sched)
    t = torch.tensor([3, 400, 1000])
    assert training_loss(lambda x, ts: x0, x0, t, eps, sched, "x0", "beta")["loss"].abs().max() < 1e-12
    assert training_loss(lambda x, ts: eps, x0, t, eps, sched, "eps", "beta")["loss"].abs().max() < 1e-12


def test_vb_term_matches_brute_force_kl(sched):
    """Hybrid loss: vb = KL(true posterior || model Gaussian) in bits/dim, times T/1000."""
    x0, eps = _tiny_case(sched)
    t = torch.tensor([1, 250, 900])
    pred = torch.zeros_like(x0) + 0.25
    v = torch.linspace(-1, 1, x0.numel(), dtype=torch.float64).view_as(x0)
    terms = training_loss(lambda x, ts: torch.cat([pred, v], 1), x0, t, eps, sched, "x0", "learned_range")
    xt = q_sample(x0, t, eps, sched)
    for b in range(3):
        tb = int(t[b])
        true_mean, true_var = _bayes_posterior(x0[b], xt[b], tb, sched)
        model_mean, _ = _bayes_posterior(pred[b], xt[b], tb, sched)
        frac = (v[b] + 1) / 2
        log_var = frac * sched.betas[tb].log() + (1 - frac) * sched.posterior_variance[tb].log()
        kl = torch.distributions.kl_divergence(
            torch.distributions.Normal(true_mean, true_var.sqrt().expand_as(true_mean)),
            torch.distributions.Normal(model_mean, (0.5 * log_var).exp()),
        )
        expected = kl.mean().item() / math.log(2) * 1024 / 1000
        assert terms["vb"][b].item() == pytest.approx(expected, rel=1e-8)
    assert terms["mse"][0].item() == pytest.approx(((x0[0] - 0.25) ** 2).mean().item())
    assert torch.allclose(terms["loss"], terms["mse"] + terms["vb"])


def test_vb_term_at_t0_is_decoder_nll(sched):
    x0, eps = _tiny_case(sched, seed=4)
    t = torch.zeros(3, dtype=torch.long)
    out = torch.cat([x0, torch.zeros_like(x0)], 1)
    xt = q_sample(x0, t, eps, sched)
    vb = vb_terms_bpd(out, x0, xt, t, sched, "x0", "learned_range")
    pred = interpret_output(out, xt, t, sched, "x0", "learned_range", clip_x0=False)
    nll = -discretized_gaussian_log_likelihood(x0, pred.mean, 0.5 * pred.log_var).mean(dim=(1, 2)) / math.log(2)
    assert torch.allclose(vb, nll)


def test_vb_gradient_stops_at_the_mean(sched):
    x0, eps = _tiny_case(sched, seed=5)
    t = torch.tensor([10, 500, 1000])
    pred = torch.full_like(x0, 0.1, requires_grad=True)
    v = torch.zeros_like(x0, requires_grad=True)
    terms = training_loss(lambda x, ts: torch.cat([pred, v], 1), x0, t, eps, sched, "x0", "learned_range")
    terms["vb"].sum().backward()
    assert pred.grad is None or pred.grad.abs().max().item() == 0.0
    assert v.grad.abs().max().item() > 0
    assert torch.isfinite(terms["loss"]).all()


def test_training_loss_passes_original_timesteps(sched):
    r = respace(sched, 10)
    seen = []
    x0, eps = _tiny_case(sched)
    training_loss(lambda x, ts: seen.append(ts.clone()) or x0, x0, torch.tensor([0, 5, 9]), eps, r)
    assert seen[0].tolist() == r.timesteps[[0, 5, 9]].tolist()


def test_training_loss_mask_excludes_elements(sched):
    x0, eps = _tiny_case(sched)
    t = torch.tensor([3, 4, 5])
    mask = torch.ones(3, 1, 4, dtype=torch.float64)
    mask[..., 2:] = 0
    pred = x0.clone()
    pred[..., 2:] += 100.0  # errors only where masked out
    assert training_loss(lambda x, ts: pred, x0, t, eps, sched, mask=mask)["loss"].abs().max() < 1e-12
    with pytest.raises(ValueError, match="does not match x0"):
        training_loss(lambda x, ts: pred[:, :2], x0, t, eps, sched)
