"""Checks every `Method` must pass, plus a tiny synthetic dataset and a tiny method to test the loop.

Use from a method's test file (tests/ is on sys.path under pytest)::

    from tests.method_checks import check_overfits, check_resume_exact, check_checkpoint_roundtrip, \
        check_sample_valid_and_deterministic

    def test_my_method_overfits(tiny_dataset, tmp_path):
        before, after = check_overfits(get_method("my-method", cfg), "main", tiny_dataset, tmp_path, steps=60)

Every check trains through `pointuv.train.loop.train_stage`, so it also checks that the method
fits the loop's contract (loss terms, per-sample generators, state dicts that load with
weights_only=True).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import nn

from pointuv.config import Config
from pointuv.data.shape import PreparedDataset, PreparedShape
from pointuv.io import atomic_save_npz, atomic_write_json
from pointuv.methods.base import Method, apply_overrides
from pointuv.train.checkpoint import load_checkpoint, load_stage_model
from pointuv.train.loop import train_stage
from tests.tolerances import assert_float_close, layer_stats

# --------------------------------------------------------------------------- synthetic data


def write_synthetic_dataset(
    root: str | Path, num_shapes: int = 4, resolution: int = 8, num_points: int = 16, num_test: int = 1, seed: int = 0
) -> PreparedDataset:
    """A prepared dataset of random (not mesh-derived) arrays in the on-disk contract.

    Shape i: a sphere-ish point set with a smooth colour field, a mask covering the inner
    texels, style label i % 2. Good for loop tests, not for anything geometric.
    """
    root = Path(root)
    rng = np.random.default_rng(seed)
    ids = [f"shape_{i:02d}" for i in range(num_shapes)]
    R, K = resolution, num_points
    for i, sid in enumerate(ids):
        d = root / sid
        coord = rng.uniform(-0.5, 0.5, (R, R, 3)).astype(np.float32)
        normal = coord / np.linalg.norm(coord, axis=-1, keepdims=True).clip(1e-6)
        mask = np.zeros((R, R), bool)
        mask[1:-1, 1:-1] = True
        texture = (0.5 + 0.5 * np.sin(3.0 * coord + i)).astype(np.float32)
        texel = np.stack([rng.integers(1, R - 1, K), rng.integers(1, R - 1, K)], axis=1).astype(np.int64)
        xyz = coord[texel[:, 0], texel[:, 1]]
        atomic_save_npz(
            d / "maps.npz", coord=coord * mask[..., None], normal=normal * mask[..., None], mask=mask, texture=texture
        )
        atomic_save_npz(
            d / "points.npz",
            xyz=xyz,
            normal=normal[texel[:, 0], texel[:, 1]],
            color=texture[texel[:, 0], texel[:, 1]],
            texel=texel,
        )
        verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32) - 0.5
        atomic_save_npz(
            d / "atlas.npz",
            vertices=verts,
            faces=np.array([[0, 1, 2]], np.int64),
            uv=np.array([[0, 0], [1, 0], [0, 1]], np.float32),
        )
        atomic_write_json(d / "meta.json", {"shape_id": sid, "category": "synthetic", "resolution": R})
    train, test = ids[: num_shapes - num_test], ids[num_shapes - num_test :]
    atomic_write_json(
        root / "manifest.json",
        {sid: {"status": "prepared", "split": "train" if sid in train else "test"} for sid in ids},
    )
    atomic_write_json(root / "splits.json", {"train": train, "test": test})
    atomic_write_json(root / "style.json", {"labels": {sid: i % 2 for i, sid in enumerate(ids)}, "k": 2})
    return PreparedDataset(root)


class OneShape:
    """A view of a dataset whose training split is a single shape (for overfitting checks)."""

    def __init__(self, dataset: PreparedDataset, shape_id: str):
        self._dataset, self.shape_id, self.root = dataset, shape_id, dataset.root

    def ids(self, split: str | None = None) -> list[str]:
        return [self.shape_id]

    def style_label(self, shape_id: str) -> int | None:
        return self._dataset.style_label(shape_id)

    def __getitem__(self, shape_id: str) -> PreparedShape:
        return self._dataset[shape_id]


# --------------------------------------------------------------------------- a tiny method


@dataclasses.dataclass
class TinyOptions:
    hidden: int = 32
    dropout: float = 0.0


class TinyNet(nn.Module):
    """Per-point denoiser: (noisy colour, noise level, xyz, normal) -> clean colour."""

    def __init__(self, hidden: int, dropout: float):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(10, hidden),
            nn.SiLU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, hidden),
            nn.SiLU(),
            nn.Linear(hidden, 3),
        )

    def forward(self, x_t: torch.Tensor, level: torch.Tensor, xyz: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
        lv = level[:, None, None].expand(-1, x_t.shape[1], 1)
        return self.net(torch.cat([x_t, lv, xyz, normal], dim=-1))


class TinyMethod(Method):
    """A one-stage point-colour denoiser: small enough for loop tests, real enough to overfit."""

    name = "tiny"
    description = "tiny per-point denoiser (tests only)"
    SAMPLING_KNOBS = ("steps",)
    Config = TinyOptions

    def stages(self) -> list[str]:
        return ["main"]

    def build_model(self, stage: str) -> nn.Module:
        return TinyNet(self.options.hidden, self.options.dropout)

    @staticmethod
    def _points(batch: Sequence[PreparedShape], device: torch.device):
        xyz = torch.stack([torch.from_numpy(s.points) for s in batch]).to(device)
        nrm = torch.stack([torch.from_numpy(s.point_normals) for s in batch]).to(device)
        x0 = torch.stack([torch.from_numpy(s.point_colors) for s in batch]).to(device) * 2 - 1
        return xyz, nrm, x0

    def training_loss(self, stage, model, batch, generators):
        device = next(model.parameters()).device
        xyz, nrm, x0 = self._points(batch, device)
        level = torch.stack([torch.rand((), generator=g) for g in generators]).to(device)
        eps = torch.stack([torch.randn(x0.shape[1:], generator=g) for g in generators]).to(device)
        x_t = (1 - level[:, None, None]).sqrt() * x0 + level[:, None, None].sqrt() * eps
        pred = model(x_t, level, xyz, nrm)
        mse = ((pred - x0) ** 2).mean(dim=(1, 2))
        return {"loss": mse, "mse": mse.detach()}

    @torch.no_grad()
    def sample(self, models, shapes, seeds, progress=False, steps: int = 4):
        net = models["main"]
        device = next(net.parameters()).device
        xyz, nrm, _ = self._points(shapes, device)
        x = torch.stack(
            [torch.randn(xyz.shape[1:], generator=torch.Generator().manual_seed(int(s))) for s in seeds]
        ).to(device)
        for k in range(steps, 0, -1):
            level = torch.full((len(shapes),), k / steps, device=device)
            x0 = net(x, level, xyz, nrm).clamp(-1, 1)
            x = (1 - (k - 1) / steps) ** 0.5 * x0 + ((k - 1) / steps) ** 0.5 * x
        out = []
        for s, colors in zip(shapes, ((x + 1) / 2).clamp(0, 1).cpu()):
            tex = colors.mean(0)[:, None, None].expand(3, s.resolution, s.resolution).clone()
            tex[:, s.point_texels[:, 0], s.point_texels[:, 1]] = colors.T
            out.append(tex)
        return out


def tiny_method(**train_overrides) -> TinyMethod:
    """TinyMethod at a small, fast training config (train.* overrides as keyword arguments)."""
    base = {
        "train.batch_size": 4,
        "train.steps": 10,
        "train.log_every": 1,
        "train.checkpoint_every": 5,
        "train.cosine_cycle_steps": 8,
        "train.ema_decay": 0.9,
        "train.lr": 1e-2,
    }
    base.update({f"train.{k}": v for k, v in train_overrides.items()})
    return TinyMethod(apply_overrides(Config(), base))


# A CPU-sized Point-UV (overrides on top of a config preparing R = 32, K = 64 shapes): same code as
# the paper config, only sizes differ. Its fine part also sizes the fine-stage U-Net for other methods.
POINTUV_TINY = {
    "coarse.width_multiplier": 0.125,
    "coarse.voxel_resolution_multiplier": 0.25,
    "coarse.center_multiplier": 0.0625,
    "coarse.diffusion.sample_steps": 3,
    "fine.channels": [8, 16, 16, 16, 16],
    "fine.encoder_blocks": [1, 1, 1, 1, 1],
    "fine.decoder_blocks": [2, 2, 2, 2, 2],
    "fine.norm_groups": 8,
    "fine.num_heads": 2,
    "fine.shape_encoding_dim": 8,
    "fine.render_resolution": 32,
    "fine.render_crop": 16,
    "fine.render_views": 2,
    "fine.render_bank_views": 2,
    "fine.render_bank_crops": 2,
    "fine.diffusion.sample_steps": 3,
    "train.batch_size": 2,
    "train.log_every": 1,
    "train.checkpoint_every": 2,
    "train.cosine_cycle_steps": 10,
    "train.ema_decay": 0.9,
}


# --------------------------------------------------------------------------- the checks


def _fixed_loss(method: Method, stage: str, model: nn.Module, shape: PreparedShape, n: int, term: str) -> float:
    gens = [torch.Generator().manual_seed(1000 + i) for i in range(n)]
    model.eval()
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        terms = method.training_loss(stage, model, [shape] * n, gens)
    return float(terms[term].mean())


def check_overfits(
    method: Method,
    stage: str,
    dataset: PreparedDataset,
    out_dir: str | Path,
    *,
    steps: int,
    shape_id: str | None = None,
    factor: float = 10.0,
    eval_samples: int = 8,
    term: str = "loss",
) -> tuple[float, float]:
    """Train `stage` on one shape for `steps` steps; loss term `term` on a fixed set of
    `eval_samples` draws (timesteps, noise, ...: generators seeded 1000, 1001, ...), in eval mode
    with the raw weights, must fall by `factor`. Returns (before, after)."""
    from pointuv.seeds import INIT, derive_seed

    sid = shape_id or dataset.ids("train")[0]
    shape = dataset[sid]
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(derive_seed(INIT, method.cfg.train.seed))  # the loop's initial weights
        init = method.build_model(stage)
    before = _fixed_loss(method, stage, init, shape, eval_samples, term)
    path = train_stage(method, stage, OneShape(dataset, sid), out_dir, steps=steps, resume=False, progress=False)
    after = _fixed_loss(method, stage, load_stage_model(method, stage, path, ema=False), shape, eval_samples, term)
    assert after <= before / factor, (
        f"{method.variant}:{stage} did not overfit one shape in {steps} steps: {term} {before:.4g} -> {after:.4g}"
    )
    return before, after


def _assert_state_equal(a: dict, b: dict, what: str) -> None:
    assert a.keys() == b.keys(), f"{what}: keys differ"
    for k in a:
        assert torch.equal(a[k], b[k]), (
            f"{what}: {k} differs (max |diff| {float((a[k].float() - b[k].float()).abs().max()):.3g})"
        )


def check_resume_exact(
    method: Method, stage: str, dataset: PreparedDataset, out_dir: str | Path, *, steps: int = 4
) -> None:
    """Training `steps` in one go equals training steps // 2, stopping, and resuming: same
    weights, EMA weights and optimiser state, bit for bit."""
    out_dir = Path(out_dir)
    full = train_stage(method, stage, dataset, out_dir / "full", steps=steps, resume=False, progress=False)
    train_stage(method, stage, dataset, out_dir / "split", steps=steps // 2, resume=False, progress=False)
    resumed = train_stage(method, stage, dataset, out_dir / "split", steps=steps, resume=True, progress=False)
    a, b = load_checkpoint(full), load_checkpoint(resumed)
    assert a["step"] == b["step"] == steps
    _assert_state_equal(a["model"], b["model"], "weights")
    _assert_state_equal(a["ema"], b["ema"], "EMA weights")
    assert a["lr_scheduler"]["last_epoch"] == b["lr_scheduler"]["last_epoch"]
    for (ka, va), (kb, vb) in zip(a["optimizer"]["state"].items(), b["optimizer"]["state"].items()):
        _assert_state_equal(va, vb, f"optimizer state {ka}")


def check_checkpoint_roundtrip(
    method: Method, stage: str, dataset: PreparedDataset, out_dir: str | Path, *, steps: int = 2
) -> nn.Module:
    """A trained checkpoint loads (weights_only) into a fresh network with exactly its EMA and raw
    weights, and the loaded network's outputs match what the saved weights compute."""
    path = train_stage(method, stage, dataset, out_dir, steps=steps, resume=False, progress=False)
    state = torch.load(path, map_location="cpu", weights_only=True)
    ema_model = load_stage_model(method, stage, path, ema=True)
    raw_model = load_stage_model(method, stage, path, ema=False)
    _assert_state_equal(ema_model.state_dict(), dict(state["ema"]), "EMA weights")
    _assert_state_equal(raw_model.state_dict(), dict(state["model"]), "raw weights")
    json.loads(state["config"]), json.loads(state["stage_config"])
    assert state["stage_key"] == method.stage_key(stage)
    return ema_model


def check_sample_valid_and_deterministic(
    method: Method,
    models: dict[str, nn.Module],
    shapes: Sequence[PreparedShape],
    seeds: Sequence[int],
    steps: int | None = None,
    **knobs,
) -> list[torch.Tensor]:
    """Textures are (3, R_i, R_i) float32, finite, in [0, 1]; equal seeds give equal textures;
    each texture is the same sampled alone as in the batch; different seeds differ.

    steps: network calls per model in one sample where the batch is stacked into one call, so that
    alone and batched are different computations (`tests/tolerances.py`, the depth being every
    model's layers times `steps`); None where each shape runs by itself and alone must equal
    batched bit for bit."""
    assert len(shapes) == len(seeds) >= 2, "give at least two (shape, seed) pairs"
    a = method.sample(models, shapes, seeds, **knobs)
    b = method.sample(models, shapes, seeds, **knobs)
    assert len(a) == len(shapes)
    for tex, again, shape in zip(a, b, shapes):
        R = shape.resolution
        assert tex.shape == (3, R, R) and tex.dtype == torch.float32, f"texture shape {tuple(tex.shape)} {tex.dtype}"
        assert torch.isfinite(tex).all() and tex.min() >= 0 and tex.max() <= 1
        assert torch.equal(tex, again), "same seed, different texture"
    alone = method.sample(models, shapes[-1:], seeds[-1:], **knobs)[0]
    if steps is None:
        assert torch.equal(alone, a[-1]), f"batch dependence: max |diff| {float((alone - a[-1]).abs().max()):.3g}"
    else:
        stats = [layer_stats(m) for m in models.values()]
        fan_in, layers = max(f for f, _ in stats), sum(n for _, n in stats)
        assert_float_close(
            alone, a[-1], terms=max(fan_in, alone[0].numel()), depth=layers * steps, what="batch dependence"
        )
    other = method.sample(models, shapes[:1], [seeds[0] + 1], **knobs)[0]
    assert not torch.equal(other, a[0]), "different seeds gave identical textures"
    return a


__all__ = [
    "POINTUV_TINY",
    "write_synthetic_dataset",
    "OneShape",
    "TinyMethod",
    "tiny_method",
    "check_overfits",
    "check_resume_exact",
    "check_checkpoint_roundtrip",
    "check_sample_valid_and_deterministic",
]
