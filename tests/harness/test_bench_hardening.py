"""The bench's run folder is ours, one run holds it, its workers die with it, its markers vouch
for their files, and no `.npz` reader raises `BadZipFile` (issue 13 items 1, 5-8)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from harness.runner import BenchError, StageJob, StageRunner, fresh_folder
from pointuv.errors import PointUVError
from pointuv.outdir import LOCK_FILE, MARKER_FILE
from pointuv.watchdog import process_alive
from tests.micro_run import REPO, bench_command, bench_env, micro_run_dir, run_bench


def _truncate(p: Path, keep: float = 0.5) -> None:
    data = p.read_bytes()
    p.write_bytes(data[: int(len(data) * keep)])


# --------------------------------------------------------------------------- fresh_folder (item 1)


def test_fresh_folder_refuses_a_folder_it_did_not_write(tmp_path):
    d = tmp_path / "samples" / "pointuv"
    d.mkdir(parents=True)
    (d / "thesis.txt").write_text("not ours")
    with pytest.raises(BenchError, match=r"pointuv: folder holds files pointuv did not write"):
        fresh_folder(d, {"a": 1})
    assert (d / "thesis.txt").read_text() == "not ours"
    (d / ".fingerprint.json").write_text("{trunc")  # we write it atomically: a torn one is not ours
    with pytest.raises(BenchError, match="did not write"):
        fresh_folder(d, {"a": 1})
    assert (d / "thesis.txt").is_file()
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(BenchError, match=r"file: exists and is not a folder"):
        fresh_folder(f, {"a": 1})
    empty = tmp_path / "empty"
    empty.mkdir()
    fresh_folder(empty, {"a": 1})  # empty (e.g. killed before the fingerprint): adopted
    assert json.loads((empty / ".fingerprint.json").read_text()) == {"a": 1}


# --------------------------------------------------------------------------- markers (item 8)


def _writer(path: Path, payload: bytes, calls: list):
    def fn():
        calls.append(1)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(payload)
        return {"file": path.name}

    return fn


def test_marker_vouches_for_its_files_and_a_changed_one_is_redone(tmp_path):
    out = tmp_path / "o" / "ckpt.pt"
    calls: list = []

    def job():
        return StageJob(
            "train:x",
            "train",
            {"k": 1},
            _writer(out, b"weights" * 100, calls),
            outputs=lambda r: [out],
        )

    StageRunner(tmp_path, quiet=True).run_all([job()])
    rec = json.loads(StageRunner(tmp_path).marker("train:x").read_text())["files"]
    assert rec == {"o/ckpt.pt": {"size": 700, "sha1": __import__("hashlib").sha1(b"weights" * 100).hexdigest()}}
    r = StageRunner(tmp_path, quiet=True)
    r.run_all([job()])
    assert calls == [1] and r.times[-1].status == "cached"
    _truncate(out)  # a truncated checkpoint behind a valid marker
    r = StageRunner(tmp_path, quiet=True)
    r.run_all([job()])
    assert calls == [1, 1] and r.times[-1].status == "ran" and out.read_bytes() == b"weights" * 100
    assert (
        "train:x: 1 file(s) it wrote changed or are missing (o/ckpt.pt); redoing it"
        in (tmp_path / "bench.log").read_text()
    )
    out.write_bytes(b"w" * 700)  # same size, other bytes: the checksum catches it
    StageRunner(tmp_path, quiet=True).run_all([job()])
    assert calls == [1, 1, 1]
    out.unlink()
    StageRunner(tmp_path, quiet=True).run_all([job()])
    assert calls == [1, 1, 1, 1]


def test_marker_valid_check_redoes_a_stage_whose_output_does_not_read_back(tmp_path):
    calls: list = []
    metrics = tmp_path / "metrics.json"

    def fn():
        calls.append(1)
        metrics.write_text('{"ok": 1}')
        return {}

    def readable():
        try:
            json.loads(metrics.read_text())
            return True
        except (OSError, ValueError):
            return False

    StageRunner(tmp_path, quiet=True).run_all([StageJob("metrics", "metrics", {}, fn, valid=readable)])
    StageRunner(tmp_path, quiet=True).run_all([StageJob("metrics", "metrics", {}, fn, valid=readable)])
    assert calls == [1]
    metrics.write_text('{"ok"')
    StageRunner(tmp_path, quiet=True).run_all([StageJob("metrics", "metrics", {}, fn, valid=readable)])
    assert calls == [1, 1] and json.loads(metrics.read_text()) == {"ok": 1}


def test_a_forged_marker_never_deletes_outside_the_run_folder(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    run = tmp_path / "run"
    r = StageRunner(run, quiet=True)
    r.run_all([StageJob("s", "k", {}, lambda: {})])
    marker = json.loads(r.marker("s").read_text())
    atomic = {**marker, "files": {"../victim.txt": {"size": 1, "sha1": "0" * 40}}}
    r.marker("s").write_text(json.dumps(atomic))
    calls: list = []
    StageRunner(run, quiet=True).run_all([StageJob("s", "k", {}, lambda: calls.append(1) or {})])
    assert calls == [1] and victim.read_text() == "precious"


def test_marker_refuses_an_output_outside_the_run_folder(tmp_path):
    outside = tmp_path / "elsewhere.bin"
    job = StageJob("s", "k", {}, _writer(outside, b"x", []), outputs=lambda r: [outside])
    with pytest.raises(BenchError, match=r"elsewhere\.bin: a stage output outside the run folder"):
        StageRunner(tmp_path / "run", quiet=True).run_all([job])


# --------------------------------------------------------------------------- workers (item 6)

DRIVER = textwrap.dedent("""
    import functools, os, sys, time
    from pathlib import Path
    from harness.runner import StageJob, StageRunner

    def work(out, i):
        out = Path(out)
        (out / f"started-{i}-{os.getpid()}").write_text("")
        time.sleep(30)
        (out / f"orphan-{i}").write_text("written after the run died")
        return {}

    if __name__ == "__main__":
        out = Path(sys.argv[1])
        jobs = [StageJob(f"s{i}", "train", {"i": i}, functools.partial(work, str(out), i)) for i in range(2)]
        StageRunner(out, quiet=True).run_all(jobs, workers=2)
""")


def test_workers_die_with_the_killed_main_process(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    script = tmp_path / "driver.py"
    script.write_text(DRIVER)
    main = subprocess.Popen(
        [sys.executable, str(script), str(out)],
        cwd=REPO,
        env=bench_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.time() + 120
        while time.time() < deadline and len(list(out.glob("started-*"))) < 2 and main.poll() is None:
            time.sleep(0.05)
        started = list(out.glob("started-*"))
        assert len(started) == 2, "the workers never started their stages"
        workers = [int(p.name.rsplit("-", 1)[1]) for p in started]
        assert all(process_alive(pid) for pid in workers)
    finally:
        main.send_signal(signal.SIGKILL)
        main.wait()
    deadline = time.time() + 5
    while time.time() < deadline and any(process_alive(pid) for pid in workers):
        time.sleep(0.05)
    alive = [pid for pid in workers if process_alive(pid)]
    for pid in alive:  # do not leave them to the suite
        os.kill(pid, signal.SIGKILL)
    assert not alive, f"workers {alive} outlived their killed run"
    assert not list(out.glob("orphan-*"))


# --------------------------------------------------------------------------- npz readers (item 7)


def test_truncated_shape_npz_names_the_file_and_says_re_prepare(toy_prepared, tmp_path):
    from pointuv.data.shape import DatasetError, load_shape

    ds, _ = toy_prepared
    sid = ds.ids("test")[0]
    d = tmp_path / "shape"
    shutil.copytree(ds.root / sid, d)
    assert load_shape(d).texture.shape[-1] == 3
    for name in ("maps.npz", "points.npz", "atlas.npz"):
        keep = (d / name).read_bytes()
        _truncate(d / name)
        with pytest.raises(DatasetError, match=rf"{name}: truncated, corrupt .*re-prepare the dataset"):
            load_shape(d)
        (d / name).write_bytes(keep)
    (d / "maps.npz").unlink()
    with pytest.raises(DatasetError, match=r"incomplete, maps\.npz: file not found; re-prepare"):
        load_shape(d)


def test_truncated_cache_npz_is_a_miss_and_recomputed(toy_prepared, tmp_path):
    from eval.cache import EvalCache
    from pointuv.render.camera import Camera
    from pointuv.render.gbuffer import sparse_gbuffer

    ds, _ = toy_prepared
    shape = ds[ds.ids("test")[0]]
    cache = EvalCache(tmp_path)
    arrays = dict(
        features=np.ones((2, 4), np.float32),
        groups=np.array(["a", "b"]),
        views=np.arange(2),
        mu=np.zeros(4),
        sigma=np.eye(4),
    )
    path = cache.save_real("ab" * 20, **arrays)
    assert np.array_equal(cache.load_real("ab" * 20)["sigma"], np.eye(4))
    _truncate(path)
    assert cache.load_real("ab" * 20) is None  # a miss, not BadZipFile: the caller recomputes

    cams = [Camera(0.0, 0.0), Camera(90.0, 20.0)]
    first = sparse_gbuffer(shape.vertices, shape.faces, shape.uv, cams, 32, cache_dir=tmp_path)
    files = list((tmp_path / "gbuffer").rglob("*.npz"))
    assert len(files) == 1 and sum(len(v.pix) for v in first) > 0
    size = files[0].stat().st_size
    _truncate(files[0])
    again = sparse_gbuffer(shape.vertices, shape.faces, shape.uv, cams, 32, cache_dir=tmp_path)
    for a, b in zip(first, again):
        assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("pix", "face", "uv", "depth"))
    assert files[0].stat().st_size == size  # recomputed and rewritten whole


# --------------------------------------------------------------------------- bench --out (items 1, 5, 8)

HOLDER = textwrap.dedent("""
    import sys, time
    from pointuv.outdir import claim_output_dir, output_lock
    claim_output_dir(sys.argv[1], "bench")
    with output_lock(sys.argv[1], "pointuv bench --config seed1.yaml"):
        print("held", flush=True)
        time.sleep(120)
""")


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "harness.cli", *args],
        cwd=REPO,
        env=bench_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_bench_refuses_a_foreign_out_folder_untouched(tmp_path):
    victim = tmp_path / "victim"
    (victim / "chair" / "m").mkdir(parents=True)
    (victim / "chair" / "m" / "thesis.txt").write_text("years of work")
    (victim / "config.yaml").write_text("mine: 1\n")
    before = sorted(p.relative_to(victim) for p in victim.rglob("*"))
    proc = subprocess.run(bench_command(victim), cwd=REPO, env=bench_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert "victim: folder is not empty and was not written by pointuv" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert sorted(p.relative_to(victim) for p in victim.rglob("*")) == before
    assert (victim / "config.yaml").read_text() == "mine: 1\n"


def test_second_run_on_a_locked_out_is_refused_naming_the_holder(tmp_path):
    out = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(out)], cwd=REPO, env=bench_env(), stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        bench = subprocess.run(
            bench_command(out), cwd=REPO, env=bench_env(), capture_output=True, text=True, timeout=300
        )
        regress = _cli(
            "regress",
            "--baseline",
            str(tmp_path / "m.json"),
            "--method",
            "pointuv",
            "--checkpoint",
            "x",
            "--work",
            str(out),
        )
    finally:
        holder.kill()
        holder.wait()
    for proc in (bench, regress):
        assert proc.returncode == 2, proc.stderr
        assert f"in use by another pointuv run (pid {holder.pid}" in proc.stderr
        assert "`pointuv bench --config seed1.yaml`" in proc.stderr and "Traceback" not in proc.stderr
    assert sorted(p.name for p in out.iterdir()) == [LOCK_FILE, MARKER_FILE]  # nothing else was written


@pytest.fixture(scope="module")
def micro_run(tmp_path_factory) -> Path:
    return micro_run_dir(tmp_path_factory)


def _comparable(m) -> dict:
    from eval.schema import to_json

    d = to_json(m)
    for k in ("created", "timings", "code"):
        d.pop(k)
    d["dataset"].pop("root")  # the copy lives elsewhere
    for res in d["methods"].values():
        res.pop("sample_seconds_per_mesh")  # a redone set samples only what was missing
        for st in res["stages"].values():
            st.pop("sha1")  # checkpoints record their data folder
    return d


def test_damaged_outputs_behind_valid_markers_are_redone(micro_run, tmp_path):
    """A truncated checkpoint, sample PNG, feature set and metrics.json behind valid markers,
    in a run folder from before ownership markers with a stale lock of a dead run: the rerun
    adopts the folder, takes the lock over, redoes exactly the damaged stages, and its metrics
    equal the untouched run's."""
    from eval.schema import load_metrics

    run = tmp_path / "damaged"
    shutil.copytree(micro_run, run)
    original = load_metrics(micro_run)
    (run / MARKER_FILE).unlink()  # legacy: adopted through its .stages/
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (run / LOCK_FILE).write_text(json.dumps({"pid": int(dead.stdout), "command": "pointuv bench (killed)"}))
    png = sorted((run / "samples" / "uv-diffusion").rglob("*.png"))[0]
    _truncate(png)
    _truncate(run / "features" / "pointuv-no-fine.npz")
    _truncate(run / "metrics.json")

    proc = run_bench(run)
    log = (run / "bench.log").read_text()
    for stage in ("sample:uv-diffusion", "features:pointuv-no-fine"):
        assert f"{stage}: 1 file(s) it wrote changed or are missing" in log, stage
    assert "metrics: its output does not read back; redoing it" in log
    assert "took over the lock of pid" in proc.stderr and "pointuv bench (killed)" in proc.stderr
    assert png.read_bytes() == (micro_run / png.relative_to(run)).read_bytes()
    assert _comparable(load_metrics(run)) == _comparable(original)
    assert (run / MARKER_FILE).is_file()

    # a truncated checkpoint: retrained (the cheapest stage), and everything downstream follows
    key = original.methods["texture-fields"].stages["field"].key
    _truncate(run / "train" / key / "checkpoint.pt")
    run_bench(run)
    log = (run / "bench.log").read_text()
    assert f"train:{key}: 1 file(s) it wrote changed or are missing (train/{key}/checkpoint.pt); redoing it" in log
    assert log.count(f"train:{key}: start") == 1
    assert _comparable(load_metrics(run)) == _comparable(original)


# --------------------------------------------------------------------------- leftovers


def test_bench_and_eval_errors_are_project_errors():
    from eval.renders import EvalInputError

    assert issubclass(BenchError, PointUVError) and issubclass(BenchError, ValueError)
    assert issubclass(EvalInputError, PointUVError) and issubclass(EvalInputError, ValueError)


def test_regress_run_lets_a_stray_key_error_surface(tmp_path, monkeypatch, capsys):
    from harness.cli import regress
    from harness.cli.main import main

    def buggy(request):
        raise KeyError("a bug in our code")

    monkeypatch.setattr(regress, "gate", buggy)
    argv = ["regress", "--baseline", str(tmp_path / "base"), "--method", "pointuv", "--checkpoint", "x"]
    assert main([*argv, "--work", str(tmp_path / "work")]) == 2  # never "worse" (1), and never one tidy line:
    err = capsys.readouterr().err  # a bug shows its traceback
    assert "Traceback" in err and "KeyError: 'a bug in our code'" in err
    assert "pointuv regress: error: evaluation failed (traceback above)" in err
    assert "error: 'a bug in our code'" not in err


def test_resume_from_a_checkpoint_with_nan_weights_names_it(tmp_path_factory, tmp_path):
    import torch

    from pointuv.train.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from pointuv.train.loop import train_stage
    from tests.method_checks import tiny_method, write_synthetic_dataset

    synth = write_synthetic_dataset(tmp_path_factory.mktemp("synth_nan"), num_shapes=3, num_test=1)
    m = tiny_method()
    path = train_stage(m, "main", synth, tmp_path, steps=2, progress=False)
    state = load_checkpoint(path)
    name = next(k for k, v in state["ema"].items() if v.is_floating_point())
    state["ema"][name] = torch.full_like(state["ema"][name], float("nan"))
    save_checkpoint(path, state)
    with pytest.raises(CheckpointError, match=rf"checkpoint\.pt: 'ema' weights hold NaN or infinite values \({name}"):
        train_stage(m, "main", synth, tmp_path, steps=4, progress=False)


def test_report_thumbnails_scale_16_bit_images(tmp_path):
    from harness.report_figures import _load_thumb

    gray = np.full((8, 8), 32768, np.uint16)  # half intensity in 16 bits
    Image.fromarray(gray).save(tmp_path / "g16.png")
    thumb = _load_thumb(tmp_path, "g16.png", size=4)
    assert thumb.shape == (4, 4, 3) and thumb.dtype == np.uint8
    assert np.all(thumb == 128)  # PIL's convert("RGB") saturates it to 255
    (tmp_path / "text.png").write_text("not an image")
    with pytest.raises(PointUVError, match=r"text\.png: not an image file"):
        _load_thumb(tmp_path, "text.png")


def test_metrics_folder_names_an_unreadable_png(tmp_path):
    from eval.image_folders import load_image_folder

    for i in range(2):
        Image.fromarray(np.full((8, 8, 3), 40 * i, np.uint8)).save(tmp_path / f"{i:03d}.png")
    _truncate(tmp_path / "001.png", 0.6)
    with pytest.raises(PointUVError, match=r"001\.png: unreadable image \(OSError: image file is truncated\)"):
        load_image_folder(tmp_path)


def test_a_stage_worker_is_tied_to_its_run_before_it_imports_torch():
    """A spawned worker imports its initialiser's module before running it; until the initialiser
    ran, a `kill -9` of the run leaves the worker alive. So the initialiser's module must not pull
    torch in (seconds of import on a loaded machine)."""
    from harness.runner import WORKER_INIT
    from pointuv.watchdog import die_with_parent

    assert WORKER_INIT is die_with_parent
    code = f"import sys, {WORKER_INIT.__module__}; print('torch' in sys.modules, 'numpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]
