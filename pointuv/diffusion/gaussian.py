"""Gaussian diffusion as pure functions: forward process, posteriors, model-output
interpretation, likelihood terms and the training loss.

Conventions used by every function here:
    - tensors are (B, C, ...) in any layout (points (B, C, N), images (B, C, H, W)); the
      channel axis is 1; computation follows the input dtype and device;
    - `t` is a (B,) int64 tensor of *schedule indices* into `schedule` (for the training
      schedule these are the timesteps themselves; a network is always shown the original
      timestep `schedule.timesteps[t]`);
    - `scale` is the input scaling of Chen 2023 ("On the importance of noise scheduling"):
      the chain runs on y_0 = scale * x_0, while networks predict the unscaled x_0.

Equations: DDPM (Ho et al. 2020) eqs. 4, 6, 7, 12; improved DDPM (Nichol & Dhariwal 2021)
eqs. 13-16 (learned-range variance and the hybrid loss); the paper's supplement eq. 7 (x0 loss).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

from pointuv.diffusion.schedule import Schedule
from pointuv.errors import SettingError

PARAMETERIZATIONS = ("x0", "eps")
VARIANCES = ("beta", "beta_tilde", "learned_range")

ModelFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _check(parameterization: str, variance: str) -> None:
    if parameterization not in PARAMETERIZATIONS:
        raise SettingError(f"parameterization={parameterization!r}: expected one of {', '.join(PARAMETERIZATIONS)}")
    if variance not in VARIANCES:
        raise SettingError(f"variance={variance!r}: expected one of {', '.join(VARIANCES)}")


def extract(arr: torch.Tensor, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """arr[t] as (B, 1, ..., 1) in `like`'s dtype and device, for broadcasting against `like`."""
    out = arr.to(like.device)[t.to(like.device)].to(like.dtype)
    return out.reshape(t.shape[0], *([1] * (like.dim() - 1)))


def mean_flat(x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean over all non-batch axes: (B,). With `mask` (broadcastable to x, 1 = counted),
    a masked mean over the counted elements."""
    if mask is None:
        return x.mean(dim=tuple(range(1, x.dim())))
    m = mask.to(x.dtype).expand_as(x)
    dims = tuple(range(1, x.dim()))
    return (x * m).sum(dim=dims) / m.sum(dim=dims).clamp_min(1.0)


def unit_std(x: torch.Tensor) -> torch.Tensor:
    """x / std(x) per sample: (B, ...) with unit (unbiased) standard deviation over each
    sample's non-batch elements, as `x.std(axis=(1, 2, 3))` in the authors' code.

    The fine stage's noise scaling (Chen 2023) as the authors apply it: to the network input in
    training, and to the network input (ours) or the chain state itself (theirs) in sampling
    (docs/samplers.md, "renormalise").
    """
    return x / x.std(dim=tuple(range(1, x.dim())), keepdim=True)


# --------------------------------------------------------------------------- forward process


def q_sample(
    x0: torch.Tensor, t: torch.Tensor, eps: torch.Tensor, schedule: Schedule, scale: float = 1.0
) -> torch.Tensor:
    """x_t = sqrt(abar_t) * scale * x0 + sqrt(1 - abar_t) * eps (DDPM eq. 4; Chen 2023 scaling).

    Args:
        x0: (B, C, ...) clean data (colours in [-1, 1]).
        t: (B,) int64 schedule indices.
        eps: (B, C, ...) standard normal noise.
    """
    abar = extract(schedule.alphas_cumprod, t, x0)
    return abar.sqrt() * (scale * x0) + (1.0 - abar).sqrt() * eps


def q_posterior(
    x0: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor, schedule: Schedule
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """q(x_{t-1} | x_t, x_0) = N(mean, var) (DDPM eqs. 6-7).

    `x0` is in the chain's space (already multiplied by `scale` if the chain is scaled).

    Returns:
        (mean (B, C, ...), var (B, 1, ...), log_var (B, 1, ...)); log_var is the clipped one
        (entry 0 borrows entry 1, see `Schedule.posterior_log_variance_clipped`).
    """
    mean = extract(schedule.posterior_mean_coef1, t, x_t) * x0 + extract(schedule.posterior_mean_coef2, t, x_t) * x_t
    return mean, extract(schedule.posterior_variance, t, x_t), extract(schedule.posterior_log_variance_clipped, t, x_t)


def predict_x0_from_eps(x_t: torch.Tensor, t: torch.Tensor, eps: torch.Tensor, schedule: Schedule) -> torch.Tensor:
    """x0 = (x_t - sqrt(1 - abar) eps) / sqrt(abar), in the chain's (scaled) space."""
    abar = extract(schedule.alphas_cumprod, t, x_t)
    return (x_t - (1.0 - abar).sqrt() * eps) / abar.sqrt()


def predict_eps_from_x0(x_t: torch.Tensor, t: torch.Tensor, x0: torch.Tensor, schedule: Schedule) -> torch.Tensor:
    """eps = (x_t - sqrt(abar) x0) / sqrt(1 - abar), with x0 in the chain's (scaled) space."""
    abar = extract(schedule.alphas_cumprod, t, x_t)
    return (x_t - abar.sqrt() * x0) / (1.0 - abar).sqrt()


# --------------------------------------------------------------------------- reverse process


@dataclass(frozen=True, eq=False)  # tensor fields: compare explicitly, hash by identity
class ModelPrediction:
    """The reverse-step distribution p(x_{t-1} | x_t) a network output implies.

    Attributes:
        mean: (B, C, ...) posterior mean given the predicted x0.
        var: (B, 1 or C, ...) variance sigma_t^2.
        log_var: log of `var`, same shape.
        pred_x0: (B, C, ...) predicted clean data, unscaled (data space, clipped if asked).
        pred: (B, C, ...) the raw prediction channels (x0 or eps), variance channels removed.
    """

    mean: torch.Tensor
    var: torch.Tensor
    log_var: torch.Tensor
    pred_x0: torch.Tensor
    pred: torch.Tensor


def split_learned_range(output: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Split a 2C-channel output into (prediction (B, C, ...), v (B, C, ...))."""
    if output.shape[1] % 2:
        raise ValueError(f"learned_range variance needs 2C output channels, got {output.shape[1]}")
    return output.chunk(2, dim=1)


def model_variance(
    variance: str, t: torch.Tensor, x_t: torch.Tensor, schedule: Schedule, v: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """sigma_t^2 and its log for a variance choice.

    "beta": sigma^2 = beta_t (the paper's choice; DDPM "fixed large"; entry 0 uses
    beta_tilde_1 as improved-diffusion does, which matters only for the t = 0 likelihood);
    "beta_tilde": the posterior variance; "learned_range": exp(f log beta_t + (1 - f) log beta_tilde_t)
    with f = (v + 1) / 2 and v the network's extra channels (improved DDPM eq. 15).
    """
    if variance == "learned_range":
        if v is None:
            raise ValueError("learned_range variance needs the network's variance channels v")
        min_log = extract(schedule.posterior_log_variance_clipped, t, x_t)
        max_log = extract(torch.log(schedule.betas), t, x_t)
        frac = (v + 1.0) / 2.0
        log_var = frac * max_log + (1.0 - frac) * min_log
        return log_var.exp(), log_var
    if variance == "beta":
        var_arr = (
            torch.cat([schedule.posterior_variance[1:2], schedule.betas[1:]])
            if schedule.num_steps > 1
            else schedule.betas
        )
        var = extract(var_arr, t, x_t)
        return var, extract(torch.log(var_arr), t, x_t)
    if variance == "beta_tilde":
        return extract(schedule.posterior_variance, t, x_t), extract(schedule.posterior_log_variance_clipped, t, x_t)
    raise SettingError(f"variance={variance!r}: expected one of {', '.join(VARIANCES)}")


def interpret_output(
    output: torch.Tensor,
    x_t: torch.Tensor,
    t: torch.Tensor,
    schedule: Schedule,
    parameterization: str = "x0",
    variance: str = "beta",
    clip_x0: bool = True,
    scale: float = 1.0,
) -> ModelPrediction:
    """Turn a network output into the reverse-step Gaussian (improved-diffusion p_mean_variance).

    Args:
        output: (B, C, ...) prediction, or (B, 2C, ...) [prediction, v] for "learned_range".
        x_t: (B, C, ...) current state of the chain.
        t: (B,) int64 schedule indices.
        parameterization: "x0" (the paper) or "eps".
        clip_x0: clamp the predicted x0 to [-1, 1] (data range) before the posterior.
        scale: Chen 2023 input scale of the chain (1 = none).
    """
    _check(parameterization, variance)
    v = None
    if variance == "learned_range":
        pred, v = split_learned_range(output)
    else:
        pred = output
    if pred.shape != x_t.shape:
        raise ValueError(
            f"model output {tuple(output.shape)} does not match x_t {tuple(x_t.shape)} for variance={variance!r}"
        )
    var, log_var = model_variance(variance, t, x_t, schedule, v)
    x0 = pred if parameterization == "x0" else predict_x0_from_eps(x_t, t, pred, schedule) / scale
    if clip_x0:
        x0 = x0.clamp(-1.0, 1.0)
    mean, _, _ = q_posterior(scale * x0, x_t, t, schedule)
    return ModelPrediction(mean=mean, var=var, log_var=log_var, pred_x0=x0, pred=pred)


# --------------------------------------------------------------------------- likelihood terms


def normal_kl(mean1: torch.Tensor, logvar1: torch.Tensor, mean2: torch.Tensor, logvar2: torch.Tensor) -> torch.Tensor:
    """Elementwise KL(N(mean1, exp(logvar1)) || N(mean2, exp(logvar2))) in nats (broadcasting)."""
    return 0.5 * (-1.0 + logvar2 - logvar1 + torch.exp(logvar1 - logvar2) + (mean1 - mean2) ** 2 * torch.exp(-logvar2))


def discretized_gaussian_log_likelihood(
    x: torch.Tensor, means: torch.Tensor, log_scales: torch.Tensor, bin_width: float = 2.0 / 255.0
) -> torch.Tensor:
    """Elementwise log-likelihood of data in [-1, 1] quantised to bins of `bin_width` (DDPM L_0).

    The end bins extend to -inf / +inf (PixelCNN++ / DDPM convention); the normal CDF is exact
    (`torch.special.ndtr`) rather than the tanh approximation of the reference code.

    Args:
        x: (B, C, ...) targets in [-1, 1]; means, log_scales: broadcastable (log standard deviation).
    Returns:
        log-probabilities in nats, x's shape.
    """
    centred = x - means
    inv_std = torch.exp(-log_scales)
    cdf_plus = torch.special.ndtr(inv_std * (centred + bin_width / 2))
    cdf_min = torch.special.ndtr(inv_std * (centred - bin_width / 2))
    log_cdf_plus = torch.log(cdf_plus.clamp(min=1e-12))
    log_one_minus_cdf_min = torch.log((1.0 - cdf_min).clamp(min=1e-12))
    log_delta = torch.log((cdf_plus - cdf_min).clamp(min=1e-12))
    return torch.where(x < -0.999, log_cdf_plus, torch.where(x > 0.999, log_one_minus_cdf_min, log_delta))


def vb_terms_bpd(
    output: torch.Tensor,
    x0: torch.Tensor,
    x_t: torch.Tensor,
    t: torch.Tensor,
    schedule: Schedule,
    parameterization: str,
    variance: str,
    scale: float = 1.0,
    mask: torch.Tensor | None = None,
    t0_term: bool = True,
) -> torch.Tensor:
    """Per-sample variational-bound term in bits per dimension (improved-diffusion _vb_terms_bpd).

    L_{t-1} = KL(q(x_{t-1} | x_t, x_0) || p(x_{t-1} | x_t)) for t > 0, and the decoder NLL
    -log p(x_0 | x_1) at t = 0 (0 there when not `t0_term`, the authors' coarse loss). No
    clipping of x0 (as in training there).

    Returns:
        (B,) float.
    """
    pred = interpret_output(output, x_t, t, schedule, parameterization, variance, clip_x0=False, scale=scale)
    true_mean, _, true_log_var = q_posterior(scale * x0, x_t, t, schedule)
    kl = mean_flat(normal_kl(true_mean, true_log_var, pred.mean, pred.log_var), mask) / math.log(2.0)
    # The decoder sees the chain's y_0 = scale * x0; with scale = 1 this is DDPM's L_0.
    nll = -mean_flat(discretized_gaussian_log_likelihood(scale * x0, pred.mean, 0.5 * pred.log_var), mask) / math.log(
        2.0
    )
    return torch.where(t.to(kl.device) == 0, nll if t0_term else torch.zeros_like(nll), kl)


# --------------------------------------------------------------------------- training


def training_loss(
    model_fn: ModelFn,
    x0: torch.Tensor,
    t: torch.Tensor,
    eps: torch.Tensor,
    schedule: Schedule,
    parameterization: str = "x0",
    variance: str = "beta",
    *,
    scale: float = 1.0,
    mask: torch.Tensor | None = None,
    vb_terms: str = "rescaled",
) -> dict[str, torch.Tensor]:
    """Denoising loss for one batch (paper supplement eq. 7; improved DDPM hybrid loss).

    mse = ||target - prediction||^2 averaged per sample, target = x0 (unscaled) or eps.
    With variance "learned_range", adds vb = L_vlb term with the mean's gradient stopped
    (only the variance channels learn from it); loss = mse + vb. `vb_terms` "rescaled": vb
    scaled by T / 1000 as improved-diffusion's RESCALED_MSE does, with the t = 0 decoder NLL;
    "authors": their coarse loss (improved-diffusion's MSE loss type with the t = 0 term
    zeroed): vb unscaled, 0 at t = 0.

    Args:
        model_fn: (x_t (B, C, ...), timesteps (B,) int64 ORIGINAL timesteps) -> output
            (B, C, ...), or (B, 2C, ...) for learned_range.
        x0: (B, C, ...) clean data in [-1, 1].
        t: (B,) int64 indices into `schedule` (normally the full training schedule).
        eps: (B, C, ...) standard normal noise.
        scale: Chen 2023 input scale; the network sees x_t and still predicts unscaled x0.
        mask: optional (B, 1 or C, ...) 0/1 weights; elements with 0 are excluded from both terms.

    Returns:
        dict of (B,) tensors: "loss", "mse", and "vb" when the variance is learned.
    """
    _check(parameterization, variance)
    if vb_terms not in ("rescaled", "authors"):
        raise SettingError(f"vb_terms={vb_terms!r}: expected 'rescaled' or 'authors'")
    x_t = q_sample(x0, t, eps, schedule, scale)
    output = model_fn(x_t, schedule.timesteps.to(t.device)[t])
    if variance == "learned_range":
        pred, v = split_learned_range(output)
    else:
        pred, v = output, None
    if pred.shape != x0.shape:
        raise ValueError(
            f"model output {tuple(output.shape)} does not match x0 {tuple(x0.shape)} for variance={variance!r}"
        )
    target = x0 if parameterization == "x0" else eps
    terms = {"mse": mean_flat((target - pred) ** 2, mask)}
    if v is not None:
        frozen = torch.cat([pred.detach(), v], dim=1)
        rescaled = vb_terms == "rescaled"
        vb = vb_terms_bpd(frozen, x0, x_t, t, schedule, parameterization, variance, scale, mask, t0_term=rescaled)
        terms["vb"] = vb * (schedule.num_steps / 1000.0) if rescaled else vb
        terms["loss"] = terms["mse"] + terms["vb"]
    else:
        terms["loss"] = terms["mse"]
    return terms
