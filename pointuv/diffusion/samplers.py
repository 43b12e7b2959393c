"""Reverse-process samplers as plain functions (ancestral DDPM and DDIM).

Every sampler takes

    model_fn(x_t, timesteps) -> output

with x_t (B, C, ...) the chain's state and `timesteps` a (B,) int64 tensor of ORIGINAL
training timesteps (`schedule.timesteps[i]`, in [0, T)), whatever schedule is sampled, so a
network never sees a respaced index and a wrapper can decide conditioning from t (the fine
stage's condition truncation: coarse map while t / T > t_c). Step i of n is also reported
to `callback`.

Randomness: `generators` holds one `torch.Generator` per sample, and every noise tensor of
sample b is drawn from generators[b] with that sample's own shape, so a sample depends only
on its seed, never on the batch it is drawn in.

A full schedule gives DDPM's 1024-step ancestral sampling (the paper's); `respace(schedule, n)`
gives the same sampler over n evenly spaced steps (improved DDPM section 4); which of the two a
stage runs is `pointuv.diffusion.schedule.sampling_schedule`.

Two ways of running a chain with Chen 2023's input scaling (docs/samplers.md, "renormalise"):
`scale=s` runs the chain on s * x0 and leaves normalising the network input to `model_fn`
(ours); `normalize_state=True` replaces the chain state itself by x_t / std(x_t) before every
step, and the posterior then uses the unscaled x0_hat (`scale=1`, the authors' fine sampler).
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import torch
from tqdm.auto import tqdm

from pointuv.diffusion.gaussian import ModelFn, extract, interpret_output, predict_eps_from_x0, unit_std
from pointuv.diffusion.schedule import Schedule
from pointuv.errors import SettingError

Callback = Callable[[dict[str, Any]], None]


def make_generators(seeds: Sequence[int], device: str | torch.device = "cpu") -> list[torch.Generator]:
    """One seeded `torch.Generator` per sample."""
    gens = []
    for s in seeds:
        g = torch.Generator(device=device)
        g.manual_seed(int(s))
        gens.append(g)
    return gens


def randn_like_per_sample(x: torch.Tensor, generators: Sequence[torch.Generator]) -> torch.Tensor:
    """Standard normal noise shaped like x (B, ...), row b drawn from generators[b].

    Noise is drawn in float32 on each generator's device and then moved to x's dtype and
    device, so it is the same whatever precision or device the model runs in.
    """
    if len(generators) != x.shape[0]:
        raise SettingError(f"need one generator per sample: got {len(generators)} for batch {x.shape[0]}")
    rows = [torch.randn(x.shape[1:], generator=g, device=g.device, dtype=torch.float32) for g in generators]
    return torch.stack(rows).to(device=x.device, dtype=x.dtype)


def _initial_noise(shape: Sequence[int], generators, x_T, device, dtype) -> torch.Tensor:
    if x_T is not None:
        if tuple(x_T.shape) != tuple(shape):
            raise SettingError(f"x_T has shape {tuple(x_T.shape)}, expected {tuple(shape)}")
        return x_T.to(device=device, dtype=dtype)
    return randn_like_per_sample(torch.empty(shape, device=device, dtype=dtype), generators)


def _steps(n: int, progress: bool, desc: str):
    it = range(n - 1, -1, -1)
    return tqdm(it, total=n, desc=desc, leave=False) if progress else it


@torch.no_grad()
def sample_ancestral(
    model_fn: ModelFn,
    shape: Sequence[int],
    schedule: Schedule,
    *,
    generators: Sequence[torch.Generator],
    parameterization: str = "x0",
    variance: str = "beta",
    clip_x0: bool = True,
    scale: float = 1.0,
    normalize_state: bool = False,
    callback: Callback | None = None,
    progress: bool = False,
    x_T: torch.Tensor | None = None,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Ancestral sampling x_{t-1} = mu(x_t, x0_hat) + sigma_t z (paper supplement eq. 9; DDPM Alg. 2).

    Args:
        model_fn: see the module docstring; returns (B, C, ...) or (B, 2C, ...) for learned_range.
        shape: (B, C, ...) of the samples.
        schedule: full training schedule, or `respace(schedule, n)`.
        generators: B generators (`make_generators(seeds)`).
        parameterization: "x0" | "eps" — what the network predicts.
        variance: "beta" (sigma^2 = beta_t, the paper) | "beta_tilde" | "learned_range".
        clip_x0: clamp x0_hat to [-1, 1] at every step.
        scale: Chen 2023 input scale of the chain; the result is returned unscaled.
        normalize_state: replace the state x_t by `unit_std(x_t)` before every step (the
            authors' fine sampler; use with scale=1). model_fn then sees the normalised state.
        callback: called after every step with {"i": steps remaining index (n-1 .. 0), "n": n,
            "t": (B,) original timesteps, "x": x_{t-1}, "pred_x0": x0_hat (data space)}.
        x_T: optional starting noise (B, C, ...) instead of drawing it from the generators.

    Returns:
        (B, C, ...) samples in data space (x0 scale, [-1, 1] when clip_x0), `dtype` on `device`.
    """
    x = _initial_noise(shape, generators, x_T, device, dtype)
    n = schedule.num_steps
    for i in _steps(n, progress, "ancestral"):
        if normalize_state:
            x = unit_std(x)
        t = torch.full((shape[0],), i, dtype=torch.long, device=device)
        ts = schedule.timesteps.to(device)[t]
        pred = interpret_output(model_fn(x, ts), x, t, schedule, parameterization, variance, clip_x0, scale)
        if i > 0:
            x = pred.mean + torch.exp(0.5 * pred.log_var) * randn_like_per_sample(x, generators)
        else:
            x = pred.mean
        if callback is not None:
            callback({"i": i, "n": n, "t": ts, "x": x, "pred_x0": pred.pred_x0})
    # At index 0 the posterior mean is exactly scale * x0_hat (coef1 = 1, coef2 = 0).
    return x / scale if scale != 1.0 else x


@torch.no_grad()
def sample_ddim(
    model_fn: ModelFn,
    shape: Sequence[int],
    schedule: Schedule,
    *,
    generators: Sequence[torch.Generator],
    eta: float = 0.0,
    parameterization: str = "x0",
    variance: str = "beta",
    clip_x0: bool = True,
    scale: float = 1.0,
    normalize_state: bool = False,
    callback: Callback | None = None,
    progress: bool = False,
    x_T: torch.Tensor | None = None,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """DDIM sampling (Song et al. 2021, eq. 12), normally over `respace(schedule, n)`.

    eta = 0 is deterministic given x_T; eta = 1 matches the ancestral sampler with
    sigma^2 = beta_tilde. With variance "learned_range" the variance channels are ignored.
    Arguments and return value as `sample_ancestral`.
    """
    x = _initial_noise(shape, generators, x_T, device, dtype)
    n = schedule.num_steps
    for i in _steps(n, progress, "ddim"):
        if normalize_state:
            x = unit_std(x)
        t = torch.full((shape[0],), i, dtype=torch.long, device=device)
        ts = schedule.timesteps.to(device)[t]
        pred = interpret_output(model_fn(x, ts), x, t, schedule, parameterization, variance, clip_x0, scale)
        y0 = scale * pred.pred_x0
        eps = predict_eps_from_x0(x, t, y0, schedule)
        abar = extract(schedule.alphas_cumprod, t, x)
        abar_prev = extract(schedule.alphas_cumprod_prev, t, x)
        sigma = eta * torch.sqrt((1 - abar_prev) / (1 - abar)) * torch.sqrt(1 - abar / abar_prev)
        x = abar_prev.sqrt() * y0 + torch.sqrt((1 - abar_prev - sigma**2).clamp_min(0.0)) * eps
        if i > 0 and eta > 0:
            x = x + sigma * randn_like_per_sample(x, generators)
        if callback is not None:
            callback({"i": i, "n": n, "t": ts, "x": x, "pred_x0": pred.pred_x0})
    return x / scale if scale != 1.0 else x
