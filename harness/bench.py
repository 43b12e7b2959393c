"""`pointuv bench`: the whole benchmark, resumable, from meshes to the paper's tables.

    toy set (or --data) -> prepare -> train every stage once -> sample -> protocol renders
    -> Inception features -> FID / KID / LPIPS / t_c sweep -> metrics.json -> report

Stages and the run folder (`--out`)::

    config.yaml                  the resolved config          bench.log    stage log + times
    .stages/<stage>.json         completion marker: input hash, seconds, result
    toyset/                      generated toy meshes (no --data)
    data/                        prepared dataset (unless --data is already prepared)
    train/<stage_key>/           checkpoints (`pointuv.train.checkpoint` layout); a stage shared
                                 by several variants (equal `Method.stage_key`) trains once
    samples/<set>/<shape_id>/<k>.png, samples.json   textures (`pointuv.data.samples`)
    renders/real/<shape_id>/view<v>.png              GT renders
    renders/<set>/<shape_id>/s<k>_view<v>.png        renders of the generated textures
    features/<set>.npz           Inception pool3 features of a render set
    diagnostics/<set>.json       per-mesh diagnostics of a sample set (`eval.diagnostics`)
    artifacts/                   texture varieties, style-cluster renders (figures)
    cache/                       content-addressed G-buffers and per-render features
    metrics.json                 everything measured (`eval.schema`)
    .pointuv-output, .pointuv-lock   ownership marker and the run's exclusive lock (docs/outputs.md)

`--out` must be new, empty or a run folder of ours, and one run at a time holds it
(`harness.runner.bench_folder`, docs/outputs.md).

A sample set is one method at one setting of its sampling knobs (`harness.plan`): `pointuv`,
`pvd-tex`, ..., and the t_c sweep's `pointuv@t_c=0.2`; the reference rows `oracle`,
`retrieval`, `mean-colour`, `noise` (`eval.calibration`, docs/calibration.md) are sample sets
made without a network, recorded in metrics.json with role "reference". metrics.json records
every method's and the real set's feature file (path and sha1) for paired comparisons.

`--checkpoint [METHOD:]STAGE=PATH` (repeatable) gives a stage a checkpoint instead of training
it, e.g. the authors' released networks through `pointuv import-checkpoint`; the rules are
`harness.plan.given_checkpoints`. The file's path and sha1 are the stage record in metrics.json,
and the sample stage's fingerprint holds the sha1, so a different file resamples and re-measures.

Every stage records a marker with the hash of its inputs (`harness.runner`); a rerun skips a
stage whose marker matches. The inputs are contents, not names: the prepared files a stage
reads (`harness.dataset_view.content_key`: test geometry for sampling, geometry and ground
truth for the real renders and the oracle row, the training split for training), the files
the stage before it wrote (a render set follows its sample folder's checksums, as the sample
marker records them), and the metrics stage the dataset's resolved root it records. So an
edited prepared file or sample folder redoes exactly the stages that read it, and a stage killed
midway continues from what it had written (items
are written atomically and seeded by (shape id, sample index), training resumes exactly), so a
resumed run gives the same numbers.

Where each part lives: the stage runner and markers `harness.runner`; the data and its category
view `harness.dataset_view`; the sample-set plan `harness.plan`; the worker tasks (train a stage,
sample a set) `harness.tasks`; the sample folders `pointuv.data.samples`; the figures' images
`harness.artifacts`; the measurements `eval.extraction` and `eval.feature_sets`; the records of
metrics.json that describe the run (dataset, protocol, weights, seeds) `harness.records`; under torchrun,
the split of the per-shape stages over ranks `harness.shards`. This module
wires them in the order above: `Bench.prepare` (data) then `Bench.run` (the rest). It is
longer than the project's other modules because it is the one place the stages meet (each
method here is one stage's inputs, call and record); every stage's work lives elsewhere.

Categories: a toy run trains one model per method on all toy categories (the toy set is
small; per-category training would split 26 training shapes further) and reports FID / KID per
category over that category's test shapes, plus "all". With `--data` and a paper config,
`cfg.category` selects the shapes (train and test) and the tables show that category, with
the paper's numbers beside the measured ones for ShapeNet.

One concept, the pipeline's orchestration (`Bench`, its stages in order, `run_bench`); it is
over 500 lines because every stage's inputs hash and resume rule sit beside the stage (the
diagnostics stage included). The work
of each stage lives elsewhere: `harness.tasks` (picklable jobs), `harness.plan`, `eval.metrics`.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Sequence

from tqdm.auto import tqdm

from eval.cache import EvalCache
from eval.calibration import FOOTNOTES, oracle_protocol
from eval.diagnostics import DIAGNOSTICS, diagnostic_records, mesh_diagnostics, mesh_geometry
from eval.extraction import fake_features, lpips_diversity, real_features
from eval.feature_sets import FeatureSet, compute_metrics, estimate
from eval.features import inception_weights_sha1
from eval.prdc import prdc_records
from eval.protocol import protocol_from_config
from eval.renders import fake_texture, real_texture, render_views
from eval.resize import quantize
from eval.schema import (
    METRICS_FILE,
    Artifacts,
    FeatureFile,
    FidKid,
    Lpips,
    MethodResult,
    MetricsFile,
    StageRecord,
    StyleRecord,
    Sweep,
    SweepPoint,
    load_metrics,
    save_metrics,
)
from eval.toy_diagnostics import style_coverage
from harness import records as run_records
from harness.artifacts import collect_artifacts
from harness.dataset_view import BenchData, content_key, dataset_checksum, prepare_bench_data
from harness.plan import (
    SAMPLE_RULE,
    GivenCheckpoint,
    SampleSet,
    calibration_sets,
    check_config,
    describe_plan,
    effective_knobs,
    flat_ids,
    given_checkpoints,
    plan_sample_sets,
    sampling_config,
)
from harness.registry import METHODS, get_method, resolve_bench
from harness.runner import (
    FINGERPRINT_FILE,
    BenchError,
    ShardedWork,
    StageJob,
    StageRunner,
    StageTime,
    bench_folder,
    claim_run_folder,
    files_under,
    fresh_folder,
    remove_tree,
    safe_name,
)
from harness.shards import gather_features, stage_runner
from harness.swd_sets import SWD_VERSION, render_paths, renders_digest, set_descriptors, swd_records
from harness.tasks import SampleJob, TrainJob, calibration_stage, sample_work, train_stage_task
from pointuv.config import Config, config_hash, save_config, to_dict
from pointuv.data.content import ContentIndex
from pointuv.data.samples import SAMPLES_FILE, SampleTextures
from pointuv.data.toy_parts import load_toy_parts
from pointuv.io import atomic_write_json, content_hash, read_json, save_png, sha1_file
from pointuv.precision import check_precision, non_default
from pointuv.train import distributed

# what the diagnostics score a texture against, in their stage's key: the GT texture (detail
# energy) and toy.json (part colour, style match) of the shapes (`pointuv.data.content` parts)
DIAGNOSTICS_TRUTH = ("texture", "parts")
DIAGNOSTICS_VERSION = 3  # of the per-mesh diagnostics (`eval.diagnostics`): a change re-measures


@dataclass
class BenchOptions:
    out: Path
    data: Path | None = None  # prepared dataset, or a folder of meshes / ShapeNet to prepare
    source: str = "auto"  # for unprepared --data: "shapenet" | "meshes" | "auto"
    report: Path | None = None
    device: str = "auto"
    progress: bool = True
    quiet: bool = False
    checkpoints: tuple[str, ...] = ()  # "[METHOD:]STAGE=PATH": stages not trained (`harness.plan.given_checkpoints`)


@dataclass
class MeasuredSet:
    """One sample set measured (`Bench.measure_method`): its metrics-file entry and the feature
    rows a paired comparison reads (`eval.feature_sets.FeatureSet`: the real set's and its own)."""

    result: MethodResult
    real: FeatureSet
    fake: FeatureSet


class Bench:
    """One benchmark run on prepared data (see the module docstring).

    `Bench.prepare(cfg, opts)` checks the config, prepares the data and returns the bench;
    `run()` does everything else. A caller with a prepared dataset already (the regression
    gate) constructs `Bench(cfg, opts, BenchData(...))` directly.
    """

    def __init__(
        self,
        cfg: Config,
        opts: BenchOptions,
        data: BenchData,
        runner: StageRunner | None = None,
        _checked: tuple[Config, Any] | None = None,
    ):
        # `prepare` passes the config and protocol it checked already: the checks run once per bench
        self.cfg, self.protocol = _checked or _checked_run(cfg)
        self.opts = opts
        self.runner = runner or stage_runner(Path(opts.out), quiet=opts.quiet, progress=opts.progress)
        # rank 0 claims the folder (under torchrun the others work inside it)
        self.out = claim_run_folder(Path(opts.out)) if self.runner.is_main else Path(opts.out)
        self.cache = EvalCache(self.out / "cache")
        self.data = data
        # content of the prepared files, remembered per file identity (`pointuv.data.content`)
        data.dataset.content_index = ContentIndex(self.out / "cache" / "prepared_content.json")
        self._get_method = get_method
        self._methods: dict[str, Any] = {}
        self._weights_sha1: str | None = None
        self._given: dict[str, GivenCheckpoint] | None = None
        # what the metrics file records of the run's measurements, filled as they are made
        self.lpips_trunk: tuple[str, bool, str | None] | None = None
        self.eval_warnings: set[str] = set()
        self._geometry: dict[str, Any] = {}  # shape id -> `eval.diagnostics.MeshGeometry`
        self._training_styles: list[str] | None = None

    @classmethod
    def prepare(cls, cfg: Config, opts: BenchOptions) -> "Bench":
        """Check the config, then make the run's dataset (stages toyset, prepare) and the bench."""
        cfg, protocol = _checked_run(cfg)
        out = Path(opts.out)
        runner = stage_runner(out, quiet=opts.quiet, progress=opts.progress)
        if runner.is_main:  # under torchrun rank 0 alone owns the folder's shared files
            out = claim_run_folder(out)
            save_config(cfg, out / "config.yaml")
        runner.log(f"run {cfg.name}: config {config_hash(cfg)}, protocol {protocol}")
        data = prepare_bench_data(cfg, runner, out, opts.data, opts.source, opts.progress)
        return cls(cfg, opts, data, runner, _checked=(cfg, protocol))

    @property
    def dataset(self):
        """The `harness.dataset_view.CategoryDataset` evaluated."""
        return self.data.dataset

    @property
    def _worker_progress(self) -> bool:
        # a worker process's (or another rank's) bar would interleave with the others'
        return self.opts.progress and self.cfg.bench.workers <= 1 and self.runner.is_main

    def method(self, name: str):
        if name not in self._methods:
            self._methods[name] = self._get_method(name, self.cfg)
        return self._methods[name]

    def _bar(self, total: int, desc: str):
        return tqdm(total=total, desc=desc, disable=not self.opts.progress, dynamic_ncols=True, leave=False)

    def test_ids(self) -> dict[str, list[str]]:
        """Category -> sorted test ids (the first bench.max_test_shapes of each, if set)."""
        by_cat: dict[str, list[str]] = {}
        for sid in self.dataset.ids("test"):
            by_cat.setdefault(self.dataset.category_of(sid), []).append(sid)
        n = self.cfg.bench.max_test_shapes
        out = {c: (ids[:n] if n > 0 else ids) for c, ids in sorted(by_cat.items())}
        if not out:
            raise BenchError(
                f"{self.dataset.root}: no prepared test shapes"
                + (f" of category {self.dataset.category!r}" if self.dataset.category else "")
            )
        return out

    # ------------------------------------------------------------------ train

    @property
    def given(self) -> dict[str, GivenCheckpoint]:
        """Stage key -> the checkpoint given for it with --checkpoint (those stages are not trained)."""
        if self._given is None:
            self._given = given_checkpoints(self.cfg, self.method, self.opts.checkpoints)
            for key, g in self._given.items():
                self.runner.log(
                    f"stage {key}: given checkpoint {g.path} (sha1 {g.sha1[:12]}) for {', '.join(g.methods)}"
                )
        return self._given

    def train_all(self) -> dict[str, str]:
        """Train every stage of every bench method once per stage key (in `bench.workers`
        processes), except those given a checkpoint; returns key -> checkpoint sha1."""
        ds = self.dataset
        data_hash = {"manifest": dataset_checksum(ds, ds.ids("train")), "content": content_key(ds, ds.ids("train"))}
        jobs: dict[str, StageJob] = {}
        for name in self.cfg.bench.methods:
            m = self.method(name)
            for stage in m.stages():
                key = m.stage_key(stage)
                if key not in self.given and f"train:{key}" not in jobs:
                    task = TrainJob(
                        self.cfg, name, stage, str(ds.root), ds.category, str(self.out), self._worker_progress
                    )
                    jobs[f"train:{key}"] = StageJob(
                        f"train:{key}",
                        "train",
                        {"stage_key": key, "data": data_hash},
                        partial(train_stage_task, task),
                        on_stale=lambda d=self.out / "train" / key: remove_tree(d, self.out),
                        outputs=lambda r: [self.out / r["checkpoint"]],
                    )
        results = self.runner.run_all(list(jobs.values()), self.cfg.bench.workers)
        return {
            **{name.split(":", 1)[1]: r["sha1"] for name, r in results.items()},
            **{key: g.sha1 for key, g in self.given.items()},
        }

    def stage_records(self, method_name: str, checkpoints: dict[str, Path] | None = None) -> dict[str, StageRecord]:
        m = self.method(method_name)
        out = {}
        for stage in m.stages():
            key = m.stage_key(stage)
            if checkpoints is not None:
                p = Path(checkpoints[stage])
                p = p / "checkpoint.pt" if p.is_dir() else p
                out[stage] = StageRecord(key, str(p), sha1_file(p))
            elif key in self.given:
                out[stage] = StageRecord(key, str(self.given[key].path), self.given[key].sha1)
            else:
                marker = self.runner.read(f"train:{key}")
                if marker is None:
                    raise BenchError(
                        f"{self.out}: stage {stage!r} of {method_name!r} has not been trained; "
                        f"rerun `pointuv bench` (stage train:{key})"
                    )
                out[stage] = StageRecord(key, marker["result"]["checkpoint"], marker["result"]["sha1"])
        return out

    # ------------------------------------------------------------------ sample

    def sample_job(self, s: SampleSet, ids: list[str], checkpoints: dict[str, Path] | None = None) -> StageJob:
        """The stage writing `s.samples` textures per shape of `ids` into samples/<set>/."""
        records = self.stage_records(s.method, checkpoints)
        # the checkpoints (by sha1) and the sampling-only config: a new checkpoint or sampler
        # preset resamples, and everything downstream follows the sample stage's input hash
        fingerprint = {
            "method": s.method,
            "knobs": s.knob_dict,
            "stages": {k: dataclasses.asdict(v) for k, v in records.items()},
            "data": content_key(self.dataset, ids, ("geometry",)),
            "seed": self.cfg.seed,
            "sample_rule": SAMPLE_RULE,
            "sampling": sampling_config(self.method(s.method)),
            **non_default(self.cfg.bench.precision, self.cfg.bench.tf32),
        }
        paths = tuple(
            (st, str(Path(r.checkpoint) if Path(r.checkpoint).is_absolute() else self.out / r.checkpoint))
            for st, r in records.items()
        )
        task = SampleJob(
            self.cfg,
            s.method,
            s.knobs,
            tuple(ids),
            s.samples,
            str(self.dataset.root),
            self.dataset.category,
            str(self.sample_folder(s.name)),
            paths,
            fingerprint,
            self.opts.device,
            checkpoints is None,
            self._worker_progress,
        )
        work = sample_work(task)
        return StageJob(
            f"sample:{s.name}",
            "sample",
            {"fingerprint": fingerprint, "ids": ids, "samples": s.samples},
            work.run,
            shard=work,
            outputs=lambda r, d=self.sample_folder(s.name): files_under(d),
        )

    def sample_sets(
        self, sets: Sequence[SampleSet], ids: list[str], checkpoints: dict[str, Path] | None = None
    ) -> None:
        self.runner.run_all([self.sample_job(s, ids, checkpoints) for s in sets], self.cfg.bench.workers)

    def calibration_job(self, s: SampleSet, ids: list[str]) -> StageJob:
        """The stage writing reference row `s.name`'s textures into samples/<row>/ (`eval.calibration`)."""
        return calibration_stage(self.cfg, self.dataset, s.name, ids, s.samples, self.sample_folder(s.name))

    def sample_upstream(self, set_name: str, ids: list[str]) -> str:
        """What a render set of generated textures depends on: the sample stage's input hash, the
        checksums of the files its marker vouches for (checked when the stage was resumed) and
        the geometry of the test shapes the textures are rendered on."""
        marker = self.runner.read(f"sample:{set_name}") or {}
        # the textures only: samples.json and the folder's fingerprint name paths, not pixels
        textures = {
            rel: rec
            for rel, rec in (marker.get("files") or {}).items()
            if Path(rel).name not in (SAMPLES_FILE, FINGERPRINT_FILE)
        }
        return content_hash(
            {
                "sample": marker.get("input_hash"),
                "files": textures,
                "geometry": content_key(self.dataset, ids, ("geometry",)),
            }
        )

    def set_protocol(self, set_name: str):
        """The protocol a set is rendered with: the run's, except the oracle row's independent
        camera draw (`eval.calibration.oracle_protocol`)."""
        return oracle_protocol(self.protocol) if set_name == "oracle" else self.protocol

    # ------------------------------------------------------------------ render

    def sample_folder(self, set_name: str) -> Path:
        """samples/<set>/: the set's sample folder (`pointuv.data.samples`)."""
        return self.out / "samples" / safe_name(set_name)

    def textures(self, set_name: str, ids: list[str], samples: int) -> SampleTextures:
        """(shape id, k) -> (3, R, R) float texture of a sample set, read from its PNGs on access."""
        return SampleTextures(
            self.sample_folder(set_name),
            ids,
            samples,
            missing_hint=f"rerun `pointuv bench` (stage sample:{safe_name(set_name)})",
        )

    def render_paths(self, set_name: str, sid: str, k: int | None = None) -> list[Path]:
        """renders/<set>/<sid>/ PNGs by view: the real set's (k None) or sample k's
        (`harness.swd_sets.render_paths`)."""
        return render_paths(self.out, set_name, sid, self.protocol.views, k)

    def _camera_sample(self, k: int) -> int:
        # LPIPS-only samples are seen with sample 0's views (`eval.extraction.lpips_diversity` does the same)
        return k if k < self.cfg.bench.samples_per_shape else 0

    def render_set(self, set_name: str, ids: list[str], samples: int, upstream: str) -> str:
        """Protocol renders as PNG (what the gallery and a reader look at): renders/<set>/...

        Returns the stage's input hash (what downstream stages depend on).
        """
        real = set_name == "real"
        protocol = self.set_protocol(set_name)
        fingerprint = {"protocol": protocol.checksum, "upstream": upstream, "ids": ids, "samples": samples}
        folder = self.out / "renders" / safe_name(set_name)

        def render(sub: list[str]) -> None:
            tex = None if real else self.textures(set_name, sub, samples)
            bar = self._bar(len(sub), f"render {set_name}")
            for sid in sub:
                shape = self.dataset[sid]
                ks = [None] if real else list(range(samples))
                for k in ks:
                    outs = self.render_paths(set_name, sid, k)
                    if all(p.is_file() for p in outs):
                        continue
                    t = real_texture(shape, protocol) if real else fake_texture(shape, tex[(sid, k)], protocol)
                    imgs = render_views(
                        shape,
                        t[None],
                        protocol,
                        role="real" if real else "fake",
                        samples=[0 if real else self._camera_sample(k)],
                        cache_dir=self.cache.gbuffer_dir,
                    )
                    for p, img in zip(outs, quantize(imgs[0])):
                        save_png(p, img.permute(1, 2, 0).numpy())
                bar.update(1)
            bar.close()

        work = ShardedWork(
            tuple(ids),
            render,
            lambda _: {"images": len(ids) * (1 if real else samples) * self.protocol.views},
            partial(fresh_folder, folder, fingerprint),
        )
        inputs = {"fingerprint": fingerprint}
        self.runner.run(
            f"render:{set_name}", "render", inputs, work.run, shard=work, outputs=lambda r: files_under(folder)
        )
        return content_hash(inputs)

    # ------------------------------------------------------------------ features

    def features(self, set_name: str, ids: list[str], samples: int, upstream: str):
        """features/<set>.npz (`eval.feature_sets.FeatureSet`): Inception features of the protocol renders.

        The generated set holds the first `bench.samples_per_shape` samples of each shape.
        """
        path = self.feature_path(set_name)
        n = min(samples, self.cfg.bench.samples_per_shape)
        protocol = self.set_protocol(set_name)
        kw = dict(
            protocol=protocol,
            cache_dir=self.out / "cache",
            progress=self.opts.progress and self.runner.is_main,
            weights_path=self.cfg.eval.inception_weights or None,
            batch_size=self.cfg.eval.batch_size,
        )

        def extract(sub: list[str]):  # a shard: any subset of ids (under torchrun, one rank's)
            if not sub:
                return None
            shapes = [self.dataset[i] for i in sub]
            if set_name == "real":
                return real_features(shapes, **kw)
            return fake_features(shapes, self.textures(set_name, sub, n), **kw)

        def save(parts) -> dict:
            fs = gather_features(parts, ids)
            fs.save(path)
            return {"file": str(path.relative_to(self.out)), "images": fs.n_images}

        inputs = {
            "upstream": upstream,
            "protocol": protocol.checksum,
            "ids": ids,
            "samples": n,
            "weights": self.protocol.weights_sha1,
        }
        work = ShardedWork(tuple(ids), extract, save)
        self.runner.run(f"features:{set_name}", "features", inputs, work.run, shard=work, outputs=lambda r: [path])
        return FeatureSet.load(path), content_hash(inputs)

    def feature_path(self, set_name: str) -> Path:
        """features/<set>.npz of a render set."""
        return self.out / "features" / f"{safe_name(set_name)}.npz"

    def feature_record(self, set_name: str) -> FeatureFile:
        """The metrics file's record of a set's feature rows (path relative to the run, sha1)."""
        path = self.feature_path(set_name)
        return FeatureFile(str(path.relative_to(self.out)), sha1_file(path))

    # ------------------------------------------------------------------ diagnostics

    def diagnostics(self, set_name: str, ids: list[str], samples: int, upstream: str) -> tuple[dict, str]:
        """diagnostics/<set>.json: per-mesh diagnostics of a sample set's first
        `bench.samples_per_shape` textures (`eval.diagnostics.mesh_diagnostics`); returns
        ({mesh id: {"values": ..., "families": ...}}, the stage's input hash)."""

        path = self.out / "diagnostics" / f"{safe_name(set_name)}.json"
        n = min(samples, self.cfg.bench.samples_per_shape)
        protocol = self.set_protocol(set_name)

        def measure(sub: list[str]) -> dict:  # a shard: each mesh's values depend on it alone
            tex = self.textures(set_name, sub, n)
            out = {}
            for sid in sub:
                shape = self.dataset[sid]
                if sid not in self._geometry:  # shared by every set of the run
                    self._geometry[sid] = mesh_geometry(shape)
                d = mesh_diagnostics(shape, [tex[(sid, k)] for k in range(n)], self._geometry[sid])
                out[sid] = {"values": d.values, "families": d.families, "gt": d.gt}
            return out

        def save(parts) -> dict:
            merged = {sid: v for p in parts if p for sid, v in p.items()}
            atomic_write_json(
                path, {"diagnostics": sorted(DIAGNOSTICS), "samples": n, "meshes": {sid: merged[sid] for sid in ids}}
            )
            return {"file": str(path.relative_to(self.out)), "meshes": len(ids)}

        inputs = {
            "upstream": upstream,
            "protocol": protocol.checksum,
            "ids": ids,
            "samples": n,
            "version": DIAGNOSTICS_VERSION,
            "truth": content_key(self.dataset, ids, DIAGNOSTICS_TRUTH),
        }
        work = ShardedWork(tuple(ids), measure, save)
        self.runner.run(
            f"diagnostics:{set_name}", "diagnostics", inputs, work.run, shard=work, outputs=lambda r: [path]
        )
        return read_json(path)["meshes"], content_hash(inputs)

    def diagnostic_records(self, per_mesh: dict, ids: list[str]):
        """(name -> `eval.schema.Diagnostic` over `ids`, `eval.schema.StyleRecord` or None) of one set."""

        n = max((len(per_mesh[i]["families"]) for i in ids), default=0)
        out = diagnostic_records(per_mesh, ids, self.cfg.bench.samples_per_shape)
        families = {sid: list(per_mesh[sid]["families"]) for sid in ids if per_mesh[sid]["families"]}
        cov = (
            style_coverage([f for sid in sorted(families) for f in families[sid]], self.training_styles())
            if n
            else None
        )
        style = (
            StyleRecord(families, cov.histogram, cov.training, cov.tv, cov.rare_recall, cov.n)
            if cov is not None
            else None
        )
        return out, style

    def swd_records(self, sets: dict[str, int], ids: list[str]) -> dict:
        """name -> the "swd" `eval.schema.SetMetric` of each set (samples per mesh given) against the
        real set, from the run's render PNGs (`harness.swd_sets`): the first
        `bench.samples_per_shape` samples of each mesh, as for FID."""
        views, bg, skipped = self.protocol.views, self.protocol.background, {}
        real = set_descriptors(self.out, "real", ids, views, None, bg, self.opts.progress, skipped)
        n = {name: min(k, self.cfg.bench.samples_per_shape) for name, k in sets.items()}
        kept = [i for i in ids if i in real]  # a mesh the real set cannot use is left out of every set
        descs = {
            name: set_descriptors(self.out, name, kept, views, n[name], bg, self.opts.progress, skipped)
            for name in sets
        }
        for sid, why in sorted(skipped.items()):  # the record's n_meshes counts the meshes kept
            self.runner.log(f"swd: mesh {sid} left out of the SWD ({why})")
        digests = {name: renders_digest(self.out, name, ids, views, n[name]) for name in sets}
        return swd_records(
            real, descs, n_perm=max(self.cfg.eval.bootstrap, 1), seed=self.cfg.eval.bootstrap_seed, digests=digests
        )

    def training_styles(self) -> list[str]:
        """The style family of every training shape that has a `toy.json` (toy shapes)."""

        if self._training_styles is None:
            parts = [load_toy_parts(Path(self.dataset.root) / sid) for sid in self.dataset.ids("train")]
            self._training_styles = [p.style for p in parts if p is not None]
        return self._training_styles

    # ------------------------------------------------------------------ metrics

    def fid_kid(self, real, fake, ids: list[str]) -> FidKid:
        """FID / KID with bootstrap intervals over the meshes `ids` (`eval.feature_sets.compute_metrics`)."""
        r, f = real.subset(ids), fake.subset(ids)
        res = compute_metrics(
            r,
            f,
            self.protocol,
            weights_sha1=self.weights_sha1,
            bootstrap=self.cfg.eval.bootstrap,
            bootstrap_seed=self.cfg.eval.bootstrap_seed,
        )
        fid, kid = res.estimates()
        self.eval_warnings.update(res.warnings)
        return FidKid(fid, kid, n_meshes=len(ids), n_real=r.n_images, n_fake=f.n_images)

    def lpips(self, set_name: str, ids: list[str], samples: int) -> Lpips:
        """LPIPS diversity among the `samples` textures of each mesh (`eval.extraction.lpips_diversity`)."""
        per_shape = self.textures(set_name, ids, samples).per_shape()
        res = lpips_diversity(
            [self.dataset[i] for i in ids],
            per_shape,
            self.protocol,
            weights_path=self.cfg.eval.lpips_weights or None,
            cache_dir=self.cache.gbuffer_dir,
            bootstrap=self.cfg.eval.bootstrap,
            bootstrap_seed=self.cfg.eval.bootstrap_seed,
            progress=self.opts.progress,
        )
        self.lpips_trunk = (res.trunk, res.calibrated, res.trunk_sha256)
        return Lpips(estimate(float(res.mean), res.interval), dict(res.per_mesh), res.samples, res.views, res.n_meshes)

    # ------------------------------------------------------------------ assemble

    def method_result(
        self,
        s: SampleSet,
        test_ids: dict[str, list[str]],
        real,
        fake,
        checkpoints: dict[str, Path] | None = None,
        lpips: bool | None = None,
    ) -> MethodResult:
        """FID / KID per category (+ "all"), LPIPS diversity, sampling time of one sample set."""
        want_lpips = (s.method in self.cfg.bench.lpips_methods) if lpips is None else lpips
        cats, lp = self._measure(s, test_ids, real, fake, want_lpips)
        timing = (self.runner.read(f"sample:{s.name}") or {}).get("result") or {}
        return MethodResult(
            description=METHODS[s.method].description,
            stages=self.stage_records(s.method, checkpoints),
            knobs=effective_knobs(self.method(s.method), s.knob_dict),
            categories=cats,
            lpips=lp,
            sample_seconds_per_mesh=timing.get("seconds_per_texture"),
        )

    def measure_method(
        self,
        s: SampleSet,
        test_ids: dict[str, list[str]],
        checkpoints: dict[str, Path] | None = None,
        *,
        lpips: bool,
        prdc: bool = True,
        diagnostics: bool = True,
        swd: bool = True,
    ) -> MeasuredSet:
        """Sample set `s` (with `checkpoints`, {stage: file}, or the run's own stages) on the test
        shapes `test_ids` and measure it as the bench measures a method: FID / KID per category,
        LPIPS (`lpips`), and on request the precision / recall / density / coverage rows
        (`prdc`), the per-mesh diagnostics (`diagnostics`) and the SWD of its render PNGs (`swd`,
        rendering the real set and `s`). The regression gate's measurement of a checkpoint.

        Its feature and diagnostics stages follow the sample stage's input hash (the set's render
        PNGs are written only for the SWD), so a rerun in the same folder reuses them.
        """
        ids = flat_ids(test_ids)
        checksum = dataset_checksum(self.dataset, ids)
        self.sample_sets([s], ids, checkpoints=checkpoints)
        sampled = self.runner.read(f"sample:{s.name}")["input_hash"]
        real, _ = self.features("real", ids, 1, checksum)
        fake, _ = self.features(s.name, ids, s.samples, sampled)
        res = self.method_result(s, test_ids, real, fake, checkpoints=checkpoints, lpips=lpips)
        if prdc:
            res.set_metrics = set_metrics(real, fake, ids)
        if diagnostics:
            per_mesh, _ = self.diagnostics(s.name, ids, s.samples, sampled)
            res.diagnostics, res.style = self.diagnostic_records(per_mesh, ids)
        if swd:  # the PNG renders the SWD reads (`harness.swd_sets`), as `run` writes them
            self.render_set("real", ids, 1, content_hash([checksum, content_key(self.dataset, ids)]))
            self.render_set(s.name, ids, s.samples, self.sample_upstream(s.name, ids))
            res.set_metrics["swd"] = self.swd_records({s.name: s.samples}, ids)[s.name]
        return MeasuredSet(res, real, fake)

    def calibration_result(self, s: SampleSet, test_ids: dict[str, list[str]], real, fake) -> MethodResult:
        """A reference row (role "reference", never ranked): FID / KID per category, and LPIPS
        when the run measures it for methods; its description is the row's footnote."""
        cats, lp = self._measure(s, test_ids, real, fake, bool(self.cfg.bench.lpips_methods))
        return MethodResult(
            description=FOOTNOTES[s.name],
            stages={},
            knobs={},
            categories=cats,
            lpips=lp,
            features=self.feature_record(s.name),
            role="reference",
        )

    def _measure(
        self, s: SampleSet, test_ids: dict[str, list[str]], real, fake, want_lpips: bool
    ) -> tuple[dict[str, FidKid], Lpips | None]:
        all_ids = flat_ids(test_ids)
        cats = {c: self.fid_kid(real, fake, ids) for c, ids in test_ids.items()}
        if len(test_ids) > 1:
            cats["all"] = self.fid_kid(real, fake, all_ids)
        lp = self.lpips(s.name, all_ids, s.samples) if want_lpips and s.samples >= 2 else None
        return cats, lp

    @property
    def weights_sha1(self) -> str:
        if self._weights_sha1 is None:
            self._weights_sha1 = inception_weights_sha1(
                self.cfg.eval.inception_weights or None, self.protocol.weights_sha1
            )
        return self._weights_sha1

    def metrics_file(
        self, methods: dict[str, MethodResult], test_ids: dict[str, list[str]], sweep: Sweep | None, art: Artifacts
    ) -> MetricsFile:
        """The run's metrics file (`harness.records.metrics_file`) around the measured rows."""
        weights = run_records.weights_record(self.cfg, self.weights_sha1, self.lpips_trunk)
        return run_records.metrics_file(
            self.cfg,
            self.protocol,
            self.data,
            methods,
            test_ids,
            sweep,
            art,
            weights,
            self.feature_record("real"),
            self.eval_warnings,
        )

    # ------------------------------------------------------------------ run

    def run(self) -> MetricsFile:
        """Train, sample, render, extract, measure and report (the data is prepared already)."""
        cfg = self.cfg
        test_ids = self.test_ids()
        all_ids = flat_ids(test_ids)
        self.train_all()
        sets, sweep = plan_sample_sets(cfg, self.method)
        calib = calibration_sets(cfg)
        self.sample_sets(sets, all_ids)
        self.runner.run_all([self.calibration_job(s, all_ids) for s in calib], cfg.bench.workers)
        real_data = content_hash([dataset_checksum(self.dataset, all_ids), content_key(self.dataset, all_ids)])
        real, real_hash = self.features("real", all_ids, 1, self.render_set("real", all_ids, 1, real_data))
        fakes, hashes = {}, {"real": real_hash}
        for s in sets + calib:
            up = self.render_set(s.name, all_ids, s.samples, self.sample_upstream(s.name, all_ids))
            fakes[s.name], hashes[s.name] = self.features(s.name, all_ids, s.samples, up)
        diags = {}
        for s in sets + calib:
            if s.name == s.method or s in calib:  # the table rows (not the t_c sweep's points)
                diags[s.name], hashes[f"diagnostics:{s.name}"] = self.diagnostics(
                    s.name, all_ids, s.samples, self.sample_upstream(s.name, all_ids)
                )
        art = collect_artifacts(self, test_ids, sets)  # the images the figures are drawn from

        def metrics():
            methods = {s.name: self.method_result(s, test_ids, real, fakes[s.name]) for s in sets if s.name == s.method}
            for name, res in methods.items():
                res.features = self.feature_record(name)
            methods.update({s.name: self.calibration_result(s, test_ids, real, fakes[s.name]) for s in calib})
            for name, res in methods.items():
                res.diagnostics, res.style = self.diagnostic_records(diags[name], all_ids)
                res.set_metrics = set_metrics(real, fakes[name], all_ids)
            for name, rec in self.swd_records(
                {s.name: s.samples for s in sets + calib if s.name in methods}, all_ids
            ).items():
                methods[name].set_metrics["swd"] = rec
            sw = None
            if sweep:
                cat = "all" if len(test_ids) > 1 else next(iter(test_ids))
                ids = all_ids if cat == "all" else test_ids[cat]
                pts = []
                for t, name in sweep:
                    fk = methods[name].categories[cat] if name in methods else self.fid_kid(real, fakes[name], ids)
                    pts.append(SweepPoint(t, fk.fid, fk.kid, fk.n_meshes, fk.n_fake))
                sw = Sweep(cfg.bench.sweep_method, cat, pts)
            save_metrics(self.metrics_file(methods, test_ids, sw, art), self.out / METRICS_FILE)
            return {"methods": sorted(methods)}

        def metrics_readable() -> bool:
            # metrics.json is rewritten after this stage (timings), so the marker cannot vouch for
            # its checksum: it must still parse
            try:
                load_metrics(self.out)
            except (OSError, ValueError):
                return False
            return True

        # the dataset root metrics.json records: relative when it lies in the run (a moved run stays cached)
        root, out = Path(self.dataset.root).resolve(), self.out.resolve()
        inputs = {
            "features": hashes,
            "eval": to_dict(cfg.eval),
            "bench": to_dict(cfg.bench),
            "config": config_hash(cfg),
            "artifacts": dataclasses.asdict(art),
            "data_root": str(root.relative_to(out)) if root.is_relative_to(out) else str(root),
            "swd": SWD_VERSION,
            # the style-coverage record compares with the training shapes' style families (toy.json)
            "train_parts": content_key(self.dataset, self.dataset.ids("train"), ("parts",)),
        }
        self.runner.run_all([StageJob("metrics", "metrics", inputs, metrics, valid=metrics_readable)])
        # the time per stage is the only part of the file a resumed run may change (it keeps the
        # originally measured seconds of cached stages)
        mf = load_metrics(self.out)
        mf.timings = self.runner.by_kind()
        if not self.runner.is_main:  # under torchrun rank 0 alone writes the run's files
            return mf
        save_metrics(mf, self.out / METRICS_FILE)
        if self.opts.report is not None:
            from harness.report import build_report  # deferred: matplotlib, only when a report is asked for

            t0 = time.perf_counter()
            rep = build_report(self.out, self.opts.report)
            self.runner.times.append(StageTime("report", "report", time.perf_counter() - t0, "ran"))
            self.runner.log(f"report: {len(rep.tables)} tables, {len(rep.figures)} figures -> {rep.out_dir}")
        return mf


def _checked_run(cfg: Config) -> tuple[Config, Any]:
    """The run's config with the registry's method lists where it sets none (so the config saved
    beside the run lists its methods) and its LPIPS network resolved (`eval.lpips_trunk: auto`
    becomes the protocol's, so the saved config, the protocol and the weights record name one
    network), and its protocol, both checked (`harness.plan.check_config`,
    `pointuv.precision.check_precision`) before anything runs."""
    cfg = resolve_bench(cfg)
    protocol = protocol_from_config(cfg.eval)
    cfg = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, lpips_trunk=protocol.lpips_trunk))
    check_config(cfg, protocol)
    check_precision(cfg.bench.precision, cfg.bench.tf32)
    return cfg, protocol


def set_metrics(real, fake, ids: list[str]) -> dict:
    """Precision / recall / density / coverage (`eval.prdc.prdc_records`) of a set's feature rows
    on `ids` (the SWD row comes from the renders: `harness.swd_sets`)."""

    return prdc_records(real, fake, ids)


# --------------------------------------------------------------------------- entry points


def bench_plan(cfg: Config, opts: BenchOptions) -> list[str]:
    """What `run_bench` would do, as lines, running nothing (`pointuv bench --dry-run`): the
    stages and the methods' checkpoints, the last line naming the run folder. A bad
    `opts.checkpoints` entry fails here, before any output."""
    get = lambda n: get_method(n, cfg)  # noqa: E731
    given = given_checkpoints(cfg, get, opts.checkpoints)
    lines = describe_plan(cfg, get, given)
    return lines[:-1] + [f"{lines[-1]}; run folder {opts.out}"]


def run_bench(cfg: Config, opts: BenchOptions) -> tuple[Bench, MetricsFile]:
    """Run the whole pipeline for `cfg` into `opts.out`, resuming what the folder holds; under
    torchrun every rank calls it (rank 0 claims and locks the run folder, the others work inside
    it under that lock; `harness.shards`)."""
    info = distributed.init_distributed()  # a no-op outside torchrun (`harness.shards`)
    held = (
        bench_folder(opts.out, log=lambda line: print(f"bench: {line}", file=sys.stderr))
        if info.is_main
        else nullcontext()
    )
    try:
        with held:
            bench = Bench.prepare(cfg, opts)
            mf = bench.run()
    finally:
        distributed.shutdown()
    return bench, mf
