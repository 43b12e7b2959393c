"""`pointuv bench --checkpoint`, the sample fingerprint, the protocol's texture rules in the
render paths, the dataset frame in the checksum and `pointuv compare`, on the session's micro run."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from eval.protocol import get_protocol, protocol_from_config
from eval.renders import real_texture
from eval.schema import load_metrics
from harness.bench import Bench, BenchOptions
from harness.dataset_view import BenchData, CategoryDataset, dataset_checksum
from harness.paired import CompareError
from harness.plan import SampleSet, check_config, given_checkpoints
from harness.registry import get_method, load_run_config
from harness.runner import BenchError
from harness.side_by_side import compare_table1
from pointuv.data.shape import TEXTURE_HOM_FILE, load_shape
from pointuv.io import content_hash, save_png
from pointuv.render.deferred import mask_and_dilate
from pointuv.train.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from tests.micro_run import MICRO, micro_run_dir, run_bench


@pytest.fixture(scope="module")
def micro(tmp_path_factory) -> Path:
    return micro_run_dir(tmp_path_factory)


def _stage_file(run: Path, method: str, stage: str) -> Path:
    cfg = load_run_config(MICRO)
    key = get_method(method, cfg).stage_key(stage)
    return run / "train" / key / "checkpoint.pt"


def _altered_copy(src: Path, dest: Path) -> Path:
    """The same stage (same key) with one EMA weight changed: another sha1."""
    state = load_checkpoint(src)
    name = next(iter(state["ema"]))
    state["ema"][name] = state["ema"][name] + 1.0
    return save_checkpoint(dest, state)


def test_given_checkpoint_rules(micro, tmp_path):
    cfg = load_run_config(MICRO)
    get = lambda n: get_method(n, cfg)  # noqa: E731
    coarse = _stage_file(micro, "pointuv", "coarse")
    g = given_checkpoints(cfg, get, [f"coarse={coarse}"])
    key = get("pointuv").stage_key("coarse")
    sharing = tuple(n for n in cfg.bench.methods if "coarse" in get(n).stages() and get(n).stage_key("coarse") == key)
    assert list(g) == [key] and g[key].methods == sharing and "pointuv-no-style" not in sharing
    assert g[key].path == coarse.resolve() and len(g[key].sha1) == 40
    # one method: checked against its own stage config (style guidance differs)
    with pytest.raises(CheckpointError, match=r"trained with another config.*style_guidance"):
        given_checkpoints(cfg, get, [f"pointuv-no-style:coarse={coarse}"])
    with pytest.raises(BenchError, match=r"fits the stage 'fine' of none of bench.methods.*holds stage 'coarse'"):
        given_checkpoints(cfg, get, [f"fine={coarse}"])
    with pytest.raises(BenchError, match=r"method 'pvd-tex' has no stage 'coarse'"):
        given_checkpoints(cfg, get, [f"pvd-tex:coarse={coarse}"])
    with pytest.raises(BenchError, match=r"expected \[METHOD:\]STAGE=PATH"):
        given_checkpoints(cfg, get, [str(coarse)])
    with pytest.raises(FileNotFoundError, match=r"checkpoint file not found"):
        given_checkpoints(cfg, get, [f"coarse={tmp_path / 'none.pt'}"])
    other = _altered_copy(coarse, tmp_path / "other.pt")
    with pytest.raises(BenchError, match=r"two different checkpoints for stage " + key):
        given_checkpoints(cfg, get, [f"coarse={coarse}", f"pointuv:coarse={other}"])


def _bench(micro: Path, out: Path, *overrides: str, checkpoints: tuple[str, ...] = ()) -> Bench:
    cfg = load_run_config(MICRO, list(overrides))
    opts = BenchOptions(out=out, progress=False, quiet=True, checkpoints=checkpoints)
    return Bench(cfg, opts, BenchData(CategoryDataset(micro / "data"), "toy"))


def _sample_inputs(bench: Bench, method: str = "pointuv") -> str:
    ids = [i for v in bench.test_ids().values() for i in v]
    return content_hash(bench.sample_job(SampleSet(method, method, (), 2), ids).inputs)


def test_sample_marker_follows_the_checkpoint_and_the_sampler(micro, tmp_path):
    fine = _stage_file(micro, "pointuv", "fine")
    other = _altered_copy(fine, tmp_path / "fine2.pt")
    coarse = f"coarse={_stage_file(micro, 'pointuv', 'coarse')}"
    a = _sample_inputs(_bench(micro, tmp_path / "a", checkpoints=(coarse, f"pointuv:fine={fine}")))
    assert a == _sample_inputs(_bench(micro, tmp_path / "b", checkpoints=(coarse, f"fine={fine}")))
    assert a != _sample_inputs(_bench(micro, tmp_path / "c", checkpoints=(coarse, f"pointuv:fine={other}")))
    # the sampler preset is sampling-only config: the stage keys stay, the samples do not
    plain = _bench(micro, tmp_path / "d", checkpoints=(coarse, f"fine={fine}"))
    preset = _bench(micro, tmp_path / "e", "fine.sampler.preset=authors", checkpoints=(coarse, f"pointuv:fine={fine}"))
    assert preset.method("pointuv").stage_key("fine") == plain.method("pointuv").stage_key("fine")
    assert _sample_inputs(preset) != _sample_inputs(plain)


def test_bench_with_given_checkpoints_trains_nothing_and_reproduces_the_run(micro, tmp_path):
    """The micro run's own pointuv checkpoints, given: no stage trains, the stage records name the
    files and their sha1, and FID / KID / LPIPS equal the micro run's bit for bit."""
    files = {st: _stage_file(micro, "pointuv", st) for st in ("coarse", "fine")}
    out = tmp_path / "given"
    run_bench(
        out,
        "--set",
        "bench.methods=[pointuv]",
        "--set",
        "bench.lpips_methods=[pointuv]",
        "--set",
        "eval.t_c_sweep=[]",
        "--checkpoint",
        f"coarse={files['coarse']}",
        "--checkpoint",
        f"pointuv:fine={files['fine']}",
    )
    assert not list((out / ".stages").glob("train:*")) and not (out / "train").exists()
    got, want = load_metrics(out).methods["pointuv"], load_metrics(micro).methods["pointuv"]
    for st, f in files.items():
        rec = got.stages[st]
        assert (rec.checkpoint, rec.key) == (str(f.resolve()), want.stages[st].key)
        assert rec.sha1 == want.stages[st].sha1
    assert got.categories == want.categories and got.lpips.mean == want.lpips.mean


def test_authors_protocol_texture_rules_reach_every_render(micro, tmp_path):
    sid = sorted(json.loads((micro / "data" / "splits.json").read_text())["test"])[0]
    shape_dir = tmp_path / "shape"
    shutil.copytree(micro / "data" / sid, shape_dir)
    authors, ours = get_protocol("authors-v1"), get_protocol()
    shape = load_shape(shape_dir, sid)
    assert torch.equal(real_texture(shape, authors), shape.texture_tensor())  # no twin: the GT itself
    hom = np.random.default_rng(0).random(shape.texture.shape)
    save_png(shape_dir / TEXTURE_HOM_FILE, hom)
    shape = load_shape(shape_dir, sid)
    got = real_texture(shape, authors)
    assert torch.allclose(got, torch.from_numpy(hom.transpose(2, 0, 1)).float(), atol=0.5 / 255 + 1e-6)
    assert torch.equal(real_texture(shape, ours), shape.texture_tensor())
    # the fake rule: features are of the masked + dilated texture (cached by its hash), so a
    # texture and its finished twin share one cache entry under authors-v1, and not under "raw"
    from eval.extraction import fake_features

    g = torch.Generator().manual_seed(0)
    t = torch.rand(3, shape.resolution, shape.resolution, generator=g)
    finished = mask_and_dilate(t[None], shape.mask_tensor()[None])[0]
    assert not torch.equal(t, finished)
    small = dict(views=1, resolution=64)
    for name, protocol, entries in (
        ("authors", get_protocol("authors-v1", **small), 1),
        ("raw", get_protocol("authors-v1", fake_texture="raw", **small), 2),
    ):
        cache = tmp_path / f"cache_{name}"
        f = [
            fake_features([shape], {(sid, 0): x}, protocol, cache_dir=cache, progress=False).features
            for x in (t, finished)
        ]
        assert len(list((cache / "features").rglob("*.npz"))) == entries, name
        if entries == 1:
            assert np.array_equal(f[0], f[1])


def test_unpaired_lpips_check_names_the_protocol():
    cfg = load_run_config(MICRO, ["eval.protocol=authors-v1", "bench.samples_per_shape=2"])
    with pytest.raises(BenchError, match=r"protocol authors-v1 draws real and generated cameras independently"):
        check_config(cfg, protocol_from_config(cfg.eval))
    cfg = load_run_config(MICRO, ["eval.paired_cameras=false", "bench.samples_per_shape=2"])
    with pytest.raises(BenchError, match=r"^eval.paired_cameras=false with bench.samples_per_shape > 1"):
        check_config(cfg, protocol_from_config(cfg.eval))


def test_dataset_frame_enters_the_checksum_only_when_not_the_unit_cube(micro):
    ds = CategoryDataset(micro / "data")
    ids = ds.ids("test")
    rows = [
        [
            i,
            ds.manifest[i].get("source_hash"),
            ds.manifest[i].get("config_hash"),
            ds.manifest[i].get("split"),
            ds.category_of(i),
        ]
        for i in sorted(ids)
    ]
    assert ds.normalisation == "unit-cube" and dataset_checksum(ds, ids) == content_hash(rows)
    for v in ds.manifest.values():
        v["frame"] = {"normalisation": "none"}
    assert ds.normalisation == "none" and dataset_checksum(ds, ids) != content_hash(rows)


def test_compare_puts_two_protocols_side_by_side(micro, tmp_path):
    ours = load_metrics(micro)
    theirs = load_metrics(micro)
    theirs.protocol.name = "authors-v1+views=2"
    theirs.methods["pointuv"].categories["all"].fid.value += 1.0
    table, notes = compare_table1([theirs, ours], ["theirs", "ours"])
    row = table[table.method == "Point-UV (ours)"].iloc[0]
    fid = ours.methods["pointuv"].categories["all"].fid
    assert row[f"FID {ours.protocol.name}"].startswith(f"{fid.value:.2f}")
    assert row["FID authors-v1+views=2"].startswith(f"{fid.value + 1.0:.2f}")
    assert "PVD-Tex" in set(table.method) and "w/o fine stage" not in set(table.method)  # Table 1 rows only
    with pytest.raises(CompareError, match=r"share protocol"):
        compare_table1([ours, load_metrics(micro)], ["a", "b"])
    theirs.dataset.checksum = "0" * 16
    with pytest.raises(CompareError, match=r"theirs: measured other test shapes"):
        compare_table1([ours, theirs], ["ours", "theirs"])
