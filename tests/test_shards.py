"""`pointuv bench` under torchrun (`harness.shards`): shard assignment, feature gathering, and the
micro bench on 2 and 3 CPU processes (gloo) giving the one-process run's metrics and texture
bytes, including a rerun after one rank is killed midway."""

from __future__ import annotations

import json
import os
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
from micro_run import MICRO, REPO, bench_env, micro_run_dir
from pointuv.config import load_config
from test_bench import _comparable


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


def _torchrun(run: Path, n: int) -> list[str]:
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
    ]


def _assert_same_as_one_process(run: Path, micro_run: Path) -> None:
    assert _comparable(load_metrics(run)) == _comparable(load_metrics(micro_run))
    pngs = sorted(p.relative_to(micro_run) for p in (micro_run / "samples").rglob("*.png"))
    assert pngs and pngs == sorted(p.relative_to(run) for p in (run / "samples").rglob("*.png"))
    for p in pngs:
        assert (run / p).read_bytes() == (micro_run / p).read_bytes(), p
    for f in (micro_run / "features").glob("*.npz"):
        a, b = FeatureSet.load(f), FeatureSet.load(run / "features" / f.name)
        assert np.array_equal(a.features, b.features) and np.array_equal(a.groups, b.groups), f.name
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


@pytest.mark.slow
def test_torchrun_two_processes_match_one(micro_run, tmp_path):
    run = _run_without_sampling(micro_run, tmp_path / "two")
    proc = subprocess.run(_torchrun(run, 2), cwd=REPO, env=bench_env(), capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-5000:]
    _assert_same_as_one_process(run, micro_run)
    log = (run / "bench.log").read_text()
    assert "sample:pointuv: start (2 shapes over 2 ranks)" in log and "metrics: done" in log


@pytest.mark.slow
def test_torchrun_killed_rank_resumes_with_three_processes(micro_run, tmp_path):
    """Kill rank 1 of 2 once a sample set has textures, rerun with 3 processes: textures
    written before the kill are kept as they were, and the result is the one-process run's."""
    run = _run_without_sampling(micro_run, tmp_path / "killed")
    proc = subprocess.Popen(
        _torchrun(run, 2),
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

    done = subprocess.run(_torchrun(run, 3), cwd=REPO, env=bench_env(), capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stderr[-5000:]
    assert all(p.stat().st_mtime_ns == t for p, t in kept.items())  # finished textures not made again
    assert not [p for p in (run / "samples").rglob("*") if ".tmp." in p.name]  # no interrupted write left
    _assert_same_as_one_process(run, micro_run)


def _cli(n: int, *args: str) -> subprocess.CompletedProcess:
    cmd = (
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(n)]
        if n > 1
        else [sys.executable]
    ) + ["-m", "harness.cli", *args]
    proc = subprocess.run(cmd, cwd=REPO, env=bench_env(), capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-5000:]
    return proc


@pytest.mark.slow
def test_sample_and_evaluate_under_torchrun_match_one_process(micro_run, tmp_path):
    """`pointuv sample` and `pointuv evaluate` on 2 processes: the 1-process textures, manifest
    and FID / KID file."""
    common = ["--config", str(MICRO), "--data", str(micro_run / "data")]
    outs = {}
    for n in (1, 2):
        out = tmp_path / f"n{n}"
        _cli(
            n,
            "sample",
            *common,
            "--method",
            "pointuv",
            "--checkpoint",
            str(micro_run / "train"),
            "--out",
            str(out / "tex"),
            "--samples",
            "2",
            "--batch-size",
            "1",
            "--no-mesh",
            "--quiet",
        )
        _cli(
            n,
            "evaluate",
            *common[2:],
            "--config",
            str(MICRO),
            "--textures",
            str(out / "tex"),
            "--json",
            str(out / "eval.json"),
            "--cache",
            str(out / "cache"),
        )
        outs[n] = out
    one, two = outs[1], outs[2]
    pngs = sorted(p.relative_to(one / "tex") for p in (one / "tex").rglob("*.png"))
    n_ids = sum(len(v) for v in load_metrics(micro_run).dataset.test_ids.values())
    assert len([p for p in pngs if p.stem.isdigit()]) == 2 * n_ids  # <shape id>/<k>.png; the rest intermediates
    assert pngs == sorted(p.relative_to(two / "tex") for p in (two / "tex").rglob("*.png"))
    for p in pngs:
        assert (one / "tex" / p).read_bytes() == (two / "tex" / p).read_bytes(), p
    m1, m2 = (json.loads((o / "tex" / "samples.json").read_text()) for o in (one, two))
    assert m1 == m2 and len(m1["textures"]) == 2 * n_ids
    e1, e2 = (load_metrics(o / "eval.json") for o in (one, two))
    assert e1.evaluation.pop("textures") == str(one / "tex") and e2.evaluation.pop("textures") == str(two / "tex")
    assert e1.evaluation == e2.evaluation and e1.methods["textures"].categories == e2.methods["textures"].categories
    assert e1.methods["textures"].categories["all"].n_fake == len(m1["textures"]) * load_config(MICRO).eval.views
    for rows in ("real.npz", "textures.npz"):
        assert (one / "eval.features" / rows).read_bytes() == (two / "eval.features" / rows).read_bytes()
