"""`pointuv render`, `pointuv metrics`, `pointuv evaluate`, `pointuv cache`: the evaluation from the command line.

    pointuv render SHAPE_DIR_OR_MESH [--texture PNG] --out DIR
        protocol views as PNG + cameras.json (per view: azimuth, elevation, radius, fovy and the
        4x4 camera-to-world matrix, OpenGL convention). A prepared shape folder renders its GT
        texture (or --texture, an atlas-sized PNG); a raw mesh file (.obj/.glb/.gltf/.ply) is
        normalised as preparation does (`pointuv.data.mesh.load_mesh`) and renders its own
        materials (or --texture through its own UVs).
    pointuv metrics --real DIR --fake DIR [--json OUT]
        FID / KID between two folders of images (sorted by name), like clean-fid's folder mode.
    pointuv evaluate --data PREPARED_DIR --textures DIR [--split test] [--json OUT]
        FID / KID (and LPIPS diversity with --lpips) of generated textures on a prepared
        dataset's meshes. Textures: DIR/<shape id>.png (sample 0) or DIR/<shape id>/<k>.png
        (samples k = 0, 1, ...), each R x R RGB in the shape's atlas.
    pointuv evaluate --data PREPARED_DIR --meshes DIR [--tolerance 0.02] [--json OUT]
        FID / KID of textured meshes from any method (own UVs + images, vertex or face colours;
        OBJ+MTL+PNG, GLB, PLY), matched to the test shapes by id and checked against their
        geometry (`eval.meshes`: the matching rule, the tolerance, what is skipped), beside the
        floor row: the test shapes' own source meshes through the same path (docs/meshes.md).
        --json OUT writes a metrics file (`harness.evaluate_record`; `-` = stdout) that
        `pointuv compare` and `pointuv regress --candidate` read; --strict makes any unscored
        test shape (or extra texture entry) exit code 1.
    pointuv cache DIR [--clean]
        size of an evaluation cache; --clean deletes the entries pointuv wrote (`eval.cache`).

Every output names the protocol (label + checksum) and N; `--config` / `--set eval.KEY=VALUE`
select the protocol's knobs (`EvalConfig`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pointuv.data.mesh import MESH_EXTENSIONS


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="YAML config whose `eval:` section sets the protocol knobs")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY.PATH=VALUE",
        help="config override, repeatable (e.g. eval.resize=legacy)",
    )


def register(subparsers) -> None:
    fmt = argparse.ArgumentDefaultsHelpFormatter
    p = subparsers.add_parser(
        "render",
        help="protocol views of a prepared shape or a mesh file as PNG + cameras.json",
        formatter_class=fmt,
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("source", help="prepared shape folder (with atlas.npz) or a mesh file (.obj/.glb/.gltf/.ply)")
    p.add_argument(
        "--texture",
        default=None,
        help="texture PNG (atlas-sized for a prepared shape); default: the GT / the mesh's materials",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--role",
        choices=("real", "fake"),
        default=None,
        help="camera stream (only matters with unpaired cameras); default real without --texture, else fake",
    )
    p.add_argument("--sample", type=int, default=0, help="sample index (unpaired cameras only)")
    p.add_argument(
        "--shape-id", default=None, help="id that seeds the cameras (default: the shape's id / the file stem)"
    )
    _add_config_args(p)
    p.set_defaults(func=run_render)

    p = subparsers.add_parser(
        "metrics",
        help="FID / KID between two folders of images",
        formatter_class=fmt,
        description="FID / KID (clean-fid folder mode) between two folders of images, sorted by name.",
    )
    p.add_argument("--real", required=True, help="folder of real images")
    p.add_argument("--fake", required=True, help="folder of generated images")
    p.add_argument("--json", default=None, help="write the result here (- = stdout)")
    p.add_argument("--cache", default=None, help="feature cache folder (default: none)")
    p.add_argument(
        "--bootstrap", type=int, default=None, help="bootstrap resamples over images (default: eval.bootstrap)"
    )
    _add_config_args(p)
    p.set_defaults(func=run_metrics)

    p = subparsers.add_parser(
        "evaluate",
        help="FID / KID (+ LPIPS) of generated textures on a prepared dataset",
        formatter_class=fmt,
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
    _add_config_args(p)
    p.set_defaults(func=run_evaluate)

    p = subparsers.add_parser(
        "cache",
        help="size of an evaluation cache, or empty it",
        formatter_class=fmt,
        description="Size of an evaluation cache (default DATA/.cache/eval) and, with --clean, "
        "delete the entries pointuv wrote there (nothing else).",
    )
    p.add_argument("folder", help="the cache folder (e.g. DATA/.cache/eval)")
    p.add_argument("--clean", action="store_true", help="delete the cache's own entries")
    p.set_defaults(func=run_cache)


def _eval_config(args):
    from pointuv.config import load_config

    return load_config(args.config, args.overrides).eval


def _protocol(args):
    from eval.protocol import protocol_from_config

    cfg = _eval_config(args)
    return cfg, protocol_from_config(cfg)


# --------------------------------------------------------------------------- render


def _render_prepared(src: Path, texture: Path | None, protocol, role: str, sample: int, shape_id: str | None):
    import numpy as np
    import torch

    from eval.api import render_views
    from eval.renders import fake_texture, real_texture
    from pointuv.data.shape import load_shape

    shape = load_shape(src, shape_id)
    if texture is None:
        tex = real_texture(shape, protocol)
    else:
        from pointuv.io import load_rgb

        img, _ = load_rgb(texture)
        if img.shape[:2] != (shape.resolution, shape.resolution):
            raise ValueError(
                f"{texture}: texture is {img.shape[1]}x{img.shape[0]}, the atlas of {src} is "
                f"{shape.resolution}x{shape.resolution}"
            )
        tex = torch.from_numpy(img.transpose(2, 0, 1).astype(np.float32) / 255.0)
        if role == "fake":
            tex = fake_texture(shape, tex, protocol)
    cams = protocol.cameras(shape.shape_id, role, sample)
    images = render_views(shape, tex[None], protocol, role, samples=[sample])[0]
    return shape.shape_id, cams, images


def _render_mesh_file(
    src: Path,
    texture: Path | None,
    protocol,
    role: str,
    sample: int,
    shape_id: str | None,
    on_missing_texture: str = "fallback",
):
    import sys

    import numpy as np

    from eval.meshes import render_mesh
    from pointuv.data.mesh import load_mesh

    mesh = load_mesh(src, on_missing_texture=on_missing_texture)
    for w in mesh.warnings:  # what was assumed (e.g. a texture its UVs cannot apply): said, counted
        print(f"pointuv render: warning: {src}: {w}", file=sys.stderr)
    sid = shape_id or src.stem
    cams = protocol.cameras(sid, role, sample)
    tex_img = None
    if texture is not None:
        from pointuv.io import load_rgb

        if not np.isfinite(mesh.corner_uv).all():
            raise ValueError(f"{src}: --texture needs UVs on every face; this mesh has faces without UVs")
        tex_img = load_rgb(texture)[0].astype(np.float32) / 255.0
    return sid, cams, render_mesh(mesh, mesh.vertices, cams, protocol, tex_img)


def run_render(args) -> int:
    from eval.resize import quantize
    from pointuv.io import atomic_write_json, save_png
    from pointuv.outdir import claim_output_dir, json_has_fields

    _, protocol = _protocol(args)
    src = Path(args.source)
    texture = Path(args.texture) if args.texture else None
    if texture is not None and not texture.is_file():
        raise FileNotFoundError(f"{texture}: texture file not found")
    role = args.role or ("real" if texture is None else "fake")
    if src.is_dir():
        if not (src / "atlas.npz").is_file():
            raise FileNotFoundError(
                f"{src}: not a prepared shape folder (no atlas.npz); give a shape folder of a "
                "prepared dataset or a mesh file"
            )
        sid, cams, images = _render_prepared(src, texture, protocol, role, args.sample, args.shape_id)
    elif src.is_file() and src.suffix.lower() in MESH_EXTENSIONS:
        from pointuv.config import load_config

        on_missing = load_config(args.config, args.overrides).data.on_missing_texture
        sid, cams, images = _render_mesh_file(src, texture, protocol, role, args.sample, args.shape_id, on_missing)
    else:
        raise FileNotFoundError(
            f"{src}: neither a prepared shape folder nor a mesh file ({', '.join(MESH_EXTENSIONS)})"
        )
    # a folder of an earlier version: our cameras.json (its protocol, views and convention fields)
    out = claim_output_dir(
        args.out, "render", legacy=lambda d: json_has_fields(d / "cameras.json", ("protocol", "views", "convention"))
    )
    names = []
    for i, img in enumerate(quantize(images)):
        names.append(f"view_{i:02d}.png")
        save_png(out / names[-1], img.permute(1, 2, 0).numpy())
    atomic_write_json(
        out / "cameras.json",
        {
            "protocol": protocol.to_json(),
            "shape_id": sid,
            "source": str(src),
            "role": role,
            "sample": args.sample,
            "texture": str(texture) if texture else None,
            "resolution": protocol.resolution,
            "convention": (
                "OpenGL camera-to-world (camera looks down -z, +y up); azimuth about +y from +z towards +x, degrees"
            ),
            "views": [
                {
                    "file": n,
                    "index": i,
                    "azimuth": c.azimuth,
                    "elevation": c.elevation,
                    "radius": c.radius,
                    "fovy": c.fovy,
                    "cam_to_world": c.cam_to_world().tolist(),
                }
                for i, (n, c) in enumerate(zip(names, cams))
            ],
        },
    )
    print(f"{len(names)} views of {sid} -> {out} ({protocol})")
    return 0


# --------------------------------------------------------------------------- metrics


def run_metrics(args) -> int:
    from eval.api import compute_metrics, folder_features
    from eval.features import inception_weights_sha1
    from pointuv.io import atomic_write_json

    cfg, protocol = _protocol(args)
    kw = dict(
        protocol=protocol, cache_dir=args.cache, weights_path=cfg.inception_weights or None, batch_size=cfg.batch_size
    )
    real, notes_r = folder_features(args.real, **kw)
    fake, notes_f = folder_features(args.fake, **kw)
    notes = notes_r + notes_f
    shape_r, shape_f = _first_size(args.real), _first_size(args.fake)
    if shape_r != shape_f:
        notes.append(
            f"real images are {shape_r[0]}x{shape_r[1]}, generated {shape_f[0]}x{shape_f[1]}; both are resized to "
            f"{protocol.feature_size}"
        )
    boot = cfg.bootstrap if args.bootstrap is None else args.bootstrap
    weights_sha1 = inception_weights_sha1(cfg.inception_weights or None, protocol.weights_sha1)
    res = compute_metrics(real, fake, protocol, weights_sha1, boot, cfg.bootstrap_seed, notes, group_unit="images")
    _say(args)(res.summary())
    payload = {**res.to_json(), "mode": "folders", "real": str(args.real), "fake": str(args.fake)}
    if args.json == "-":
        import json
        import sys

        sys.stdout.write(json.dumps(payload, indent=2) + "\n")
    elif args.json:
        atomic_write_json(args.json, payload)
    return 0


def _first_size(folder) -> tuple[int, int]:
    from eval.api import IMAGE_EXTENSIONS
    from pointuv.io import read_image

    first = min(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
    h, w = read_image(first)[0].shape[:2]
    return w, h


# --------------------------------------------------------------------------- evaluate


def run_evaluate(args) -> int:
    """FID / KID (and LPIPS) of a texture folder; under torchrun each rank extracts the features
    of its shard of the shapes and rank 0 computes and writes the result (`harness.shards`)."""
    from pointuv.train import distributed

    info = distributed.init_distributed()
    try:
        return _evaluate(args, info)
    finally:
        distributed.shutdown()


def _say(args):
    """print for the human-readable lines: stderr when --json - keeps stdout for the JSON."""
    import sys

    stream = sys.stderr if args.json == "-" else sys.stdout
    return lambda *a: print(*a, file=stream)


def _check_weights(args, cfg, protocol) -> None:
    """Every weights file the evaluation will need, resolved and checked before the first
    forward pass, so a missing one fails before minutes of work rather than after."""
    from eval.features import resolve_inception_weights

    resolve_inception_weights(cfg.inception_weights or None, protocol.weights_sha1)
    if args.lpips:
        from eval.lpips_weights import network_weights_path

        network_weights_path(protocol.lpips_trunk, cfg.lpips_weights or None)


def _evaluate(args, info) -> int:
    from eval.api import evaluate_textures, load_texture_folder
    from harness.dataset_view import CategoryDataset
    from harness.shards import evaluate_sharded
    from pointuv.data.samples import extra_texture_entries

    cfg, protocol = _protocol(args)
    full_cfg = _full_config(args)
    dataset = CategoryDataset(args.data)
    ids = dataset.ids(args.split)
    if not ids:
        raise ValueError(f"{args.data}: split {args.split!r} has no prepared shapes")
    _check_weights(args, cfg, protocol)
    cache = None if args.no_cache else (args.cache or Path(args.data) / ".cache" / "eval")
    say = _say(args)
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
        from eval.api import lpips_diversity

        if shapes is None:
            shapes = dataset.shapes(args.split)
            textures, _ = load_texture_folder(args.textures, shapes)
            per_shape = _lpips_inputs(args, shapes, textures)
        lp = lpips_diversity(
            shapes,
            per_shape,
            protocol,
            weights_path=cfg.lpips_weights or None,
            cache_dir=cache,
            bootstrap=boot,
            bootstrap_seed=cfg.bootstrap_seed,
            progress=not args.quiet,
        )
        say(lp.summary())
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
        {args.name or "textures": _scored(res, f"textures of {args.textures}", lpips=lp)},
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


def _scored(result, description: str, role: str = "comparison", lpips=None):
    from harness.evaluate_record import ScoredSet

    return ScoredSet(result, description, role, lpips)


def _full_config(args):
    from pointuv.config import load_config

    return load_config(args.config, args.overrides)


def _write_result(args, cfg, protocol, dataset, sets: dict, evaluation: dict, cache, say) -> None:
    """The metrics file (`harness.evaluate_record`) to --json (stdout for '-'), and the cache's size."""
    import json
    import sys

    from eval.cache import cache_size, format_bytes
    from eval.schema import to_json
    from harness.evaluate_record import evaluation_file, write_evaluation

    if cache is not None:
        say(f"cache {cache}: {format_bytes(cache_size(cache))} (empty it with `pointuv cache {cache} --clean`)")
    if not args.json:
        return
    if args.json == "-":
        m = evaluation_file(cfg, protocol, dataset, sets, evaluation, None)
        sys.stdout.write(json.dumps(to_json(m), indent=2) + "\n")
        return
    path = Path(args.json)
    m = evaluation_file(cfg, protocol, dataset, sets, evaluation, path)
    write_evaluation(m, path)
    say(
        f"wrote {path} (feature rows in {path.stem}.features/; "
        "`pointuv compare` and `pointuv regress --candidate` read it)"
    )


def _evaluate_meshes(args, cfg, full_cfg, protocol, dataset, shapes, cache, say) -> int:
    from eval.meshes import (
        DEFAULT_TOLERANCE,
        FLOOR_NAME,
        FLOOR_NOTE,
        MATCH_RULE,
        evaluate_mesh_files,
        evaluate_meshes,
        source_mesh_files,
    )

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
    score = evaluate_meshes(shapes, args.meshes, protocol, dataset.normalisation, **kw)
    say(f"matching: {MATCH_RULE}")
    for path, why in score.skipped.items():
        say(f"skipped {path}: {why}")
    if score.missing:
        say(f"no mesh for {len(score.missing)} test shape(s): {', '.join(score.missing)}")
    say(score.result.summary())
    say(score.scored_line)
    name = args.name or "meshes"
    sets = {name: _scored(score.result, f"meshes of {args.meshes}")}
    floor = None
    if not args.no_floor:
        used = [s for s in shapes if s.shape_id in score.used]
        files, why_not = source_mesh_files(used, dataset.manifest)
        if why_not:
            say(
                f"floor not measured: {len(why_not)} source mesh(es) unavailable ("
                + "; ".join(f"{k}: {v}" for k, v in list(why_not.items())[:5])
                + ")"
            )
        else:
            floor = evaluate_mesh_files(used, files, protocol, dataset.normalisation, where="source meshes", **kw)
            fid, kid = floor.result.fid, floor.result.kid.mean
            say(
                f"floor ({FLOOR_NAME}, the test shapes' own source meshes through the same path): "
                f"FID {fid:.2f}   KID x 10^2 {100 * kid:.2f}   on the same {len(floor.used)} shapes "
                f"(docs/meshes.md#the-floor)"
            )
            if len(floor.used) == len(used):
                sets[FLOOR_NAME] = _scored(floor.result, FLOOR_NOTE, role="reference")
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


# --------------------------------------------------------------------------- cache


def run_cache(args) -> int:
    from eval.cache import cache_entries, clean_cache, format_bytes

    folder = Path(args.folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: cache folder not found")
    ours, other = cache_entries(folder)
    size = sum(p.stat().st_size for p in ours)
    if not args.clean:
        print(
            f"cache {folder}: {len(ours)} entries, {format_bytes(size)}"
            + (f"; {len(other)} other files (not pointuv's, never deleted)" if other else "")
        )
        return 0
    n, freed, kept = clean_cache(folder)
    print(
        f"cache {folder}: deleted {n} entries, freed {format_bytes(freed)}"
        + (f"; kept {len(kept)} files pointuv did not write: {', '.join(map(str, kept[:5]))}" if kept else "")
    )
    return 0
