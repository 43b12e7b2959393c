"""The generic training loop: one `Method` stage, from a prepared dataset to a checkpoint.

Owns what every method shares (paper supplement "Training Configurations"): AdamW (lr 2e-4,
betas 0.9 / 0.999; the fused kernel), cyclic cosine annealing stepped every step, gradient clipping, EMA 0.9995,
atomic checkpoints with exact resumption, a JSONL log, tqdm progress, and data parallelism
under torchrun.

Determinism. Nothing depends on iteration or file-listing order:
  - the global batch of step s is a pure function of (train.seed, s) over the split's sorted
    ids (one seeded permutation per epoch, `BatchPlan`);
  - batch element j of step s gets a generator seeded from (train.seed, s, j), j being its
    index in the *global* batch;
  - the global torch RNG (nn.Dropout) is re-seeded inside every step from (seed, s, rank).
So "train 10 steps" equals "train 5, stop, resume to 10", and rank r of N processes trains on
elements [r B/N, (r+1) B/N) of the same global batch with the same per-element generators:
with DDP averaging the gradients of per-rank mean losses, N processes give the update of one
process on the whole batch (up to float summation order; dropout masks differ).

The module stays whole though over 500 lines: the batch plan, the rank sampler, the log, the
resume checks and the step loop are one contract (the determinism above, and "resume equals an
uninterrupted run"), which holds only if they change together.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import torch
from tqdm.auto import tqdm

from pointuv.config import save_config
from pointuv.data.shape import PreparedDataset, PreparedShape, load_shape, shape_path
from pointuv.errors import InputDataError, PointUVError, SettingError
from pointuv.io import atomic_write_json, atomic_write_text
from pointuv.seeds import BATCH_ORDER, DROPOUT, INIT, SAMPLE, derive_seed
from pointuv.train import distributed
from pointuv.train.checkpoint import (
    CHECKPOINT_FILE,
    RNG_SCHEME,
    STAGE_CONFIG_FILE,
    CheckpointError,
    check_stage,
    load_checkpoint,
    load_weights,
    save_checkpoint,
    stage_record,
    stage_weights,
)
from pointuv.train.ema import EMA
from pointuv.train.lr import CyclicCosineLR

LOG_FILE = "log.jsonl"


class TrainingError(PointUVError, RuntimeError):
    """Training cannot go on (non-finite loss, malformed loss terms, empty split)."""


# --------------------------------------------------------------------------- data order


class BatchPlan:
    """Which items each step trains on: a pure function of (seed, step).

    Items are visited epoch by epoch, each epoch a fresh seeded permutation of range(n); the
    global batch of step s is positions [s B, (s + 1) B) of that endless sequence.
    """

    def __init__(self, num_items: int, batch_size: int, seed: int):
        if num_items < 1:
            raise InputDataError("BatchPlan: no items to train on")
        if batch_size < 1:
            raise SettingError(f"BatchPlan: batch_size={batch_size} must be >= 1")
        self.num_items, self.batch_size, self.seed = num_items, batch_size, seed
        self._epoch, self._perm = -1, None

    def _permutation(self, epoch: int) -> list[int]:
        if epoch != self._epoch:
            g = torch.Generator().manual_seed(derive_seed(BATCH_ORDER, self.seed, epoch))
            self._epoch, self._perm = epoch, torch.randperm(self.num_items, generator=g).tolist()
        return self._perm

    def indices(self, step: int) -> list[int]:
        """Item indices of step `step`'s global batch (length batch_size)."""
        out = []
        for pos in range(step * self.batch_size, (step + 1) * self.batch_size):
            out.append(self._permutation(pos // self.num_items)[pos % self.num_items])
        return out


def sample_generators(seed: int, step: int, global_indices: Sequence[int]) -> list[torch.Generator]:
    """One CPU generator per batch element, seeded from (seed, step, index in the global batch)."""
    return [torch.Generator().manual_seed(derive_seed(SAMPLE, seed, step, j)) for j in global_indices]


class _ShapeSource(torch.utils.data.Dataset):
    """Loads prepared shapes by index into the sorted id list, with a small LRU cache."""

    def __init__(self, dataset: PreparedDataset, ids: Sequence[str], cache_size: int):
        self.root = dataset.root
        self.ids = list(ids)
        self.labels = {i: dataset.style_label(i) for i in self.ids}
        self.cache_size = cache_size
        self._cache: OrderedDict[int, PreparedShape] = OrderedDict()

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, index: int) -> PreparedShape:
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        sid = self.ids[index]
        shape = load_shape(shape_path(self.root, sid, self.root), sid, self.labels[sid])
        if self.cache_size > 0:
            self._cache[index] = shape
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return shape


class _RankBatches(torch.utils.data.Sampler):
    """For steps start..stop-1, this rank's slice of the global batch (item indices)."""

    def __init__(self, plan: BatchPlan, start: int, stop: int, rank: int, local_batch: int):
        self.plan, self.start, self.stop, self.rank, self.local_batch = plan, start, stop, rank, local_batch

    def __len__(self) -> int:
        return max(self.stop - self.start, 0)

    def __iter__(self) -> Iterator[list[int]]:
        lo = self.rank * self.local_batch
        for step in range(self.start, self.stop):
            yield self.plan.indices(step)[lo : lo + self.local_batch]


def _as_list(batch: list[PreparedShape]) -> list[PreparedShape]:
    return batch


# --------------------------------------------------------------------------- helpers


def _batch_means(terms: dict[str, torch.Tensor], batch_size: int, stage: str) -> dict[str, torch.Tensor]:
    if not isinstance(terms, dict) or "loss" not in terms:
        raise TrainingError(
            f"stage {stage!r}: training_loss must return a dict with a 'loss' entry, "
            f"got {type(terms).__name__} {list(terms) if isinstance(terms, dict) else ''}"
        )
    out = {}
    for name, value in terms.items():
        if not torch.is_tensor(value):
            raise TrainingError(f"stage {stage!r}: loss term {name!r} is a {type(value).__name__}, expected a tensor")
        if value.dim() == 0:
            out[name] = value
        elif value.shape == (batch_size,):
            out[name] = value.mean()
        else:
            raise TrainingError(
                f"stage {stage!r}: loss term {name!r} has shape {tuple(value.shape)}; "
                f"expected a scalar or ({batch_size},)"
            )
    return out


def _ids_digest(ids: Sequence[str]) -> str:
    return hashlib.sha1("\n".join(ids).encode()).hexdigest()


def _read_log(path: Path, up_to_step: int) -> list[dict[str, Any]]:
    """Entries of an existing log with step <= up_to_step (a torn last line is dropped)."""
    if not path.is_file():
        return []
    entries = []
    for line in path.read_text().splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        if entry.get("step", math.inf) <= up_to_step:
            entries.append(entry)
    return entries


def _loader_workers(requested: int, device: torch.device, world_size: int) -> int:
    if requested >= 0:
        return requested
    if device.type != "cuda":
        return 0
    return max(1, min(4, (os.cpu_count() or 1) // max(world_size, 1) - 1))


def make_optimizer(
    model: torch.nn.Module, lr: float, betas: tuple[float, float], weight_decay: float
) -> torch.optim.AdamW:
    """AdamW over `model`'s parameters, with the fused kernel where PyTorch has one.

    The per-tensor loop of the default implementation costs ~25 ms per step for 2 M
    parameters on one CPU thread (a tenth of a toy training step); the fused kernel does the
    same update in ~6 ms and differs from it only by float rounding (~1 ulp of a parameter).
    It is deterministic, and a resumed run reloads the same setting with the optimiser state.
    """
    params = list(model.parameters())
    fused = (
        bool(params)
        and all(p.device.type in ("cpu", "cuda") and p.is_floating_point() for p in params)
        and len({(p.device, p.dtype) for p in params}) == 1
    )
    return torch.optim.AdamW(params, lr=lr, betas=betas, weight_decay=weight_decay, fused=fused or None)


def _grad_norm(params: list[torch.Tensor], max_norm: float) -> torch.Tensor:
    """Global gradient norm before clipping; clips to `max_norm` when it is > 0."""
    if max_norm > 0:
        return torch.nn.utils.clip_grad_norm_(params, max_norm)
    return torch.linalg.vector_norm(
        torch.stack([torch.linalg.vector_norm(p.grad) for p in params if p.grad is not None])
    )


class _TrainLog:
    """Loss terms averaged over each logging window (and over ranks), kept as JSONL.

    The whole file is rewritten atomically at every entry, so a killed run never leaves a
    torn line; on resume, entries past the checkpoint's step are dropped.
    """

    def __init__(self, path: Path, entries: list[dict[str, Any]], write: bool):
        self.path, self.entries, self.write = path, entries, write
        self._reset()

    def _reset(self) -> None:
        self.sums: dict[str, torch.Tensor] = {}
        self.count, self.t0 = 0, time.perf_counter()

    def add(self, terms: dict[str, torch.Tensor], grad_norm: torch.Tensor) -> None:
        for k, v in {**terms, "grad_norm": grad_norm}.items():
            self.sums[k] = self.sums.get(k, 0.0) + v.detach().float()
        self.count += 1

    def flush(self, step: int, lr: float) -> dict[str, Any]:
        keys = sorted(self.sums)
        means = distributed.all_reduce_mean(torch.stack([self.sums[k] for k in keys]) / self.count).tolist()
        entry = {
            "step": step,
            **dict(zip(keys, means)),
            "lr": lr,
            "sec_per_step": (time.perf_counter() - self.t0) / self.count,
        }
        self.entries.append(entry)
        if self.write:
            atomic_write_text(self.path, "".join(json.dumps(e) + "\n" for e in self.entries))
        self._reset()
        return entry


def _check_same_shapes(
    state: dict[str, Any], ckpt_path: Path, dataset: PreparedDataset, split: str, ids: list[str]
) -> None:
    saved = state.get("dataset", {})
    if saved.get("ids_sha1") != _ids_digest(ids):
        raise CheckpointError(
            f"{ckpt_path}: trained on other shapes ({saved.get('num_shapes')} in split {saved.get('split')!r} of "
            f"{saved.get('root')}) than {dataset.root} split {split!r} ({len(ids)} shapes); "
            "train into another folder or pass resume=False"
        )


# --------------------------------------------------------------------------- the loop


def train_stage(
    method,
    stage: str,
    dataset: PreparedDataset,
    out_dir: str | Path,
    *,
    split: str = "train",
    steps: int | None = None,
    resume: bool = True,
    progress: bool = True,
) -> Path:
    """Train `method`'s `stage` on `dataset[split]` up to `steps` optimiser steps.

    The stage trains in ``out_dir / method.stage_key(stage)`` (shared by variants with equal
    stage configs). With `resume`, an existing checkpoint there continues exactly where it
    stopped; one already at or past `steps` is returned untouched. Works the same in one
    process and under torchrun (call `distributed.init_distributed()` first); only rank 0
    writes files.

    Args:
        method: a `pointuv.methods.base.Method`; its `cfg.train` gives batch size, lr, EMA, ...
        stage: one of `method.stages()`.
        dataset: prepared dataset; batches are drawn from `dataset.ids(split)` (sorted).
        out_dir: run folder.
        steps: total optimiser steps (default `cfg.train.steps`).
        resume: continue from the stage's checkpoint if there is one (else start afresh).
        progress: tqdm bar on rank 0.

    Returns:
        Path of the stage's `checkpoint.pt`.

    Raises:
        SettingError: unknown stage, global batch not divisible by the number of processes.
        TrainingError: empty split, malformed loss terms, non-finite loss (naming the step).
        CheckpointError: the existing checkpoint belongs to another method, stage, config or dataset.
    """
    tcfg = method.cfg.train
    if stage not in method.stages():
        raise SettingError(
            f"method {method.variant!r} has no stage {stage!r} (stages: {', '.join(method.stages()) or 'none'})"
        )
    total = int(tcfg.steps if steps is None else steps)
    info = distributed.current()
    if tcfg.batch_size % info.world_size:
        raise SettingError(f"train.batch_size={tcfg.batch_size} is not divisible by the {info.world_size} processes")
    device = distributed.resolve_device(tcfg.device, info)
    ids = dataset.ids(split)
    if not ids:
        raise TrainingError(f"{dataset.root}: split {split!r} has no prepared shapes to train on")
    stage_dir = Path(out_dir) / method.stage_key(stage)
    ckpt_path = stage_dir / CHECKPOINT_FILE

    run = _build_stage(method, stage, device)
    start = 0
    if resume and ckpt_path.is_file():
        start = _restore(run, ckpt_path, method, stage, dataset, split, ids)
        if start >= total:
            return ckpt_path
    if info.is_main:
        _write_stage_files(stage_dir, method, stage)
    log = _TrainLog(stage_dir / LOG_FILE, _read_log(stage_dir / LOG_FILE, start) if start > 0 else [], info.is_main)
    distributed.barrier()
    method.setup_training(stage, stage_dir)
    fixed = _checkpoint_fields(method, stage, dataset, split, ids, info, run.model)
    _run_steps(run, method, stage, dataset, ids, start, total, info, device, fixed, ckpt_path, log, progress)
    return ckpt_path


@dataclass
class _StageModels:
    """What a stage's optimiser steps update: the network, its EMA, the optimiser and the
    learning-rate schedule."""

    model: torch.nn.Module
    ema: EMA
    optimizer: torch.optim.Optimizer
    scheduler: CyclicCosineLR


def _build_stage(method, stage: str, device: torch.device) -> _StageModels:
    """The stage's network, initialised from its own seed (whatever the global RNG holds), on
    `device` in training mode, with its EMA, optimiser and schedule."""
    tcfg = method.cfg.train
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(derive_seed(INIT, tcfg.seed))
        model = method.build_model(stage)
    model.to(device).train()
    ema = EMA(model, tcfg.ema_decay)
    optimizer = make_optimizer(model, tcfg.lr, tuple(tcfg.betas), tcfg.weight_decay)
    scheduler = CyclicCosineLR(optimizer, tcfg.cosine_cycle_steps, tcfg.min_lr, tcfg.warmup_steps)
    return _StageModels(model, ema, optimizer, scheduler)


def _restore(run: _StageModels, ckpt_path: Path, method, stage: str, dataset, split: str, ids) -> int:
    """Load the stage's checkpoint into `run` after checking it is this method's, stage's and
    shapes'; the step it stopped at."""
    state = load_checkpoint(ckpt_path)
    check_stage(state, method, stage, ckpt_path)
    _check_same_shapes(state, ckpt_path, dataset, split, ids)
    # stage_weights: a checkpoint with NaN / infinite weights is an error naming it, not a resume
    load_weights(run.model, stage_weights(state, "model", ckpt_path), ckpt_path)
    run.ema.load_state_dict(stage_weights(state, "ema", ckpt_path))
    run.optimizer.load_state_dict(state["optimizer"])
    run.scheduler.load_state_dict(state["lr_scheduler"])
    return int(state["step"])


def _write_stage_files(stage_dir: Path, method, stage: str) -> None:
    """The stage folder's stage config (what the stage key stands for) and the method's config."""
    stage_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(
        stage_dir / STAGE_CONFIG_FILE,
        {
            "method_class": type(method).__name__,
            "variant": method.variant,
            "stage": stage,
            "stage_key": method.stage_key(stage),
            "stage_config": method.stage_config(stage),
        },
    )
    save_config(method.cfg, stage_dir / "config.yaml")


def _checkpoint_fields(method, stage: str, dataset, split: str, ids, info, model: torch.nn.Module) -> dict:
    """The fields every checkpoint of the stage holds besides its step and state dicts: what
    trained it, on which shapes, with which seed, on how many processes."""
    tcfg = method.cfg.train
    return {
        **stage_record(method, stage),
        "rng": {"seed": tcfg.seed, "scheme": RNG_SCHEME},
        "dataset": {"root": str(dataset.root), "split": split, "num_shapes": len(ids), "ids_sha1": _ids_digest(ids)},
        "world_size": info.world_size,
        "num_parameters": sum(p.numel() for p in model.parameters()),
        "torch_version": str(torch.__version__),
    }


def _run_steps(
    run: _StageModels,
    method,
    stage: str,
    dataset,
    ids,
    start: int,
    total: int,
    info,
    device: torch.device,
    fixed: dict,
    ckpt_path: Path,
    log: _TrainLog,
    progress: bool,
) -> None:
    """Optimiser steps `start` .. `total` - 1: this rank's share of each global batch, its loss
    terms (checked: the same names every step, a finite loss), the step, the EMA; logged every
    `train.log_every` steps and checkpointed every `train.checkpoint_every` (rank 0 writes)."""
    tcfg = method.cfg.train
    model, ema, optimizer, scheduler = run.model, run.ema, run.optimizer, run.scheduler
    local_batch = tcfg.batch_size // info.world_size

    def checkpoint(step: int) -> None:
        if info.is_main:
            save_checkpoint(
                ckpt_path,
                {
                    **fixed,
                    "step": step,
                    "model": model.state_dict(),
                    "ema": ema.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "lr_scheduler": scheduler.state_dict(),
                },
            )
        distributed.barrier()

    loader = _rank_loader(tcfg, dataset, ids, start, total, info, device)
    ddp_model = distributed.wrap_ddp(model, device, tcfg.find_unused_parameters)
    params = [p for p in model.parameters() if p.requires_grad]
    rng_devices = [device.index or 0] if device.type == "cuda" else []
    first = info.rank * local_batch  # this rank's first index in the global batch
    names: list[str] | None = None
    bar = tqdm(
        total=total,
        initial=start,
        desc=f"{method.variant}:{stage}",
        disable=not (progress and info.is_main),
        dynamic_ncols=True,
    )
    for step, batch in enumerate(loader, start=start):
        lr = optimizer.param_groups[0]["lr"]
        gens = sample_generators(tcfg.seed, step, range(first, first + local_batch))
        with torch.random.fork_rng(devices=rng_devices):
            torch.manual_seed(derive_seed(DROPOUT, tcfg.seed, step, info.rank))
            terms = _batch_means(method.training_loss(stage, ddp_model, batch, gens), local_batch, stage)
        names = names or sorted(terms)
        _check_terms(terms, names, method, stage, step, ckpt_path)
        optimizer.zero_grad(set_to_none=True)
        terms["loss"].backward()
        grad_norm = _grad_norm(params, tcfg.grad_clip)
        optimizer.step()
        scheduler.step()
        ema.update(model)

        done = step + 1
        log.add(terms, grad_norm)
        bar.update(1)
        if done % tcfg.log_every == 0 or done == total:
            entry = log.flush(done, lr)
            bar.set_postfix(loss=f"{entry['loss']:.4g}", lr=f"{lr:.2e}")
        if done % tcfg.checkpoint_every == 0 or done == total:
            checkpoint(done)
    bar.close()


def _rank_loader(tcfg, dataset, ids, start: int, total: int, info, device: torch.device):
    """This rank's batches of steps `start` .. `total` - 1 (lists of `PreparedShape`): its share
    of each global batch of `BatchPlan`, loaded on `train.loader_workers` processes."""
    workers = _loader_workers(tcfg.loader_workers, device, info.world_size)
    return torch.utils.data.DataLoader(
        _ShapeSource(dataset, ids, tcfg.shape_cache),
        batch_sampler=_RankBatches(
            BatchPlan(len(ids), tcfg.batch_size, tcfg.seed), start, total, info.rank, tcfg.batch_size // info.world_size
        ),
        collate_fn=_as_list,
        num_workers=workers,
        prefetch_factor=2 if workers else None,
    )


def _check_terms(terms: dict[str, torch.Tensor], names: list[str], method, stage: str, step: int, ckpt_path) -> None:
    """A step's loss terms have the names of the first step's and a finite "loss"."""
    if sorted(terms) != names:
        raise TrainingError(f"stage {stage!r}, step {step}: loss terms changed from {names} to {sorted(terms)}")
    if not torch.isfinite(terms["loss"].detach()):
        values = ", ".join(f"{k}={float(v.detach()):.4g}" for k, v in terms.items())
        raise TrainingError(
            f"stage {stage!r} of {method.variant!r}: non-finite loss at step {step} ({values}); "
            f"last good checkpoint: {ckpt_path}"
        )


def read_log(stage_dir: str | Path) -> list[dict[str, Any]]:
    """The training log of a stage folder: one dict per logged step (step, loss terms, lr, ...)."""
    return _read_log(Path(stage_dir) / LOG_FILE, math.inf)
