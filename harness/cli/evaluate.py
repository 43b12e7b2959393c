"""`pointuv evaluate`: FID / KID (+ LPIPS) of generated textures or textured meshes on a prepared dataset.

    pointuv evaluate --data PREPARED_DIR --textures DIR [--split test] [--json OUT]
        FID / KID (and LPIPS diversity with --lpips) of generated textures on a prepared
        dataset's meshes. Textures: DIR/<shape id>.png (sample 0) or DIR/<shape id>/<k>.png
        (samples k = 0, 1, ...), each R x R RGB in the shape's atlas.
    pointuv evaluate --data PREPARED_DIR --meshes DIR [--tolerance 0.02] [--json OUT]
        FID / KID of textured meshes from any method (own UVs + images, vertex or face colours;
        OBJ+MTL+PNG, GLB, PLY), matched to the test shapes by id and checked against their
        geometry (`eval.meshes`: the matching rule, the tolerance, what is skipped), beside the
        floor row: the test shapes' own source meshes through the same path (docs/meshes.md).

--json OUT writes a metrics file (`harness.evaluate_record`; `-` = stdout) that `pointuv compare`
and `pointuv regress --candidate` read; --strict makes any unscored test shape (or extra texture
entry) exit code 1. Every output names the protocol (label + checksum) and N; `--config` /
`--set eval.KEY=VALUE` select the protocol's knobs (`EvalConfig`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from eval.api import evaluate_textures, load_texture_folder, lpips_diversity
from eval.cache import EvalCache, cache_size, format_bytes
from eval.diagnostics import texture_set_diagnostics
from eval.features import resolve_inception_weights
from eval.lpips_diversity import alexnet_trunk_path
from eval.meshes import (
    DEFAULT_TOLERANCE,
    FLOOR_NAME,
    FLOOR_NOTE,
    MATCH_RULE,
    evaluate_mesh_files,
    evaluate_meshes,
    source_mesh_files,
)
from eval.schema import to_json
from harness.cli.options import EVAL_CONFIG_HELP, FORMATTER, add_config_options, eval_protocol, say_for
from harness.dataset_view import CategoryDataset
from harness.evaluate_record import (
    ScoredSet,
    evaluation_file,
    keep_renders,
    mesh_renders_dir,
    renders_folder,
    write_evaluation,
)
from harness.shards import evaluate_sharded
from pointuv.config import load_config
from pointuv.data.samples import extra_texture_entries
from pointuv.train import distributed


def add_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="FID / KID (+ LPIPS) of generated textures on a prepared dataset",
        formatter_class=FORMATTER,
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--data", required=True, help="prepared dataset root")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--textures", help="folder: <shape id>.png or <shape id>/<sample>.png per test shape")
    what.add_argument(
        "--meshes", help="folder of textured meshes (**/<shape id>.obj or **/<shape id>/*.obj, .glb, .ply)"
    )
    p.add_argument(
        "--tolerance",
        type=float,
        default=None,
        help="--meshes: largest relative Chamfer distance to the test shape (default eval.meshes.DEFAULT_TOLERANCE)",
    )
    p.add_argument("--split", default="test", help="dataset split to evaluate")
    p.add_argument(
        "--json",
        default=None,
        help="write the result here as a metrics file (`pointuv compare` / `regress --candidate` read it); - = stdout",
    )
    p.add_argument("--cache", default=None, help="feature / G-buffer cache folder (default: DATA/.cache/eval)")
    p.add_argument("--no-cache", action="store_true", help="keep nothing on disk")
    p.add_argument(
        "--bootstrap", type=int, default=None, help="bootstrap resamples over meshes (default: eval.bootstrap)"
    )
    p.add_argument(
        "--lpips", action="store_true", help="also LPIPS diversity over each shape's samples (needs >= 2 per shape)"
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="exit 1 when any test shape is not scored (no mesh, refused or unreadable) or --textures has "
        "entries for no test shape",
    )
    p.add_argument("--name", default=None, help="the scored set's name in the --json file (default: meshes / textures)")
    p.add_argument(
        "--no-floor",
        action="store_true",
        help="--meshes: skip the floor row (the test shapes' own source meshes through the same path)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_config_options(p, EVAL_CONFIG_HELP, config_type=None)
    p.set_defaults(func=run_evaluate)


def run_evaluate(args) -> int:
    """FID / KID (and LPIPS) of a texture folder; under torchrun each rank extracts the features
    of its shard of the shapes and rank 0 computes and writes the result (`harness.shards`)."""
    info = distributed.init_distributed()
    try:
        return _evaluate(args, info)
    finally:
        distributed.shutdown()


def _check_weights(args, cfg, protocol) -> None:
    """Every weights file the evaluation will need, resolved and checked before the first
    forward pass, so a missing one fails before minutes of work rather than after."""
    resolve_inception_weights(cfg.inception_weights or None, protocol.weights_sha1)
    if args.lpips and cfg.lpips_trunk == "alexnet":
        alexnet_trunk_path(cfg.lpips_weights or None)


def _evaluate(args, info) -> int:
    cfg, protocol = eval_protocol(args)
    full_cfg = load_config(args.config, args.overrides)
    dataset = CategoryDataset(args.data)
    ids = dataset.ids(args.split)
    if not ids:
        raise ValueError(f"{args.data}: split {args.split!r} has no prepared shapes")
    _check_weights(args, cfg, protocol)
    cache = None if args.no_cache else (args.cache or Path(args.data) / ".cache" / "eval")
    say = say_for(args.json)
    if args.meshes:  # one process: the meshes are scored on rank 0 alone
        if not info.is_main:
            return 0
        return _evaluate_meshes(args, cfg, full_cfg, protocol, dataset, dataset.shapes(args.split), cache, say)
    if args.tolerance is not None:
        raise ValueError("--tolerance applies to --meshes only")
    boot = cfg.bootstrap if args.bootstrap is None else args.bootstrap
    shapes = textures = None
    if args.lpips:  # every shape's sample count, checked before any forward pass
        shapes = dataset.shapes(args.split)
        textures, _ = load_texture_folder(args.textures, shapes)
        per_shape = _lpips_inputs(args, shapes, textures)
    extra = extra_texture_entries(args.textures, ids)
    if info.distributed:
        res = evaluate_sharded(
            dataset,
            ids,
            args.textures,
            protocol,
            cache,
            boot,
            cfg.bootstrap_seed,
            cfg.inception_weights or None,
            cfg.batch_size,
        )
        if not info.is_main:
            return 0
    else:
        if shapes is None:
            shapes = dataset.shapes(args.split)
            textures, notes = load_texture_folder(args.textures, shapes)
        else:
            notes = load_texture_folder(args.textures, shapes)[1]
        res = evaluate_textures(
            shapes,
            textures,
            protocol,
            cache_dir=cache,
            bootstrap=boot,
            bootstrap_seed=cfg.bootstrap_seed,
            weights_path=cfg.inception_weights or None,
            batch_size=cfg.batch_size,
            progress=not args.quiet,
        )
        res.warnings.extend(notes)
    if extra:
        res.warnings.append(
            f"{len(extra)} entries of {args.textures} belong to no {args.split} shape and are not scored: "
            + ", ".join(extra[:20])
            + (" ..." if len(extra) > 20 else "")
        )
    say(res.summary())
    say(
        f"scored {len(ids)} of {len(ids)} {args.split} shapes"
        + (f"; {len(extra)} extra entries ignored" if extra else "")
    )
    lp = None
    if args.lpips:  # on rank 0 alone under torchrun
        if shapes is None:
            shapes = dataset.shapes(args.split)
            textures, _ = load_texture_folder(args.textures, shapes)
            per_shape = _lpips_inputs(args, shapes, textures)
        lp = lpips_diversity(
            shapes,
            per_shape,
            protocol,
            trunk=cfg.lpips_trunk,
            weights_path=cfg.lpips_weights or None,
            cache_dir=cache,
            bootstrap=boot,
            bootstrap_seed=cfg.bootstrap_seed,
            progress=not args.quiet,
        )
        say(lp.summary())
    # the per-mesh diagnostics (docs/diagnostics.md) of every sample, and the renders the SWD reads
    if shapes is None:
        shapes = dataset.shapes(args.split)
        textures, _ = load_texture_folder(args.textures, shapes)
    name = args.name or "textures"
    diagnostics = texture_set_diagnostics(shapes, textures)
    render_samples = _keep_renders(args, name, shapes, protocol, textures, cache)
    evaluation = {
        "mode": "textures",
        "data": str(args.data),
        "split": args.split,
        "textures": str(args.textures),
        "scored": len(ids),
        "test_shapes": len(ids),
        "extra_entries": extra,
    }
    _write_result(
        args,
        full_cfg,
        protocol,
        dataset,
        {name: _scored(res, f"textures of {args.textures}", lpips=lp, diagnostics=diagnostics, renders=render_samples)},
        evaluation,
        cache,
        say,
    )
    return 1 if args.strict and extra else 0


def _lpips_inputs(args, shapes, textures) -> dict:
    per_shape = {}
    for s in shapes:
        ks = sorted(k for sid, k in textures if sid == s.shape_id)
        if len(ks) < 2:
            raise ValueError(
                f"{args.textures}: --lpips needs at least 2 samples per shape; shape {s.shape_id!r} "
                f"has {len(ks)} (write {s.shape_id}/0.png, {s.shape_id}/1.png, ...)"
            )
        per_shape[s.shape_id] = [textures[(s.shape_id, k)] for k in ks]
    return per_shape


def _scored(result, description: str, role: str = "comparison", lpips=None, diagnostics=None, renders=None):
    return ScoredSet(result, description, role, lpips, diagnostics, renders or None)


def _json_file(args) -> Path | None:
    """The --json file when the result goes to a file (not stdout): its renders are kept beside it."""
    return Path(args.json) if args.json and args.json != "-" else None


def _keep_renders(args, name: str, shapes, protocol, textures, cache) -> int | None:
    """Write the real and the scored set's renders beside the --json file, for its SWD row
    (`harness.evaluate_record.keep_renders`); the samples per mesh written (None: no file)."""
    path = _json_file(args)
    if path is None:
        return None
    return keep_renders(path, name, shapes, protocol, textures, EvalCache(cache).gbuffer_dir, not args.quiet)


def _write_result(args, cfg, protocol, dataset, sets: dict, evaluation: dict, cache, say) -> None:
    """The metrics file (`harness.evaluate_record`) to --json (stdout for '-'), and the cache's size."""
    if cache is not None:
        say(f"cache {cache}: {format_bytes(cache_size(cache))} (empty it with `pointuv cache {cache} --clean`)")
    if not args.json:
        return
    if args.json == "-":
        m = evaluation_file(cfg, protocol, dataset, sets, evaluation, None)
        sys.stdout.write(json.dumps(to_json(m), indent=2) + "\n")
        return
    path = Path(args.json)
    m = evaluation_file(cfg, protocol, dataset, sets, evaluation, path, renders_folder(path))
    write_evaluation(m, path)
    say(
        f"wrote {path} (feature rows and the renders its SWD read in {path.stem}.features/; "
        "`pointuv compare` and `pointuv regress --candidate` read it)"
    )


def _evaluate_meshes(args, cfg, full_cfg, protocol, dataset, shapes, cache, say) -> int:
    if args.lpips:
        raise ValueError("--lpips needs several textures per shape; --meshes scores one mesh per shape")
    tol = DEFAULT_TOLERANCE if args.tolerance is None else args.tolerance
    boot = cfg.bootstrap if args.bootstrap is None else args.bootstrap
    kw = dict(
        tolerance=tol,
        cache_dir=cache,
        bootstrap=boot,
        bootstrap_seed=cfg.bootstrap_seed,
        weights_path=cfg.inception_weights or None,
        batch_size=cfg.batch_size,
        progress=not args.quiet,
    )
    name = args.name or "meshes"
    json_file = _json_file(args)
    score = evaluate_meshes(
        shapes,
        args.meshes,
        protocol,
        dataset.normalisation,
        render_dir=mesh_renders_dir(json_file, name) if json_file else None,
        **kw,
    )
    say(f"matching: {MATCH_RULE}")
    for path, why in score.skipped.items():
        say(f"skipped {path}: {why}")
    if score.missing:
        say(f"no mesh for {len(score.missing)} test shape(s): {', '.join(score.missing)}")
    say(score.result.summary())
    say(score.scored_line)
    used = [s for s in shapes if s.shape_id in score.used]
    kept = _keep_renders(args, name, used, protocol, None, cache)  # the real set's renders
    sets = {name: _scored(score.result, f"meshes of {args.meshes}", diagnostics=score.diagnostics, renders=kept)}
    floor = None
    if not args.no_floor:
        files, why_not = source_mesh_files(used, dataset.manifest)
        if why_not:
            say(
                f"floor not measured: {len(why_not)} source mesh(es) unavailable ("
                + "; ".join(f"{k}: {v}" for k, v in list(why_not.items())[:5])
                + ")"
            )
        else:
            floor = evaluate_mesh_files(
                used,
                files,
                protocol,
                dataset.normalisation,
                where="source meshes",
                render_dir=mesh_renders_dir(json_file, FLOOR_NAME) if json_file else None,
                **kw,
            )
            fid, kid = floor.result.fid, floor.result.kid.mean
            say(
                f"floor ({FLOOR_NAME}, the test shapes' own source meshes through the same path): "
                f"FID {fid:.2f}   KID x 10^2 {100 * kid:.2f}   on the same {len(floor.used)} shapes "
                f"(docs/meshes.md#the-floor)"
            )
            if len(floor.used) == len(used):
                sets[FLOOR_NAME] = _scored(
                    floor.result, FLOOR_NOTE, role="reference", diagnostics=floor.diagnostics, renders=kept
                )
            else:
                say(f"floor row not kept: {len(used) - len(floor.used)} source mesh(es) refused")
    evaluation = {
        "mode": "meshes",
        "data": str(args.data),
        "split": args.split,
        "meshes_folder": str(args.meshes),
        "tolerance": tol,
        "match_rule": MATCH_RULE,
        "meshes": score.used,
        "skipped": score.skipped,
        "missing": score.missing,
        "scored": len(score.used),
        "test_shapes": score.total,
        "floor": None
        if floor is None
        else {
            "name": FLOOR_NAME,
            "fid": floor.result.fid,
            "kid": floor.result.kid.mean,
            "meshes": floor.used,
            "skipped": floor.skipped,
        },
    }
    _write_result(args, full_cfg, protocol, dataset, sets, evaluation, cache, say)
    if args.strict and len(score.used) < score.total:
        say(f"--strict: {score.total - len(score.used)} test shape(s) not scored")
        return 1
    return 0
