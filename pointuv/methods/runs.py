"""Training and sampling a method into folders: what `pointuv train`, `pointuv sample` and
`pointuv info` run (`harness.cli`), for a `Method` instance the caller built from the registry.

`sample_method` writes a sample folder (what `pointuv evaluate --textures DIR` reads):
textures, intermediate maps, textured meshes and `samples.json`, as `pointuv.data.samples` documents.
Under torchrun both run data parallel with the same result (`pointuv.train.distributed`).

Texture k of shape s is seeded from (seed, s, k) only, so it does not depend on the batch,
the order of ids, or which other ids are sampled.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import torch
from tqdm.auto import tqdm

from pointuv.config import config_hash, save_config, to_dict
from pointuv.data import samples as sample_folder
from pointuv.data.shape import PreparedDataset
from pointuv.data.textured_mesh import write_textured_mesh
from pointuv.errors import PointUVError
from pointuv.io import atomic_write_json
from pointuv.methods.base import Method, UnknownKnobError
from pointuv.outdir import claim_output_dir, json_has_fields
from pointuv.precision import numerics
from pointuv.seeds import texture_seed
from pointuv.train import distributed
from pointuv.train.checkpoint import load_checkpoint, load_models
from pointuv.train.loop import train_stage


class MethodRunError(PointUVError, ValueError):
    """Arguments of a train or sample run that do not fit the method, the data or the output
    folder (a stage the method lacks, a knob it does not take, a shape not prepared, ...)."""


# --------------------------------------------------------------------------- arguments


def stages_to_run(method: Method, which: str) -> list[str]:
    """`which` ("all" = every stage in order) as a list of the method's stages.

    Raises:
        MethodRunError: the method has no stage `which`.
    """
    stages = method.stages()
    if which == "all":
        return stages
    if which not in stages:
        raise MethodRunError(
            f"method {method.variant!r} has no stage {which!r}; its stages: {', '.join(stages) or 'none'}"
        )
    return [which]


def parse_checkpoints(values: Sequence[str]) -> str | dict[str, str]:
    """["RUN_DIR"] -> "RUN_DIR"; ["coarse=a.pt", "fine=b.pt"] -> {"coarse": "a.pt", "fine": "b.pt"}."""
    if len(values) == 1 and "=" not in values[0]:
        return values[0]
    out = {}
    for v in values:
        if "=" not in v:
            raise MethodRunError(f"--checkpoint {v!r}: with several checkpoints, write each as STAGE=PATH")
        stage, path = v.split("=", 1)
        out[stage] = path
    return out


def sampling_knobs(method: Method, knobs: dict[str, Any]) -> dict[str, Any]:
    """Only the knobs given (None = not given); each must be one the method declares
    (`Method.sampling_knobs`), else `MethodRunError` names the flags and the accepted knobs."""
    try:
        return method.sampling_knobs(knobs)
    except UnknownKnobError:
        given = [k for k, v in knobs.items() if v is not None and k not in method.SAMPLING_KNOBS]
        accepted = ", ".join(method.SAMPLING_KNOBS) or "none"
        flags = ", ".join("--" + k.replace("_", "-") for k in given)
        raise MethodRunError(
            f"method {method.variant!r} has no sampling knob {flags}; it accepts: {accepted}"
        ) from None


def train_steps(method: Method, steps: int | None) -> int:
    """Optimiser steps per stage: `steps`, or the config's train.steps when None (>= 1)."""
    steps = method.cfg.train.steps if steps is None else steps
    if steps < 1:
        raise MethodRunError(f"--steps {steps}: must be >= 1")
    return steps


# --------------------------------------------------------------------------- train


def train_method(
    method: Method,
    data: str | Path,
    out: str | Path,
    *,
    stages: Sequence[str],
    steps: int,
    split: str = "train",
    restart: bool = False,
    progress: bool = True,
    config_path: str | Path | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Path]:
    """Train `stages` of `method` in order on the prepared dataset `data`, each in
    OUT/<stage_key>/ (resuming a stage's checkpoint unless `restart`); rank 0 writes
    OUT/methods/<variant>.yaml and .json (the resolved config; the stage keys, data and
    `config_path`) and `log`s one line per stage. Returns {stage: checkpoint file}."""
    out = Path(out)
    dataset = PreparedDataset(data)
    # every rank claims (same answer on each, so a refusal stops them all, not only rank 0)
    claim_output_dir(out, "train", legacy=is_legacy_train)
    info = distributed.init_distributed()
    paths = {}
    try:
        if info.is_main:
            save_config(method.cfg, out / "methods" / f"{method.variant}.yaml")
            atomic_write_json(
                out / "methods" / f"{method.variant}.json",
                {
                    "method": method.variant,
                    "stages": {s: method.stage_key(s) for s in method.stages()},
                    "data": str(dataset.root),
                    "config": str(config_path) if config_path else None,
                },
            )
        for s in stages:
            t0 = time.perf_counter()
            path = paths[s] = train_stage(
                method, s, dataset, out, split=split, steps=steps, resume=not restart, progress=progress
            )
            if info.is_main:
                seconds = time.perf_counter() - t0
                log(f"{method.variant}:{s}: {path} (step {load_checkpoint(path)['step']}, {seconds:.1f} s)")
    finally:
        distributed.shutdown()
    return paths


def is_legacy_train(d: Path) -> bool:
    """A training folder of an earlier version (no ownership marker): a `methods/<variant>.json`
    of ours (its method, stages and data fields) beside the variant's config."""
    methods = d / "methods"
    return (
        methods.is_dir()
        and not methods.is_symlink()
        and any(
            json_has_fields(p, ("method", "stages", "data")) and p.with_suffix(".yaml").is_file()
            for p in sorted(methods.glob("*.json"))[:50]
        )
    )


# --------------------------------------------------------------------------- sample


def is_legacy_samples(d: Path) -> bool:
    """A sample folder of an earlier version (no ownership marker): a samples.json that reads as
    our manifest (`pointuv.data.samples.read_manifest`: fingerprint and textures)."""
    try:
        return sample_folder.read_manifest(d) is not None
    except (ValueError, OSError):
        return False


@dataclass(frozen=True)
class SampleRun:
    """What `sample_method` did: textures written now, textures asked for, the folder, and the
    processes that sampled (`distributed`: under torchrun)."""

    made: int
    total: int
    out: Path
    world_size: int
    distributed: bool


def sample_method(
    method: Method,
    data: str | Path,
    checkpoints: Sequence[str],
    out: str | Path,
    *,
    ids: Sequence[str] | None = None,
    split: str = "test",
    samples: int = 1,
    seed: int = 0,
    knobs: dict[str, Any] | None = None,
    batch_size: int = 8,
    device: str = "auto",
    mesh: bool = True,
    overwrite: bool = False,
    progress: bool = True,
) -> SampleRun | None:
    """Sample `samples` textures per shape (`ids`, or the whole `split`) of the prepared
    dataset `data` with the networks of `checkpoints` (`parse_checkpoints`) into the sample
    folder `out`, resuming what a folder of the same fingerprint holds unless `overwrite`.
    `knobs` are sampling knobs already checked by `sampling_knobs`. Under torchrun each rank
    samples its shard of the shapes (`pointuv.train.distributed.shard_of`) and rank 0 writes the
    manifest with every rank's entries; the other ranks return None."""
    info = distributed.init_distributed()
    try:
        return _sample(
            method, data, checkpoints, out, info, ids, split, samples, seed, knobs or {}, batch_size, device, mesh,
            overwrite, progress,
        )  # fmt: skip
    finally:
        distributed.shutdown()


def _sample(
    method,
    data,
    checkpoints,
    out,
    info,
    ids,
    split,
    samples,
    seed,
    knobs,
    batch_size,
    device,
    mesh,
    overwrite,
    progress,
) -> SampleRun | None:
    cfg = method.cfg
    dataset = PreparedDataset(data)
    ids = list(ids) if ids else dataset.ids(split)
    missing = [i for i in ids if i not in dataset]
    if missing:
        raise MethodRunError(f"{dataset.root}: no prepared shape(s) {', '.join(map(repr, missing))}")
    if samples < 1:
        raise MethodRunError(f"--samples {samples}: must be >= 1")
    device = distributed.resolve_device(device)
    models = load_models(method, parse_checkpoints(checkpoints), device=device)

    out = claim_output_dir(out, "samples", legacy=is_legacy_samples)
    fingerprint = {
        "method": method.variant,
        "stage_keys": {s: method.stage_key(s) for s in method.stages()},
        "knobs": knobs,
        "seed": seed,
        "config_hash": config_hash(to_dict(method.cfg)),
    }
    entries = {} if overwrite else _kept_entries(out, fingerprint)
    distributed.group_barrier()  # every rank has read the old manifest before rank 0 rewrites it
    mine = distributed.shard_of(ids, info.rank, info.world_size)
    todo = [
        (sid, k)
        for sid in mine
        for k in range(samples)
        if not (f"{sid}/{k}" in entries and sample_folder.texture_path(out, sid, k).is_file())
    ]
    made: dict[str, dict] = {}

    def save_manifest() -> None:
        if info.is_main:
            sample_folder.write_manifest(out, fingerprint, entries.values(), checkpoint=checkpoints, data=dataset.root)

    bar = tqdm(total=len(todo), desc=f"sample {method.variant}", disable=not progress or not info.is_main)
    for start in range(0, len(todo), batch_size):
        chunk = todo[start : start + batch_size]
        shapes = [dataset[sid] for sid, _ in chunk]
        seeds = [texture_seed(seed, sid, k) for sid, k in chunk]
        with torch.no_grad(), numerics(device, cfg.bench.precision, cfg.bench.tf32):
            textures = method.sample(models, shapes, seeds, progress=False, **knobs)
        textures = [t.float() for t in textures]
        _check_finite(chunk, textures, checkpoints)
        written = _write_chunk(out, chunk, shapes, textures, seeds, method.sample_intermediates(), mesh)
        entries.update(written)
        made.update(written)
        save_manifest()
        bar.update(len(chunk))
    bar.close()
    gathered = distributed.gather_to_main(made)
    if not info.is_main:
        return None
    for part in gathered:
        entries.update(part)
    save_manifest()
    return SampleRun(sum(map(len, gathered)), len(ids) * samples, out, info.world_size, info.distributed)


def _kept_entries(out: Path, fingerprint: dict) -> dict[str, dict]:
    """The manifest entries ("<shape id>/<k>" -> entry) of an earlier run into `out` that this
    run continues; a folder holding samples of another method, checkpoint, seed or knobs is refused."""
    old = sample_folder.read_manifest(out)
    if old is None:
        return {}
    if old.get("fingerprint") != fingerprint:
        raise MethodRunError(
            f"{out / sample_folder.SAMPLES_FILE}: holds samples of another method, checkpoint, seed "
            "or knobs; use another --out or --overwrite"
        )
    return {f"{e['shape_id']}/{e['sample']}": e for e in old["textures"]}


def _check_finite(chunk, textures: list[torch.Tensor], checkpoints) -> None:
    """Refuse a batch whose (3, R, R) textures hold NaN or infinite texels (before anything of it is written)."""
    bad = [sid for (sid, _), tex in zip(chunk, textures) if not bool(torch.isfinite(tex).all())]
    if bad:
        raise MethodRunError(
            f"{' '.join(checkpoints)}: sampling gave NaN or infinite texels for "
            f"{', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''}; the checkpoint's networks are "
            "numerically broken (nothing was written for these shapes)"
        )


def _write_chunk(out: Path, chunk, shapes, textures, seeds, extras: dict, mesh: bool) -> dict[str, dict]:
    """Write each (shape id, k) of `chunk`: its texture, its intermediate maps (`extras`: name ->
    one per sample) and, with `mesh`, its textured OBJ / GLB; their manifest entries."""
    entries = {}
    for j, ((sid, k), shape, tex, s) in enumerate(zip(chunk, shapes, textures, seeds)):
        sample_folder.write_texture(out, sid, k, tex)
        folder = sample_folder.extras_dir(out, sid, k)
        for name, values in extras.items():
            sample_folder.write_intermediate(folder, name, values[j], shape.resolution)
        if mesh:
            write_textured_mesh(folder, shape.vertices, shape.faces, shape.uv, tex)
        entries[f"{sid}/{k}"] = sample_folder.manifest_entry(sid, k, s, extras)
    return entries


# --------------------------------------------------------------------------- info


def count_stage_parameters(method: Method, stage: str) -> int:
    """Parameters of `stage`'s network, built on the meta device (no memory, no init cost)."""
    try:
        with torch.device("meta"):
            model = method.build_model(stage)
    except (NotImplementedError, RuntimeError):
        model = method.build_model(stage)  # a builder that computes on real tensors
    return sum(p.numel() for p in model.parameters())


def parameter_rows(methods: Sequence[Method]) -> list[dict]:
    """One row per network of each method: method, stage, stage key, parameter count."""
    return [
        {
            "method": m.variant,
            "stage": stage,
            "stage_key": m.stage_key(stage),
            "parameters": count_stage_parameters(m, stage),
        }
        for m in methods
        for stage in m.stages()
    ]
