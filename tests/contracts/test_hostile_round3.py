"""Hostile inputs against the cache, the output files, the stage keys, JSON inputs and numbers on
the command line: each case one input a user could give, asserting the clean outcome (refused
with one line naming the file or option, nothing of the user's touched, nothing stale scored)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from harness.cli.main import main
from tests.locations import REPO

RUN = REPO / "reports" / "micro"  # a committed bench run: metrics.json and its feature rows


def _cli(argv: list[str], capsys) -> tuple[int, str]:
    """Exit code and stderr of `pointuv ARGV` (argparse's exit included); no traceback allowed."""
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return rc, err


def _one_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 or lines[0].startswith("usage:"), err
    return lines[-1]


def _run_copy(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    shutil.copytree(RUN, run)
    return run


def _dataset_copy(toy_prepared, tmp_path: Path) -> tuple[Path, Path]:
    """A copy of the session's prepared toy set and a texture folder of its GT for the test shapes."""
    from pointuv.io import save_png

    ds, _ = toy_prepared
    data = tmp_path / "data"
    shutil.copytree(ds.root, data)
    textures = tmp_path / "textures"
    for s in ds.shapes("test"):
        save_png(textures / s.shape_id / "0.png", s.texture)
    return data, textures


TINY = ["--set", "eval.resolution=48", "--set", "eval.views=2", "--quiet"]


# --------------------------------------------------------------------------- the cache


def _entries(root: Path) -> None:
    """Entries as the cache writes them (through the evaluation cache's own API)."""
    from eval.cache import EvalCache

    c = EvalCache(root)
    for i in range(2):
        c.save_features("%040x" % (0xAB << 152 | i), np.ones((2, 4), np.float32))
    c.save_real("%040x" % 7, np.ones((2, 4)), np.array(["a", "b"]), np.zeros(2), np.zeros(4), np.eye(4))


def cache_linked_features(tmp_path, capsys, **_):
    user, cache = tmp_path / "user", tmp_path / "cache"
    (user / "sub").mkdir(parents=True)
    (user / "empty").mkdir()
    (user / ("ab" * 10 + ".npy")).write_bytes(b"mine")
    np.save(user / "sub" / ("cd" * 10 + ".npy"), np.zeros(2))
    _entries(cache)
    shutil.rmtree(cache / "features")
    (cache / "features").symlink_to(user, target_is_directory=True)
    before = sorted(p.relative_to(user) for p in user.rglob("*"))
    rc, _ = _cli(["cache", str(cache), "--clean"], capsys)
    assert rc == 0 and sorted(p.relative_to(user) for p in user.rglob("*")) == before


def cache_prefix_pointuv_would_not_use(tmp_path, capsys, **_):
    key = "12" * 20
    mine = tmp_path / "cache" / "features" / "ab" / f"{key}.npy"
    mine.parent.mkdir(parents=True)
    np.save(mine, np.zeros(2))
    rc, _ = _cli(["cache", str(tmp_path / "cache"), "--clean"], capsys)
    assert rc == 0 and mine.is_file()


def cache_nested_where_flat(tmp_path, capsys, **_):
    key = "34" * 20
    mine = tmp_path / "cache" / "real" / "mine" / f"{key}.npz"
    mine.parent.mkdir(parents=True)
    np.savez(mine, x=np.zeros(2))
    rc, _ = _cli(["cache", str(tmp_path / "cache"), "--clean"], capsys)
    assert rc == 0 and mine.is_file()


def cache_users_empty_folders(tmp_path, capsys, **_):
    cache = tmp_path / "cache"
    _entries(cache)
    empty = [cache / "features" / "ef", cache / "gbuffer" / "00", cache / "real" / "keep"]
    for d in empty:
        d.mkdir(parents=True)
    rc, _ = _cli(["cache", str(cache), "--clean"], capsys)
    assert rc == 0 and all(d.is_dir() for d in empty)
    assert not list(cache.rglob("*.npy")) and not list(cache.rglob("*.npz"))


# --------------------------------------------------------------------------- output files


def evaluate_json_over_the_manifest(tmp_path, capsys, toy_prepared, **_):
    data, textures = _dataset_copy(toy_prepared, tmp_path)
    manifest = (data / "manifest.json").read_bytes()
    cache = tmp_path / "cache"
    rc, err = _cli(
        [
            "evaluate",
            "--data",
            str(data),
            "--textures",
            str(textures),
            "--json",
            str(data / "manifest.json"),
            "--cache",
            str(cache),
            *TINY,
        ],
        capsys,
    )
    assert rc == 2 and "manifest.json" in _one_line(err) and "--overwrite" in err
    assert (data / "manifest.json").read_bytes() == manifest and not cache.exists()  # refused before any work


def evaluate_json_is_a_folder(tmp_path, capsys, toy_prepared, **_):
    data, textures = _dataset_copy(toy_prepared, tmp_path)
    out, cache = tmp_path / "out", tmp_path / "cache"
    out.mkdir()
    rc, err = _cli(
        [
            "evaluate",
            "--data",
            str(data),
            "--textures",
            str(textures),
            "--json",
            str(out),
            "--cache",
            str(cache),
            *TINY,
        ],
        capsys,
    )
    assert rc == 2 and "--json" in _one_line(err) and not cache.exists()


def evaluate_name_of_the_floor_row(tmp_path, capsys, toy_prepared, **_):
    from eval.meshes import FLOOR_NAME

    data, _ = _dataset_copy(toy_prepared, tmp_path)
    meshes, cache, out = tmp_path / "meshes", tmp_path / "cache", tmp_path / "e.json"
    for sid in json.loads((data / "splits.json").read_text())["test"]:
        (meshes / sid).mkdir(parents=True)
        shutil.copy(data / sid / "model.obj", meshes / sid / "model.obj")
    rc, err = _cli(
        [
            "evaluate",
            "--data",
            str(data),
            "--meshes",
            str(meshes),
            "--name",
            FLOOR_NAME,
            "--json",
            str(out),
            "--cache",
            str(cache),
            *TINY,
        ],
        capsys,
    )
    assert rc == 2 and f"--name {FLOOR_NAME}" in _one_line(err) and not out.exists() and not cache.exists()


def junit_over_the_baseline(tmp_path, capsys, **_):
    run = _run_copy(tmp_path)
    baseline = (run / "metrics.json").read_bytes()
    rc, err = _cli(
        [
            "regress",
            "--baseline",
            str(run),
            "--candidate",
            str(run / "metrics.json"),
            "--method",
            "pointuv",
            "--junit",
            str(run / "metrics.json"),
        ],
        capsys,
    )
    assert rc == 2 and "--junit" in _one_line(err) and (run / "metrics.json").read_bytes() == baseline


# --------------------------------------------------------------------------- what a stage's key holds


def _edited_keys(toy_prepared, tmp_path, edit) -> tuple[str, str]:
    """The diagnostics stage's key on the test shapes of a copy of the toy set, before and after `edit`."""
    from harness.bench import DIAGNOSTICS_TRUTH
    from harness.dataset_view import CategoryDataset, content_key

    data = tmp_path / "data"
    shutil.copytree(toy_prepared[0].root, data)
    ids = CategoryDataset(data).ids("test")
    before = content_key(CategoryDataset(data), ids, DIAGNOSTICS_TRUTH)
    edit(data / ids[0])
    return before, content_key(CategoryDataset(data), ids, DIAGNOSTICS_TRUTH)


def diagnostics_key_holds_the_gt_texture(tmp_path, toy_prepared, **_):
    def blur(d: Path) -> None:
        from scipy.ndimage import gaussian_filter

        arrays = dict(np.load(d / "maps.npz"))
        arrays["texture"] = gaussian_filter(arrays["texture"], (2, 2, 0))
        np.savez_compressed(d / "maps.npz", **arrays)

    before, after = _edited_keys(toy_prepared, tmp_path, blur)
    assert before != after


def diagnostics_key_holds_toy_json(tmp_path, toy_prepared, **_):
    def recolour(d: Path) -> None:
        doc = json.loads((d / "toy.json").read_text())
        doc["parts"][0]["color"] = "red" if doc["parts"][0]["color"] != "red" else "blue"
        (d / "toy.json").write_text(json.dumps(doc))

    before, after = _edited_keys(toy_prepared, tmp_path, recolour)
    assert before != after


# --------------------------------------------------------------------------- JSON inputs


def deeply_nested_json(tmp_path, capsys, **_):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 200_000)
    rc, err = _cli(["compare", str(deep), str(RUN / "metrics.json")], capsys)
    assert rc == 2 and str(deep) in _one_line(err)


def non_utf8_metrics_file(tmp_path, capsys, **_):
    bad = tmp_path / "bad.json"
    bad.write_bytes(b'{"schema_version": "\xff\xfe"}')
    rc, err = _cli(["compare", str(bad), str(RUN / "metrics.json")], capsys)
    assert rc == 2 and str(bad) in _one_line(err) and "UTF-8" in err


# --------------------------------------------------------------------------- numbers


def sigma_nan(tmp_path, capsys, **_):
    run = _run_copy(tmp_path)
    junit = tmp_path / "gate.xml"
    rc, err = _cli(
        [
            "regress",
            "--baseline",
            str(run),
            "--candidate",
            str(run / "metrics.json"),
            "--method",
            "pointuv",
            "--sigma",
            "nan",
            "--junit",
            str(junit),
        ],
        capsys,
    )
    assert rc == 2 and "--sigma" in err and "finite" in err


def tolerance_nan_in_set(tmp_path, capsys, **_):
    run = _run_copy(tmp_path)
    rc, err = _cli(
        [
            "regress",
            "--baseline",
            str(run),
            "--candidate",
            str(run / "metrics.json"),
            "--method",
            "pointuv",
            "--set",
            "gate.margins.fid=.nan",
        ],
        capsys,
    )
    assert rc == 2 and "gate.margins.fid" in _one_line(err) and "finite" in err


def negative_bootstrap(tmp_path, capsys, **_):
    rc, err = _cli(["compare", str(RUN), str(RUN), "--bootstrap", "-5"], capsys)
    assert rc == 2 and "--bootstrap" in err and ">= 0" in err


# --------------------------------------------------------------------------- messages and warnings


def protocol_checksum_changed(**_):
    from eval.schema import load_metrics
    from harness.paired import CompareError
    from harness.side_by_side import compare_table1

    a, b = load_metrics(RUN), load_metrics(RUN)
    b.protocol.checksum = "0" * 12
    b.protocol.spec = {**b.protocol.spec, "views": 4}
    with pytest.raises(CompareError) as e:
        compare_table1([a, b], ["a", "b"])
    assert "differ" in str(e.value) and "views 2 vs 4" in str(e.value) and "share protocol" not in str(e.value)


def authors_release_all_nan_normals(tmp_path, **_):
    from pointuv.config import load_config
    from pointuv.data.prepare import prepare
    from tests.authors_fixtures import CHAIR, write_shape, write_splits

    root = tmp_path / "release"
    write_shape(root, "tr", 0.1, 16, 24, 3, label=1)
    write_shape(root, "te", -0.1, 16, 24, 4)
    pos = root / "uv_model_512" / CHAIR / "te" / "uv_position_512.npz"
    z = dict(np.load(pos))
    z["normals"][:] = np.nan
    np.savez(pos, **z)
    write_splits(root, {"train": ["tr"], "test": ["te"]})
    s = prepare(load_config(None, ["data.workers=1"]), "authors", root, tmp_path / "out", "chair", progress=False)
    assert s.ok and any("non-finite normal" in w and str(pos) in w for w in s.warnings.get("te", []))


CASES = {
    f.__name__: f
    for f in (
        cache_linked_features,
        cache_prefix_pointuv_would_not_use,
        cache_nested_where_flat,
        cache_users_empty_folders,
        evaluate_json_over_the_manifest,
        evaluate_json_is_a_folder,
        evaluate_name_of_the_floor_row,
        junit_over_the_baseline,
        diagnostics_key_holds_the_gt_texture,
        diagnostics_key_holds_toy_json,
        deeply_nested_json,
        non_utf8_metrics_file,
        sigma_nan,
        tolerance_nan_in_set,
        negative_bootstrap,
        protocol_checksum_changed,
        authors_release_all_nan_normals,
    )
}


@pytest.mark.parametrize("case", list(CASES))
def test_hostile_input_ends_cleanly(case, tmp_path, capsys, request):
    fixtures = (
        {"toy_prepared": request.getfixturevalue("toy_prepared")}
        if "toy_prepared" in CASES[case].__code__.co_varnames
        else {}
    )
    CASES[case](tmp_path=tmp_path, capsys=capsys, **fixtures)
