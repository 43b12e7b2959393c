"""Worker tasks of the bench: train one stage, sample one set, write one calibration set. Each
takes one frozen job.

A job holds plain values only (the config, names, paths), so a task runs the same in the
bench's process or in a spawned worker process (`harness.runner.StageRunner.run_all`). Sampling
splits by shape id (`sample_work`): any subset of the shapes is sampled alone (`sample_shard`,
one torchrun rank's share) and the folder's manifest is written once (`finish_samples`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from eval.calibration import CalibrationTextures
from harness.dataset_view import CategoryDataset, content_key, dataset_checksum
from harness.registry import get_method
from harness.runner import ShardedWork, StageJob, files_under, fresh_folder
from pointuv.config import Config
from pointuv.data import samples as sample_folder
from pointuv.io import sha1_file
from pointuv.precision import numerics
from pointuv.seeds import texture_seed
from pointuv.train.checkpoint import load_models
from pointuv.train.distributed import resolve_device
from pointuv.train.loop import train_stage


@dataclass(frozen=True)
class TrainJob:
    """Train stage `stage` of `method` on the dataset at `data_root` (seen through `category`)
    into OUT/train/<stage_key>/, resuming its checkpoint."""

    cfg: Config
    method: str
    stage: str
    data_root: str
    category: str | None
    out: str
    progress: bool = False


@dataclass(frozen=True)
class SampleJob:
    """Write `samples` textures per shape of `ids` into the sample folder `folder`.

    Attributes:
        knobs: sampling knobs as (name, value) pairs; checkpoints: (stage, file) pairs.
        fingerprint: what made the textures (`pointuv.data.samples` manifest field).
        strict: refuse a checkpoint trained under another config (False for external ones).
    """

    cfg: Config
    method: str
    knobs: tuple[tuple[str, Any], ...]
    ids: tuple[str, ...]
    samples: int
    data_root: str
    category: str | None
    folder: str
    checkpoints: tuple[tuple[str, str], ...]
    fingerprint: dict
    device: str = "auto"
    strict: bool = True
    progress: bool = False


@dataclass(frozen=True)
class CalibrationJob:
    """Write `samples` textures per shape of `ids` of reference row `row` (`eval.calibration`)
    into the sample folder `folder`; the training split of `data_root` gives retrieval sources
    and the mean colour."""

    row: str
    ids: tuple[str, ...]
    samples: int
    data_root: str
    category: str | None
    folder: str
    fingerprint: dict
    seed: int
    dilate_texels: int


def train_stage_task(job: TrainJob) -> dict:
    """Train one stage; returns {checkpoint (relative to OUT), sha1, trained_by}."""
    m = get_method(job.method, job.cfg)
    path = train_stage(
        m, job.stage, CategoryDataset(job.data_root, job.category), Path(job.out) / "train", progress=job.progress
    )
    return {"checkpoint": str(path.relative_to(job.out)), "sha1": sha1_file(path), "trained_by": job.method}


def sample_task(job: SampleJob) -> dict:
    """Write FOLDER/<shape_id>/<k>.png for k < samples (those not there yet) and samples.json.

    Texture k of shape s is seeded by (cfg.seed, s, k) only, so what a killed run left is reused
    and the result does not depend on batching or on which other textures are made.
    Returns {seconds_per_texture (None when nothing was made), textures}.
    """
    return sample_work(job).run()


def sample_work(job: SampleJob) -> ShardedWork:
    """The sample stage split by shape id (`harness.runner.ShardedWork`)."""
    return ShardedWork(
        job.ids,
        partial(sample_shard, job),
        partial(finish_samples, job),
        partial(fresh_folder, Path(job.folder), job.fingerprint),
    )


def sample_shard(job: SampleJob, ids: list[str]) -> dict:
    """Write the missing textures of the shapes `ids` (a subset of `job.ids`), in batches of
    `cfg.bench.sample_batch_size` shapes per denoiser call, in the arithmetic of
    `cfg.bench.precision` / `cfg.bench.tf32` (`pointuv.precision`). Returns {seconds, made}: the
    sampling seconds (after loading the models) and the number of textures written."""
    cfg, folder = job.cfg, Path(job.folder)
    fresh_folder(folder, job.fingerprint)
    todo = [
        (sid, k) for sid in ids for k in range(job.samples) if not sample_folder.texture_path(folder, sid, k).is_file()
    ]
    if not todo:
        return {"seconds": 0.0, "made": 0}
    ds = CategoryDataset(job.data_root, job.category)
    m = get_method(job.method, cfg)
    checkpoints = {st: Path(p) for st, p in job.checkpoints}
    device = resolve_device(job.device)
    models = load_models(m, checkpoints, device=device, strict_config=job.strict) if checkpoints else {}
    bar = tqdm(total=len(todo), desc=f"sample {folder.name}", disable=not job.progress, dynamic_ncols=True, leave=False)
    t0 = time.perf_counter()
    bs = max(1, cfg.bench.sample_batch_size)
    for start in range(0, len(todo), bs):
        chunk = todo[start : start + bs]
        shapes = [ds[sid] for sid, _ in chunk]
        seeds = [texture_seed(cfg.seed, sid, k) for sid, k in chunk]
        with torch.no_grad(), numerics(device, cfg.bench.precision, cfg.bench.tf32):
            textures = m.sample(models, shapes, seeds, progress=False, **dict(job.knobs))
        for (sid, k), tex in zip(chunk, textures):
            sample_folder.write_texture(folder, sid, k, tex.float())
        bar.update(len(chunk))
    bar.close()
    return {"seconds": time.perf_counter() - t0, "made": len(todo)}


def finish_samples(job: SampleJob, parts: list[dict]) -> dict:
    """Write samples.json for every texture of the set once its shards are done.
    Returns {seconds_per_texture (None when nothing was made), textures}."""
    folder = Path(job.folder)
    made = sum(p["made"] for p in parts)
    entries = [
        sample_folder.manifest_entry(sid, k, texture_seed(job.cfg.seed, sid, k))
        for sid in job.ids
        for k in range(job.samples)
    ]
    sample_folder.write_manifest(folder, job.fingerprint, entries, data=job.data_root)
    return {"seconds_per_texture": sum(p["seconds"] for p in parts) / made if made else None, "textures": len(entries)}


def calibration_task(job: CalibrationJob) -> dict:
    """Write FOLDER/<shape_id>/<k>.png of a reference row (those not there yet) and samples.json.

    Texture k of shape s depends on (seed, s, k) and the training split only (`eval.calibration`),
    so the row does not depend on which shapes are evaluated or in what order.
    Returns {seconds_per_texture (None when nothing was made), textures}.
    """
    folder = Path(job.folder)
    fresh_folder(folder, job.fingerprint)
    todo = [
        (sid, k)
        for sid in job.ids
        for k in range(job.samples)
        if not sample_folder.texture_path(folder, sid, k).is_file()
    ]
    seconds = None
    if todo:
        ds = CategoryDataset(job.data_root, job.category)
        calib = CalibrationTextures([ds[i] for i in ds.ids("train")], job.seed, job.dilate_texels)
        t0 = time.perf_counter()
        for sid, k in todo:
            sample_folder.write_texture(folder, sid, k, calib.texture(job.row, ds[sid], sample=k))
        seconds = (time.perf_counter() - t0) / len(todo)
    entries = [sample_folder.manifest_entry(sid, k, job.seed) for sid in job.ids for k in range(job.samples)]
    sample_folder.write_manifest(folder, job.fingerprint, entries, data=job.data_root)
    return {"seconds_per_texture": seconds, "textures": len(entries)}


# what a reference row reads of the test shapes: the oracle copies their ground truth; the others
# write into their atlases (`eval.calibration`)
CALIBRATION_TEST_PARTS = {"oracle": ("geometry", "texture")}


def calibration_stage(
    cfg: Config, dataset: CategoryDataset, row: str, ids: list[str], samples: int, folder: Path
) -> StageJob:
    """The bench stage `sample:<row>` of a reference row: its marker depends on the row, the seed,
    the dilation, the training split's prepared files and the test shapes' content it reads
    (`CALIBRATION_TEST_PARTS`: the oracle's GT, every row's atlases)."""
    train = dataset.ids("train")
    fingerprint = {
        "reference_row": row,
        "seed": cfg.seed,
        "dilate": cfg.data.dilate,
        "train": dataset_checksum(dataset, train),
        "train_content": content_key(dataset, train),
        "test": content_key(dataset, ids, CALIBRATION_TEST_PARTS.get(row, ("geometry",))),
    }
    task = CalibrationJob(
        row,
        tuple(ids),
        samples,
        str(dataset.root),
        dataset.category,
        str(folder),
        fingerprint,
        cfg.seed,
        cfg.data.dilate,
    )
    return StageJob(
        f"sample:{row}",
        "sample",
        {"fingerprint": fingerprint, "ids": ids, "samples": samples},
        partial(calibration_task, task),
        outputs=lambda r: files_under(folder),
    )
