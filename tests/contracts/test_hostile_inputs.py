"""Hostile inputs, each refused with one message naming the file or handled as a counted
warning: unusable UVs, foreign folders that look like ours, links out of a run folder, ids that
climb out of their root, 16-bit PNGs, undecodable file names, configs, and the threads of a
stage redone alone."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from pointuv.config import ConfigError, load_config
from pointuv.data.mesh import MeshError, load_mesh
from pointuv.data.shape import PreparedDataset
from pointuv.outdir import MARKER_FILE, OutputDirError, claim_output_dir
from tests.locations import REPO
from tests.mesh_fixtures import box_soup, planar_uv, uv_gradient_png, write_mtl, write_obj

KD = (0.2, 0.4, 0.6)


def _box(folder: Path, uv) -> Path:
    """The unit box with a texture in its MTL (map_Kd) and the given UVs (None: no vt lines)."""
    v, f = box_soup()
    folder.mkdir(parents=True, exist_ok=True)
    uv_gradient_png(folder / "box.png")
    write_mtl(folder / "box.mtl", {"m": {"Kd": KD, "map_Kd": "box.png"}})
    return write_obj(folder / "box.obj", v, f, uv=None if uv is None else uv(v), mtl="box.mtl", material="m")


UNUSABLE_UV = {
    "no vt": (None, "no texture coordinates"),
    "NaN vt": (lambda v: np.full((len(v), 2), np.nan), "NaN or infinite"),
    "huge vt": (lambda v: np.tile([1e30, -1e30], (len(v), 1)), "too large to address a texel"),
}


@pytest.mark.parametrize("case", list(UNUSABLE_UV))
def test_texture_that_the_uvs_cannot_apply_is_a_counted_warning_or_a_failure(case, tmp_path):
    uv, why = UNUSABLE_UV[case]
    obj = _box(tmp_path / "m", uv)
    mesh = load_mesh(obj)
    assert len(mesh.warnings) == 1 and why in mesh.warnings[0] and "'m'" in mesh.warnings[0], mesh.warnings
    assert f"{len(mesh.faces)} of its {len(mesh.faces)} faces" in mesh.warnings[0] or "any of its" in mesh.warnings[0]
    with pytest.raises(MeshError, match=rf"{obj}: the texture of material 'm' cannot be applied .*{why}"):
        load_mesh(obj, on_missing_texture="fail")
    # the GT then is the flat Kd, with no numpy warning about casting 1e30
    from pointuv.data.transfer import sample_source

    with np.errstate(all="raise"):
        col = sample_source(mesh, np.arange(len(mesh.faces)), np.full((len(mesh.faces), 3), 1 / 3))
    assert np.allclose(col, KD, atol=1e-6)


def test_usable_uvs_are_untouched_and_partly_bad_ones_counted(tmp_path):
    good = load_mesh(_box(tmp_path / "good", planar_uv))
    assert good.warnings == [] and np.isfinite(good.corner_uv).all()

    def some_nan(v):
        uv = planar_uv(v).astype(np.float64)
        uv[0] = np.nan  # vertex 0: the faces using it lose their texture
        return uv

    mesh = load_mesh(_box(tmp_path / "part", some_nan))
    bad = int((~np.isfinite(mesh.corner_uv).all(axis=(1, 2))).sum())
    assert 0 < bad < len(mesh.faces)
    assert f"{bad} of its {len(mesh.faces)} faces ({bad} with NaN" in mesh.warnings[0], mesh.warnings


# --------------------------------------------------------------------------- adopting folders


def _report_files(d: Path) -> None:
    d.mkdir(parents=True)
    (d / "index.html").write_text("<html><title>my site</title></html>")
    (d / "report.md").write_text("# my notes\n")


def test_report_out_with_a_users_index_html_is_refused_untouched(tmp_path):
    from harness.report import build_report

    out = tmp_path / "site"
    _report_files(out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(OutputDirError, match=rf"{out}: folder is not empty and was not written by pointuv"):
        build_report(REPO / "reports" / "micro" / "metrics.json", out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_a_report_of_an_earlier_version_is_recognised_by_its_title(tmp_path):
    from harness.report import _is_legacy_report

    ours = tmp_path / "ours"
    ours.mkdir()
    shutil.copy(REPO / "reports" / "micro" / "index.html", ours / "index.html")
    assert _is_legacy_report(ours)
    theirs = tmp_path / "theirs"
    _report_files(theirs)
    assert not _is_legacy_report(theirs)


def _legacy_cases(tmp_path: Path):
    """(kind, legacy test, a folder of ours from before the marker, a user's look-alike)."""
    from harness.runner import _is_legacy_run
    from pointuv.data.prepare import _is_prepared_dataset
    from pointuv.methods.runs import is_legacy_samples as _is_legacy_samples
    from pointuv.methods.runs import is_legacy_train as _is_legacy_train

    def folder(name: str, files: dict[str, str]) -> Path:
        d = tmp_path / name
        for rel, text in files.items():
            (d / rel).parent.mkdir(parents=True, exist_ok=True)
            (d / rel).write_text(text)
        return d

    marker = json.dumps({"stage": "train:x", "kind": "train", "input_hash": "0" * 16})
    return [
        (
            "samples",
            _is_legacy_samples,
            folder("s_ours", {"samples.json": json.dumps({"fingerprint": {}, "textures": []})}),
            folder("s_theirs", {"samples.json": json.dumps({"photos": ["a.jpg"]})}),
        ),
        (
            "train",
            _is_legacy_train,
            folder(
                "t_ours",
                {
                    "methods/pointuv.json": json.dumps({"method": "pointuv", "stages": {}, "data": "d"}),
                    "methods/pointuv.yaml": "name: x\n",
                },
            ),
            folder("t_theirs", {"methods/notes.txt": "mine"}),
        ),
        (
            "bench",
            _is_legacy_run,
            folder("b_ours", {".stages/train_x.json": marker}),
            folder("b_theirs", {".stages/todo.json": json.dumps({"stage": "draft"})}),
        ),
        (
            "dataset",
            _is_prepared_dataset,
            folder(
                "d_ours",
                {
                    "config.yaml": "name: x\n",
                    "manifest.json": json.dumps({"a": {"source_hash": "1", "config_hash": "2", "status": "prepared"}}),
                },
            ),
            folder("d_theirs", {"config.yaml": "name: x\n", "manifest.json": json.dumps({"files": ["a", "b"]})}),
        ),
    ]


def test_legacy_folders_are_adopted_by_their_contents_not_their_file_names(tmp_path):
    for kind, legacy, ours, theirs in _legacy_cases(tmp_path):
        assert legacy(ours), kind
        assert not legacy(theirs), kind
        before = sorted(p.relative_to(theirs) for p in theirs.rglob("*"))
        with pytest.raises(OutputDirError, match="was not written by pointuv"):
            claim_output_dir(theirs, kind, legacy=legacy)
        assert (
            sorted(p.relative_to(theirs) for p in theirs.rglob("*")) == before and not (theirs / MARKER_FILE).exists()
        )
        assert claim_output_dir(ours, kind, legacy=legacy) == ours and (ours / MARKER_FILE).is_file()


def test_render_folder_with_a_users_cameras_json_is_refused(tmp_path, toy_prepared, capsys):
    from harness.cli.main import main

    dataset, _ = toy_prepared
    out = tmp_path / "views"
    out.mkdir()
    (out / "cameras.json").write_text('{"my": "rig"}')
    rc = main(
        [
            "render",
            str(dataset.root / dataset.ids("test")[0]),
            "--out",
            str(out),
            "--set",
            "eval.resolution=16",
            "--set",
            "eval.views=1",
        ]
    )
    assert rc == 2 and "was not written by pointuv" in capsys.readouterr().err
    assert (out / "cameras.json").read_text() == '{"my": "rig"}' and sorted(os.listdir(out)) == ["cameras.json"]


# --------------------------------------------------------------------------- links out of a run


def test_no_deletion_through_a_link_in_the_run_folder(tmp_path):
    from harness.runner import BenchError, claim_run_folder, fresh_folder, remove_tree

    run, victim = tmp_path / "run", tmp_path / "victim"
    (victim / "key").mkdir(parents=True)
    (victim / "key" / "keep.txt").write_text("mine")
    (victim / "key" / ".fingerprint.json").write_text(json.dumps({"old": 1}))  # looks like ours
    claim_run_folder(run)
    (run / "samples").symlink_to(victim, target_is_directory=True)
    with pytest.raises(BenchError, match=rf"{run / 'samples'}: is a symbolic link"):
        fresh_folder(run / "samples" / "key", {"new": 2})
    with pytest.raises(BenchError, match="is a symbolic link"):
        remove_tree(run / "samples" / "key", run)
    with pytest.raises(BenchError, match="is a symbolic link"):
        claim_run_folder(run)  # refused before any stage runs
    (run / "samples").unlink()
    (run / "train").mkdir()
    (run / "train" / "key").symlink_to(victim / "key", target_is_directory=True)
    with pytest.raises(BenchError, match="is a symbolic link"):
        remove_tree(run / "train" / "key", run)
    with pytest.raises(BenchError, match="outside the run folder"):
        remove_tree(victim / "key", run)
    assert (victim / "key" / "keep.txt").read_text() == "mine"
    # inside the run and reached without a link: removed
    (run / "renders" / "real").mkdir(parents=True)
    (run / "renders" / "real" / "x.png").write_bytes(b"1")
    remove_tree(run / "renders" / "real", run)
    assert not (run / "renders" / "real").exists()


# --------------------------------------------------------------------------- ids out of their root


BAD_IDS = ["chair/../../elsewhere/x", "../x", "/etc/passwd", "a//b", "a/./b", ".", "", "a\\b", "x\x00y", "a/b/"]


def test_shape_ids_are_checked_against_one_pattern():
    from pointuv.data.shape import ShapeIdError, check_shape_id

    for sid in BAD_IDS + [None, 3]:
        with pytest.raises(ShapeIdError, match="manifest.json: invalid shape id"):
            check_shape_id(sid, "manifest.json")
    for sid in ["chair/chair_000", "03001627/1a2b3c", "my chair (1)", "a/..b", "é/x"]:
        assert check_shape_id(sid, "manifest.json") == sid


@pytest.mark.parametrize("where", ["manifest.json", "splits.json", "style.json"])
def test_a_dataset_naming_an_id_outside_its_root_is_refused(where, toy_prepared, tmp_path):
    dataset, _ = toy_prepared
    root = tmp_path / "data"
    shutil.copytree(dataset.root, root)
    bad = "chair/../../elsewhere/x"
    doc = json.loads((root / where).read_text())
    if where == "manifest.json":
        doc[bad] = doc[dataset.ids("test")[0]]
    elif where == "splits.json":
        doc["test"].append(bad)
    else:
        doc["labels"][bad] = 0
    (root / where).write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=rf"{root / where}: invalid shape id '{bad}'"):
        PreparedDataset(root)


def test_sample_folder_paths_stay_inside_their_folder(tmp_path):
    from pointuv.data import samples

    with pytest.raises(ValueError, match="invalid shape id"):
        samples.texture_path(tmp_path, "chair/../../x", 0)
    samples.write_manifest(tmp_path, {}, [samples.manifest_entry("../x", 0, 1)])
    with pytest.raises(ValueError, match=r"samples.json: invalid shape id '\.\./x'"):
        samples.read_manifest(tmp_path)


# --------------------------------------------------------------------------- smaller defects


def test_sample_out_without_a_marker_is_refused_not_a_name_error(tmp_path):
    from pointuv.methods.runs import is_legacy_samples as _is_legacy_samples

    out = tmp_path / "out"
    out.mkdir()
    (out / "holiday.jpg").write_bytes(b"x")
    with pytest.raises(OutputDirError, match="was not written by pointuv"):
        claim_output_dir(out, "samples", legacy=_is_legacy_samples)
    (out / "samples.json").write_text("not json")
    assert not _is_legacy_samples(out)


@pytest.mark.parametrize("alpha", [False, True])
def test_16_bit_png_is_read_at_16_bits(alpha, tmp_path):
    import cv2

    from pointuv.io import read_image

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 65536, (5, 7, 3), dtype=np.uint16)
    a = np.full((5, 7, 1), 65535, np.uint16) if not alpha else rng.integers(0, 65536, (5, 7, 1), dtype=np.uint16)
    img = np.concatenate([rgb, a], -1) if alpha else rgb
    path = tmp_path / "t.png"
    cv2.imwrite(str(path), img[..., [2, 1, 0, 3]] if alpha else img[..., ::-1])
    got, had_alpha = read_image(path, dtype=np.float64)
    want = rgb / 65535.0
    if alpha:
        want = want * (a / 65535.0) + (1.0 - a / 65535.0)
    assert had_alpha == alpha
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)  # float64 arithmetic on exact 16-bit levels


def test_undecodable_file_name_is_one_named_failed_item(tmp_path):
    from pointuv.data.sources import discover_meshes

    root = tmp_path / "src"
    good = _box(root / "chair", lambda v: planar_uv(v))
    bad = os.fsencode(root / "chair") + b"/b\xff.obj"
    shutil.copy(good, bad)
    items, skipped = discover_meshes(root, None)
    by_problem = {bool(it.problem): it for it in items}
    assert by_problem[False].shape_id == "chair/box"
    failed = by_problem[True]
    assert failed.shape_id == repr(bad) and "not valid UTF-8" in failed.problem
    json.dumps(skipped)  # every skipped name is printable


def test_undecodable_file_name_fails_alone_in_prepare(tmp_path):
    from pointuv.data.prepare import prepare

    root = tmp_path / "src"
    good = _box(root / "chair", lambda v: planar_uv(v))
    bad = os.fsencode(root / "chair") + b"/b\xff.obj"
    shutil.copy(good, bad)
    cfg = load_config(REPO / "configs" / "micro.yaml", ["data.test_fraction=0.0"])
    summary = prepare(cfg, "meshes", root, tmp_path / "out", category="all", progress=False)
    assert summary.failed == {repr(bad): "file name is not valid UTF-8; rename it (shape ids are UTF-8 text)"}
    assert summary.prepared == ["chair/box"]
    assert "chair/box" in json.loads((tmp_path / "out" / "manifest.json").read_text())


def test_config_base_outside_its_folder_and_non_finite_values_are_refused(tmp_path):
    cfg = tmp_path / "configs" / "run.yaml"
    cfg.parent.mkdir()
    (tmp_path / "outside.yaml").write_text("name: x\n")
    for base in ("../outside.yaml", "../../../../etc/passwd", "/etc/passwd", "run.txt"):
        cfg.write_text(f"base: {base}\n")
        with pytest.raises(ConfigError, match=rf"{cfg}: 'base: {base}' must name a YAML file .* refused, not opened"):
            load_config(cfg)
    (cfg.parent / "common.yaml").write_text("name: common\n")
    cfg.write_text("base: common.yaml\n")
    assert load_config(cfg).name == "common"
    for value, why in (
        (".nan", "must be a finite number"),
        (".inf", "must be a finite number"),
        ("1.0", r"must be in \[0, 1\)"),
        ("-0.1", r"must be in \[0, 1\)"),
    ):
        cfg.write_text(f"train:\n  ema_decay: {value}\n")
        with pytest.raises(ConfigError, match=rf"train.ema_decay: .*{why}"):
            load_config(cfg)


def test_compare_out_does_not_replace_a_users_file(tmp_path, capsys):
    from harness.cli.main import main

    mine = tmp_path / "notes.md"
    mine.write_text("my notes")
    run = REPO / "reports" / "micro" / "metrics.json"
    assert main(["compare", str(run), str(run), "--out", str(mine)]) == 2
    assert "file exists and is not one pointuv wrote" in capsys.readouterr().err and mine.read_text() == "my notes"
    assert main(["compare", str(tmp_path), str(tmp_path), "--out", str(tmp_path)]) == 2
    assert "not a regular file" in capsys.readouterr().err


def _threads() -> int:
    return torch.get_num_threads()


def test_a_stage_redone_alone_runs_with_a_workers_threads(tmp_path):
    from harness.runner import StageJob, StageRunner, worker_threads

    before = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        runner = StageRunner(tmp_path, quiet=True)
        got = runner.run_all([StageJob("train:a", "train", {"a": 1}, _threads)], workers=4)
        assert got["train:a"] == worker_threads(4) == max(1, (os.cpu_count() or 1) // 4)
        assert torch.get_num_threads() == 3  # restored after
        assert runner.run_all([StageJob("train:b", "train", {"b": 1}, _threads)], workers=1)["train:b"] == 3
    finally:
        torch.set_num_threads(before)
