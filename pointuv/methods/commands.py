"""`pointuv methods | train | sample | info`: the command line of the method interface.

    pointuv methods
    pointuv train  --config C --data PREPARED --method NAME --out RUN_DIR [--stage all] [--steps N]
                   [--set K=V ...] [--dry-run]
    torchrun --nproc_per_node 4 -m pointuv.cli train ...          (data parallel, same result)
    pointuv sample --config C --data PREPARED --method NAME --checkpoint RUN_DIR --out DIR [--split test] [--samples S]
    pointuv info   [--config C] [--json OUT]

`pointuv sample --out DIR` writes a sample folder (what `pointuv evaluate --textures DIR` reads):
textures, intermediate maps, textured meshes and `samples.json`, as `pointuv.data.samples` documents.

Texture k of shape s is seeded from (--seed, s, k) only, so it does not depend on the batch,
the order of ids, or which other ids are sampled.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any, Sequence

import yaml

from pointuv.cli import CLIError
from pointuv.outdir import claim_output_dir, json_has_fields

# --------------------------------------------------------------------------- helpers


def _config(path: Path | None, overrides: Sequence[str]):
    from pointuv.methods.registry import load_run_config

    return load_run_config(path, list(overrides))


def _method(name: str, cfg):
    from pointuv.methods.registry import get_method

    return get_method(name, cfg)


def _stages(method, which: str) -> list[str]:
    stages = method.stages()
    if which == "all":
        return stages
    if which not in stages:
        raise CLIError(f"method {method.variant!r} has no stage {which!r}; its stages: {', '.join(stages) or 'none'}")
    return [which]


def parse_checkpoints(values: Sequence[str]) -> str | dict[str, str]:
    """["RUN_DIR"] -> "RUN_DIR"; ["coarse=a.pt", "fine=b.pt"] -> {"coarse": "a.pt", "fine": "b.pt"}."""
    if len(values) == 1 and "=" not in values[0]:
        return values[0]
    out = {}
    for v in values:
        if "=" not in v:
            raise CLIError(f"--checkpoint {v!r}: with several checkpoints, write each as STAGE=PATH")
        stage, path = v.split("=", 1)
        out[stage] = path
    return out


def _sample_knobs(method, knobs: dict[str, Any]) -> dict[str, Any]:
    """Only the knobs given; each must be one the method declares (`Method.sampling_knobs`)."""
    from pointuv.methods.base import UnknownKnobError

    try:
        return method.sampling_knobs(knobs)
    except UnknownKnobError:
        given = [k for k, v in knobs.items() if v is not None and k not in method.SAMPLING_KNOBS]
        accepted = ", ".join(method.SAMPLING_KNOBS) or "none"
        flags = ", ".join("--" + k.replace("_", "-") for k in given)
        raise CLIError(f"method {method.variant!r} has no sampling knob {flags}; it accepts: {accepted}") from None


# --------------------------------------------------------------------------- methods


def run_methods(args: argparse.Namespace) -> int:
    from pointuv.config import Config
    from pointuv.methods.registry import METHODS

    cfg = Config()
    stages = {name: "[" + ", ".join(_method(name, cfg).stages()) + "]" for name in METHODS}
    w_name, w_stages = max(map(len, METHODS), default=0), max(map(len, stages.values()), default=0)
    for name, spec in METHODS.items():
        print(f"{name:<{w_name}}  {stages[name]:<{w_stages}}  {spec.description}")
    return 0


# --------------------------------------------------------------------------- train


def run_train(args: argparse.Namespace) -> int:
    from pointuv.config import save_config, to_dict
    from pointuv.data.shape import PreparedDataset
    from pointuv.io import atomic_write_json
    from pointuv.train import distributed
    from pointuv.train.checkpoint import CHECKPOINT_FILE, load_checkpoint
    from pointuv.train.loop import train_stage

    cfg = _config(args.config, args.overrides)
    method = _method(args.method, cfg)
    stages = _stages(method, args.stage)
    steps = method.cfg.train.steps if args.steps is None else args.steps
    if steps < 1:
        raise CLIError(f"--steps {steps}: must be >= 1")
    out = Path(args.out)
    plan = {s: out / method.stage_key(s) for s in stages}
    if args.dry_run:
        print(yaml.safe_dump(to_dict(method.cfg), sort_keys=False), end="")
        print(f"# method {method.variant}: {steps} steps per stage, global batch {method.cfg.train.batch_size}")
        for s, d in plan.items():
            ckpt = d / CHECKPOINT_FILE
            state = f"at step {load_checkpoint(ckpt).get('step', '?')}" if ckpt.is_file() else "new"
            print(f"# stage {s}: {d} ({state})")
        return 0

    dataset = PreparedDataset(args.data)
    # every rank claims (same answer on each, so a refusal stops them all, not only rank 0)
    claim_output_dir(out, "train", legacy=_is_legacy_train)
    info = distributed.init_distributed()
    try:
        if info.is_main:
            save_config(method.cfg, out / "methods" / f"{method.variant}.yaml")
            atomic_write_json(
                out / "methods" / f"{method.variant}.json",
                {
                    "method": method.variant,
                    "stages": {s: method.stage_key(s) for s in method.stages()},
                    "data": str(dataset.root),
                    "config": str(args.config) if args.config else None,
                },
            )
        for s in stages:
            t0 = time.perf_counter()
            path = train_stage(
                method, s, dataset, out, split=args.split, steps=steps, resume=not args.restart, progress=not args.quiet
            )
            if info.is_main:
                print(
                    f"{method.variant}:{s}: {path} "
                    f"(step {load_checkpoint(path)['step']}, {time.perf_counter() - t0:.1f} s)"
                )
    finally:
        distributed.shutdown()
    return 0


# --------------------------------------------------------------------------- sample


def _is_legacy_train(d: Path) -> bool:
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


def _is_legacy_samples(d: Path) -> bool:
    """A sample folder of an earlier version (no ownership marker): a samples.json that reads as
    our manifest (`pointuv.data.samples.read_manifest`: fingerprint and textures)."""
    from pointuv.data import samples as sample_folder

    try:
        return sample_folder.read_manifest(d) is not None
    except (ValueError, OSError):
        return False


def run_sample(args: argparse.Namespace) -> int:
    """`pointuv sample`; under torchrun each rank samples its shard of the shapes
    (`pointuv.train.distributed.shard_of`) and rank 0 writes the manifest with every rank's entries."""
    from pointuv.train import distributed

    info = distributed.init_distributed()
    try:
        return _sample(args, info)
    finally:
        distributed.shutdown()


def _sample(args: argparse.Namespace, info) -> int:
    import torch
    from tqdm.auto import tqdm

    from pointuv.config import config_hash, to_dict
    from pointuv.data import samples as sample_folder
    from pointuv.data.shape import PreparedDataset
    from pointuv.data.textured_mesh import write_textured_mesh
    from pointuv.precision import numerics
    from pointuv.seeds import texture_seed
    from pointuv.train import distributed
    from pointuv.train.checkpoint import load_models

    cfg = _config(args.config, args.overrides)
    method = _method(args.method, cfg)
    knobs = _sample_knobs(method, {"t_c": args.t_c, "sample_steps": args.sample_steps, "style": args.style})
    dataset = PreparedDataset(args.data)
    ids = list(args.ids) if args.ids else dataset.ids(args.split)
    missing = [i for i in ids if i not in dataset]
    if missing:
        raise CLIError(f"{dataset.root}: no prepared shape(s) {', '.join(map(repr, missing))}")
    if args.samples < 1:
        raise CLIError(f"--samples {args.samples}: must be >= 1")
    device = distributed.resolve_device(args.device)
    models = load_models(method, parse_checkpoints(args.checkpoint), device=device)

    out = claim_output_dir(args.out, "samples", legacy=_is_legacy_samples)
    fingerprint = {
        "method": method.variant,
        "stage_keys": {s: method.stage_key(s) for s in method.stages()},
        "knobs": knobs,
        "seed": args.seed,
        "config_hash": config_hash(to_dict(method.cfg)),
    }
    entries: dict[str, dict] = {}
    old = None if args.overwrite else sample_folder.read_manifest(out)
    if old is not None:
        if old.get("fingerprint") != fingerprint:
            raise CLIError(
                f"{out / sample_folder.SAMPLES_FILE}: holds samples of another method, checkpoint, seed "
                "or knobs; use another --out or --overwrite"
            )
        entries = {f"{e['shape_id']}/{e['sample']}": e for e in old["textures"]}
    distributed.group_barrier()  # every rank has read the old manifest before rank 0 rewrites it
    mine = distributed.shard_of(ids, info.rank, info.world_size)
    todo = [
        (sid, k)
        for sid in mine
        for k in range(args.samples)
        if not (f"{sid}/{k}" in entries and sample_folder.texture_path(out, sid, k).is_file())
    ]
    made: dict[str, dict] = {}

    def save_manifest() -> None:
        if info.is_main:
            sample_folder.write_manifest(
                out, fingerprint, entries.values(), checkpoint=args.checkpoint, data=dataset.root
            )

    bar = tqdm(total=len(todo), desc=f"sample {method.variant}", disable=args.quiet or not info.is_main)
    for start in range(0, len(todo), args.batch_size):
        chunk = todo[start : start + args.batch_size]
        shapes = [dataset[sid] for sid, _ in chunk]
        seeds = [texture_seed(args.seed, sid, k) for sid, k in chunk]
        with torch.no_grad(), numerics(device, cfg.bench.precision, cfg.bench.tf32):
            textures = method.sample(models, shapes, seeds, progress=False, **knobs)
        textures = [t.float() for t in textures]
        bad = [sid for (sid, _), tex in zip(chunk, textures) if not bool(torch.isfinite(tex).all())]
        if bad:
            raise CLIError(
                f"{' '.join(args.checkpoint)}: sampling gave NaN or infinite texels for "
                f"{', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''}; the checkpoint's networks are "
                "numerically broken (nothing was written for these shapes)"
            )
        extras = method.sample_intermediates()
        for j, ((sid, k), shape, tex, seed) in enumerate(zip(chunk, shapes, textures, seeds)):
            sample_folder.write_texture(out, sid, k, tex)
            folder = sample_folder.extras_dir(out, sid, k)
            for name, values in extras.items():
                sample_folder.write_intermediate(folder, name, values[j], shape.resolution)
            if not args.no_mesh:
                write_textured_mesh(folder, shape.vertices, shape.faces, shape.uv, tex)
            entries[f"{sid}/{k}"] = made[f"{sid}/{k}"] = sample_folder.manifest_entry(sid, k, seed, extras)
        save_manifest()
        bar.update(len(chunk))
    bar.close()
    gathered = distributed.gather_to_main(made)
    if not info.is_main:
        return 0
    for part in gathered:
        entries.update(part)
    save_manifest()
    n_made = sum(map(len, gathered))
    print(
        f"{n_made} textures written, {len(ids) * args.samples - n_made} already there: {out}"
        + (f" ({info.world_size} processes)" if info.distributed else "")
    )
    return 0


# --------------------------------------------------------------------------- info


def count_stage_parameters(method, stage: str) -> int:
    """Parameters of `stage`'s network, built on the meta device (no memory, no init cost)."""
    import torch

    try:
        with torch.device("meta"):
            model = method.build_model(stage)
    except (NotImplementedError, RuntimeError):
        model = method.build_model(stage)  # a builder that computes on real tensors
    return sum(p.numel() for p in model.parameters())


def run_info(args: argparse.Namespace) -> int:
    from pointuv.io import atomic_write_json
    from pointuv.methods.registry import METHODS

    cfg = _config(args.config, args.overrides)
    names = args.methods or list(METHODS)
    rows = []
    for name in names:
        method = _method(name, cfg)
        for stage in method.stages():
            rows.append(
                {
                    "method": name,
                    "stage": stage,
                    "stage_key": method.stage_key(stage),
                    "parameters": count_stage_parameters(method, stage),
                }
            )
    width = max((len(r["method"]) for r in rows), default=6)
    print(f"{'method':<{width}}  {'stage':<8} {'parameters':>12}  stage key")
    for r in rows:
        print(f"{r['method']:<{width}}  {r['stage']:<8} {r['parameters']:>12,}  {r['stage_key']}")
    if args.json:
        atomic_write_json(
            args.json, {"config": str(args.config) if args.config else "defaults (paper)", "networks": rows}
        )
    return 0


# --------------------------------------------------------------------------- parsers


def _common(p: argparse.ArgumentParser, config_required: bool = True) -> None:
    if config_required:
        p.add_argument("--config", type=Path, required=True, default=argparse.SUPPRESS, help="run config (YAML)")
    else:
        p.add_argument(
            "--config", type=Path, default=None, help="run config (YAML); None = built-in defaults (paper values)"
        )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, repeatable, e.g. --set fine.p_hybrid=1.0",
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    fmt = argparse.ArgumentDefaultsHelpFormatter

    p = subparsers.add_parser("methods", formatter_class=fmt, help="list the registered methods and ablation variants")
    p.set_defaults(func=run_methods)

    p = subparsers.add_parser("train", formatter_class=fmt, help="train a method's stages (works under torchrun, DDP)")
    _common(p)
    p.add_argument("--data", type=Path, required=True, default=argparse.SUPPRESS, help="prepared dataset folder")
    p.add_argument("--method", required=True, default=argparse.SUPPRESS, help="registry name (see `pointuv methods`)")
    p.add_argument("--stage", default="all", help="stage to train (e.g. coarse, fine), or all in order")
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        default=argparse.SUPPRESS,
        help="run folder; each stage trains in RUN_DIR/<stage_key>/",
    )
    p.add_argument("--split", default="train", help="split to train on")
    p.add_argument("--steps", type=int, default=None, help="total optimiser steps per stage; None = train.steps")
    p.add_argument("--restart", action="store_true", help="start afresh instead of resuming a stage's checkpoint")
    p.add_argument(
        "--dry-run", action="store_true", help="print the resolved config and the stage folders, train nothing"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_train)

    p = subparsers.add_parser(
        "sample", formatter_class=fmt, help="generate textures (PNG, intermediate maps, textured OBJ and GLB)"
    )
    _common(p)
    p.add_argument("--data", type=Path, required=True, default=argparse.SUPPRESS, help="prepared dataset folder")
    p.add_argument("--method", required=True, default=argparse.SUPPRESS, help="registry name (see `pointuv methods`)")
    p.add_argument(
        "--checkpoint",
        nargs="+",
        required=True,
        default=argparse.SUPPRESS,
        metavar="CKPT",
        help=(
            "a run folder (stages found by key), a checkpoint file (single-stage methods), or STAGE=PATH for each stage"
        ),
    )
    p.add_argument("--out", type=Path, required=True, default=argparse.SUPPRESS, help="output folder")
    p.add_argument("--split", default="test", help="split to sample when --ids is not given")
    p.add_argument("--ids", nargs="*", default=None, help="shape ids to sample; None = the whole --split")
    p.add_argument("--samples", type=int, default=1, help="textures per shape")
    p.add_argument("--seed", type=int, default=0, help="run seed; texture k of shape s is seeded from (seed, s, k)")
    p.add_argument(
        "--t-c", dest="t_c", type=float, default=None, help="condition truncation t_c; None = the config's fine.t_c"
    )
    p.add_argument(
        "--sample-steps", type=int, default=None, help="reverse steps; None = the config's diffusion.sample_steps"
    )
    p.add_argument(
        "--style", type=int, default=None, help="style label for every texture; None = drawn per texture from its seed"
    )
    p.add_argument("--batch-size", type=int, default=8, help="textures per network batch (results do not depend on it)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda[:i]")
    p.add_argument("--no-mesh", action="store_true", help="skip the textured OBJ / GLB exports")
    p.add_argument("--overwrite", action="store_true", help="resample everything, replacing what --out holds")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_sample)

    p = subparsers.add_parser("info", formatter_class=fmt, help="parameter counts of every network at a config")
    _common(p, config_required=False)
    p.add_argument("--methods", nargs="*", default=None, help="methods to list; None = all registered")
    p.add_argument("--json", type=Path, default=None, help="also write the counts as JSON here")
    p.set_defaults(func=run_info)
