"""`pointuv prepare`: the written contract, resumability, atomicity, splits, and bad inputs."""

import io
import json

import numpy as np
import pytest
import torch
import trimesh

from harness.cli.main import main
from pointuv.config import load_config
from pointuv.data.prepare import ProgressLines, data_config_hash, prepare
from pointuv.data.shape import PreparedDataset
from pointuv.data.sources import PrepareError, SourceItem, read_split_file, seeded_split
from pointuv.ops.sampling import farthest_point_sample
from tests.mesh_fixtures import box_soup, disjoint_triangles, textured_box, vertex_color_box, write_mtl, write_obj

SMALL = ["data.resolution=32", "data.num_points=64", "data.workers=1", "data.style_clusters=2", "data.dilate=2"]


def _cfg(*extra):
    return load_config(None, SMALL + list(extra))


@pytest.fixture()
def good(tmp_path):
    src = tmp_path / "src"
    textured_box(src / "chair", "a")
    vertex_color_box(src / "chair" / "b.ply")
    (src / "table").mkdir()
    trimesh.creation.cylinder(0.3, 0.8, sections=16).export(src / "table" / "c.ply")
    return src


def test_prepared_shapes_follow_the_contract(good, tmp_path):
    out = tmp_path / "out"
    s = prepare(_cfg(), "meshes", good, out, "all")
    assert s.ok and sorted(s.prepared) == ["chair/a", "chair/b", "table/c"]
    ds = PreparedDataset(out)
    assert ds.ids() == ["chair/a", "chair/b", "table/c"]
    assert sorted(ds.ids("train") + ds.ids("test")) == ds.ids()
    assert ds.num_styles == 2 and all(ds.style_label(i) in (0, 1) for i in ds.ids())
    for sid in ds.ids():
        sh = ds[sid]
        assert sh.category == sid.split("/")[0] and sh.resolution == 32 and sh.points.shape == (64, 3)
        m = sh.mask
        # points are FPS (reference op, start at the first valid texel) of the valid texels' surface points
        want = farthest_point_sample(torch.from_numpy(sh.coord[m]), 64).numpy()
        np.testing.assert_array_equal(sh.point_texels, np.argwhere(m)[want])
        r, c = sh.point_texels.T
        np.testing.assert_array_equal(sh.points, sh.coord[r, c])
        np.testing.assert_array_equal(sh.point_colors, sh.texture[r, c])
        np.testing.assert_array_equal(sh.point_normals, sh.normal[r, c])
        np.testing.assert_allclose(np.linalg.norm(sh.normal[m], axis=1), 1.0, atol=1e-5)
        assert np.abs(sh.coord).max() <= 0.5 + 1e-6 and sh.shape_map().shape == (7, 32, 32)
        assert 0.0 <= sh.texture.min() and sh.texture.max() <= 1.0
        # the viewer OBJ is the atlas mesh with its texture
        obj = trimesh.load(sh.root / "model.obj", force="mesh", process=False)
        assert len(obj.faces) == len(sh.faces) and obj.visual.material.image.size == (32, 32)
    # vertex colours xyz + 0.5 transfer exactly into the new atlas
    b = ds["chair/b"]
    np.testing.assert_allclose(b.texture[b.mask], b.coord[b.mask] + 0.5, atol=1e-5)
    man = json.loads((out / "manifest.json").read_text())
    assert {v["status"] for v in man.values()} == {"prepared"}
    assert all(v["config_hash"] == data_config_hash(_cfg().data) for v in man.values())
    assert (out / "config.yaml").is_file() and (out / "style_model.npz").is_file()
    assert not (out / ".staging").exists()


def test_second_run_recomputes_nothing_and_config_changes_recompute(good, tmp_path):
    out = tmp_path / "out"
    prepare(_cfg(), "meshes", good, out, "all")
    mtime = (out / "chair/a/maps.npz").stat().st_mtime_ns
    s = prepare(_cfg(), "meshes", good, out, "all")
    assert s.prepared == [] and sorted(s.up_to_date) == ["chair/a", "chair/b", "table/c"]
    assert (out / "chair/a/maps.npz").stat().st_mtime_ns == mtime
    # dataset-level settings (clusters, workers) change no shape
    s = prepare(_cfg("data.style_clusters=3"), "meshes", good, out, "all")
    assert s.prepared == []
    s = prepare(_cfg("data.dilate=3"), "meshes", good, out, "all")
    assert sorted(s.prepared) == ["chair/a", "chair/b", "table/c"]
    # touching one source (its texture) recomputes only that shape
    png = good / "chair" / "a.png"
    png.write_bytes(png.read_bytes() + b"\0")
    s = prepare(_cfg("data.dilate=3"), "meshes", good, out, "all")
    assert s.prepared == ["chair/a"] and len(s.up_to_date) == 2


def test_partial_shape_folders_are_never_counted(good, tmp_path):
    out = tmp_path / "out"
    prepare(_cfg(), "meshes", good, out, "all")
    # a kill mid-write: the folder lost its meta.json (written last) -> recomputed, never reused
    (out / "chair/a/meta.json").unlink()
    s = prepare(_cfg(), "meshes", good, out, "all")
    assert s.prepared == ["chair/a"]
    # a kill after the folder was swapped in but before the manifest was written -> adopted as is
    man = json.loads((out / "manifest.json").read_text())
    del man["chair/b"]
    (out / "manifest.json").write_text(json.dumps(man))
    s = prepare(_cfg(), "meshes", good, out, "all")
    assert s.prepared == [] and "chair/b" in s.up_to_date
    # a half-written folder that no manifest knows is not a prepared shape
    (out / "chair/a/points.npz").unlink()
    man = json.loads((out / "manifest.json").read_text())
    del man["chair/a"]
    (out / "manifest.json").write_text(json.dumps(man))
    assert "chair/a" not in PreparedDataset(out)
    assert prepare(_cfg(), "meshes", good, out, "all").prepared == ["chair/a"]


def _bad_sources(root):
    v, f = box_soup()
    write_obj(root / "ok.obj", v, f)
    (root / "empty.obj").write_bytes(b"")
    (root / "garbage.glb").write_bytes(b"\x13\x37 definitely not glTF" * 20)
    (root / "nan.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    (root / "nofaces.obj").write_text("v 0 0 0\nv 1 0 0\n")
    (root / "degenerate.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    write_obj(root / "huge.obj", *disjoint_triangles(40, seed=1))
    write_obj(root / "unwrap.obj", *disjoint_triangles(30, seed=2))
    write_mtl(root / "notex.mtl", {"m": {"Kd": (0.2, 0.3, 0.4), "map_Kd": "lost.png"}})
    write_obj(root / "notex.obj", v, f, uv=np.zeros((len(v), 2)), mtl="notex.mtl", material="m")
    (root / "model.stl").write_bytes(b"solid x\nendsolid x\n")
    (root / "readme.txt").write_text("not a mesh, not reported")


BAD_REASONS = {
    "empty": r"empty\.obj: empty file",
    "garbage": r"garbage\.glb: unreadable mesh file",
    "nan": r"nan\.obj: 1 of 3 vertices are NaN or infinite",
    "nofaces": r"nofaces\.obj: no faces",
    "degenerate": r"degenerate\.obj: all 1 faces are degenerate",
    "huge": r"huge\.obj: 40 faces exceeds data\.max_faces=35",
    "unwrap": r"unwrap\.obj: 30 charts do not fit one 16x16 atlas",
}


def test_bad_inputs_fail_one_by_one_and_the_batch_goes_on(tmp_path):
    src, out = tmp_path / "bad", tmp_path / "out"
    src.mkdir()
    _bad_sources(src)
    cfg = load_config(None, ["data.resolution=16", "data.num_points=8", "data.workers=1", "data.max_faces=35"])
    s = prepare(cfg, "meshes", src, out, "all")
    assert not s.ok
    assert sorted(s.prepared) == ["notex", "ok"]
    assert set(s.failed) == set(BAD_REASONS)
    man = json.loads((out / "manifest.json").read_text())
    import re

    for sid, pattern in BAD_REASONS.items():
        assert man[sid]["status"] == "failed" and re.search(pattern, man[sid]["reason"]), man[sid]["reason"]
        assert "traceback" not in man[sid]
        assert not (out / sid).exists()
    assert any("lost.png" in w and "missing" in w for w in man["notex"]["warnings"])
    ds = PreparedDataset(out)
    np.testing.assert_allclose(
        ds["notex"].texture[ds["notex"].mask], np.tile([0.2, 0.3, 0.4], (ds["notex"].mask.sum(), 1)), atol=1e-6
    )
    assert (
        list(s.skipped) == [str(src / "model.stl")]
        and "unsupported extension '.stl'" in s.skipped[str(src / "model.stl")]
    )
    # failures are remembered: a rerun does not retry them, and still reports them
    s2 = prepare(cfg, "meshes", src, out, "all")
    assert set(s2.failed) == set(BAD_REASONS) and s2.prepared == []
    assert "--retry-failed" in s2.failed["nan"]


def test_cli_exit_code_and_no_traceback(tmp_path, capsys):
    src = tmp_path / "bad"
    src.mkdir()
    v, f = box_soup()
    write_obj(src / "ok.obj", v, f)
    (src / "nan.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    code = main(
        [
            "prepare",
            "--root",
            str(src),
            "--out",
            str(tmp_path / "o"),
            "--category",
            "all",
            "--set",
            "data.resolution=16",
            "--set",
            "data.num_points=8",
            "--workers",
            "1",
        ]
    )
    cap = capsys.readouterr()
    assert code == 1
    assert "nan.obj: 1 of 3 vertices are NaN or infinite" in cap.err and "Traceback" not in cap.err + cap.out
    assert "prepared 1 (1 computed, 0 up to date), failed 1, skipped 0" in cap.out
    assert main(["prepare", "--root", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert "source root not found" in capsys.readouterr().err


def test_prepare_help_shows_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["prepare", "--help"])
    out = capsys.readouterr().out
    assert "--gt-method" in out and "(default: meshes)" in out


def test_worker_pool_gives_the_same_shapes(good, tmp_path):
    a = prepare(_cfg(), "meshes", good, tmp_path / "a", "all")
    b = prepare(_cfg("data.workers=2"), "meshes", good, tmp_path / "b", "all")
    assert a.ok and b.ok
    for sid in ["chair/a", "chair/b", "table/c"]:
        for f in ("maps.npz", "points.npz", "atlas.npz"):
            za, zb = np.load(tmp_path / "a" / sid / f), np.load(tmp_path / "b" / sid / f)
            for k in za.files:
                np.testing.assert_array_equal(za[k], zb[k])


def test_seeded_split_is_stratified_and_order_independent():
    items = [SourceItem(f"{c}/{i}", None, c) for c in ("chair", "table") for i in range(10)]
    a = seeded_split(items, 0.2, 0)
    b = seeded_split(list(reversed(items)), 0.2, 0)
    assert a == b
    assert sum(v == "test" for k, v in a.items() if k.startswith("chair")) == 2
    assert sum(v == "test" for k, v in a.items() if k.startswith("table")) == 2
    assert seeded_split(items, 0.2, 1) != a


def test_split_files(good, tmp_path):
    (tmp_path / "s.json").write_text(json.dumps({"train": ["chair/a", "table/c"], "test": ["chair/b"]}))
    (tmp_path / "s.txt").write_text("# id split\nchair/a train\nchair/b test\nghost/x test\n")
    (tmp_path / "bad.txt").write_text("chair/a train extra\n")
    (tmp_path / "both.json").write_text(json.dumps({"train": ["a"], "test": ["a"]}))
    assert read_split_file(tmp_path / "s.txt") == {"chair/a": "train", "chair/b": "test", "ghost/x": "test"}
    with pytest.raises(PrepareError, match=r"bad\.txt:1: expected '<id> <split>'"):
        read_split_file(tmp_path / "bad.txt")
    with pytest.raises(PrepareError, match=r"both\.json: id 'a' is in both 'train' and 'test'"):
        read_split_file(tmp_path / "both.json")
    s = prepare(_cfg(), "meshes", good, tmp_path / "o1", "all", split_file=tmp_path / "s.json")
    ds = PreparedDataset(tmp_path / "o1")
    assert ds.ids("train") == ["chair/a", "table/c"] and ds.ids("test") == ["chair/b"]
    s = prepare(_cfg(), "meshes", good, tmp_path / "o2", "all", split_file=tmp_path / "s.txt")
    assert sorted(s.prepared) == ["chair/a", "chair/b"] and str(good / "table" / "c.ply") in s.skipped
    assert any("1 ids listed" in n for n in s.notes)


def test_shapenet_layout(tmp_path):
    root = tmp_path / "ShapeNetCore.v2"
    for synset, mid in [("03001627", "abc123"), ("03001627", "def456"), ("04379243", "tab789")]:
        textured_box(root / synset / mid / "models", "model_normalized")
    (root / "03001627" / "empty_model").mkdir()
    s = prepare(_cfg(), "shapenet", root, tmp_path / "o", "chair")
    assert sorted(s.prepared) == ["abc123", "def456"] and "no models/model_normalized.obj" in " ".join(
        s.skipped.values()
    )
    assert PreparedDataset(tmp_path / "o")["abc123"].category == "chair"
    s = prepare(_cfg(), "shapenet", root, tmp_path / "o2", "all")
    assert sorted(s.prepared) == ["abc123", "def456", "tab789"]
    with pytest.raises(PrepareError, match="ShapeNet categories are chair, table, car, bench"):
        prepare(_cfg(), "shapenet", root, tmp_path / "o3", "sofa")


def test_plain_mesh_folder_takes_every_mesh_and_dry_run_says_so(tmp_path, capsys):
    """No --category on a folder of meshes: every mesh (ShapeNet's default category would find
    none); --dry-run prints the category it resolved, and a category that finds nothing says why."""
    src = tmp_path / "flat"
    textured_box(src, "duck")
    vertex_color_box(src / "ball.ply")
    out = tmp_path / "o"
    assert main(["prepare", "--root", str(src), "--out", str(out), "--dry-run"]) == 0
    cap = capsys.readouterr().out
    assert "category: all" in cap and "2 shapes found" in cap
    assert main(["prepare", "--root", str(src), "--out", str(out), "--dry-run", "--category", "chair"]) == 0
    assert "category: chair" in capsys.readouterr().out
    assert main(["prepare", "--root", str(src), "--out", str(out), "--category", "chair"]) == 2
    err = capsys.readouterr().err
    assert "no mesh files found for category 'chair'" in err and "--category all" in err
    assert main(["prepare", "--root", str(src), "--out", str(out), *sum((["--set", s] for s in SMALL), [])]) == 0
    assert sorted(PreparedDataset(out).ids()) == ["ball", "duck"]


def test_summary_counts_each_split_and_a_whole_folder_can_be_the_test_set(good, tmp_path):
    s = prepare(_cfg(), "meshes", good, tmp_path / "out", "all")
    ds = PreparedDataset(tmp_path / "out")
    assert s.splits == {"train": len(ds.ids("train")), "test": len(ds.ids("test"))}
    text = s.format()
    assert f"split: train {s.splits['train']}, test {s.splits['test']} (seeded: data.test_fraction 0.2" in text
    assert "--set data.test_fraction=1" in text  # not every mesh is in the test split
    whole = prepare(_cfg("data.test_fraction=1"), "meshes", good, tmp_path / "whole", "all")
    assert whole.ok and whole.splits == {"train": 0, "test": 3}
    assert PreparedDataset(tmp_path / "whole").ids("test") == ["chair/a", "chair/b", "table/c"]
    assert "data.test_fraction=1 (docs" not in whole.format()


def test_progress_lines_off_a_terminal(good, tmp_path, capsys):
    # under pytest stderr is not a terminal: progress=None gives plain lines, first and last shape
    s = prepare(_cfg(), "meshes", good, tmp_path / "out", "all")
    text = capsys.readouterr().err
    err = [ln for ln in text.splitlines() if ln.startswith("prepare: ")]
    assert s.ok and len(err) == 2 and "\r" not in text
    assert err[0].startswith("prepare: 1 / 3 shapes (1 prepared, 0 failed, 0 skipped)")
    assert err[1].startswith("prepare: 3 / 3 shapes (3 prepared, 0 failed, 0 skipped)")
    prepare(_cfg(), "meshes", good, tmp_path / "quiet", "all", progress=False)
    assert "prepare: " not in capsys.readouterr().err


def test_progress_lines_are_spaced_by_the_interval():
    now = [0.0]
    out = io.StringIO()
    lines = ProgressLines(5, out, interval_s=30.0, clock=lambda: now[0])
    for i, (t, status) in enumerate(
        [(1, "prepared"), (10, "failed"), (31, "prepared"), (40, "skipped"), (45, "prepared")]
    ):
        now[0] = t
        lines.update(f"s{i}", status)
    got = out.getvalue().splitlines()
    assert got == [
        "prepare: 1 / 5 shapes (1 prepared, 0 failed, 0 skipped), 1 s, last s0",
        "prepare: 3 / 5 shapes (2 prepared, 1 failed, 0 skipped), 31 s, last s2",
        "prepare: 5 / 5 shapes (3 prepared, 1 failed, 1 skipped), 45 s, last s4",
    ]
