"""`pointuv bench` under torchrun (`harness.shards`): shard assignment, feature gathering, and the
micro bench on 2 and 3 CPU processes (gloo) giving the one-process run's metrics and texture
bytes, including a rerun after one rank is killed midway; the metrics stage re-measured with
another thread count giving every number within the float error of its computation."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from eval.feature_sets import FeatureSet
from eval.schema import load_metrics
from harness.runner import BenchError, ShardedWork
from harness.shards import gather_features, in_id_order, shard_of
from pointuv.config import load_config
from tests.harness.test_bench import _comparable
from tests.micro_run import MICRO, POINTUV_ONLY, REPO, bench_command, bench_env, micro_run_dir
from tests.tolerances import EPS32, float_tolerance, layer_stats


@pytest.fixture(scope="session")
def micro_run(tmp_path_factory) -> Path:
    return micro_run_dir(tmp_path_factory)


# --------------------------------------------------------------------------- units


def test_shards_partition_sorted_ids_whatever_the_order():
    ids = [f"chair/{i:03d}" for i in range(10)] + ["table/a", "table/b"]
    rng = np.random.default_rng(0)
    for world in (1, 2, 3, 5, 13):
        shards = [shard_of(ids, r, world) for r in range(world)]
        assert sorted(i for s in shards for i in s) == sorted(ids)  # a partition
        shuffled = list(rng.permutation(ids))
        assert [shard_of(shuffled, r, world) for r in range(world)] == shards  # listing order does not matter
        assert max(map(len, shards)) - min(map(len, shards)) <= 1  # balanced
    assert shard_of(ids, 1, 3) == sorted(ids)[1::3]
    assert shard_of(["b", "a"], 2, 3) == []
    with pytest.raises(ValueError, match="rank 3 outside a group of 3"):
        shard_of(ids, 3, 3)


def _features(ids, samples=1, views=2, seed=0):
    rng = np.random.default_rng(seed)
    n = len(ids) * samples * views
    return FeatureSet(
        rng.standard_normal((n, 5)).astype(np.float32),
        np.repeat(np.asarray(ids, str), samples * views),
        np.tile(np.arange(views), len(ids) * samples),
        np.tile(np.repeat(np.arange(samples), views), len(ids)),
    )


def test_gathered_features_equal_the_whole_set():
    ids = ["c", "a", "d", "b", "e"]
    whole = _features(ids, samples=2)
    parts = [whole.subset(shard_of(ids, r, 3)) for r in range(3)]
    for order in ([0, 1, 2], [2, 0, 1]):
        got = gather_features([parts[i] for i in order] + [None], ids)
        for k in ("features", "groups", "views", "samples"):
            assert np.array_equal(getattr(got, k), getattr(whole, k)), k
    assert np.array_equal(in_id_order(whole, ids).features, whole.features)
    with pytest.raises(BenchError, match="outside the stage: x"):
        in_id_order(_features(["x"]), ids)
    with pytest.raises(BenchError, match="no features were gathered"):
        gather_features([None, None], ids)


def test_sharded_work_run_is_prepare_then_every_id():
    calls = []
    work = ShardedWork(
        ("b", "a"),
        lambda sub: calls.append(("shard", sub)) or len(sub),
        lambda parts: {"n": sum(parts)},
        lambda: calls.append("prepare"),
    )
    assert work.run() == {"n": 2} and calls == ["prepare", ("shard", ["b", "a"])]


def _whole_job(name: str) -> dict:
    from pointuv.train import distributed

    if name == "bad":
        raise RuntimeError("no such texture")
    # inside the job the rank sees one process; the group still knows who it is
    return {"job": name, "rank": distributed.group_info().rank, "alone": not distributed.current().distributed}


def _rank_main(rank: int, world: int, rdzv: str, root: str) -> None:
    import torch.distributed as dist

    from harness.runner import StageJob
    from harness.shards import ShardedRunner
    from pointuv.train import distributed

    dist.init_process_group("gloo", init_method=rdzv, rank=rank, world_size=world)
    try:
        runner = ShardedRunner(Path(root), distributed.current(), quiet=True)
        out = {
            "whole": runner.run_all(
                [StageJob(f"train:{i}", "train", {"i": i}, partial(_whole_job, str(i))) for i in range(3)]
            )
        }
        seen = []
        work = ShardedWork(
            ("d", "a", "c", "b", "e"),
            lambda sub: seen.append(sub) or {r: rank for r in sub},
            lambda parts: dict(sorted(kv for p in parts for kv in p.items())),
        )
        out["sharded"] = runner.run("sample:x", "sample", {"x": 1}, work.run, shard=work)
        out["mine"] = seen
        out["again"] = runner.run("sample:x", "sample", {"x": 1}, work.run, shard=work)  # cached: runs nothing
        try:
            runner.run_all(
                [StageJob("a", "k", 1, partial(_whole_job, "ok")), StageJob("b", "k", 2, partial(_whole_job, "bad"))]
            )
        except BenchError as e:
            out["error"] = str(e)
        (Path(root) / f"rank{rank}.json").write_text(json.dumps(out))
    finally:
        dist.destroy_process_group()


def test_sharded_runner_spreads_shards_gathers_and_names_a_failing_rank(tmp_path):
    """Two gloo processes (file rendezvous): whole stages on alternating ranks, a sharded stage
    split by sorted id, one marker per stage written by rank 0, a failure named on every rank."""
    import torch.multiprocessing as mp

    mp.spawn(_rank_main, args=(2, f"file://{tmp_path / 'rdzv'}", str(tmp_path)), nprocs=2)
    outs = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    for out in outs:
        assert {k: (v["rank"], v["alone"]) for k, v in out["whole"].items()} == {
            "train:0": (0, True),
            "train:1": (1, True),
            "train:2": (0, True),
        }
        assert out["sharded"] == {"a": 0, "b": 1, "c": 0, "d": 1, "e": 0} == out["again"]
        assert out["error"].endswith(
            "stage b failed on rank 1: RuntimeError: no such texture (rerun to continue from what was written)"
        )
    assert outs[0]["mine"] == [["a", "c", "e"]] and outs[1]["mine"] == [["b", "d"]]
    markers = sorted(p.name for p in (tmp_path / ".stages").iterdir())
    assert markers == ["a.json", "sample:x.json", "train:0.json", "train:1.json", "train:2.json"]
    assert "b failed" not in (tmp_path / "bench.log").read_text() and "a: done" in (tmp_path / "bench.log").read_text()


# --------------------------------------------------------------------------- torchrun end to end

REDO = ("sample:", "render:", "features:", "metrics", "artifacts")


def _run_without_sampling(micro_run: Path, dst: Path) -> Path:
    """A copy of the one-process run keeping data and trained stages, G-buffers included;
    samples, renders, features (and their caches), artifacts, metrics are redone."""
    shutil.copytree(
        micro_run,
        dst,
        ignore=shutil.ignore_patterns("samples", "renders", "features", "real", "artifacts", "report", "metrics.json"),
    )
    for m in (dst / ".stages").glob("*.json"):
        if m.stem.startswith(REDO):
            m.unlink()
    return dst


def _torchrun(run: Path, n: int, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        str(n),
        "-m",
        "harness.cli",
        "bench",
        "--config",
        str(MICRO),
        "--out",
        str(run),
        "--quiet",
        *extra,
    ]


def _assert_same_as_one_process(run: Path, micro_run: Path, rows_only: bool = False) -> None:
    """`run`'s metrics.json, textures, feature arrays and manifests are the one-process run's;
    `rows_only`: `run` measured some of its rows (`POINTUV_ONLY`), which must be those rows."""
    got, want = _comparable(load_metrics(run)), _comparable(load_metrics(micro_run))
    if rows_only:
        assert got["methods"] and set(got["methods"]) < set(want["methods"])
        assert all(got["methods"][k] == want["methods"][k] for k in got["methods"])
    else:
        assert got == want
    sets = {p.parent.name for p in (run / "samples").glob("*/samples.json")}
    pngs = sorted(p.relative_to(micro_run) for p in (micro_run / "samples").rglob("*.png") if p.parts[-4] in sets)
    assert pngs and pngs == sorted(p.relative_to(run) for p in (run / "samples").rglob("*.png"))
    for p in pngs:
        assert (run / p).read_bytes() == (micro_run / p).read_bytes(), p
    feats = sorted(f.name for f in (run / "features").glob("*.npz"))
    assert feats and set(feats) <= {f.name for f in (micro_run / "features").glob("*.npz")}
    assert rows_only or len(feats) == len(list((micro_run / "features").glob("*.npz")))
    for name in feats:
        a, b = FeatureSet.load(micro_run / "features" / name), FeatureSet.load(run / "features" / name)
        assert np.array_equal(a.features, b.features) and np.array_equal(a.groups, b.groups), name
    for name in {p.parts[1] for p in pngs}:
        a, b = (json.loads((r / "samples" / name / "samples.json").read_text()) for r in (run, micro_run))
        assert a.pop("data") == str(run / "data") and b.pop("data") == str(micro_run / "data")  # the copy's root
        assert a == b, name


def _ranks(pid: int) -> dict[int, int]:
    """rank -> pid of the worker processes torchrun `pid` started (from /proc)."""
    out = {}
    for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        try:
            env = dict(
                kv.split("=", 1) for kv in Path(f"/proc/{child}/environ").read_bytes().decode().split("\0") if "=" in kv
            )
        except OSError:
            continue
        if "RANK" in env:
            out[int(env["RANK"])] = int(child)
    return out


EPS64 = float(np.finfo(np.float64).eps)


def _metric_tolerances(run: Path) -> list[tuple[str, float]]:
    """(path pattern, absolute tolerance) of the metrics.json numbers whose computation in the
    metrics stage depends on the thread count, from the same inputs (features, renders); every
    other number must be equal.

    - FID and KID (values, bootstrap bounds, the t_c sweep) are float64 from the same float32
      features: products of D = 2048 terms, sums over the N rows of a set (FID's means and
      covariances) or the N^2 kernel values of a subset (KID), then the matrix square root
      (depth 3); FID cancels terms up to 4 max|f|^2 (|mu_a - mu_b|^2 and the traces), KID's
      kernel values are at most (max|f|^2 / D + 1)^3 and it cancels 4 of them. A bootstrap bound
      is an order statistic of such values: the same tolerance.
    - LPIPS is float32 through the network (its widest fan-in and its layers, plus the spatial
      mean); a distance is a mean of squared differences of unit-normalised features, so an
      error e in the features moves it by about 2 sqrt(d) e: the scale is 2 sqrt(max d).
    - The exact SWD's projections are float32 products of 147 terms (scale: the largest
      |projection| of the run's sets); a Wasserstein-1 distance moves by at most the largest
      change of the values on either side, so by twice a projection's tolerance.
    - Precision / recall count float64 distance comparisons, and the SWD's paired delta and p
      are computed in exact arithmetic (`eval.swd.exact_projections`): equal.
    """
    from eval.lpips_diversity import build_lpips
    from eval.swd import SlicedProjector
    from harness.swd_sets import set_descriptors

    m, cfg = load_metrics(run), load_config(MICRO)
    feats = [FeatureSet.load(f).features.astype(np.float64) for f in (run / "features").glob("*.npz")]
    sq = max(float((f**2).sum(axis=1).max()) for f in feats)
    rows, dim = max(len(f) for f in feats), feats[0].shape[1]
    fid = float_tolerance(None, terms=max(dim, rows), depth=3, eps=EPS64, scale=4 * sq)
    kid = float_tolerance(None, terms=max(dim, rows**2), depth=3, eps=EPS64, scale=4 * (sq / dim + 1) ** 3)
    fan_in, layers = layer_stats(build_lpips("random").net)
    d_max = max(res.lpips.mean.value for res in m.methods.values() if res.lpips is not None)
    lpips = float_tolerance(None, terms=fan_in, depth=layers + 1, eps=EPS32, scale=2 * math.sqrt(d_max))
    ids = [i for v in m.dataset.test_ids.values() for i in v]
    real = set_descriptors(run, "real", ids, cfg.eval.views, None)
    proj = SlicedProjector(real)
    sets = [real] + [set_descriptors(run, k, ids, cfg.eval.views, cfg.bench.samples_per_shape) for k in m.methods]
    top = max(float(np.abs(p).max()) for d in sets for p in proj.pooled(d))
    swd = 2 * float_tolerance(None, terms=proj.dim, eps=EPS32, scale=top)
    return [
        (r"(methods/[^/]+/categories/[^/]+|t_c_sweep/points/#)/fid/", fid),
        (r"(methods/[^/]+/categories/[^/]+|t_c_sweep/points/#)/kid/", kid),
        (r"methods/[^/]+/lpips/", lpips),
        (r"methods/[^/]+/set_metrics/swd/(value|per_level)", swd),
    ]


def _assert_numbers_within(got, want, tolerances: list[tuple[str, float]], path: str = "") -> int:
    """Every leaf of two metrics.json trees: numbers under a pattern of `tolerances` within its
    tolerance, every other value equal. Returns how many numbers were compared."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and set(got) == set(want), path
        return sum(_assert_numbers_within(got[k], want[k], tolerances, f"{path}/{k}".lstrip("/")) for k in want)
    if isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), path
        return sum(_assert_numbers_within(g, w, tolerances, f"{path}/#") for g, w in zip(got, want))
    if isinstance(want, float) and isinstance(got, float):
        tol = next((t for pat, t in tolerances if re.match(pat, path)), 0.0)
        assert abs(got - want) <= tol, f"{path}: {got!r} vs {want!r}, tolerance {tol:.3g}"
        return 1
    assert got == want and type(got) is type(want), f"{path}: {got!r} vs {want!r}"
    return int(isinstance(want, (int, float)) and not isinstance(want, bool))


@pytest.mark.slow
def test_torchrun_two_processes_match_one(micro_run, tmp_path):
    """2 processes (torchrun: 1 thread each) give the one-process run's numbers to the bit; the
    metrics stage re-measured in one process with 2 threads (what `pointuv bench` uses on 2
    cores) gives every number within the float error of its computation, the SWD's paired
    delta and p equal."""
    run = _run_without_sampling(micro_run, tmp_path / "two")
    proc = subprocess.run(_torchrun(run, 2), cwd=REPO, env=bench_env(), capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-5000:]
    _assert_same_as_one_process(run, micro_run)
    log = (run / "bench.log").read_text()
    assert "sample:pointuv: start (2 shapes over 2 ranks)" in log and "metrics: done" in log

    (run / ".stages" / "metrics.json").unlink()
    # passive waits: a 2-thread OpenMP pool spinning beside the other test worker is many times slower
    env = {**bench_env(), "OMP_NUM_THREADS": "2", "MKL_NUM_THREADS": "2", "OMP_WAIT_POLICY": "PASSIVE"}
    proc = subprocess.run(bench_command(run), cwd=REPO, env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-5000:]
    again = load_metrics(run)
    assert again.code.threads == 2 and load_metrics(micro_run).code.threads == 1
    n = _assert_numbers_within(_comparable(again), _comparable(load_metrics(micro_run)), _metric_tolerances(run))
    assert n > 1000  # every number of the file, not a part


@pytest.mark.slow
def test_torchrun_killed_rank_resumes_with_three_processes(micro_run, tmp_path):
    """Kill rank 1 of 2 once a sample set has textures, rerun with 3 processes: textures
    written before the kill are kept as they were, and the result is the one-process run's
    (on Point-UV and the reference rows, `POINTUV_ONLY`)."""
    run = _run_without_sampling(micro_run, tmp_path / "killed")
    proc = subprocess.Popen(
        _torchrun(run, 2, *POINTUV_ONLY),
        cwd=REPO,
        env=bench_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )

    def finished() -> list[Path]:
        """Textures written and renamed; a ".<k>.<host>-<pid>.<random>.tmp.png" is a write in progress."""
        return [p for p in (run / "samples").rglob("*.png") if ".tmp." not in p.name]

    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None and not finished():
        time.sleep(0.01)
    ranks = _ranks(proc.pid) if proc.poll() is None else {}
    assert 1 in ranks, "the run finished or failed before a rank could be killed"
    os.kill(ranks[1], signal.SIGKILL)
    try:
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode != 0
    assert not (run / "metrics.json").exists()
    kept = {p: p.stat().st_mtime_ns for p in finished()}
    assert kept

    done = subprocess.run(
        _torchrun(run, 3, *POINTUV_ONLY), cwd=REPO, env=bench_env(), capture_output=True, text=True, timeout=1200
    )
    assert done.returncode == 0, done.stderr[-5000:]
    assert all(p.stat().st_mtime_ns == t for p, t in kept.items())  # finished textures not made again
    assert not [p for p in (run / "samples").rglob("*") if ".tmp." in p.name]  # no interrupted write left
    _assert_same_as_one_process(run, micro_run, rows_only=True)
