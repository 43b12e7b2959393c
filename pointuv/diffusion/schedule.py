"""Noise schedules: beta sequences, the derived DDPM quantities, timestep respacing, and the
rule that picks the chain a sampler runs (`sampling_schedule`).

A `Schedule` holds every per-step constant the forward process, the posteriors and the
samplers need, as float64 tensors indexed by *schedule index* i = 0..n-1. For the training
schedule i equals the timestep t; a respaced schedule (`respace`) keeps a subset of the
original steps, and `Schedule.timesteps[i]` is the original t of entry i, which is what a
network is always shown.

Formulas: Ho et al. 2020 (DDPM) eqs. 4, 6, 7; Nichol & Dhariwal 2021 (improved DDPM) eq. 17
for the cosine schedule and section 4 / `space_timesteps` for respacing.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Sequence

import torch

from pointuv.config import DiffusionConfig
from pointuv.errors import SettingError

SCHEDULES = ("cosine", "linear")


def cosine_alpha_bar(t: torch.Tensor | float) -> torch.Tensor:
    """alpha_bar(t) = cos^2(((t + 0.008) / 1.008) * pi / 2) for t in [0, 1] (improved DDPM eq. 17)."""
    t = torch.as_tensor(t, dtype=torch.float64)
    return torch.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2


def cosine_betas(T: int = 1024, max_beta: float = 0.999) -> torch.Tensor:
    """Cosine schedule: beta_i = min(1 - alpha_bar((i+1)/T) / alpha_bar(i/T), max_beta).

    Returns:
        (T,) float64 betas in (0, max_beta]. Capping keeps the last steps from being
        singular (alpha_bar(1) = 0 exactly, which would make beta_T = 1).
    """
    if T < 1:
        raise SettingError(f"cosine_betas: T={T} must be >= 1")
    if not 0.0 < max_beta < 1.0:
        raise SettingError(f"cosine_betas: max_beta={max_beta} must be in (0, 1)")
    i = torch.arange(T, dtype=torch.float64)
    betas = 1.0 - cosine_alpha_bar((i + 1) / T) / cosine_alpha_bar(i / T)
    return betas.clamp(max=max_beta)


def linear_betas(T: int = 1000, start: float = 1e-4, end: float = 0.02) -> torch.Tensor:
    """DDPM's linear schedule (Ho et al. 2020): (T,) float64 from `start` to `end`."""
    if T < 1:
        raise SettingError(f"linear_betas: T={T} must be >= 1")
    if not 0.0 < start <= end < 1.0:
        raise SettingError(f"linear_betas: need 0 < start <= end < 1, got start={start}, end={end}")
    return torch.linspace(start, end, T, dtype=torch.float64)


@dataclass(frozen=True, eq=False)  # tensor fields: compare explicitly, hash by identity
class Schedule:
    """Per-step DDPM constants, all (n,) float64 on the CPU (`to_dtype` rounds them), indexed by schedule index i.

    Attributes:
        betas: beta_i of this (possibly respaced) chain.
        alphas: 1 - beta_i.
        alphas_cumprod: alpha_bar_i, the marginal q(x_i | x_0) = N(sqrt(abar) x0, (1 - abar) I).
        alphas_cumprod_prev: alpha_bar_{i-1}, with alpha_bar_{-1} = 1.
        posterior_variance: beta_tilde_i = beta_i (1 - abar_{i-1}) / (1 - abar_i) (DDPM eq. 7).
        posterior_log_variance_clipped: log beta_tilde_i with entry 0 replaced by entry 1
            (beta_tilde_0 = 0; the sampler adds no noise there).
        posterior_mean_coef1: coefficient of x_0 in the posterior mean, sqrt(abar_{i-1}) beta_i / (1 - abar_i).
        posterior_mean_coef2: coefficient of x_i, sqrt(alpha_i) (1 - abar_{i-1}) / (1 - abar_i).
        timesteps: (n,) int64, the original training timestep of each entry (0..T-1).
        num_train_timesteps: T of the training chain the entries come from.
    """

    betas: torch.Tensor
    alphas: torch.Tensor
    alphas_cumprod: torch.Tensor
    alphas_cumprod_prev: torch.Tensor
    posterior_variance: torch.Tensor
    posterior_log_variance_clipped: torch.Tensor
    posterior_mean_coef1: torch.Tensor
    posterior_mean_coef2: torch.Tensor
    timesteps: torch.Tensor
    num_train_timesteps: int

    @property
    def num_steps(self) -> int:
        """Number of entries n (reverse steps a sampler takes over this schedule)."""
        return int(self.betas.shape[0])

    def __len__(self) -> int:
        return self.num_steps

    def to_dtype(self, dtype: torch.dtype) -> "Schedule":
        """The same chain with every float constant held in `dtype` (rounded once).

        `Schedule.to_dtype(torch.float32)` is the authors' fine schedule: their constants are
        computed in float64 and stored as float32 buffers. (A sampler casts each constant to
        the state's dtype when it uses it, so this changes a float32 chain only where a
        constant is combined in float64 before that cast.)
        """
        if dtype == torch.float64:
            return self
        return dataclasses.replace(
            self,
            **{
                f.name: getattr(self, f.name).to(dtype)
                for f in dataclasses.fields(self)
                if isinstance(getattr(self, f.name), torch.Tensor) and getattr(self, f.name).is_floating_point()
            },
        )

    @staticmethod
    def from_betas(
        betas: torch.Tensor,
        alphas_cumprod: torch.Tensor | None = None,
        timesteps: torch.Tensor | None = None,
        num_train_timesteps: int | None = None,
    ) -> "Schedule":
        """Derive every constant from `betas` (n,).

        `alphas_cumprod` may be given so that a respaced chain keeps the original marginals
        bit for bit instead of re-accumulating a product (which rounds differently).
        """
        betas = torch.as_tensor(betas, dtype=torch.float64).flatten()
        if betas.numel() == 0:
            raise SettingError("Schedule: empty beta sequence")
        if not bool(((betas > 0) & (betas < 1)).all()):
            raise SettingError("Schedule: every beta must be in (0, 1)")
        alphas = 1.0 - betas
        abar = (
            torch.cumprod(alphas, 0) if alphas_cumprod is None else torch.as_tensor(alphas_cumprod, dtype=torch.float64)
        )
        abar_prev = torch.cat([abar.new_ones(1), abar[:-1]])
        post_var = betas * (1.0 - abar_prev) / (1.0 - abar)
        # Entry 0 is 0 (x_0 is known given x_1 and x_0); log of it is -inf, so borrow entry 1.
        post_log_var = torch.log(torch.cat([post_var[1:2], post_var[1:]])) if len(betas) > 1 else torch.log(betas)
        n = betas.shape[0]
        return Schedule(
            betas=betas,
            alphas=alphas,
            alphas_cumprod=abar,
            alphas_cumprod_prev=abar_prev,
            posterior_variance=post_var,
            posterior_log_variance_clipped=post_log_var,
            posterior_mean_coef1=betas * torch.sqrt(abar_prev) / (1.0 - abar),
            posterior_mean_coef2=(1.0 - abar_prev) * torch.sqrt(alphas) / (1.0 - abar),
            timesteps=torch.arange(n, dtype=torch.long)
            if timesteps is None
            else torch.as_tensor(timesteps, dtype=torch.long),
            num_train_timesteps=n if num_train_timesteps is None else int(num_train_timesteps),
        )

    @staticmethod
    def from_config(cfg: DiffusionConfig) -> "Schedule":
        """The training schedule described by a `DiffusionConfig` (steps, schedule, betas)."""
        if cfg.schedule == "cosine":
            betas = cosine_betas(cfg.steps, cfg.max_beta)
        elif cfg.schedule == "linear":
            betas = linear_betas(cfg.steps, cfg.beta_start, cfg.beta_end)
        else:
            raise SettingError(f"diffusion.schedule={cfg.schedule!r}: expected one of {', '.join(SCHEDULES)}")
        return Schedule.from_betas(betas)


def space_timesteps(num_timesteps: int, section_counts: int | Sequence[int]) -> list[int]:
    """Schedule indices to keep, improved-diffusion's `space_timesteps`.

    The chain is cut into len(section_counts) equal sections and section k keeps
    section_counts[k] evenly spaced steps, always its first and its last. An int keeps that
    many steps over the whole chain (first and last included).

    Returns:
        Sorted list of kept indices in [0, num_timesteps).
    """
    counts = [section_counts] if isinstance(section_counts, int) else list(section_counts)
    if not counts or any(c < 1 for c in counts):
        raise SettingError(f"respace: step counts must be >= 1, got {section_counts!r}")
    size_per, extra = divmod(num_timesteps, len(counts))
    kept: list[int] = []
    start = 0
    for k, count in enumerate(counts):
        size = size_per + (1 if k < extra else 0)
        if count > size:
            raise SettingError(
                f"respace: cannot take {count} steps from a section of {size} (of {num_timesteps} steps)"
            )
        stride = 1.0 if count <= 1 else (size - 1) / (count - 1)
        kept.extend(start + round(stride * j) for j in range(count))
        start += size
    return sorted(set(kept))


def respace(schedule: Schedule, n_steps: int | Sequence[int]) -> Schedule:
    """A shorter chain over a subset of `schedule`'s steps with the same marginals.

    beta'_j = 1 - abar_{k_j} / abar_{k_{j-1}} over the kept indices k_j, so alpha_bar of the
    new chain equals alpha_bar of the old one at every kept step (improved DDPM section 4).
    Where kept steps are consecutive the quotient is beta_{k_j} itself, and the original
    value is reused so that respacing with every step returns the original chain exactly.

    Args:
        schedule: any schedule (respacing a respaced schedule composes).
        n_steps: number of steps to keep (int), or per-section counts as in improved-diffusion.

    Returns:
        A `Schedule` whose `timesteps` are the original training timesteps of the kept steps.
    """
    kept = torch.tensor(space_timesteps(schedule.num_steps, n_steps), dtype=torch.long)
    abar = schedule.alphas_cumprod[kept]
    abar_prev = torch.cat([abar.new_ones(1), abar[:-1]])
    betas = 1.0 - abar / abar_prev
    consecutive = torch.cat([kept[:1] == 0, kept[1:] == kept[:-1] + 1])
    betas = torch.where(consecutive, schedule.betas[kept], betas)
    return Schedule.from_betas(
        betas,
        alphas_cumprod=abar,
        timesteps=schedule.timesteps[kept],
        num_train_timesteps=schedule.num_train_timesteps,
    )


def sampling_schedule(cfg: DiffusionConfig, sample_steps: int | None = None, full: Schedule | None = None) -> Schedule:
    """The chain a sampler runs: the training schedule of `cfg`, respaced to `sample_steps`.

    The one rule every sampler of the suite uses (coarse, fine, the baselines): `sample_steps`
    (default `cfg.sample_steps`) equal to the training T gives the full chain itself (the
    paper's 1024 ancestral steps), fewer gives `respace(full, sample_steps)`.

    Args:
        cfg: the stage's diffusion settings.
        sample_steps: reverse steps; None = `cfg.sample_steps`.
        full: the training schedule of `cfg` if the caller already built it (saves rebuilding).

    Raises:
        SettingError: sample_steps outside [1, T], naming both.
    """
    full = Schedule.from_config(cfg) if full is None else full
    n = cfg.sample_steps if sample_steps is None else int(sample_steps)
    if not 1 <= n <= full.num_steps:
        raise SettingError(f"sample_steps={n} must be in [1, {full.num_steps}] (diffusion.steps)")
    return full if n == full.num_steps else respace(full, n)
