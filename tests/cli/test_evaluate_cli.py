"""`pointuv evaluate` as a CI step: its --json file is a metrics file `pointuv compare` and
`pointuv regress --candidate` read (paired), --strict, extra entries named, --json - on stdout,
weights checked before any work, the cache's size and `pointuv cache --clean`, and the
regression gate's JUnit report. Real Inception features on 3 tiny meshes (48 px, 2 views)."""

from __future__ import annotations

import json
import shutil
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from eval.cache import cache_entries, cache_size
from eval.schema import BETTER, KID_TABLE_SCALE, load_metrics, parse_metrics
from harness.cli.main import main
from pointuv.io import save_png
from tests.shape_fixtures import R, icosphere_shape, write_prepared

TINY = ["--set", "eval.resolution=48", "--set", "eval.views=2", "--bootstrap", "5", "--quiet"]


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    root = tmp_path_factory.mktemp("evalcli")
    shapes = [icosphere_shape(i) for i in range(3)]
    write_prepared(root / "data", shapes)
    for name, seed in (("a", 0), ("b", 0), ("c", 7)):
        for s in shapes:
            save_png(root / name / s.shape_id / "0.png", np.random.default_rng(seed).random((R, R, 3)))
    return root, shapes


def _evaluate(root, textures, out, *extra):
    return main(
        [
            "evaluate",
            "--data",
            str(root / "data"),
            "--textures",
            str(root / textures),
            "--json",
            str(out),
            "--cache",
            str(root / "cache"),
            *TINY,
            *extra,
        ]
    )


def test_evaluate_file_is_what_compare_and_regress_read(prepared, tmp_path, capsys):
    root, shapes = prepared
    a, b, c = (tmp_path / f"{n}.json" for n in "abc")
    for name, out in (("a", a), ("b", b), ("c", c)):
        assert _evaluate(root, name, out) == 0
    m = load_metrics(a)
    assert (
        m.methods["textures"].features.file == "a.features/textures.npz"
        and m.real_features.file == "a.features/real.npz"
    )
    assert m.evaluation["scored"] == m.evaluation["test_shapes"] == 3
    capsys.readouterr()
    # two scored folders compare paired: identical textures give a zero difference
    assert main(["compare", str(a), str(b)]) == 0
    out = capsys.readouterr().out
    assert "paired A - B" in out and "+0.000 [+0.000, +0.000]" in out
    # the gate on a measured candidate, with its JUnit report: identical passes with no failure
    junit = tmp_path / "junit.xml"
    rc = main(["regress", "--baseline", str(a), "--candidate", str(b), "--method", "textures", "--junit", str(junit)])
    assert rc == 0
    suite = ET.parse(junit).getroot().find("testsuite")
    cases = suite.findall("testcase")
    # FID / KID, and the diagnostics an evaluation file records like a bench run (docs/diagnostics.md)
    names = [x.get("name") for x in cases]
    assert names[:2] == ["all fid", "all kid"] and suite.get("failures") == "0"
    assert {"- seam_jump", "- gt_detail", "- gt_colour", "- swd"} <= set(names)
    assert all(x.find("failure") is None for x in cases)
    assert all("candidate - baseline +0.0000" in x.find("system-out").text for x in cases)
    assert all("family-wise 1.0000" in x.find("system-out").text for x in cases)  # every row tested, SWD too
    # another set of textures: the JUnit failures are exactly the rows the printed table calls WORSE
    capsys.readouterr()
    rc = main(
        [
            "regress",
            "--baseline",
            str(a),
            "--candidate",
            str(c),
            "--method",
            "textures",
            "--rule",
            "bootstrap",
            "--junit",
            str(junit),
        ]
    )
    table = capsys.readouterr().out
    suite = ET.parse(junit).getroot().find("testsuite")
    failed = [x.get("name") for x in suite.findall("testcase") if x.find("failure") is not None]
    assert rc == (1 if failed else 0) and int(suite.get("failures")) == len(failed) == table.count("WORSE") - bool(
        failed
    )
    # a gate that cannot compare is one erroring case, never a pass
    assert (
        main(["regress", "--baseline", str(a), "--candidate", str(c), "--method", "nope", "--junit", str(junit)]) == 2
    )
    suite = ET.parse(junit).getroot().find("testsuite")
    assert suite.get("errors") == "1" and "no entry for method 'nope'" in suite.find("testcase/error").text


def test_extra_entries_are_named_and_strict_fails(prepared, tmp_path, capsys):
    root, shapes = prepared
    tex = tmp_path / "tex"
    shutil.copytree(root / "a", tex)
    save_png(tex / "cat" / "train_shape.png", np.zeros((R, R, 3)))
    save_png(tex / "unknown" / "0.png", np.zeros((R, R, 3)))
    args = ["evaluate", "--data", str(root / "data"), "--textures", str(tex), "--cache", str(root / "cache"), *TINY]
    assert main([*args, "--json", str(tmp_path / "e.json")]) == 0
    assert load_metrics(tmp_path / "e.json").evaluation["extra_entries"] == ["cat/train_shape", "unknown"]
    assert "2 entries of" in capsys.readouterr().out
    assert main([*args, "--strict"]) == 1


def test_json_dash_is_stdout(prepared, tmp_path, capsys, monkeypatch):
    root, _ = prepared
    monkeypatch.chdir(tmp_path)
    assert _evaluate(root, "a", "-") == 0
    cap = capsys.readouterr()
    m = parse_metrics(json.loads(cap.out))  # stdout is the metrics file alone
    assert not (tmp_path / "-").exists() and "FID" in cap.err
    assert m.conventions.better == BETTER and m.conventions.kid_table_scale == KID_TABLE_SCALE


def test_missing_lpips_weights_fail_before_any_work(prepared, tmp_path, capsys):
    root, _ = prepared
    rc = _evaluate(root, "a", tmp_path / "e.json", "--lpips", "--set", f"eval.lpips_weights={tmp_path / 'none.pth'}")
    cap = capsys.readouterr()
    assert rc == 2 and "--set eval.lpips_trunk=random" in cap.err
    assert "FID" not in cap.out and not (tmp_path / "e.json").exists()


def test_cache_size_is_shown_and_clean_deletes_only_its_entries(prepared, tmp_path, capsys):
    root, _ = prepared
    cache = tmp_path / "cache"
    assert (
        main(["evaluate", "--data", str(root / "data"), "--textures", str(root / "a"), "--cache", str(cache), *TINY])
        == 0
    )
    size = cache_size(cache)
    assert size > 0 and f"cache {cache}: " in capsys.readouterr().out
    foreign = [cache / "features" / "notes.txt", cache / "README.md"]
    for f in foreign:
        f.write_text("mine")
    ours = cache_entries(cache)[0]
    assert ours and all(p.suffix == ".npz" for p in ours)
    assert main(["cache", str(cache)]) == 0
    assert f"{len(ours)} entries" in capsys.readouterr().out
    assert main(["cache", str(cache), "--clean"]) == 0
    assert f"deleted {len(ours)} entries" in capsys.readouterr().out
    assert cache_size(cache) == 0 and all(f.read_text() == "mine" for f in foreign)
    assert not (cache / "real").exists()  # emptied folders go, the one holding a foreign file stays
    assert main(["cache", str(tmp_path / "absent"), "--clean"]) == 2


def test_progress_bars_unless_quiet(prepared, capsys):
    root, _ = prepared
    args = [
        "evaluate",
        "--data",
        str(root / "data"),
        "--textures",
        str(root / "a"),
        "--cache",
        str(root / "cache"),
        "--set",
        "eval.resolution=48",
        "--set",
        "eval.views=2",
        "--bootstrap",
        "0",
    ]
    assert main(args) == 0
    assert "renders + features" in capsys.readouterr().err
    assert main([*args, "--quiet"]) == 0
    assert "renders + features" not in capsys.readouterr().err
