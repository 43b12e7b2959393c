"""Fine stage of Point-UV (paper section 3.2): UV diffusion with hybrid conditions.

Training (`fine_training_loss`, supplement Algorithm 2):
    - x0 is the GT texture in [-1, 1]; t ~ U{0, ..., T-1}; eps ~ N(0, I);
    - noise scaling (Chen 2023) as in the authors' code: x_t = sqrt(abar) * 0.7 * x0 +
      sqrt(1 - abar) * eps, and the network sees x_t divided by its per-sample standard
      deviation; it still predicts the unscaled x0;
    - hybrid condition: the smooth map is always given, the coarse map is kept with
      probability p_hybrid (0.3) per sample (`hybrid_drop: batch`, the authors': one draw for
      the whole batch) and zeroed otherwise. Training coarse maps are simulated from the GT
      (the shape's K FPS points with their GT colours, KNN-interpolated to every texel), or,
      with `coarse_source: release` (the authors'), their released coarse maps where a shape
      has one; cached per shape, with their smooth maps;
    - loss = MSE(x0_hat, x0) over every texel (unmasked, as in the paper and the authors'
      code, whose GT textures are dilated outside the charts; `FineConfig.loss_mask` restricts
      it to the charts) + render_loss_weight * L_render (`pointuv.stages.render_loss`).

Sampling (`sample_fine`, supplement Algorithm 3): ancestral (or DDIM) sampling over the full
or a respaced schedule with condition truncation: the coarse map conditions the network only
while the original timestep t satisfies t >= (1 - t_c) * T, i.e. during the first t_c
fraction of the reverse process (the noisiest steps), and is zeroed afterwards; the smooth
map conditions every step. t_c = 0 never shows the coarse map, t_c = 1 always does. (The
supplement's Algorithm 3 writes the test as t / T > t_c; the authors' code and the paper's
Fig. 7 axis, "percentage of time points when the coarse texture image is conditioned", use
the convention here.)

How a reverse step treats the noise scaling, the variance, the x0 clamp, the coarse map off the
charts and the finished texture is the stage's sampler semantics (`FineConfig.sampler`, resolved
by `pointuv.stages.sampling.fine_sampling`; the table is docs/samplers.md). The "pointuv" preset
runs the chain on the scaled data 0.7 * x0 (`scale=cfg.noise_scale`), shows the network
x_t / std(x_t) (the same distribution as in training), uses sigma^2 = beta_t (the paper's text)
and clamps x0_hat; the "authors" preset reproduces their released sampler: the chain state
itself is divided by its std before every step, the posterior takes the unscaled x0_hat,
sigma^2 = beta_tilde, no clamp, the coarse map is -1 off the charts, the sampled texture
is masked and dilated once (`pointuv.render.deferred.mask_and_dilate`) and floored to its
8-bit levels, and the chain's constants are float32.

All colours handed in and out are in [0, 1]; the network works in [-1, 1].
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import nn

from pointuv.config import FineConfig
from pointuv.data.maps import simulate_coarse_map, smooth_map
from pointuv.data.shape import PreparedShape, load_coarse_release
from pointuv.diffusion.gaussian import training_loss, unit_std
from pointuv.diffusion.samplers import make_generators, sample_ancestral, sample_ddim
from pointuv.diffusion.schedule import Schedule, sampling_schedule
from pointuv.errors import InputDataError, SettingError
from pointuv.render.deferred import mask_and_dilate
from pointuv.stages.render_loss import RenderBank, rendering_loss
from pointuv.stages.sampling import coarse_condition, fine_sampling, texture_levels

SAMPLERS = ("ancestral", "ddim")


# --------------------------------------------------------------------------- tensors


def as_chw(image: np.ndarray | torch.Tensor, resolution: int, name: str) -> torch.Tensor:
    """An image as a (3, R, R) float32 tensor, from (R, R, 3) or (3, R, R), numpy or torch."""
    x = torch.as_tensor(np.asarray(image) if not torch.is_tensor(image) else image).float()
    if x.shape == (resolution, resolution, 3):
        x = x.permute(2, 0, 1)
    if x.shape != (3, resolution, resolution):
        raise InputDataError(
            f"{name}: expected (3, {resolution}, {resolution}) or ({resolution}, {resolution}, 3), got {tuple(x.shape)}"
        )
    return x.contiguous()


def to_signed(image01: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Condition map in [0, 1] -> [-1, 1], zero outside the chart mask (B or no batch axis)."""
    return (image01 * 2.0 - 1.0) * mask


def scale_input(x_t: torch.Tensor) -> torch.Tensor:
    """The network input of Chen 2023's input scaling: x_t / std(x_t) per sample.

    Args:
        x_t: (B, C, H, W) float.

    Returns:
        (B, C, H, W) with unit (unbiased) standard deviation over each sample's C*H*W values
        (`pointuv.diffusion.gaussian.unit_std`).
    """
    return unit_std(x_t)


def hybrid_keep(p_hybrid: float, generator: torch.Generator) -> bool:
    """Whether one training sample keeps its coarse map this step (probability p_hybrid)."""
    if not 0.0 <= p_hybrid <= 1.0:
        raise SettingError(f"p_hybrid={p_hybrid} must be in [0, 1]")
    return bool(torch.rand((), generator=generator) < p_hybrid)


def hybrid_keeps(cfg: FineConfig, generators: Sequence[torch.Generator]) -> torch.Tensor:
    """(B,) bool: which samples of a training batch keep their coarse map.

    `cfg.hybrid_drop` "sample": one draw per sample from its own generator; "batch" (the
    authors'): one draw, from the first sample's generator, kept or dropped for the whole batch
    (every generator still draws once, so the later draws of each sample do not depend on the
    choice). On several processes "batch" is a draw per process's part of the global batch.
    """
    draws = [hybrid_keep(cfg.p_hybrid, g) for g in generators]
    if cfg.hybrid_drop == "batch":
        draws = [draws[0]] * len(draws)
    elif cfg.hybrid_drop != "sample":
        raise SettingError(f"fine.hybrid_drop={cfg.hybrid_drop!r}: expected 'sample' or 'batch'")
    return torch.tensor(draws, dtype=torch.bool)


def coarse_active(timesteps: torch.Tensor, num_train_timesteps: int, t_c: float) -> torch.Tensor:
    """Condition truncation: (B,) bool, True where the coarse map conditions original timestep t.

    True iff t >= (1 - t_c) * T: the first t_c fraction of the reverse process (t runs from
    T - 1 down to 0). Exactly round-down(t_c * T) of the T timesteps are active when t_c * T
    is an integer.
    """
    if not 0.0 <= t_c <= 1.0:
        raise SettingError(f"t_c={t_c} must be in [0, 1]")
    return timesteps.double() >= (1.0 - t_c) * num_train_timesteps


def _check_diffusion(cfg: FineConfig) -> None:
    d = cfg.diffusion
    if d.parameterization != "x0":
        raise SettingError(
            f"fine.diffusion.parameterization={d.parameterization!r}: the fine stage predicts x0 "
            "(paper section 4.1; its rendering loss renders the prediction)"
        )
    if d.variance == "learned_range":
        raise SettingError(
            "fine.diffusion.variance='learned_range': the fine U-Net has no variance channels; use 'beta'"
        )


# --------------------------------------------------------------------------- conditions


def training_conditions(shape: PreparedShape) -> tuple[torch.Tensor, torch.Tensor]:
    """Simulated coarse map and its smooth map of a training shape (paper section 3.2).

    The coarse map KNN-interpolates (k = 3, 1/d^2) the GT colours of the shape's K FPS
    points to every valid texel; the smooth map replaces each 4-connected chart region by
    its mean coarse colour.

    Returns:
        (coarse_map, smooth_map): (3, R, R) float32 in [0, 1].
    """
    r = shape.resolution
    coarse = as_chw(simulate_coarse_map(shape, int(shape.points.shape[0])), r, f"{shape.shape_id}: coarse map")
    smooth = as_chw(smooth_map(coarse.permute(1, 2, 0).numpy(), shape.mask), r, f"{shape.shape_id}: smooth map")
    return coarse, smooth


def release_conditions(shape: PreparedShape) -> tuple[torch.Tensor, torch.Tensor]:
    """The authors' training conditions: their released coarse map of the shape
    (`coarse_release.png`, their `save_fpsuv_4096/<id>.png`) and its smooth map; a shape
    without one falls back to `training_conditions` (the prepare summary counts those).

    Returns:
        (coarse_map, smooth_map): (3, R, R) float32 in [0, 1].
    """
    released = None if shape.root is None else load_coarse_release(shape.root)
    if released is None:
        return training_conditions(shape)
    r = shape.resolution
    coarse = as_chw(released, r, f"{shape.shape_id}: released coarse map")
    smooth = as_chw(smooth_map(released, shape.mask), r, f"{shape.shape_id}: smooth map")
    return coarse, smooth


CONDITION_SOURCES = {"simulated": training_conditions, "release": release_conditions}


class ConditionCache:
    """Training coarse and smooth maps per shape, computed once (they never change).

    Keyed by (shape id, shape folder); an LRU of `max_shapes` entries (two R x R x 3 float32
    maps each: 6 MB at R = 512).
    """

    def __init__(
        self,
        max_shapes: int = 1024,
        fn: Callable[[PreparedShape], tuple[torch.Tensor, torch.Tensor]] = training_conditions,
    ):
        self.max_shapes, self.fn = max_shapes, fn
        self._maps: OrderedDict[tuple[str, str], tuple[torch.Tensor, torch.Tensor]] = OrderedDict()

    def __call__(self, shape: PreparedShape) -> tuple[torch.Tensor, torch.Tensor]:
        key = (shape.shape_id, str(shape.root))
        if key in self._maps:
            self._maps.move_to_end(key)
        else:
            self._maps[key] = self.fn(shape)
            while len(self._maps) > self.max_shapes:
                self._maps.popitem(last=False)
        return self._maps[key]


def _stack_shapes(shapes: Sequence[PreparedShape], source: str = "masked") -> tuple[torch.Tensor, torch.Tensor]:
    """(shape_map (B, 7, R, R), mask (B, 1, R, R)); every shape must share R. `source`:
    `FineConfig.shape_map` (`PreparedShape.shape_map`)."""
    res = {s.resolution for s in shapes}
    if len(res) != 1:
        raise InputDataError(f"fine stage: a batch needs one atlas resolution, got {sorted(res)}")
    return torch.stack([s.shape_map(source) for s in shapes]), torch.stack([s.mask_tensor() for s in shapes])


# --------------------------------------------------------------------------- training


def fine_training_loss(
    model: nn.Module,
    shapes: Sequence[PreparedShape],
    schedule: Schedule,
    cfg: FineConfig,
    generators: Sequence[torch.Generator],
    gbuffers: RenderBank | None = None,
    conditions: ConditionCache | None = None,
    cond: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Per-sample loss of one fine-stage training batch (supplement eqs. 8-10, Algorithm 2).

    Args:
        model: a `FineUNet` (`pointuv.models.unet.build_fine_unet(cfg)`), possibly DDP-wrapped,
            in train mode. Its dropout draws from the global torch RNG, which the training
            loop seeds per step.
        shapes: B prepared shapes with one atlas resolution R (R divisible by
            2 ** (len(cfg.channels) - 1)).
        schedule: the full training schedule (`Schedule.from_config(cfg.diffusion)`).
        cfg: the fine-stage config.
        generators: B CPU generators; generators[i] is the only randomness of sample i, drawn
            in this order: timestep, noise, hybrid keep/drop, rendering patches.
        gbuffers: the rendering-loss patch bank; None draws fresh views for this call (the
            paper's procedure: 4 full G-buffer casts per shape, slow). Unused when
            cfg.render_loss_weight == 0.
        conditions: cache of training coarse / smooth maps; None computes them for this call.
        cond: optional (B, cfg.cond_dim) external embedding (e.g. CLIP).

    Returns:
        (B,) float tensors: "loss" = mse + render_loss_weight * render (differentiable),
        "mse" and "render" (detached).
    """
    _check_diffusion(cfg)
    b = len(shapes)
    if len(generators) != b:
        raise ValueError(f"fine_training_loss: {len(generators)} generators for {b} shapes")
    device = next(model.parameters()).device
    shape_map, mask = (x.to(device) for x in _stack_shapes(shapes, cfg.shape_map))
    x0 = torch.stack([s.texture_tensor() for s in shapes]).to(device) * 2.0 - 1.0

    t = torch.cat([torch.randint(0, schedule.num_steps, (1,), generator=g) for g in generators]).to(device)
    eps = torch.stack([torch.randn(x0.shape[1:], generator=g) for g in generators]).to(device)
    keep = hybrid_keeps(cfg, generators).to(device)
    coarse = smooth = None
    if cfg.use_coarse or cfg.use_smooth:
        cache = conditions if conditions is not None else ConditionCache(fn=CONDITION_SOURCES[cfg.coarse_source])
        maps = [cache(s) for s in shapes]
        if cfg.use_coarse:
            coarse = to_signed(torch.stack([m[0] for m in maps]).to(device), mask) * keep[:, None, None, None]
        if cfg.use_smooth:
            smooth = to_signed(torch.stack([m[1] for m in maps]).to(device), mask)

    seen: dict[str, torch.Tensor] = {}

    def model_fn(x_t: torch.Tensor, ts: torch.Tensor) -> torch.Tensor:
        seen["x0"] = model(scale_input(x_t), ts, shape_map, coarse, smooth, cond)
        return seen["x0"]

    terms = training_loss(
        model_fn,
        x0,
        t,
        eps,
        schedule,
        "x0",
        cfg.diffusion.variance,
        scale=cfg.noise_scale,
        mask=mask if cfg.loss_mask else None,
    )
    mse = terms["mse"]
    if cfg.render_loss_weight > 0:
        bank = gbuffers if gbuffers is not None else RenderBank(0, 1, cfg.render_resolution, cfg.render_crop)
        patches = [bank.draw(s, cfg.render_views, g).to(device) for s, g in zip(shapes, generators)]
        render = rendering_loss(seen["x0"], x0, mask, patches)
    else:
        render = torch.zeros(b, device=device)
    return {"loss": mse + cfg.render_loss_weight * render, "mse": mse.detach(), "render": render.detach()}


# --------------------------------------------------------------------------- sampling


@torch.no_grad()
def sample_fine(
    model: nn.Module,
    shapes: Sequence[PreparedShape],
    coarse_maps: Sequence[np.ndarray | torch.Tensor] | None,
    smooth_maps: Sequence[np.ndarray | torch.Tensor] | None,
    seeds: Sequence[int],
    cfg: FineConfig,
    *,
    t_c: float | None = None,
    sample_steps: int | None = None,
    sampler: str | None = None,
    progress: bool = False,
    callback: Callable[[dict[str, Any]], None] | None = None,
    cond: torch.Tensor | None = None,
) -> list[torch.Tensor]:
    """Generate fine textures with condition truncation (supplement Algorithm 3).

    Args:
        model: a trained `FineUNet` (EMA weights); put in eval mode for the call.
        shapes: B prepared shapes (atlas resolutions may differ; each resolution is sampled as
            its own batch).
        coarse_maps: B coarse maps, (3, R, R) or (R, R, 3) float in [0, 1] (from the coarse
            stage, `pointuv.data.maps.coarse_map`); None iff not cfg.use_coarse.
        smooth_maps: B smooth maps in [0, 1], same layouts; None computes them from the coarse
            maps (`pointuv.data.maps.smooth_map`); ignored if not cfg.use_smooth.
        seeds: B ints; sample i depends only on (shapes[i], its maps, seeds[i]).
        cfg: the fine-stage config.
        t_c: condition truncation (default cfg.t_c): fraction of the reverse process, from the
            noisiest step, during which the coarse map is shown.
        sample_steps: reverse steps (default cfg.diffusion.sample_steps; < T respaces).
        sampler: "ancestral" (the paper; sigma^2 per cfg.sampler) or "ddim" (eta = cfg.diffusion.ddim_eta);
            default cfg.diffusion.sampler.
        callback: called after every step with the sampler's dict plus "group" (indices of
            the samples in this batch) and "coarse_on" ((B,) bool).
        cond: optional (B, cfg.cond_dim) external embedding.

    Returns:
        B tensors (3, R_i, R_i) float32 in [0, 1] on the CPU. With `output="raw"` (the pointuv
        preset) texels outside the charts keep the network's prediction (it learns the dilated
        GT there), so bilinear lookups at chart borders stay seamless; with "mask_dilate" (the
        authors') they are 0 but for one ring of dilation (`mask_and_dilate`). With
        `levels="floor"` (the authors') every value is already an 8-bit level k / 255, the one
        their evaluator writes (`pointuv.stages.sampling.floor_levels`).
    """
    _check_diffusion(cfg)
    t_c = cfg.t_c if t_c is None else float(t_c)
    sampler = sampler or cfg.diffusion.sampler
    _check_sample_inputs(len(shapes), coarse_maps, smooth_maps, seeds, cfg, sampler)
    schedule = _fine_schedule(cfg, sample_steps, t_c)

    groups: OrderedDict[int, list[int]] = OrderedDict()
    for i, s in enumerate(shapes):
        groups.setdefault(s.resolution, []).append(i)
    out: list[torch.Tensor | None] = [None] * len(shapes)
    was_training = model.training
    model.eval()
    try:
        for idx in groups.values():
            for i, x in zip(
                idx,
                _sample_group(
                    model,
                    [shapes[i] for i in idx],
                    coarse_maps,
                    smooth_maps,
                    idx,
                    [seeds[i] for i in idx],
                    cfg,
                    schedule,
                    t_c,
                    sampler,
                    progress,
                    callback,
                    None if cond is None else cond[idx],
                ),
            ):
                out[i] = x
    finally:
        model.train(was_training)
    return out  # type: ignore[return-value]


def _check_sample_inputs(n: int, coarse_maps, smooth_maps, seeds, cfg: FineConfig, sampler: str) -> None:
    """`sample_fine`'s arguments agree with the config and with its `n` shapes: a known sampler,
    one seed per shape, the coarse and smooth maps the config's conditions need."""
    if sampler not in SAMPLERS:
        raise SettingError(f"sampler={sampler!r}: expected one of {', '.join(SAMPLERS)}")
    if len(seeds) != n:
        raise SettingError(f"sample_fine: {len(seeds)} seeds for {n} shapes")
    if cfg.use_coarse and (coarse_maps is None or len(coarse_maps) != n):
        raise SettingError("sample_fine: cfg.use_coarse needs one coarse map per shape")
    if cfg.use_smooth and smooth_maps is None and coarse_maps is None:
        raise SettingError("sample_fine: cfg.use_smooth needs smooth maps, or coarse maps to compute them from")
    if smooth_maps is not None and len(smooth_maps) != n:
        raise SettingError(f"sample_fine: {len(smooth_maps)} smooth maps for {n} shapes")


def _fine_schedule(cfg: FineConfig, sample_steps: int | None, t_c: float):
    """The reverse-process schedule of `sample_steps` steps (float32 buffers where the preset
    says so, as the authors' are); `t_c` is checked against it."""
    schedule = sampling_schedule(cfg.diffusion, sample_steps)
    if fine_sampling(cfg).schedule_dtype == "float32":
        schedule = schedule.to_dtype(torch.float32)  # the authors' float32 buffers
    coarse_active(torch.zeros(1, dtype=torch.long), schedule.num_train_timesteps, t_c)  # validates t_c
    return schedule


def _sample_group(
    model, shapes, coarse_maps, smooth_maps, idx, seeds, cfg, schedule, t_c, sampler, progress, callback, cond
):
    device = next(model.parameters()).device
    r = shapes[0].resolution
    shape_map, mask = (x.to(device) for x in _stack_shapes(shapes, cfg.shape_map))
    coarse = smooth = None
    if coarse_maps is not None:
        coarse01 = torch.stack(
            [as_chw(coarse_maps[i], r, f"{shapes[k].shape_id}: coarse map") for k, i in enumerate(idx)]
        )
    if cfg.use_smooth:
        if smooth_maps is not None:
            smooth01 = torch.stack(
                [as_chw(smooth_maps[i], r, f"{shapes[k].shape_id}: smooth map") for k, i in enumerate(idx)]
            )
        else:
            smooth01 = torch.stack(
                [
                    as_chw(smooth_map(coarse01[k].permute(1, 2, 0).numpy(), s.mask), r, f"{s.shape_id}: smooth map")
                    for k, s in enumerate(shapes)
                ]
            )
        smooth = to_signed(smooth01.to(device), mask)
    sem = fine_sampling(cfg)
    if cfg.use_coarse:
        coarse = coarse_condition(coarse01.to(device), mask, sem.coarse_outside)
    # "state": the sampler hands over the renormalised chain state, the network input as is
    net_input = (lambda x: x) if sem.renormalise == "state" else scale_input
    if cond is not None:
        cond = cond.to(device)
    T = schedule.num_train_timesteps
    state: dict[str, torch.Tensor] = {}
    reuse: dict[str, torch.Tensor] = {}
    if hasattr(model, "encode_shape"):  # a FineUNet: its shape encoding is the same at every step
        with torch.no_grad():
            reuse["shape_features"] = model.encode_shape(shape_map)

    def model_fn(x_t: torch.Tensor, ts: torch.Tensor) -> torch.Tensor:
        c = None
        if coarse is not None:
            state["on"] = coarse_active(ts, T, t_c).to(device)
            c = coarse * state["on"][:, None, None, None]  # truncation zeroes every texel
        return model(net_input(x_t), ts, shape_map, c, smooth, cond, **reuse)

    def step_callback(info: dict[str, Any]) -> None:
        if callback is not None:
            callback(
                {**info, "group": list(idx), "coarse_on": state.get("on", torch.zeros(len(idx), dtype=torch.bool))}
            )

    renormalise_state = sem.renormalise == "state"
    common = dict(
        generators=make_generators(seeds),
        parameterization="x0",
        variance=sem.variance,
        clip_x0=sem.clip_x0,
        scale=1.0 if renormalise_state else cfg.noise_scale,
        normalize_state=renormalise_state,
        callback=step_callback,
        progress=progress,
        device=device,
    )
    shape = (len(shapes), 3, r, r)
    if sampler == "ddim":
        x = sample_ddim(model_fn, shape, schedule, eta=cfg.diffusion.ddim_eta, **common)
    else:
        x = sample_ancestral(model_fn, shape, schedule, **common)
    x = ((x + 1.0) / 2.0).clamp(0.0, 1.0)
    if sem.output == "mask_dilate":
        x = mask_and_dilate(x, mask)
    x = texture_levels(x, sem.levels)
    return [xi.float().cpu() for xi in x]
