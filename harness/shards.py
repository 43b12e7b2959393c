"""The bench under torchrun: per-shape stages sharded over ranks, rank 0 gathers and records.

`torchrun --nproc_per_node N -m harness.cli bench|sample|evaluate ...` starts N copies of the
same command; each joins the group (`pointuv.train.distributed.init_distributed`: gloo on CPU,
nccl on CUDA) and walks the same pipeline. `stage_runner` gives them a `ShardedRunner`:

- Rank 0 alone decides which stages are cached (its reading of the markers is broadcast), so
  every rank takes the same path; it alone writes markers, bench.log, config.yaml,
  metrics.json and reports.
- A stage with a `harness.runner.ShardedWork` (sample sets, protocol renders, Inception features)
  runs `prepare()` on rank 0, then `shard(ids)` on every rank for its share of the shape ids
  (`shard_of`: position in the *sorted* ids modulo N, so independent of listing order), then
  rank 0 gathers the parts and runs `combine(parts)` (feature rows are put back in the stage's
  id order). Each texture is seeded by (shape id, sample index) and each feature row depends on
  its own mesh, texture and cameras only, so the files are bit-identical for any N.
- Other stages handed over together (the training stages) are spread whole over the ranks,
  stage i on rank i mod N, each trained as one process trains it (`local_process`: no DDP).
  DDP over ranks would split each stage's batch and sum gradients in another order, so the
  weights, and everything after them, would differ from a one-process run in the last bits.
  A single stage (preparation, artifacts, metrics) runs on rank 0 while the others wait.

A rank that fails (an exception) is reported by rank 0 naming the stage and the rank; a rank
that is killed takes the group down (torchrun), and a rerun, with any N, continues from what
was written: textures and renders are per-item files, features are cached by content
(`eval.cache`), finished stages have markers.

The run folder must be one filesystem every rank sees (a local disk with one node; a shared
one across nodes), as for `pointuv train` under torchrun.
"""

from __future__ import annotations

import sys
import time
import traceback
from pathlib import Path
from typing import Any, Sequence

__all__ = ["ShardedRunner", "evaluate_sharded", "gather_features", "in_id_order", "shard_of", "stage_runner"]

import numpy as np

from eval.extraction import fake_features, real_features
from eval.feature_sets import FeatureSet, compute_metrics
from eval.features import file_sha1, resolve_inception_weights
from eval.renders import EvalInputError
from harness.runner import BenchError, StageJob, StageRunner, StageTime
from pointuv.data.samples import load_texture_folder
from pointuv.io import atomic_write_json, content_hash
from pointuv.train import distributed
from pointuv.train.distributed import DistInfo, shard_of


def in_id_order(fs, ids: Sequence[str]):
    """A `eval.feature_sets.FeatureSet` with its rows grouped by mesh in the order of `ids`
    (rows of one mesh keep their order); refuses rows of other meshes."""
    pos = {sid: i for i, sid in enumerate(ids)}
    unknown = sorted(set(map(str, fs.groups)) - set(pos))
    if unknown:
        raise BenchError(f"gathered features of shapes outside the stage: {', '.join(unknown[:5])}")
    order = np.argsort(np.asarray([pos[str(g)] for g in fs.groups], np.int64), kind="stable")
    return FeatureSet(fs.features[order], fs.groups[order], fs.views[order], fs.samples[order])


def gather_features(parts: Sequence[Any], ids: Sequence[str]):
    """One FeatureSet from the shards' FeatureSets, rows in the order of `ids`."""
    parts = [p for p in parts if p is not None and p.n_images]
    if not parts:
        raise BenchError("no features were gathered from any rank")
    return in_id_order(FeatureSet.concat(parts), ids)


def _attempt(fn, *args) -> tuple[Any, float, str | None]:
    """(result, seconds, None) or (None, seconds, traceback text): a failing rank must still
    reach the collective that follows, or the others wait for it forever."""
    t0 = time.perf_counter()
    try:
        with distributed.local_process():
            out = fn(*args)
        return out, time.perf_counter() - t0, None
    except Exception as e:  # noqa: BLE001 - reported by rank 0 with the stage and rank
        print(traceback.format_exc(), file=sys.stderr, flush=True)
        return None, time.perf_counter() - t0, f"{type(e).__name__}: {e}"


class ShardedRunner(StageRunner):
    """`harness.runner.StageRunner` for one rank of a torchrun group (see the module docstring)."""

    def __init__(self, root: Path, info: DistInfo, quiet: bool = False, progress: bool = False):
        super().__init__(root, quiet=quiet or not info.is_main, progress=progress and info.is_main)
        self.info = info

    @property
    def is_main(self) -> bool:
        return self.info.is_main

    def log(self, line: str) -> None:
        if self.info.is_main:
            super().log(line)

    def run_all(self, jobs: Sequence[StageJob], workers: int = 1) -> dict[str, Any]:
        """Run the stages over the group; every rank returns name -> result. `workers` is
        unused: the ranks are the workers."""
        plan = None
        if self.info.is_main:
            plan = []
            for j in jobs:
                old = self.read(j.name)
                if old is not None and old.get("input_hash") == content_hash(j.inputs) and self._intact(j, old):
                    plan.append(old)
                    continue
                if old is not None and j.on_stale is not None:
                    self.log(f"{j.name}: inputs changed since the last run; redoing it")
                    j.on_stale()
                plan.append(None)
        plan = distributed.broadcast_from_main(plan)
        results: dict[str, Any] = {}
        todo = []
        for j, old in zip(jobs, plan):
            if old is None:
                todo.append(j)
            else:
                self.times.append(StageTime(j.name, j.kind, float(old.get("seconds", 0.0)), "cached", old.get("wall")))
                results[j.name] = old.get("result")
        whole = [j for j in todo if j.shard is None]
        if whole:
            self._spread(whole, results)
        for j in todo:
            if j.shard is not None:
                self._sharded(j, results)
        return results

    def _finish(
        self,
        outcomes: dict[str, tuple[Any, float, str | None, int]],
        wall: float,
        results: dict[str, Any],
        jobs: Sequence[StageJob],
    ) -> None:
        """Rank 0 records the stages that succeeded; every rank gets their results and times
        and raises if any failed."""
        shared = None
        if self.info.is_main:
            shared = {}
            for j in jobs:
                result, seconds, error, rank = outcomes[j.name]
                if error is None:
                    self.record(j, result, seconds)
                    marker = self.marker(j.name)
                    atomic_write_json(marker, {**self.read(j.name), "wall": round(wall / len(jobs), 3)})
                shared[j.name] = (result, round(seconds, 3), error, rank)
        shared = distributed.broadcast_from_main(shared)
        failed = []
        for j in jobs:
            result, seconds, error, rank = shared[j.name]
            if error is not None:
                failed.append(f"stage {j.name} failed on rank {rank}: {error}")
                continue
            if not self.info.is_main:
                self.times.append(StageTime(j.name, j.kind, seconds, "ran", round(wall / len(jobs), 3)))
            results[j.name] = result
        if failed:
            raise BenchError(f"{self.root}: " + "; ".join(failed) + " (rerun to continue from what was written)")
        for t in self.times[-len(jobs) :]:
            t.wall = round(wall / len(jobs), 3)

    def _spread(self, jobs: Sequence[StageJob], results: dict[str, Any]) -> None:
        """Whole stages over the ranks, stage i on rank i mod N (one stage: rank 0)."""
        t_wall = time.perf_counter()
        mine = {}
        for i, j in enumerate(jobs):
            rank = i % self.info.world_size
            self.log(f"{j.name}: start" + (f" (rank {rank})" if len(jobs) > 1 else ""))  # rank 0 logs every rank's
            if rank == self.info.rank:
                mine[j.name] = (*_attempt(j.fn), rank)
        gathered = distributed.gather_to_main(mine)
        outcomes = {k: v for part in (gathered or []) for k, v in part.items()}
        self._finish(outcomes, time.perf_counter() - t_wall, results, jobs)

    def _sharded(self, j: StageJob, results: dict[str, Any]) -> None:
        """prepare on rank 0, a shard per rank, combine on rank 0."""
        work, info = j.shard, self.info
        t_wall = time.perf_counter()
        error = None
        if info.is_main:
            self.log(f"{j.name}: start ({len(work.ids)} shapes over {info.world_size} ranks)")
            if work.prepare is not None:
                error = _attempt(work.prepare)[2]
        error = distributed.broadcast_from_main(error)
        if error is not None:
            self._finish({j.name: (None, 0.0, error, 0)}, 0.0, results, [j])
        part, seconds, error = _attempt(work.shard, shard_of(work.ids, info.rank, info.world_size))
        gathered = distributed.gather_to_main((part, seconds, error))
        outcome = None
        if info.is_main:
            failed = [(r, e) for r, (_, _, e) in enumerate(gathered) if e is not None]
            if failed:
                outcome = (None, 0.0, failed[0][1], failed[0][0])
            else:
                result, t_combine, err = _attempt(work.combine, [p for p, _, _ in gathered])
                # stage seconds: the compute of every rank (what one process would spend)
                outcome = (result, sum(s for _, s, _ in gathered) + t_combine, err, 0)
        self._finish({j.name: outcome}, time.perf_counter() - t_wall, results, [j])


def evaluate_sharded(
    dataset,
    ids: Sequence[str],
    textures_folder: Path,
    protocol,
    cache_dir: Path | None,
    bootstrap: int,
    bootstrap_seed: int,
    weights_path: str | None,
    batch_size: int,
):
    """`pointuv evaluate` under torchrun: each rank loads, renders and extracts the real and
    generated features of its shard of `ids`; rank 0 gathers them and computes FID / KID.

    Returns the `eval.feature_sets.EvalResult` on rank 0 (what `eval.api.evaluate_textures`
    gives for the same shapes, rows in the order of `ids`), None on the other ranks.
    """
    info = distributed.group_info()
    if len(set(ids)) < 2:
        raise EvalInputError(f"evaluation needs at least 2 meshes, got {len(set(ids))}")
    kw = dict(protocol=protocol, cache_dir=cache_dir, progress=False, weights_path=weights_path, batch_size=batch_size)

    def extract(mine: list[str]):
        shapes = [dataset[i] for i in mine]
        if not shapes:
            return None, None, []
        textures, notes = load_texture_folder(textures_folder, shapes)
        return real_features(shapes, **kw), fake_features(shapes, textures, **kw), notes

    part, _, error = _attempt(extract, shard_of(ids, info.rank, info.world_size))
    gathered = distributed.gather_to_main((part, error))
    failed = distributed.broadcast_from_main(
        [f"rank {r}: {e}" for r, (_, e) in enumerate(gathered) if e is not None] if info.is_main else None
    )
    if failed:
        raise EvalInputError("; ".join(failed))
    if not info.is_main:
        return None
    parts = [p for p, _ in gathered]
    real = gather_features([p[0] for p in parts], ids)
    fake = gather_features([p[1] for p in parts], ids)
    sha1 = file_sha1(resolve_inception_weights(weights_path, protocol.weights_sha1))
    res = compute_metrics(real, fake, protocol, weights_sha1=sha1, bootstrap=bootstrap, bootstrap_seed=bootstrap_seed)
    res.warnings.extend(n for p in parts for n in p[2])
    return res


def stage_runner(root: Path, quiet: bool = False, progress: bool = False) -> StageRunner:
    """The bench's stage runner: a `ShardedRunner` under torchrun (a joined group of > 1
    processes), else the one-process `harness.runner.StageRunner`."""
    info = distributed.current()
    if info.distributed:
        return ShardedRunner(root, info, quiet=quiet, progress=progress)
    return StageRunner(root, quiet=quiet, progress=progress)
