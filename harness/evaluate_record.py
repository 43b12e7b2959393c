"""What `pointuv evaluate --json FILE` writes: a metrics file of the current schema (`eval.schema`).

The file is the one `pointuv compare`, `pointuv regress --candidate` and `pointuv report`
read, so two scored mesh or texture folders (a method before and after a change) compare
paired like two bench runs. Each scored set is a method entry (`meshes` / `textures`, or
`--name`), the floor of a mesh evaluation (`eval.meshes.FLOOR_NAME`) a reference entry beside
it; what was scored (folders, per-mesh files, skips, "scored N of M") is the file's
`evaluation` record. The per-mesh feature rows are kept beside the file, in `<FILE stem>.features/`
(`real.npz`, `<name>.npz`), recorded with their sha1 so a stale copy is refused.

Each set also carries what a bench run records beside FID / KID: its per-mesh diagnostics
(`eval.diagnostics`, given by the caller: `eval.diagnostics.texture_set_diagnostics`,
`eval.meshes.MeshScore.diagnostics`), precision / recall / density / coverage of its feature
rows (`eval.prdc`), and, when the caller wrote the sets' renders under `renders_root`
(`harness.swd_sets.write_set_renders`, the bench's layout: `<FILE stem>.features/renders/`), the
SWD of those PNGs; the file's `evaluation["renders_root"]` says where they are, so
`pointuv regress --candidate` can test the SWD paired against a bench run.

Test ids are grouped by the category the manifest records (shapes without one form "all"); with
several categories each gets its FID / KID and "all" covers every shape, as in the bench.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eval.diagnostics import diagnostic_records
from eval.feature_sets import NEGATIVE_KID_NOTE, FeatureSet, compute_metrics, estimate
from eval.meshes import FLOOR_NAME
from eval.paper import PAPER_CATEGORIES
from eval.prdc import prdc_records
from eval.schema import (
    LPIPS_RANDOM_NOTE,
    SCHEMA_VERSION,
    Dataset,
    FeatureFile,
    FidKid,
    Lpips,
    MethodResult,
    MetricsFile,
    Seeds,
    Weights,
    code_version,
    lpips_note,
    save_metrics,
)
from eval.schema import Protocol as ProtocolRecord
from harness.dataset_view import CategoryDataset, dataset_checksum, is_shapenet
from harness.runner import safe_name, utc_now
from harness.swd_sets import evaluation_swd, write_set_renders
from pointuv.config import config_hash, to_dict
from pointuv.errors import SettingError
from pointuv.io import read_json, sha1_file
from pointuv.outdir import OutputDirError, claim_output_dir, is_ours, writable_file

GIVEN_SAMPLES = "given: pointuv evaluate scores the files it is pointed at"


@dataclass
class ScoredSet:
    """One scored set of an evaluation.

    Attributes:
        result: its `eval.feature_sets.EvalResult` (real and generated rows included).
        description: what the set is (the table's footnote).
        role: "comparison" for what the user scored, "reference" for the floor.
        lpips: its `eval.lpips_diversity.LPIPSResult`, when measured.
    """

    result: Any
    description: str
    role: str = "comparison"
    lpips: Any = None
    diagnostics: dict[str, dict] | None = None  # mesh id -> {"values", "families", "gt"} (`eval.diagnostics`)
    render_samples: int | None = None  # samples per mesh whose renders lie under renders_root (None: none)


def test_ids_by_category(dataset: CategoryDataset, ids: list[str]) -> dict[str, list[str]]:
    """Category (manifest's, else "all") -> sorted ids."""
    out: dict[str, list[str]] = {}
    for i in ids:
        out.setdefault(str(dataset.manifest.get(i, {}).get("category") or "all"), []).append(i)
    return {c: sorted(v) for c, v in sorted(out.items())}


def _fid_kid(res, ids: list[str], protocol, bootstrap: int, seed: int) -> FidKid:
    if sorted(set(res.fake.groups.astype(str))) == sorted(ids):
        fid, kid = res.estimates()
        return FidKid(fid, kid, n_meshes=len(ids), n_real=res.real.n_images, n_fake=res.fake.n_images)
    r, f = res.real.subset(ids), res.fake.subset(ids)
    sub = compute_metrics(r, f, protocol, weights_sha1=res.weights_sha1, bootstrap=bootstrap, bootstrap_seed=seed)
    fid, kid = sub.estimates()
    return FidKid(fid, kid, n_meshes=len(ids), n_real=r.n_images, n_fake=f.n_images)


# names the file gives rows of its own: the floor of a mesh evaluation and the real set's rows file
RESERVED_NAMES = (FLOOR_NAME, "real")
# every metrics file has these fields; an evaluation's `evaluation` record is an object
_METRICS_FIELDS = ("schema_version", "run_name", "protocol", "weights", "dataset", "methods", "config_hash")


def check_set_name(name: str, flag: str = "--name") -> str:
    """`name`, if a scored set may bear it in the file: not a row the file adds itself (the floor,
    the real rows), not empty.

    Raises:
        SettingError: naming the clash (a ValueError).
    """
    if not name.strip():
        raise SettingError(f"{flag}: an empty name")
    if name in RESERVED_NAMES or name.replace("/", "_") in RESERVED_NAMES:
        raise SettingError(
            f"{flag} {name}: the name of a row the evaluation file adds itself ({', '.join(RESERVED_NAMES)}); "
            "give another name"
        )
    return name


def is_evaluation_file(path: str | Path) -> bool:
    """True if `path` is a metrics file `pointuv evaluate --json` wrote (schema fields and an
    `evaluation` record), by its content: a bench's metrics.json or a dataset's manifest is not."""
    try:
        doc = read_json(path)
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and all(k in doc for k in _METRICS_FIELDS) and isinstance(doc.get("evaluation"), dict)


def check_evaluation_output(path: str | Path, overwrite: bool = False, flag: str = "--json") -> Path:
    """Refuse, before any work, an evaluation file that would replace a file pointuv did not
    write for it (`pointuv.outdir.writable_file`) or feature rows that would go into a folder
    that is not the evaluation's own.

    Raises:
        OutputDirError: naming the path and the reason.
    """
    path = writable_file(path, is_evaluation_file, overwrite=overwrite, flag=flag)
    rows = features_folder(path)
    if rows.is_symlink():
        raise OutputDirError(
            f"{flag} {path}: the folder for its feature rows, {rows}, is a symbolic link (to {os.readlink(rows)}); "
            "pointuv never writes through a link: remove the link, or give another file name"
        )
    if rows.exists() and not (rows.is_dir() and (is_ours(rows) or _legacy_rows(rows, path))):
        raise OutputDirError(
            f"{flag} {path}: the folder for its feature rows, {rows}, exists and was not written by pointuv "
            "(no .pointuv-output); give another file name"
        )
    return path


def _legacy_rows(rows: Path, json_path: Path) -> bool:
    """A rows folder an earlier version wrote beside its evaluation file, before the marker."""
    return is_evaluation_file(json_path) and all(p.suffix == ".npz" and p.is_file() for p in rows.iterdir())


def features_folder(json_path: Path) -> Path:
    """Where the rows of `FILE.json` are kept: `FILE.features/` beside it."""
    return json_path.with_name(json_path.stem + ".features")


def renders_folder(json_path: Path) -> Path:
    """Where the renders of `FILE.json`'s sets are kept: `FILE.features/`, holding `renders/<set>/`
    as a bench run folder does (`harness.swd_sets.render_paths`)."""
    return features_folder(json_path)


def renders_root(metrics_file: Path, mf: MetricsFile) -> Path:
    """The folder holding `renders/<set>/` for a metrics file: a bench run's own folder, or the
    one an evaluation file records (`evaluation["renders_root"]`, relative to the file)."""
    folder = Path(metrics_file).parent
    rel = (mf.evaluation or {}).get("renders_root")
    return folder / rel if rel else folder


def evaluation_folder(json_path: Path) -> Path:
    """`features_folder(json_path)`, claimed for this evaluation (`pointuv.outdir.claim_output_dir`:
    new, empty or already ours, and marked) before its rows or renders are written into it."""
    return claim_output_dir(features_folder(json_path), "evaluation rows", legacy=lambda d: _legacy_rows(d, json_path))


def _keep(fs: FeatureSet, json_path: Path, name: str) -> FeatureFile:
    folder = evaluation_folder(json_path)
    path = folder / f"{name.replace('/', '_')}.npz"
    fs.save(path)
    return FeatureFile(str(path.relative_to(json_path.parent)), sha1_file(path))


def evaluation_file(
    cfg,
    protocol,
    dataset: CategoryDataset,
    sets: dict[str, ScoredSet],
    evaluation: dict[str, Any],
    json_path: Path | None,
    renders_root: Path | None = None,
) -> MetricsFile:
    """The metrics file of an evaluation; with `json_path`, the feature rows are written beside it.

    Args:
        cfg: the resolved `pointuv.config.Config`; protocol: the `eval.protocol.Protocol` used.
        sets: name -> `ScoredSet`; the first is the scored set, the real rows come from it.
        evaluation: the file's `evaluation` record.
        renders_root: where the real set's and the sets' renders were written (`renders/<set>/`),
            for the SWD; None: no SWD row.
    """
    first = next(iter(sets.values())).result
    scored = sorted(set(first.fake.groups.astype(str)))
    test_ids = test_ids_by_category(dataset, scored)
    boot, seed = cfg.eval.bootstrap, cfg.eval.bootstrap_seed
    methods: dict[str, MethodResult] = {}
    lpips_rec = None
    notes: list[str] = []
    for name, s in sets.items():
        cats = _category_rows(s.result, test_ids, scored, protocol, boot, seed, notes)
        if s.lpips is not None:
            lpips_rec = s.lpips
            notes += [n for n in s.lpips.notes if n not in notes]
        methods[name] = _method_result(name, s, cats, json_path)
        notes += [w for w in s.result.warnings if w not in notes]
        if any(fk.kid.value < 0 for fk in cats.values()) and NEGATIVE_KID_NOTE not in notes:
            notes.append(NEGATIVE_KID_NOTE)
    with_renders = {n: s.render_samples for n, s in sets.items() if s.render_samples}
    if renders_root is not None and with_renders:
        for name, rec in evaluation_swd(
            renders_root, scored, with_renders, protocol.views, protocol.background
        ).items():
            methods[name].set_metrics["swd"] = rec
        if json_path is not None:
            evaluation = {**evaluation, "renders_root": str(Path(renders_root).relative_to(json_path.parent))}
    trunk = lpips_rec.trunk if lpips_rec else protocol.lpips_trunk
    # the saved config names the network the protocol resolved (`eval.lpips_trunk: auto`)
    cfg = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, lpips_trunk=protocol.lpips_trunk))
    calibrated = lpips_rec.calibrated if lpips_rec else trunk != "random"
    lp_note = LPIPS_RANDOM_NOTE if not calibrated else lpips_note(trunk)
    if lpips_rec is not None and lp_note and lp_note not in notes:
        notes.append(lp_note)
    return MetricsFile(
        schema_version=SCHEMA_VERSION,
        run_name=f"evaluate {evaluation.get('mode', '')}".strip(),
        created=utc_now(),
        code=code_version(),
        protocol=ProtocolRecord(**protocol.to_json()),
        weights=Weights(
            inception_sha1=first.weights_sha1,
            lpips_trunk=trunk,
            lpips_calibrated=calibrated,
            lpips_sha1=lpips_rec.trunk_sha256 if lpips_rec else None,
        ),
        dataset=_dataset_record(dataset, scored, test_ids),
        seeds=Seeds(run=cfg.seed, bootstrap=seed, sample_rule=GIVEN_SAMPLES, camera_rule=protocol.camera_rule),
        config=to_dict(cfg),
        config_hash=config_hash(cfg),
        methods=methods,
        notes=notes,
        real_features=_keep(first.real, json_path, "real") if json_path else None,
        evaluation=evaluation,
    )


def _category_rows(result, test_ids: dict[str, list[str]], scored: list[str], protocol, boot: int, seed: int, notes):
    """{category: FID / KID} of one scored set, with an "all" row when there are several
    categories; a category with fewer than 2 real or generated images has no row (noted)."""
    if len(test_ids) <= 1:
        return {c: _fid_kid(result, ids, protocol, boot, seed) for c, ids in test_ids.items()}
    cats = {}
    for c, ids in test_ids.items():
        if result.fake.subset(ids).n_images < 2 or result.real.subset(ids).n_images < 2:
            note = f"category {c}: {len(ids)} mesh(es) x {protocol.views} view(s), too few images for FID / KID"
            notes += [note] if note not in notes else []
            continue
        cats[c] = _fid_kid(result, ids, protocol, boot, seed)
    cats["all"] = _fid_kid(result, scored, protocol, boot, seed)
    return cats


def _method_result(name: str, s: ScoredSet, cats: dict, json_path: Path | None) -> MethodResult:
    """One scored set's row of the file: its FID / KID by category, LPIPS, per-mesh diagnostics,
    set metrics and (with `json_path`) its feature rows written beside the file."""
    lp = None
    if s.lpips is not None:
        lp = Lpips(
            estimate(float(s.lpips.mean), s.lpips.interval),
            dict(s.lpips.per_mesh),
            s.lpips.samples,
            s.lpips.views,
            len(s.lpips.per_mesh),
        )
    set_ids = sorted(set(s.result.fake.groups.astype(str)))
    diags = {}
    if s.diagnostics:
        n = max((len(v["families"]) for v in s.diagnostics.values()), default=0)
        samples = max(1, int(s.render_samples or 0), n)
        diags = diagnostic_records(s.diagnostics, [i for i in set_ids if i in s.diagnostics], samples)
    return MethodResult(
        description=s.description,
        stages={},
        knobs={},
        categories=cats,
        lpips=lp,
        features=_keep(s.result.fake, json_path, name) if json_path else None,
        role=s.role,
        diagnostics=diags,
        set_metrics=prdc_records(s.result.real, s.result.fake, set_ids),
    )


def _dataset_record(dataset: CategoryDataset, scored: list[str], test_ids: dict[str, list[str]]) -> Dataset:
    """The file's dataset record: kind, root, the checksum of the scored shapes, their categories."""
    cats_sorted = sorted(test_ids)
    kind = "shapenet" if is_shapenet(dataset) else "meshes"
    return Dataset(
        kind=kind,
        root=str(Path(dataset.root).resolve()),
        checksum=dataset_checksum(dataset, scored),
        categories=cats_sorted,
        test_ids=test_ids,
        num_train=len(dataset.ids("train")),
        paper_comparable=kind == "shapenet" and len(cats_sorted) == 1 and cats_sorted[0] in PAPER_CATEGORIES,
        normalisation=dataset.normalisation,
    )


def write_evaluation(m: MetricsFile, json_path: Path) -> Path:
    """Validate and write atomically (the feature rows are already beside it)."""
    return save_metrics(m, json_path)


def keep_renders(
    json_path: Path,
    name: str,
    shapes,
    protocol,
    textures=None,
    cache_dir: str | Path | None = None,
    progress: bool = False,
) -> int:
    """Write the real set's and a texture set's protocol renders beside `FILE.json`
    (`renders_folder`, `harness.swd_sets.write_set_renders`) for its SWD row; returns the samples
    per mesh the SWD reads: samples 0 .. n - 1, n the most every shape has without a gap (every
    mesh contributes the same count; 0: some shape has no sample 0, no SWD).

    Args:
        textures: (shape id, k) -> (3, R, R) texture of the set `name`; None: the real set only
            (a mesh set writes its own renders while it is scored, `eval.meshes`).
    """
    root = evaluation_folder(json_path)
    write_set_renders(root, "real", shapes, protocol, None, cache_dir, progress)
    if textures is None:
        return 1

    def leading(sid: str) -> int:
        k = 0
        while (sid, k) in textures:
            k += 1
        return k

    n = min(leading(s.shape_id) for s in shapes)
    if n == 0:
        return 0
    write_set_renders(
        root, name, shapes, protocol, {k: v for k, v in textures.items() if k[1] < n}, cache_dir, progress
    )
    return n


def mesh_renders_dir(json_path: Path, name: str) -> Path:
    """Where a mesh set `name`'s renders go beside `FILE.json` (`eval.meshes.evaluate_mesh_files`'s
    `render_dir`): the bench's `renders/<set>/` under `renders_folder`."""
    return evaluation_folder(json_path) / "renders" / safe_name(name)
