"""`pointuv prepare`: source meshes -> prepared shapes (the writer of `pointuv.data.shape`'s contract).

Per shape (`prepare_shape`, run in a pool of `data.workers` processes): load and validate the
mesh (`mesh.load_mesh`), unwrap it with xatlas into one R x R atlas (`atlas.unwrap`),
rasterise the atlas (`atlas.rasterize`) into coordinate / normal / mask maps, transfer the GT
texture (`transfer.gt_texture`, "direct" or "backproject"), take K farthest-point samples of
the valid texels' surface points (`fps.farthest_point_sample_np`, index-identical to
`ops.sampling.farthest_point_sample`), and write the shape folder, including a textured
OBJ / MTL / PNG of the normalised mesh in its new atlas.

Then, for the whole dataset: `splits.json` (from a split file, or a seeded split), style
labels fitted on the training split (`style.json`, `style_model.npz`), the resolved
`config.yaml`, and `manifest.json`.

Sources (`pointuv.data.sources`): `--source shapenet` (ShapeNetCore v2), `--source meshes` (any
folder of meshes), `--source authors` (the authors' preprocessed release, `pointuv.data.authors`:
their atlas, maps, points, splits and style labels, in the source frame). Shape folders are
written and swapped in by `pointuv.data.shape_folder`.

Resumable and atomic: a shape folder is assembled in `OUT/.staging/` and swapped in whole, its
meta.json records the source content hash and the data-config hash, and the manifest records
the shape after its folder is in place. A rerun recomputes only shapes whose source files or
data settings changed (a shape whose folder is complete but missing from the manifest, as
after a kill, is adopted; a half-written one never is). Failed shapes are not retried unless
their inputs change or `--retry-failed` is given.

Split files and the seeded split: `pointuv.data.sources`. This module is the pipeline of one
shape and of the dataset (manifest, resumption, pool, styles, CLI) and stays whole (over 500
lines) so the resumption rules read in one place.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import shutil
import sys
import time
import traceback
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from pointuv.config import Config, DataConfig, config_hash, save_config
from pointuv.data import authors
from pointuv.data.atlas import AtlasError, rasterize, surface_maps, texel_points, unwrap
from pointuv.data.companions import source_hash
from pointuv.data.fps import farthest_point_sample_np
from pointuv.data.mesh import MeshError, SourceMesh, UnsupportedMeshError, load_mesh, source_files
from pointuv.data.shape import (
    MANIFEST_FILE,
    META_FILE,
    NORMALISATION_UNIT_CUBE,
    POINTS_FILE,
    SPLITS_FILE,
    STYLE_FILE,
    STYLE_MODEL_FILE,
)
from pointuv.data.shape_folder import shape_folder_complete, swap_in, write_shape_dir
from pointuv.data.sources import (
    PrepareError,
    SourceItem,
    discover_meshes,
    discover_shapenet,
    read_split_file,
    seeded_split,
)
from pointuv.data.style import fit_style_model
from pointuv.data.toy_parts import add_toy_parts
from pointuv.data.transfer import GT_METHODS, TransferError, gt_texture
from pointuv.errors import MissingInputError
from pointuv.io import atomic_write_json, read_json
from pointuv.outdir import claim_output_dir
from pointuv.watchdog import die_with_parent

PIPELINE_VERSION = 1
# data settings that do not change a prepared shape (so changing them recomputes nothing)
_DATASET_LEVEL_KEYS = ("workers", "style_clusters", "style_pca", "style_seed", "test_fraction", "split_seed")


# --------------------------------------------------------------------------- hashing


def shape_config(data: DataConfig) -> dict:
    """The data settings a prepared shape depends on (plus the pipeline version)."""
    d = dataclasses.asdict(data)
    for k in _DATASET_LEVEL_KEYS:
        d.pop(k, None)
    d["pipeline_version"] = PIPELINE_VERSION
    return d


def data_config_hash(data: DataConfig) -> str:
    return config_hash(shape_config(data))


def _source_stat(path: Path, extra: tuple[Path, ...] = ()) -> list:
    out = []
    for f in dict.fromkeys([*source_files(path), *extra]):
        try:
            st = f.stat()
            out.append([f.name, st.st_size, st.st_mtime_ns])
        except OSError:
            out.append([f.name, None, None])
    return out


# --------------------------------------------------------------------------- one shape


def compute_shape(source: SourceMesh, data: DataConfig) -> tuple[dict[str, np.ndarray], dict]:
    """All arrays of a prepared shape from a loaded source mesh.

    Returns:
        (arrays, info): arrays keyed coord, normal, mask, texture, xyz, point_normal, color,
        texel, vertices, faces, uv; info with chart_count, coverage and per-stage seconds.

    Raises:
        AtlasError, TransferError, PrepareError.
    """
    t = {}
    t0 = time.perf_counter()
    atlas = unwrap(source.vertices, source.faces, data.resolution, data.gutter)
    t["xatlas"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    raster = rasterize(atlas.uv, atlas.faces, data.resolution)
    if len(raster.face) < data.num_points:
        raise PrepareError(
            f"only {len(raster.face)} texels covered at resolution {data.resolution}, fewer than "
            f"data.num_points={data.num_points}; raise data.resolution"
        )
    coord, normal, mask = surface_maps(source.vertices, source.faces, atlas, raster, data.normals, data.crease_angle)
    t["rasterize"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    texture, colors = gt_texture(
        source,
        raster,
        texel_points(atlas, raster),
        data.gt_method,
        data.dilate,
        data.backproject_views,
        data.backproject_resolution,
    )
    t["transfer"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    pts = coord[mask]  # row-major = raster.texel order
    idx = farthest_point_sample_np(pts, data.num_points)
    t["fps"] = time.perf_counter() - t0
    arrays = dict(
        coord=coord,
        normal=normal,
        mask=mask,
        texture=texture,
        xyz=pts[idx].astype(np.float32),
        point_normal=normal[mask][idx].astype(np.float32),
        color=colors[idx].astype(np.float32),
        texel=raster.texel[idx].astype(np.int64),
        vertices=atlas.vertices.astype(np.float32),
        faces=atlas.faces.astype(np.int64),
        uv=atlas.uv.astype(np.float32),
    )
    info = dict(
        chart_count=atlas.chart_count,
        texels_per_unit=atlas.texels_per_unit,
        valid_texels=int(mask.sum()),
        coverage=float(mask.mean()),
        seconds=t,
    )
    return arrays, info


def prepare_shape(item: SourceItem, data: DataConfig, out: Path, src_hash: str | None = None) -> dict:
    """Prepare one shape into `out/<shape_id>/` and return its manifest entry.

    Expected failures (bad mesh, atlas, transfer) come back as status "failed" with a reason;
    nothing is written for them.
    """
    out = Path(out)
    entry = {
        "source": str(item.path),
        "category": item.category,
        "source_hash": src_hash,
        "config_hash": data_config_hash(data),
        "frame": {"normalisation": NORMALISATION_UNIT_CUBE},
    }
    t_start = time.perf_counter()
    try:
        if entry["source_hash"] is None:
            entry["source_hash"] = source_hash(item.path)
        t0 = time.perf_counter()
        source = load_mesh(item.path, data.max_faces, data.on_missing_texture)
        t_load = time.perf_counter() - t0
        arrays, info = compute_shape(source, data)
        info["seconds"] = {"load": t_load, **info["seconds"]}
        meta = {
            "shape_id": item.shape_id,
            "category": item.category,
            "source": str(item.path),
            "source_hash": entry["source_hash"],
            "config_hash": entry["config_hash"],
            "pipeline_version": PIPELINE_VERSION,
            "resolution": data.resolution,
            "num_points": data.num_points,
            "gt_method": data.gt_method,
            "normals": data.normals,
            "num_faces": source.num_faces,
            "num_input_faces": source.num_input_faces,
            "num_degenerate_faces": source.num_degenerate,
            "num_vertices": int(len(arrays["vertices"])),
            "normalisation": {"center": source.center.tolist(), "scale": source.scale},
            "warnings": list(source.warnings),
            **info,
        }
        staging = out / ".staging" / uuid.uuid4().hex
        write_shape_dir(staging, arrays, meta)
        swap_in(staging, out / item.shape_id, out)
        entry.update(status="prepared", reason="", warnings=list(source.warnings))
    except UnsupportedMeshError as e:
        entry.update(status="skipped", reason=str(e))
    except (MeshError, AtlasError, TransferError, PrepareError) as e:
        msg = str(e)
        entry.update(status="failed", reason=msg if msg.startswith(str(item.path)) else f"{item.path}: {msg}")
    except Exception as e:  # noqa: BLE001 - one bad shape must not stop the batch; the traceback is kept
        entry.update(
            status="failed", reason=f"{item.path}: unexpected {type(e).__name__}: {e}", traceback=traceback.format_exc()
        )
    entry["seconds"] = round(time.perf_counter() - t_start, 3)
    return entry


def _work(task: tuple) -> tuple[str, dict]:
    prepare_fn, item, data_dict, out, src_hash = task
    return item.shape_id, prepare_fn(item, DataConfig(**data_dict), Path(out), src_hash)


def _init_worker(parent_pid: int | None = None) -> None:
    die_with_parent(parent_pid)  # a killed prepare leaves no worker writing into --out
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

    torch.set_num_threads(1)


# --------------------------------------------------------------------------- dataset


@dataclass
class PrepareSummary:
    """What a prepare run did. `ok` is False when any shape failed."""

    out: Path
    prepared: list[str] = field(default_factory=list)  # computed in this run
    up_to_date: list[str] = field(default_factory=list)  # reused from an earlier run
    failed: dict[str, str] = field(default_factory=dict)  # id -> reason
    warnings: dict[str, list[str]] = field(default_factory=dict)  # id -> what was repaired or assumed
    skipped: dict[str, str] = field(default_factory=dict)  # path or id -> reason
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0
    splits: dict[str, int] = field(default_factory=dict)  # split -> prepared shapes in it
    split_rule: str = ""  # how the split was made (seeded fraction, split file, the release)

    @property
    def ok(self) -> bool:
        return not self.failed

    @property
    def num_prepared(self) -> int:
        return len(self.prepared) + len(self.up_to_date)

    def format(self) -> str:
        lines = [
            f"prepared {self.num_prepared} ({len(self.prepared)} computed, {len(self.up_to_date)} up to date), "
            f"failed {len(self.failed)}, skipped {len(self.skipped)}, "
            f"warnings {sum(map(len, self.warnings.values()))} in {self.seconds:.1f} s -> {self.out}"
        ]
        if self.splits:
            total = sum(self.splits.values())
            lines.append(
                "split: "
                + ", ".join(f"{k} {n}" for k, n in self.splits.items())
                + (f" ({self.split_rule})" if self.split_rule else "")
            )
            if self.splits.get("test", 0) < total:
                lines.append(
                    "  evaluate scores the test split only; to score every mesh of a folder as the test set, "
                    "prepare it with --set data.test_fraction=1 (docs/meshes.md)"
                )
        lines += [f"  failed  {sid}: {r}" for sid, r in sorted(self.failed.items())]
        lines += [f"  skipped {p}: {r}" for p, r in sorted(self.skipped.items())]
        lines += [f"  warning {sid}: {w}" for sid, ws in sorted(self.warnings.items()) for w in ws]
        lines += [f"  note    {n}" for n in self.notes]
        return "\n".join(lines)


def _validate_data(data: DataConfig) -> None:
    if data.gt_method not in GT_METHODS:
        raise PrepareError(f"data.gt_method must be one of {GT_METHODS}, got {data.gt_method!r}")
    if data.normals not in ("face", "smooth"):
        raise PrepareError(f"data.normals must be 'face' or 'smooth', got {data.normals!r}")
    if data.on_missing_texture not in ("fallback", "fail"):
        raise PrepareError(f"data.on_missing_texture must be 'fallback' or 'fail', got {data.on_missing_texture!r}")
    if data.resolution < 8 or data.num_points < 1 or data.gutter < 0 or data.dilate < 0 or data.workers < 1:
        raise PrepareError(
            "data: need resolution >= 8, num_points >= 1, gutter >= 0, dilate >= 0, workers >= 1 "
            f"(got {data.resolution}, {data.num_points}, {data.gutter}, {data.dilate}, {data.workers})"
        )


PROGRESS_LINE_S = 30.0  # seconds between progress lines when stderr is not a terminal


class ProgressLines:
    """Progress of a preparation as plain lines (for a log file or a CI job, where a tqdm bar's
    carriage returns would pile up): "prepare: N / TOTAL shapes (P prepared, F failed, S skipped),
    T s, last ID" after the first shape, then at most every `interval_s` seconds, and after the last.

    Args:
        total: shapes to prepare; stream: where the lines go (default stderr);
        interval_s: least seconds between two lines; clock: seconds (default time.monotonic).
    """

    def __init__(self, total: int, stream=None, interval_s: float = PROGRESS_LINE_S, clock=time.monotonic):
        self.total, self.stream, self.interval_s, self.clock = total, stream, interval_s, clock
        self.t0 = self.last = clock()
        self.done = 0
        self.status: dict[str, int] = {"prepared": 0, "failed": 0, "skipped": 0}

    def update(self, shape_id: str, status: str) -> None:
        """One more shape finished with `status` ("prepared", "failed" or "skipped")."""
        self.done += 1
        self.status[status] = self.status.get(status, 0) + 1
        now = self.clock()
        if self.done == 1 or self.done == self.total or now - self.last >= self.interval_s:
            self.last = now
            counts = ", ".join(f"{n} {k}" for k, n in self.status.items())
            print(
                f"prepare: {self.done} / {self.total} shapes ({counts}), {now - self.t0:.0f} s, last {shape_id}",
                file=self.stream or sys.stderr,
                flush=True,
            )


def prepare(
    cfg: Config,
    source: str,
    root: str | Path,
    out: str | Path,
    category: str | None = None,
    split_file: str | Path | None = None,
    *,
    retry_failed: bool = False,
    progress: bool | None = None,
) -> PrepareSummary:
    """Prepare a dataset (see the module docstring).

    Args:
        cfg: resolved config; `cfg.data` drives everything (workers, resolution, gt_method, ...).
        source: "shapenet", "meshes" or "authors" (the authors' release, `pointuv.data.authors`).
        root: source root folder.
        out: dataset root to write (created; reused shapes are kept).
        category: ShapeNet category / top-level mesh folder to take, or "all"; None = cfg.category.
        split_file: optional split file; otherwise a seeded split (data.test_fraction, data.split_seed);
            "authors" takes its splits from the release and refuses one.
        retry_failed: recompute shapes that failed before with unchanged inputs.
        progress: True: a tqdm bar; False: nothing; None: the bar on a terminal, else a plain
            line on stderr at most every `PROGRESS_LINE_S` seconds and at the end (`ProgressLines`:
            a log or CI job shows how far a long preparation got).

    Returns:
        PrepareSummary; shapes that failed are listed there and in the manifest.

    Raises:
        PrepareError / FileNotFoundError: bad arguments (missing root, unknown source, bad split file).
    """
    t_start = time.perf_counter()
    data = cfg.data
    _validate_data(data)
    root, out = Path(root), Path(out)
    category = cfg.category if category is None else category
    if not root.is_dir():
        raise MissingInputError(f"{root}: source root not found")
    src = _discover(source, root, category, out, split_file, data)
    summary = PrepareSummary(out=out, skipped=dict(src.skipped), notes=list(src.release.notes) if src.release else [])
    # items whose name cannot be an id fail alone, named, and never reach the manifest
    summary.failed.update({it.shape_id: it.problem for it in src.items if it.problem})
    items = [it for it in src.items if not it.problem]
    if not items:
        hint = ""
        if category not in (None, "", "all"):
            hint = f" for category {category!r}" + (
                " (mesh categories are top-level folders under the root; --category all takes every mesh)"
                if source == "meshes"
                else ""
            )
        raise PrepareError(f"{root}: no {'mesh files' if source == 'meshes' else source + ' meshes'} found{hint}")
    items, splits = _assign_splits(items, src.release, split_file, data, summary)

    claim_output_dir(out, "dataset", legacy=_is_prepared_dataset)
    for tmp in (out / ".staging", out / ".trash"):
        shutil.rmtree(tmp, ignore_errors=True)  # leftovers of a killed run
    manifest, todo = _reuse_or_redo(out, items, splits, src.cfg_hash, retry_failed, summary)
    _prepare_todo(out, manifest, todo, src.prepare_fn, data, splits, summary, progress)

    prepared_ids = sorted(k for k, v in manifest.items() if v.get("status") == "prepared")
    if source == "meshes":  # a folder `pointuv toyset` wrote: keep what its generator knows
        _, unmatched = add_toy_parts(root, out, prepared_ids)
        for sid, reason in unmatched.items():
            summary.notes.append(f"{sid}: no toy parts file ({reason}); its toy diagnostics are not defined")
    split_lists = _write_splits(out, splits, manifest, src.release, split_file, data, summary)
    summary.notes.extend(src.write_style(out, data, prepared_ids, set(split_lists.get("train", []))))
    save_config(cfg, out / "config.yaml")
    for tmp in (out / ".staging", out / ".trash"):
        shutil.rmtree(tmp, ignore_errors=True)
    summary.seconds = time.perf_counter() - t_start
    return summary


@dataclass
class _Sources:
    """What a source root holds and how its shapes are prepared: the items found and the files
    skipped (path -> reason), the authors' release (None for ShapeNet / meshes), the per-shape
    function, the data-config hash shape folders record, and the style writer."""

    items: list
    skipped: dict[str, str]
    release: object | None
    prepare_fn: Callable
    cfg_hash: str
    write_style: Callable


def _discover(source: str, root: Path, category, out: Path, split_file, data) -> _Sources:
    """The source items of `root` for `source` ("shapenet", "meshes" or "authors")."""
    if source == "shapenet":
        items, skipped = discover_shapenet(root, category)
    elif source == "meshes":
        items, skipped = discover_meshes(root, category, exclude=out)
    elif source == "authors":
        release = _authors_release(root, category, split_file)
        prepare_fn, cfg_hash = authors.prepare_shape, authors.config_hash(data)
        return _Sources(release.items, release.skipped, release, prepare_fn, cfg_hash, authors.write_style)
    else:
        raise PrepareError(f"--source must be 'shapenet', 'meshes' or 'authors', got {source!r}")
    return _Sources(items, skipped, None, prepare_shape, data_config_hash(data), _write_style)


def _assign_splits(items: list, release, split_file, data, summary: PrepareSummary) -> tuple[list, dict[str, str]]:
    """(the items kept, {shape id: split}): the release's splits, a split file's (items it does
    not list are skipped, ids it lists without a mesh are noted) or a seeded split."""
    if release is not None:
        return items, release.splits
    if split_file is None:
        return items, seeded_split(items, data.test_fraction, data.split_seed)
    listed = read_split_file(split_file)
    kept = [it for it in items if it.shape_id in listed]
    for it in items:
        if it.shape_id not in listed:
            summary.skipped[str(it.path)] = f"not listed in split file {split_file}"
    unknown = set(listed) - {it.shape_id for it in items}
    if unknown:
        example = sorted(unknown)[0]
        summary.notes.append(f"{len(unknown)} ids listed in {split_file} have no source mesh (e.g. {example})")
    return kept, {it.shape_id: listed[it.shape_id] for it in kept}


def _reuse_or_redo(
    out: Path, items: list, splits: dict[str, str], cfg_hash: str, retry_failed: bool, summary: PrepareSummary
) -> tuple[dict[str, dict], list]:
    """(manifest of the shapes kept as they are, [(item, source hash, source stat)] to prepare):
    a shape folder made from exactly these inputs is reused (adopted if a killed run never
    indexed it), a shape that failed with unchanged inputs stays failed unless `retry_failed`."""
    old = _read_manifest(out)
    manifest: dict[str, dict] = {}
    todo = []
    for it in items:
        prev = old.get(it.shape_id, {})
        stat = _source_stat(it.path, it.files)
        h = prev.get("source_hash") if prev.get("source_stat") == stat and prev.get("source") == str(it.path) else None
        if h is None:
            h = source_hash(it.path, it.files)
        same = prev.get("source_hash") == h and prev.get("config_hash") == cfg_hash
        if shape_folder_complete(out / it.shape_id, h, cfg_hash):
            # made from exactly these inputs: reuse it (adopt it if a killed run never indexed it)
            entry = (
                dict(prev)
                if same and prev.get("status") == "prepared"
                else {
                    "source": str(it.path),
                    "category": it.category,
                    "source_hash": h,
                    "config_hash": cfg_hash,
                    "status": "prepared",
                    "reason": "",
                    **_meta_entry(out / it.shape_id),
                }
            )
            manifest[it.shape_id] = {**entry, "source_stat": stat, "split": splits[it.shape_id]}
            summary.up_to_date.append(it.shape_id)
            if entry.get("warnings"):
                summary.warnings[it.shape_id] = list(entry["warnings"])
        elif same and prev.get("status") == "failed" and not retry_failed:
            manifest[it.shape_id] = {**prev, "source_stat": stat, "split": splits[it.shape_id]}
            summary.failed[it.shape_id] = (
                prev.get("reason", "failed") + " (unchanged since the last run; --retry-failed retries)"
            )
        else:
            todo.append((it, h, stat))
    stale = sorted(set(old) - {it.shape_id for it in items})
    if stale:
        summary.notes.append(
            f"{len(stale)} shapes of an earlier run are not in this run's sources and were dropped from the manifest"
        )
    return manifest, todo


def _prepare_todo(
    out: Path, manifest: dict, todo: list, prepare_fn, data, splits: dict, summary: PrepareSummary, progress
) -> None:
    """Prepare the shapes of `todo` on `data.workers` processes, each result entered in
    `manifest` (flushed to disk as it goes) and `summary`."""
    writer = _ManifestWriter(out, manifest)
    data_dict = dataclasses.asdict(data)
    tasks = [(prepare_fn, it, data_dict, str(out), h) for it, h, _ in todo]
    stats = {it.shape_id: (stat, it) for it, _, stat in todo}
    bar = tqdm(
        total=len(tasks),
        desc="prepare",
        unit="shape",
        disable=(not sys.stderr.isatty()) if progress is None else not progress,
    )
    lines = ProgressLines(len(tasks)) if progress is None and not sys.stderr.isatty() else None
    try:
        for sid, entry in _run_tasks(tasks, data.workers):
            stat, it = stats[sid]
            entry.update(source_stat=stat, split=splits[sid])
            if entry["status"] == "prepared":
                summary.prepared.append(sid)
                manifest[sid] = entry
                if entry.get("warnings"):
                    summary.warnings[sid] = list(entry["warnings"])
            elif entry["status"] == "skipped":
                summary.skipped[str(it.path)] = entry["reason"]
            else:
                summary.failed[sid] = entry["reason"]
                manifest[sid] = entry
                bar.write(f"pointuv prepare: failed: {entry['reason']}", file=sys.stderr)
            writer.maybe_flush()
            bar.update(1)
            if lines is not None:
                lines.update(sid, entry["status"])
    finally:
        bar.close()
        writer.flush()


def _write_splits(
    out: Path, splits: dict, manifest: dict, release, split_file, data, summary: PrepareSummary
) -> dict[str, list[str]]:
    """splits.json ({split: sorted ids} of the shapes in the manifest, and the release's extra
    splits), its counts and rule in `summary`; the split lists."""
    split_lists: dict[str, list[str]] = {"train": [], "test": []}
    for sid, split in sorted(splits.items()):
        if sid in manifest:
            split_lists.setdefault(split, []).append(sid)
    for name, ids in (release.extra_splits if release else {}).items():
        split_lists[name] = sorted(set(ids) & set(manifest))
    atomic_write_json(out / SPLITS_FILE, split_lists)
    summary.splits = {k: len(v) for k, v in split_lists.items()}
    summary.split_rule = (
        "the release's splits"
        if release is not None
        else f"split file {split_file}"
        if split_file is not None
        else f"seeded: data.test_fraction {data.test_fraction:g}, data.split_seed {data.split_seed}"
    )
    return split_lists


def _is_prepared_dataset(out: Path) -> bool:
    """A dataset an earlier version prepared (before the ownership marker): a config.yaml beside a
    manifest.json of ours, every entry holding our fields (source_hash, config_hash, status)."""
    manifest = _read_manifest(out)
    return (
        (out / "config.yaml").is_file()
        and bool(manifest)
        and all(isinstance(e, dict) and {"source_hash", "config_hash", "status"} <= set(e) for e in manifest.values())
    )


def _meta_entry(d: Path) -> dict:
    """The manifest fields a complete shape folder's meta.json holds (adopting it after a kill)."""
    try:
        meta = read_json(d / META_FILE)
    except (OSError, ValueError):
        return {"warnings": []}
    return {
        "warnings": list(meta.get("warnings", [])),
        "frame": meta.get("frame", {"normalisation": NORMALISATION_UNIT_CUBE}),
    }


def _authors_release(root: Path, category: str | None, split_file):
    if split_file is not None:
        raise PrepareError(
            f"--split-file {split_file}: --source authors takes its splits from the release's {authors.SPLIT_DIR}/"
        )
    try:
        return authors.discover(root, category)
    except authors.AuthorsError as e:
        raise PrepareError(str(e)) from None


def _read_manifest(out: Path) -> dict[str, dict]:
    p = out / MANIFEST_FILE
    if not p.is_file():
        return {}
    try:
        doc = read_json(p)
    except ValueError:
        return {}  # unreadable index: folders are re-validated
    return doc if isinstance(doc, dict) else {}


class _ManifestWriter:
    """Rewrites manifest.json atomically at most every `interval` seconds, and at the end."""

    def __init__(self, out: Path, manifest: dict, interval: float = 5.0):
        self.out, self.manifest, self.interval = out, manifest, interval
        self.last = 0.0

    def maybe_flush(self) -> None:
        if time.monotonic() - self.last >= self.interval:
            self.flush()

    def flush(self) -> None:
        atomic_write_json(self.out / MANIFEST_FILE, dict(sorted(self.manifest.items())))
        self.last = time.monotonic()


def _run_tasks(tasks: list[tuple], workers: int):
    if workers <= 1 or len(tasks) <= 1:
        for t in tasks:
            yield _work(t)
        return
    # forkserver: workers fork from a clean server that imported the pipeline once, so they
    # inherit neither this process's threads nor a GL context, and start in milliseconds
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["pointuv.data.prepare"])
    with ctx.Pool(min(workers, len(tasks)), initializer=_init_worker, initargs=(os.getpid(),)) as pool:
        yield from pool.imap_unordered(_work, tasks, chunksize=1)


def _write_style(out: Path, data: DataConfig, prepared_ids: list[str], train_ids: set[str]) -> list[str]:
    fit_ids = [i for i in prepared_ids if i in train_ids]
    if not fit_ids:
        atomic_write_json(out / STYLE_FILE, {"labels": {}, "k": 0, "note": "no prepared training shapes"})
        return ["no prepared training shapes: style labels not computed"]
    colors = {i: np.load(out / i / POINTS_FILE)["color"] for i in prepared_ids}
    model, notes = fit_style_model(
        np.stack([colors[i] for i in fit_ids]), data.style_clusters, data.style_pca, data.style_seed
    )
    model.save(out / STYLE_MODEL_FILE)
    labels = model.predict(np.stack([colors[i] for i in prepared_ids]))
    atomic_write_json(
        out / STYLE_FILE,
        {
            "labels": {i: int(label) for i, label in zip(prepared_ids, labels)},
            "k": model.k,
            "pca": int(model.components.shape[0]),
            "seed": data.style_seed,
            "fitted_on": "train",
            "num_fit": len(fit_ids),
            "warnings": notes,
        },
    )
    return notes


def find_sources(
    source: str, root: str | Path, category: str, out: str | Path, split_file: str | Path | None = None
) -> tuple[list, list]:
    """The shapes `prepare` would read under `root` and the files it would skip, without preparing
    any (`pointuv prepare --dry-run`).

    Raises:
        FileNotFoundError: `root` is not a folder.
    """
    root = Path(root)
    if not root.is_dir():
        raise MissingInputError(f"{root}: source root not found")
    if source == "authors":
        release = _authors_release(root, category, split_file)
        return release.items, release.skipped
    if source == "shapenet":
        return discover_shapenet(root, category)
    return discover_meshes(root, category, Path(out))
