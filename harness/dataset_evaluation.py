"""The evaluation of one folder on a prepared dataset: generated textures, or textured meshes.

`evaluate_folder` runs what `pointuv evaluate` was asked (`EvaluationRequest`): FID / KID (and
LPIPS diversity) of a texture folder, under torchrun sharded over ranks (`harness.shards`), or
FID / KID of a folder of textured meshes matched to the test shapes (`eval.meshes`) beside the
floor row (the test shapes' own source meshes through the same path); then every sample's
per-mesh diagnostics, the renders its SWD reads, and the metrics file
(`harness.evaluate_record`). The command line (`harness.cli.evaluate`) only turns flags into a
request; messages name the flags the user gave.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from eval.api import evaluate_textures, load_texture_folder, lpips_diversity
from eval.cache import EvalCache, cache_size, format_bytes
from eval.diagnostics import texture_set_diagnostics
from eval.features import resolve_inception_weights
from eval.lpips_weights import network_weights_path
from eval.meshes import (
    DEFAULT_TOLERANCE,
    FLOOR_NAME,
    FLOOR_NOTE,
    MATCH_RULE,
    MeshScore,
    evaluate_mesh_files,
    evaluate_meshes,
    source_mesh_files,
)
from eval.protocol import Protocol
from eval.schema import to_json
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
from pointuv.config import Config, EvalConfig
from pointuv.data.samples import extra_texture_entries
from pointuv.errors import InputDataError, SettingError
from pointuv.train.distributed import DistInfo


@dataclass(frozen=True)
class EvaluationRequest:
    """What to evaluate and where the result goes (the flags of `pointuv evaluate`).

    Attributes:
        data: prepared dataset root; `split` its split to score.
        textures: folder of <shape id>.png or <shape id>/<k>.png; exactly one of it and `meshes`.
        meshes: folder of textured meshes (**/<shape id>.obj, .glb, .ply, ...).
        json: metrics file to write, "-" for stdout, None for none.
        name: the scored set's name in the file (None: "textures" / "meshes").
        tolerance: --meshes: largest relative Chamfer distance (None: `DEFAULT_TOLERANCE`).
        bootstrap: resamples over meshes (None: `EvalConfig.bootstrap`).
        lpips: also LPIPS diversity over each shape's samples (textures only).
        strict: exit code 1 when a test shape is not scored or a texture entry is extra.
        floor: --meshes: measure the floor row.
        cache: feature / G-buffer cache folder, None to keep nothing on disk.
        progress: progress bars.
    """

    data: str | Path
    split: str
    textures: str | Path | None
    meshes: str | Path | None
    json: str | None
    name: str | None
    tolerance: float | None
    bootstrap: int | None
    lpips: bool
    strict: bool
    floor: bool
    cache: str | Path | None
    progress: bool

    @property
    def json_file(self) -> Path | None:
        """The --json file when the result goes to a file (not stdout): its renders are kept beside it."""
        return Path(self.json) if self.json and self.json != "-" else None


@dataclass
class _Run:
    """One evaluation's inputs, shared by its steps: the request, the `eval:` settings and the
    full config (saved in the metrics file), the protocol, the dataset and the line printer."""

    req: EvaluationRequest
    cfg: EvalConfig
    full_cfg: Config
    protocol: Protocol
    dataset: CategoryDataset
    say: Callable[..., None]


def evaluate_folder(
    req: EvaluationRequest,
    cfg: EvalConfig,
    full_cfg: Config,
    protocol: Protocol,
    info: DistInfo,
    say: Callable[..., None] = print,
) -> int:
    """Score `req`'s folder on its dataset and write its metrics file; the exit code (1: --strict
    and something was not scored). Under torchrun every rank takes part in the texture features
    and rank 0 alone scores, writes and prints; meshes are scored on rank 0 alone."""
    dataset = CategoryDataset(req.data)
    ids = dataset.ids(req.split)
    if not ids:
        raise InputDataError(f"{req.data}: split {req.split!r} has no prepared shapes")
    check_weights(cfg, protocol, req.lpips)
    run = _Run(req, cfg, full_cfg, protocol, dataset, say)
    if req.meshes:  # one process: the meshes are scored on rank 0 alone
        if not info.is_main:
            return 0
        return _evaluate_meshes(run)
    if req.tolerance is not None:
        raise SettingError("--tolerance applies to --meshes only")
    return _evaluate_textures(run, ids, info)


def check_weights(cfg: EvalConfig, protocol: Protocol, lpips: bool) -> None:
    """Every weights file the evaluation will need, resolved and checked before the first
    forward pass, so a missing one fails before minutes of work rather than after."""
    resolve_inception_weights(cfg.inception_weights or None, protocol.weights_sha1)
    if lpips:
        network_weights_path(protocol.lpips_trunk, cfg.lpips_weights or None)


# --------------------------------------------------------------------------- textures


def _evaluate_textures(run: _Run, ids: list[str], info: DistInfo) -> int:
    """FID / KID (and LPIPS) of the texture folder, its diagnostics and renders, the file."""
    req, cfg = run.req, run.cfg
    boot = cfg.bootstrap if req.bootstrap is None else req.bootstrap
    shapes = textures = per_shape = None
    if req.lpips:  # every shape's sample count, checked before any forward pass
        shapes = run.dataset.shapes(req.split)
        textures, _ = load_texture_folder(req.textures, shapes)
        per_shape = lpips_inputs(req.textures, shapes, textures)
    extra = extra_texture_entries(req.textures, ids)
    if info.distributed:
        res = evaluate_sharded(
            run.dataset,
            ids,
            req.textures,
            run.protocol,
            req.cache,
            boot,
            cfg.bootstrap_seed,
            cfg.inception_weights or None,
            cfg.batch_size,
        )
        if not info.is_main:
            return 0
    else:
        if shapes is None:
            shapes = run.dataset.shapes(req.split)
            textures, notes = load_texture_folder(req.textures, shapes)
        else:
            notes = load_texture_folder(req.textures, shapes)[1]
        res = evaluate_textures(
            shapes,
            textures,
            run.protocol,
            cache_dir=req.cache,
            bootstrap=boot,
            bootstrap_seed=cfg.bootstrap_seed,
            weights_path=cfg.inception_weights or None,
            batch_size=cfg.batch_size,
            progress=req.progress,
        )
        res.warnings.extend(notes)
    if extra:
        res.warnings.append(
            f"{len(extra)} entries of {req.textures} belong to no {req.split} shape and are not scored: "
            + ", ".join(extra[:20])
            + (" ..." if len(extra) > 20 else "")
        )
    run.say(res.summary())
    run.say(
        f"scored {len(ids)} of {len(ids)} {req.split} shapes"
        + (f"; {len(extra)} extra entries ignored" if extra else "")
    )
    if shapes is None:  # on rank 0 under torchrun: the shards' textures were read on their ranks
        shapes = run.dataset.shapes(req.split)
        textures, _ = load_texture_folder(req.textures, shapes)
        if req.lpips:
            per_shape = lpips_inputs(req.textures, shapes, textures)
    lp = _texture_lpips(run, shapes, per_shape, boot) if req.lpips else None
    _write_texture_result(run, ids, extra, shapes, textures, res, lp)
    return 1 if req.strict and extra else 0


def lpips_inputs(folder: Path, shapes, textures: dict) -> dict:
    """Each shape's samples in sample order, {shape id: [(R, R, 3) texture, ...]}; a shape with
    fewer than 2 samples is refused (LPIPS diversity compares samples of one shape)."""
    per_shape = {}
    for s in shapes:
        ks = sorted(k for sid, k in textures if sid == s.shape_id)
        if len(ks) < 2:
            raise InputDataError(
                f"{folder}: --lpips needs at least 2 samples per shape; shape {s.shape_id!r} "
                f"has {len(ks)} (write {s.shape_id}/0.png, {s.shape_id}/1.png, ...)"
            )
        per_shape[s.shape_id] = [textures[(s.shape_id, k)] for k in ks]
    return per_shape


def _texture_lpips(run: _Run, shapes, per_shape: dict, boot: int):
    """LPIPS diversity of every shape's samples (on rank 0 alone under torchrun)."""
    lp = lpips_diversity(
        shapes,
        per_shape,
        run.protocol,
        weights_path=run.cfg.lpips_weights or None,
        cache_dir=run.req.cache,
        bootstrap=boot,
        bootstrap_seed=run.cfg.bootstrap_seed,
        progress=run.req.progress,
    )
    run.say(lp.summary())
    return lp


def _write_texture_result(run: _Run, ids, extra, shapes, textures, res, lp) -> None:
    """The per-mesh diagnostics (docs/diagnostics.md) of every sample, the renders the SWD reads
    and the metrics file of the texture set."""
    req = run.req
    name = req.name or "textures"
    diagnostics = texture_set_diagnostics(shapes, textures)
    render_samples = _keep_renders(run, name, shapes, textures)
    evaluation = {
        "mode": "textures",
        "data": str(req.data),
        "split": req.split,
        "textures": str(req.textures),
        "scored": len(ids),
        "test_shapes": len(ids),
        "extra_entries": extra,
    }
    scored = ScoredSet(res, f"textures of {req.textures}", "comparison", lp, diagnostics, render_samples or None)
    _write_result(run, {name: scored}, evaluation)


# --------------------------------------------------------------------------- meshes


def _evaluate_meshes(run: _Run) -> int:
    """FID / KID of the mesh folder, the floor row beside it, and the file."""
    req = run.req
    if req.lpips:
        raise SettingError("--lpips needs several textures per shape; --meshes scores one mesh per shape")
    tol = DEFAULT_TOLERANCE if req.tolerance is None else req.tolerance
    kw = _mesh_scoring(run, tol)
    name = req.name or "meshes"
    json_file = req.json_file
    shapes = run.dataset.shapes(req.split)
    score = evaluate_meshes(
        shapes,
        req.meshes,
        run.protocol,
        run.dataset.normalisation,
        render_dir=mesh_renders_dir(json_file, name) if json_file else None,
        **kw,
    )
    run.say(f"matching: {MATCH_RULE}")
    for path, why in score.skipped.items():
        run.say(f"skipped {path}: {why}")
    if score.missing:
        run.say(f"no mesh for {len(score.missing)} test shape(s): {', '.join(score.missing)}")
    run.say(score.result.summary())
    run.say(score.scored_line)
    used = [s for s in shapes if s.shape_id in score.used]
    kept = _keep_renders(run, name, used, None)  # the real set's renders
    scored = ScoredSet(score.result, f"meshes of {req.meshes}", "comparison", None, score.diagnostics, kept or None)
    sets = {name: scored}
    floor = _floor(run, used, kw) if req.floor else None
    if floor is not None:
        if len(floor.used) == len(used):
            sets[FLOOR_NAME] = ScoredSet(floor.result, FLOOR_NOTE, "reference", None, floor.diagnostics, kept or None)
        else:
            run.say(f"floor row not kept: {len(used) - len(floor.used)} source mesh(es) refused")
    _write_result(run, sets, _mesh_evaluation(req, tol, score, floor))
    if req.strict and len(score.used) < score.total:
        run.say(f"--strict: {score.total - len(score.used)} test shape(s) not scored")
        return 1
    return 0


def _mesh_scoring(run: _Run, tolerance: float) -> dict:
    """The keyword arguments of `eval.meshes.evaluate_meshes` / `evaluate_mesh_files` that the
    scored folder and the floor share."""
    cfg = run.cfg
    return dict(
        tolerance=tolerance,
        cache_dir=run.req.cache,
        bootstrap=cfg.bootstrap if run.req.bootstrap is None else run.req.bootstrap,
        bootstrap_seed=cfg.bootstrap_seed,
        weights_path=cfg.inception_weights or None,
        batch_size=cfg.batch_size,
        progress=run.req.progress,
    )


def _floor(run: _Run, used, kw: dict) -> MeshScore | None:
    """The floor: the scored test shapes' own source meshes through the same path (None when a
    source mesh is unavailable, said in one line)."""
    files, why_not = source_mesh_files(used, run.dataset.manifest)
    if why_not:
        run.say(
            f"floor not measured: {len(why_not)} source mesh(es) unavailable ("
            + "; ".join(f"{k}: {v}" for k, v in list(why_not.items())[:5])
            + ")"
        )
        return None
    json_file = run.req.json_file
    floor = evaluate_mesh_files(
        used,
        files,
        run.protocol,
        run.dataset.normalisation,
        where="source meshes",
        render_dir=mesh_renders_dir(json_file, FLOOR_NAME) if json_file else None,
        **kw,
    )
    fid, kid = floor.result.fid, floor.result.kid.mean
    run.say(
        f"floor ({FLOOR_NAME}, the test shapes' own source meshes through the same path): "
        f"FID {fid:.2f}   KID x 10^2 {100 * kid:.2f}   on the same {len(floor.used)} shapes "
        f"(docs/meshes.md#the-floor)"
    )
    return floor


def _mesh_evaluation(req: EvaluationRequest, tolerance: float, score: MeshScore, floor: MeshScore | None) -> dict:
    """The metrics file's `evaluation` record of a mesh folder: what was matched, skipped, missing."""
    return {
        "mode": "meshes",
        "data": str(req.data),
        "split": req.split,
        "meshes_folder": str(req.meshes),
        "tolerance": tolerance,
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


# --------------------------------------------------------------------------- output


def _keep_renders(run: _Run, name: str, shapes, textures) -> int | None:
    """Write the real and the scored set's renders beside the --json file, for its SWD row
    (`harness.evaluate_record.keep_renders`); the samples per mesh written (None: no file)."""
    path = run.req.json_file
    if path is None:
        return None
    gbuffers = EvalCache(run.req.cache).gbuffer_dir
    return keep_renders(path, name, shapes, run.protocol, textures, gbuffers, run.req.progress)


def _write_result(run: _Run, sets: dict, evaluation: dict) -> None:
    """The metrics file (`harness.evaluate_record`) to --json (stdout for '-'), and the cache's size."""
    req, say = run.req, run.say
    if req.cache is not None:
        size = format_bytes(cache_size(req.cache))
        say(f"cache {req.cache}: {size} (empty it with `pointuv cache {req.cache} --clean`)")
    if not req.json:
        return
    if req.json == "-":
        m = evaluation_file(run.full_cfg, run.protocol, run.dataset, sets, evaluation, None)
        sys.stdout.write(json.dumps(to_json(m), indent=2) + "\n")
        return
    path = Path(req.json)
    m = evaluation_file(run.full_cfg, run.protocol, run.dataset, sets, evaluation, path, renders_folder(path))
    write_evaluation(m, path)
    say(
        f"wrote {path} (feature rows and the renders its SWD read in {path.stem}.features/; "
        "`pointuv compare` and `pointuv regress --candidate` read it)"
    )
