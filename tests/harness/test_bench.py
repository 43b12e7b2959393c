"""`pointuv bench`: stage markers and planning (unit), the micro benchmark end to end, and
resumption after a kill giving identical metrics."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch

from eval.calibration import REFERENCE_ROWS
from eval.protocol import INCEPTION_SHA1, protocol_from_config
from eval.schema import LPIPS_RANDOM_NOTE, load_metrics, to_json
from harness.bench import Bench, BenchOptions
from harness.plan import plan_sample_sets, round_robin
from harness.registry import get_method, load_run_config
from harness.runner import BenchError, StageRunner, fresh_folder
from pointuv.io import content_hash
from tests.micro_run import MICRO, POINTUV_ONLY, bench_command, bench_env, micro_run_dir, run_bench


@pytest.fixture(scope="session")
def micro_run(tmp_path_factory) -> Path:
    return micro_run_dir(tmp_path_factory)


# --------------------------------------------------------------------------- units


def test_stage_runner_skips_same_inputs_and_redoes_changed(tmp_path):
    calls = []
    r = StageRunner(tmp_path, quiet=True)
    assert r.run("a", "k", {"x": 1}, lambda: calls.append(1) or {"v": 1}) == {"v": 1}
    assert StageRunner(tmp_path, quiet=True).run("a", "k", {"x": 1}, lambda: calls.append(2)) == {"v": 1}
    stale = []
    r2 = StageRunner(tmp_path, quiet=True)
    assert r2.run("a", "k", {"x": 2}, lambda: calls.append(3) or {"v": 3}, on_stale=lambda: stale.append(1)) == {"v": 3}
    assert calls == [1, 3] and stale == [1]
    assert [t.status for t in r2.times] == ["ran"] and "a" in r2.summary()
    marker = json.loads(r2.marker("a").read_text())
    assert marker["input_hash"] == content_hash({"x": 2}) and marker["result"] == {"v": 3}
    assert "a: done" in (tmp_path / "bench.log").read_text()


def test_fresh_folder_keeps_same_fingerprint_and_clears_other(tmp_path):
    d = tmp_path / "set"
    fresh_folder(d, {"a": 1})
    (d / "item.png").write_text("x")
    fresh_folder(d, {"a": 1})
    assert (d / "item.png").is_file()
    fresh_folder(d, {"a": 2})
    assert not (d / "item.png").exists() and json.loads((d / ".fingerprint.json").read_text()) == {"a": 2}


def test_plan_sample_sets_sweep_and_lpips_counts():
    cfg = load_run_config(MICRO)
    sets, sweep = plan_sample_sets(cfg, lambda n: get_method(n, cfg))
    by = {s.name: s for s in sets}
    # every method once, plus one set per swept t_c other than the configured 0.4
    assert set(cfg.bench.methods) <= set(by) and set(by) - set(cfg.bench.methods) == {"pointuv@t_c=0", "pointuv@t_c=1"}
    assert sweep == [(0.0, "pointuv@t_c=0"), (0.4, "pointuv"), (1.0, "pointuv@t_c=1")]
    assert by["pointuv@t_c=1"].knob_dict == {"t_c": 1.0} and by["pointuv"].knob_dict == {}
    for s in sets:
        want = cfg.eval.lpips_samples if s.name in cfg.bench.lpips_methods else cfg.bench.samples_per_shape
        assert s.samples == want, s.name


def test_plan_rejects_bad_sweep_method():
    cfg = load_run_config(MICRO, ["bench.sweep_method=pointuv-phybrid1", "bench.methods=[pointuv]"])
    with pytest.raises(BenchError, match="bench.sweep_method 'pointuv-phybrid1' is not in bench.methods"):
        plan_sample_sets(cfg, lambda n: get_method(n, cfg))
    cfg = load_run_config(MICRO, ["bench.sweep_method=texture-fields"])
    with pytest.raises(BenchError, match="'texture-fields' has no t_c sampling knob"):
        plan_sample_sets(cfg, lambda n: get_method(n, cfg))


def test_bench_rejects_bad_config(tmp_path):
    cfg = load_run_config(MICRO, ["bench.methods=[pointuv,nope]"])
    with pytest.raises(BenchError, match=r"unknown method\(s\) nope"):
        Bench.prepare(cfg, BenchOptions(out=tmp_path / "r"))
    cfg = load_run_config(MICRO, ["eval.lpips_trunk=alexnet", "eval.lpips_weights=/nonexistent/alexnet.pth"])
    with pytest.raises(BenchError, match="eval.lpips_trunk=random"):
        Bench.prepare(cfg, BenchOptions(out=tmp_path / "r"))
    cfg = load_run_config(MICRO, ["eval.lpips_trunk=st-alex", "eval.lpips_weights=/nonexistent/st.pth"])
    with pytest.raises(BenchError, match=r"/nonexistent/st\.pth.*pip install stlpips-pytorch==0\.0\.2"):
        Bench.prepare(cfg, BenchOptions(out=tmp_path / "r"))
    cfg = load_run_config(MICRO, ["eval.paired_cameras=false", "bench.samples_per_shape=2"])
    with pytest.raises(BenchError, match="paired_cameras=false"):
        Bench.prepare(cfg, BenchOptions(out=tmp_path / "r"))
    assert not (tmp_path / "r" / "toyset").exists()  # refused before any data is made
    with pytest.raises(FileNotFoundError, match="--data folder not found"):
        Bench.prepare(load_run_config(MICRO), BenchOptions(out=tmp_path / "r", data=tmp_path / "missing"))


def test_round_robin_takes_every_category():
    ids = {"chair": ["c0", "c1", "c2"], "table": ["t0"]}
    assert round_robin(ids, 3) == ["c0", "t0", "c1"]
    assert round_robin(ids, 10) == ["c0", "t0", "c1", "c2"]


def _stage_keys(cfg) -> set[str]:
    """The distinct stages the bench methods train (variants with equal stage configs share one)."""
    return {m.stage_key(st) for m in (get_method(n, cfg) for n in cfg.bench.methods) for st in m.stages()}


def test_dry_run(capsys):
    from harness.cli.main import main

    assert main(["bench", "--config", str(MICRO), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert f"# {len(_stage_keys(load_run_config(MICRO)))} stages to train" in out
    assert "pointuv@t_c=1 x1" in out and "t_c sweep: [0.0, 0.4, 1.0]" in out


# --------------------------------------------------------------------------- end to end


def test_micro_end_to_end(micro_run):
    cfg = load_run_config(MICRO)
    m = load_metrics(micro_run)
    protocol = protocol_from_config(cfg.eval)
    assert (m.protocol.name, m.protocol.checksum) == (protocol.label, protocol.checksum)
    assert m.weights.inception_sha1 == INCEPTION_SHA1 and not m.weights.lpips_calibrated
    assert LPIPS_RANDOM_NOTE in m.notes and any("toy run" in n for n in m.notes)
    assert m.dataset.kind == "toy" and not m.dataset.paper_comparable and m.dataset.categories == ["chair", "table"]
    assert {c: len(v) for c, v in m.dataset.test_ids.items()} == {"chair": 1, "table": 1}
    # the bench's methods, then the reference rows (tests/harness/test_calibration_rows.py checks those)
    assert list(m.methods) == cfg.bench.methods + list(REFERENCE_ROWS)
    for name, res in ((k, m.methods[k]) for k in cfg.bench.methods):
        assert set(res.categories) == {"chair", "table", "all"}, name
        for cat, fk in res.categories.items():
            n = 2 if cat == "all" else 1
            assert (fk.n_meshes, fk.n_real, fk.n_fake) == (n, n * protocol.views, n * protocol.views), (name, cat)
            assert fk.fid.value >= 0
        assert (res.lpips is not None) == (name in cfg.bench.lpips_methods), name
        if res.lpips:
            assert res.lpips.samples == cfg.eval.lpips_samples and set(res.lpips.per_shape) == {
                i for v in m.dataset.test_ids.values() for i in v
            }
        for st in res.stages.values():
            assert (micro_run / st.checkpoint).is_file()
    # shared stages trained once: pointuv-no-fine has pointuv's coarse stage; one checkpoint per stage key
    assert m.methods["pointuv-no-fine"].stages["coarse"] == m.methods["pointuv"].stages["coarse"]
    assert m.methods["pointuv-no-style"].stages["fine"] == m.methods["pointuv"].stages["fine"]
    keys = _stage_keys(cfg)
    assert {p.parent.name for p in (micro_run / "train").glob("*/checkpoint.pt")} == keys
    assert len(keys) < sum(len(get_method(n, cfg).stages()) for n in cfg.bench.methods)
    # the sweep's configured point is the pointuv set itself
    sw = m.t_c_sweep
    assert [p.t_c for p in sw.points] == [0.0, 0.4, 1.0] and sw.category == "all"
    assert sw.points[1].fid == m.methods["pointuv"].categories["all"].fid
    assert m.methods["pointuv-coarse-cond"].knobs == {"t_c": 1.0} and m.methods["pointuv"].knobs == {"t_c": 0.4}
    # artifacts exist; timings cover every stage kind
    a = m.artifacts
    paths = [p for v in a.real.values() for p in v] + [p for d in a.gallery.values() for v in d.values() for p in v]
    paths += [v[k] for v in a.varieties for k in ("original", "coarse", "smooth")]
    paths += [p for v in a.style_clusters.values() for p in v]
    assert paths and all((micro_run / p).is_file() for p in paths)
    assert set(a.gallery) == set(cfg.bench.methods)
    assert {"toyset", "prepare", "train", "sample", "render", "features", "metrics"} <= set(m.timings)
    # reports
    rep = micro_run / "report"
    for f in (
        "index.html",
        "report.md",
        "table1.md",
        "table2.csv",
        "table3.tex",
        "tc_sweep.csv",
        "figures/tc_sweep.png",
        "figures/gallery.png",
        "figures/varieties.png",
        "figures/style_clusters.png",
        "metrics.json",
    ):
        assert (rep / f).is_file(), f
    text = (rep / "table1.md").read_text()
    assert protocol.checksum in text and LPIPS_RANDOM_NOTE in text and "not comparable" in text
    assert (micro_run / "config.yaml").is_file() and "metrics: done" in (micro_run / "bench.log").read_text()


def test_micro_swd_rows_are_those_of_the_render_files(micro_run):
    from harness.swd_sets import renders_digest, set_descriptors, swd_records

    cfg = load_run_config(MICRO)
    m = load_metrics(micro_run)
    ids = [i for v in m.dataset.test_ids.values() for i in v]
    views, n = cfg.eval.views, cfg.bench.samples_per_shape
    for name, res in m.methods.items():
        rec = res.set_metrics["swd"]
        assert rec.better == "lower" and rec.value > 0 and len(rec.per_level) == 4, name  # 128 px: 4 levels
        assert rec.renders_sha1 == renders_digest(micro_run, name, ids, views, n), name
        assert (rec.p_vs_pointuv is None) == (name == "pointuv"), name
        assert rec.p_vs_pointuv is None or 0 < rec.p_vs_pointuv <= 1
    # recomputed from the PNGs: the same bytes
    real = set_descriptors(micro_run, "real", ids, views, None)
    sets = {k: set_descriptors(micro_run, k, ids, views, n) for k in ("pointuv", "noise")}
    again = swd_records(real, sets, n_perm=max(cfg.eval.bootstrap, 1), seed=cfg.eval.bootstrap_seed)
    for k in sets:
        assert again[k].value == m.methods[k].set_metrics["swd"].value
        assert again[k].p_vs_pointuv == m.methods[k].set_metrics["swd"].p_vs_pointuv
    # Table 1b prints it with its paired p
    assert "SWD vs Point-UV" in (micro_run / "report" / "report.md").read_text()


def test_rerun_is_all_cached_and_identical(micro_run, tmp_path):
    run = tmp_path / "again"
    shutil.copytree(micro_run, run)
    before = to_json(load_metrics(run))
    proc = run_bench(run)
    lines = [ln for ln in proc.stdout.splitlines() if ln.rstrip().endswith(("ran", "cached"))]
    assert lines and all(ln.rstrip().endswith("cached") for ln in lines), proc.stdout
    assert to_json(load_metrics(run)) == before


def _comparable(m) -> dict:
    d = to_json(m)
    for k in ("created", "timings", "code"):  # code: the commit may move while the test runs
        d.pop(k)
    d["dataset"].pop("root")  # the copy lives elsewhere
    for res in d["methods"].values():
        res.pop("sample_seconds_per_mesh")  # a resumed set samples only what was missing
        for st in res["stages"].values():
            st.pop("sha1")  # checkpoints record their data folder; weights compared below
    return d


@pytest.mark.slow
def test_resume_after_kill_gives_identical_metrics(micro_run, tmp_path):
    """Undo part of a finished run (a training stage, half of a sample set, every feature set),
    kill the rerun (Point-UV and the reference rows, `POINTUV_ONLY`) in the middle of training,
    run again: the same rows, the same textures."""
    run = tmp_path / "resumed"
    shutil.copytree(micro_run, run)
    stages = run / ".stages"
    key = load_metrics(micro_run).methods["pointuv"].stages["coarse"].key  # a stage that takes seconds
    marker = stages / f"train:{key}.json"
    marker.unlink()
    shutil.rmtree(run / "train" / key)
    (stages / "sample:pointuv.json").unlink()
    pngs = sorted((run / "samples" / "pointuv").rglob("*.png"))
    for p in pngs[::2]:
        p.unlink()
    for p in list(stages.glob("features:*.json")) + list(stages.glob("render:*.json")) + [stages / "metrics.json"]:
        p.unlink()
    shutil.rmtree(run / "features")
    shutil.rmtree(run / "cache" / "features", ignore_errors=True)
    (run / "metrics.json").unlink()

    proc = subprocess.Popen(
        bench_command(run, *POINTUV_ONLY),
        cwd=micro_run.parent,
        env=bench_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    # kill the moment the stage writes its first intermediate checkpoint (train.checkpoint_every)
    ckpt = run / "train" / key / "checkpoint.pt"
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None and not ckpt.is_file():
        time.sleep(0.005)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not marker.exists(), "the training stage finished before it could be interrupted"
    total = load_run_config(MICRO).train.steps
    assert 0 < torch.load(ckpt, map_location="cpu", weights_only=True)["step"] < total  # killed mid-training
    log = run / "bench.log"
    assert log.read_text().count(f"train:{key}: start") == 1

    run_bench(run, *POINTUV_ONLY)
    original, resumed = (_comparable(load_metrics(r))["methods"] for r in (micro_run, run))
    assert list(resumed) == ["pointuv", *REFERENCE_ROWS]
    assert all(resumed[k] == original[k] for k in resumed)
    for p in pngs:
        assert p.read_bytes() == (micro_run / p.relative_to(run)).read_bytes()
    retrained = torch.load(run / "train" / key / "checkpoint.pt", map_location="cpu", weights_only=True)
    first = torch.load(micro_run / "train" / key / "checkpoint.pt", map_location="cpu", weights_only=True)
    assert retrained["step"] == first["step"]
    for part in ("model", "ema"):
        for name, w in first[part].items():
            assert torch.equal(retrained[part][name], w), (part, name)
    assert log.read_text().count(f"train:{key}: start") == 2  # killed once, then finished


def test_data_option_selects_the_config_category(micro_run, tmp_path):
    """--data with a prepared dataset: cfg.category picks the train and test shapes."""
    cfg = load_run_config(MICRO, ["category=chair"])
    bench = Bench.prepare(cfg, BenchOptions(out=tmp_path / "r", data=micro_run / "data"))
    ds = bench.dataset
    assert bench.data.kind == "meshes" and bench.data.skipped == []  # not ShapeNet: reports say "not comparable"
    assert ds.ids("train") and all(i.startswith("chair/") for i in ds.ids("train") + ds.ids("test"))
    assert bench.test_ids() == {"chair": ds.ids("test")}
    assert not (tmp_path / "r" / "data").exists()  # a prepared --data is used in place


def test_is_shapenet_reads_the_manifest_sources(tmp_path):
    from harness.dataset_view import is_shapenet
    from pointuv.data.shape import PreparedDataset

    def dataset(sources):
        d = tmp_path / str(len(list(tmp_path.iterdir())))
        d.mkdir()
        (d / "manifest.json").write_text(
            json.dumps({f"s{i}": {"source": s, "status": "prepared"} for i, s in enumerate(sources)})
        )
        return PreparedDataset(d)

    assert is_shapenet(dataset(["/sn/03001627/abc/models/model_normalized.obj"]))
    assert not is_shapenet(dataset(["/sn/03001627/abc/models/model_normalized.obj", "/meshes/chair/x.obj"]))


def test_sample_textures_read_on_access(micro_run, tmp_path):
    from pointuv.data.samples import SampleFolderError, SampleTextures
    from pointuv.io import load_rgb

    ids = [i for v in load_metrics(micro_run).dataset.test_ids.values() for i in v]
    tex = SampleTextures(micro_run / "samples" / "pointuv", ids, 2)
    assert len(tex) == 4 and (ids[0], 1) in tex and (ids[0], 2) not in tex
    t = tex[(ids[1], 1)]
    rgb, _ = load_rgb(micro_run / "samples" / "pointuv" / ids[1] / "1.png")
    assert t.dtype == torch.float32 and t.shape == (3, *rgb.shape[:2])
    assert torch.equal(t, torch.from_numpy(rgb).permute(2, 0, 1).float() / 255.0)
    assert tex.per_shape()[ids[0]].shape == (2, *t.shape)
    with pytest.raises(
        SampleFolderError, match=r"1.png: texture missing; rerun `pointuv bench` \(stage sample:empty\)"
    ):
        SampleTextures(tmp_path / "empty", ids, 2, "rerun `pointuv bench` (stage sample:empty)")[(ids[0], 1)]
