"""`pointuv prepare --source authors`: the authors' release layout read into our prepared shapes."""

import json

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from harness.cli.main import main
from pointuv.config import load_config
from pointuv.data.prepare import PrepareError, prepare
from pointuv.data.shape import DatasetError, PreparedDataset, load_clip, load_texture_hom
from tests.authors_fixtures import CHAIR, color_of, write_release, write_shape, write_splits

R = 32


def _cfg(*extra):
    return load_config(None, ["data.workers=1", *extra])


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    root = tmp_path_factory.mktemp("authors") / "release"
    return root, write_release(root, R)


@pytest.fixture(scope="module")
def prepared(release, tmp_path_factory):
    root, _ = release
    out = tmp_path_factory.mktemp("authors_out") / "prepared"
    summary = prepare(_cfg(), "authors", root, out, "chair", progress=False)
    assert summary.ok and sorted(summary.prepared) == ["1a2b", "3c4d", "5e6f"], summary.format()
    return out


def _surface_at(obj_path, uv):
    """Independent reference: the OBJ's surface point and unit face normal at each (u, v)."""
    v, vt, faces = [], [], []
    for line in obj_path.read_text().splitlines():
        p = line.split()
        if p and p[0] == "v":
            v.append([float(x) for x in p[1:4]])
        elif p and p[0] == "vt":
            vt.append([float(x) for x in p[1:3]])
        elif p and p[0] == "f":
            faces.append([[int(i) - 1 for i in c.split("/")] for c in p[1:]])
    v, vt, faces = np.array(v), np.array(vt), np.array(faces)  # faces (F, 3, [v, vt])
    tri_uv = np.concatenate([vt[faces[..., 1]], np.zeros(faces.shape[:2] + (1,))], -1)
    pts = np.concatenate([uv, np.zeros((len(uv), 1))], 1)
    best = np.full(len(uv), -np.inf)
    xyz, nrm = np.zeros((len(uv), 3)), np.zeros((len(uv), 3))
    for f in range(len(faces)):
        b = trimesh.triangles.points_to_barycentric(np.repeat(tri_uv[f : f + 1], len(uv), 0), pts)
        score = b.min(1)
        take = score > best
        p = v[faces[f, :, 0]]
        n = np.cross(p[1] - p[0], p[2] - p[0])
        xyz[take], nrm[take], best[take] = b[take] @ p, n / np.linalg.norm(n), score[take]
    return xyz, nrm, best


def test_every_texel_agrees_with_the_source_mesh(release, prepared):
    root, written = release
    ds = PreparedDataset(prepared)
    assert ds.ids("train") == ["1a2b", "3c4d"] and ds.ids("test") == ["5e6f"] and ds.ids("train_text") == ["1a2b"]
    for sid in ds.ids():
        sh = ds[sid]
        obj = root / "uv_model_512" / CHAIR / sid / "uv_texture_512.obj"
        assert sh.resolution == R and sh.category == "chair"
        # mask = their PNG thresholded at half (values 200..255 in, 0..59 out)
        np.testing.assert_array_equal(sh.mask, written[sid]["mask"])
        rows, cols = np.nonzero(sh.mask)
        uv = np.stack([(cols + 0.5) / R, 1.0 - (rows + 0.5) / R], 1)
        xyz, nrm, inside = _surface_at(obj, uv)
        assert (inside >= -1e-9).all()  # every masked texel lies on a chart
        np.testing.assert_allclose(sh.coord[sh.mask], xyz, atol=1e-6)
        np.testing.assert_allclose(sh.normal[sh.mask], nrm, atol=1e-6)
        np.testing.assert_allclose(sh.texture[sh.mask], color_of(xyz), atol=0.51 / 255)
        # outside the charts: coord and normal 0 (their junk positions and NaN normals dropped)
        assert not sh.coord[~sh.mask].any() and not sh.normal[~sh.mask].any() and np.isfinite(sh.normal).all()
        # coarse points: theirs verbatim, each finds the texel it was taken from
        np.testing.assert_array_equal(sh.point_texels, written[sid]["point_texels"])
        r, c = sh.point_texels.T
        np.testing.assert_array_equal(sh.points, sh.coord[r, c].astype(np.float32))
        assert sh.points.shape == (48, 3) and sh.meta["point_texel_distance_max"] < 1e-6
        # the dilated twin, pixel-identical
        hom = np.asarray(Image.open(root / "uv_model_512" / CHAIR / sid / "uv_texture_hom_512.png"))
        np.testing.assert_array_equal(np.rint(load_texture_hom(sh.root) * 255).astype(np.uint8), hom)


def test_meshes_keep_the_source_frame_and_the_manifest_records_it(release, prepared):
    root, written = release
    ds = PreparedDataset(prepared)
    assert ds.normalisation == "none"
    for sid in ds.ids():
        sh, v = ds[sid], written[sid]["vertices"]
        frame = ds.manifest[sid]["frame"]
        assert frame["normalisation"] == "none" and "source file's own frame" in frame["statement"]
        np.testing.assert_allclose(frame["bbox"], [v.min(0), v.max(0)], atol=1e-6)
        # their atlas is the atlas: vertices split at the seam (4 triangles, 12 corners, 8 distinct v/vt pairs)
        assert sh.faces.shape == (4, 3) and len(sh.vertices) == 8
        np.testing.assert_allclose(sh.vertices[sh.faces], v[[[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]]], atol=1e-6)
        obj = trimesh.load(sh.root / "model.obj", force="mesh", process=False)
        np.testing.assert_allclose(obj.bounds, [v.min(0), v.max(0)], atol=1e-6)
        assert obj.visual.material.image.size == (R, R)


def test_style_labels_splits_and_clip(release, prepared):
    _, written = release
    ds = PreparedDataset(prepared)
    assert ds.num_styles == 40
    assert [ds.style_label(i) for i in ds.ids()] == [3, 7, None]  # test shapes have no label
    np.testing.assert_array_equal(load_clip(prepared / "1a2b", "text"), written["clip"]["1a2b"]["text"])
    np.testing.assert_array_equal(load_clip(prepared / "5e6f", "image"), written["clip"]["5e6f"]["image"])
    assert (
        load_clip(prepared / "1a2b", "image").shape == (1, 768)
        and load_clip(prepared / "1a2b", "text").dtype == np.float32
    )
    with pytest.raises(DatasetError, match=r"3c4d/clip_text.npy: missing"):
        load_clip(prepared / "3c4d", "text")
    with pytest.raises(DatasetError, match="kind must be one of text, image"):
        load_clip(prepared / "1a2b", "audio")


def test_rerun_recomputes_nothing_and_a_changed_file_only_its_shape(release, tmp_path):
    root = tmp_path / "release"
    write_release(root, R)
    out = tmp_path / "out"
    assert prepare(_cfg(), "authors", root, out, "chair", progress=False).ok
    stamp = {
        f: f.stat().st_mtime_ns for f in out.rglob("*") if f.is_file() and f.name != "manifest.json" and f.parent != out
    }
    again = prepare(_cfg(), "authors", root, out, "chair", progress=False)
    assert again.prepared == [] and sorted(again.up_to_date) == ["1a2b", "3c4d", "5e6f"]
    assert {f: f.stat().st_mtime_ns for f in stamp} == stamp
    # settings the reader does not use (the xatlas path's) change nothing either
    assert (
        prepare(_cfg("data.gutter=5", "data.resolution=64"), "authors", root, out, "chair", progress=False).prepared
        == []
    )
    (root / "coarse_model" / CHAIR / "pca_json" / "3c4d.json").write_text(json.dumps({"label": 9, "weight": 0.1}))
    third = prepare(_cfg(), "authors", root, out, "chair", progress=False)
    assert third.prepared == ["3c4d"] and PreparedDataset(out).style_label("3c4d") == 9
    # a run killed before the manifest was written: complete folders are adopted, frame included
    man = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").unlink()
    fourth = prepare(_cfg(), "authors", root, out, "chair", progress=False)
    assert fourth.prepared == [] and sorted(fourth.up_to_date) == ["1a2b", "3c4d", "5e6f"]
    assert {k: v["frame"] for k, v in json.loads((out / "manifest.json").read_text()).items()} == {
        k: v["frame"] for k, v in man.items()
    }


def test_non_finite_masked_positions_leave_the_mask_with_a_warning(tmp_path):
    root = tmp_path / "release"
    w = write_release(root, R)
    p = root / "uv_model_512" / CHAIR / "5e6f" / "uv_position_512.npz"
    z = dict(np.load(p))
    row, col = np.argwhere(w["5e6f"]["mask"])[5]
    z["points"][(R - 1 - row) * R + col] = np.nan  # their rows are bottom-up
    np.savez(p, **z)
    s = prepare(_cfg(), "authors", root, tmp_path / "out", "chair", progress=False)
    sh = PreparedDataset(tmp_path / "out")["5e6f"]
    assert s.ok and not sh.mask[row, col] and sh.mask.sum() == w["5e6f"]["mask"].sum() - 1
    assert sh.meta["warnings"] == [f"{p}: 1 masked texels have non-finite positions; dropped from the mask"]


def test_shapes_from_meshes_record_the_unit_cube_frame(toy_prepared):
    ds, _ = toy_prepared
    assert ds.normalisation == "unit-cube" and all(
        ds.manifest[i]["frame"] == {"normalisation": "unit-cube"} for i in ds.ids()
    )


def test_bad_shapes_are_named_and_the_batch_goes_on(tmp_path):
    root = tmp_path / "release"
    write_release(root, R)
    for sid, off in (
        ("miss", 0.1),
        ("size", 0.3),
        ("junk", 0.4),
        ("clip", 0.5),
        ("nolab", 0.6),
        ("trunc", 0.7),
        ("lab99", 0.8),
    ):
        write_shape(root, sid, off, R, 48, 5, label=1)
    d = root / "uv_model_512" / CHAIR
    (d / "miss" / "uv_mask_512.png").unlink()
    z = np.load(d / "size" / "uv_position_512.npz")
    np.savez(d / "size" / "uv_position_512.npz", points=z["points"][:-R], normals=z["normals"][:-R])
    (d / "junk" / "uv_texture_hom_512.png").write_bytes(b"not a png")
    torch.save(torch.zeros(2, 512), root / "clip_text_data" / CHAIR / "clip.pt")
    (root / "coarse_model" / CHAIR / "pca_json" / "nolab.json").unlink()
    (root / "coarse_model" / CHAIR / "pca_json" / "lab99.json").write_text('{"label": 99, "weight": 1.0}')
    torch.save(torch.zeros(1, 768), root / "clip_image_data" / CHAIR / "trunc.pt")
    blob = (root / "clip_image_data" / CHAIR / "trunc.pt").read_bytes()
    (root / "clip_image_data" / CHAIR / "trunc.pt").write_bytes(blob[: len(blob) // 2])
    bad = ["miss", "size", "junk", "nolab", "gone", "lab99"]
    write_splits(root, {"train": ["1a2b", "3c4d", *bad, "clip", "trunc"], "test": ["5e6f"]})
    (d / "stray").mkdir()
    s = prepare(_cfg(), "authors", root, tmp_path / "out", "chair", progress=False)
    # an unreadable optional CLIP file is a warning: the shape prepares without it
    assert sorted(s.prepared) == ["1a2b", "3c4d", "5e6f", "clip", "trunc"]
    assert sorted(s.failed) == sorted(bad)
    assert s.failed["miss"] == f"{d / 'miss' / 'uv_mask_512.png'}: missing"
    assert (
        s.failed["size"]
        == f"{d / 'size' / 'uv_position_512.npz'}: points has shape ({R * R - R}, 3), expected ({R * R}, 3)"
    )
    assert s.failed["junk"].startswith(f"{d / 'junk' / 'uv_texture_hom_512.png'}: unreadable dilated GT texture")
    [w] = s.warnings["clip"]
    assert w.startswith(f"{root / 'clip_text_data' / CHAIR / 'clip.pt'}: CLIP embeddings have shape (2, 512)")
    assert w.endswith("the shape prepares without clip_text.npy (pointuv-text names it if it needs it)")
    assert not (tmp_path / "out" / "clip" / "clip_text.npy").exists()
    assert s.failed["nolab"] == f"{root / 'coarse_model' / CHAIR / 'pca_json' / 'nolab.json'}: missing"
    assert s.failed["gone"] == f"{d / 'gone' / 'uv_texture_512.png'}: missing"
    assert s.warnings["trunc"][0].startswith(
        f"{root / 'clip_image_data' / CHAIR / 'trunc.pt'}: unreadable CLIP embedding file"
    )
    assert s.failed["lab99"].startswith(
        f'{root / "coarse_model" / CHAIR / "pca_json" / "lab99.json"}: expected {{"label": int in [0, 40)}}'
    )
    assert "not listed in" in s.skipped[str(d / "stray")]
    man = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert man["size"]["status"] == "failed" and not (tmp_path / "out" / "size").exists()
    # a wrong-size PNG, and the resolution read from the texture: a 16 x 16 mask against a 32 x 32 texture
    Image.fromarray(np.zeros((16, 16), np.uint8)).save(d / "miss" / "uv_mask_512.png")
    s2 = prepare(_cfg(), "authors", root, tmp_path / "out", "chair", progress=False)
    assert s2.failed["miss"] == f"{d / 'miss' / 'uv_mask_512.png'}: mask is 16x16, expected 32x32"


@pytest.mark.parametrize(
    "lines, match",
    [
        (["1a2b 3c4d"], r"train.lst:1: expected one model id per line, got '1a2b 3c4d'"),
        (["1a2b", "5e6f"], r"test.lst: id '5e6f' is also in train.lst"),
        (None, r"test.lst: split file not found"),
    ],
)
def test_bad_split_files_stop_the_run_naming_the_file(release, tmp_path, lines, match):
    root = tmp_path / "release"
    write_release(root, R)
    lst = root / "final_split_files" / CHAIR
    if lines is None:
        (lst / "test.lst").unlink()
    else:
        (lst / "train.lst").write_text("\n".join(lines) + "\n")
    with pytest.raises(PrepareError, match=match):
        prepare(_cfg(), "authors", root, tmp_path / "out", "chair", progress=False)


def test_cli_and_argument_errors(release, tmp_path, capsys):
    root, _ = release
    out = tmp_path / "out"
    assert (
        main(
            [
                "prepare",
                "--source",
                "authors",
                "--root",
                str(root),
                "--out",
                str(out),
                "--category",
                "chair",
                "--workers",
                "1",
            ]
        )
        == 0
    )
    assert "prepared 3 (3 computed" in capsys.readouterr().out
    with pytest.raises(PrepareError, match="takes its splits from the release"):
        prepare(_cfg(), "authors", root, out, "chair", split_file=root / "x.lst", progress=False)
    with pytest.raises(PrepareError, match="--category 'lamp': the authors' release has chair, table, car, bench"):
        prepare(_cfg(), "authors", root, out, "lamp", progress=False)
    with pytest.raises(PrepareError, match=r"uv_model_512/04379243: no model folder for table"):
        prepare(_cfg(), "authors", root, out, "table", progress=False)


def test_worker_pool_gives_the_same_arrays(release, prepared, tmp_path):
    root, _ = release
    out = tmp_path / "pool"
    assert prepare(_cfg("data.workers=2"), "authors", root, out, "chair", progress=False).ok
    for sid in ("1a2b", "3c4d", "5e6f"):
        for name in ("maps.npz", "points.npz", "atlas.npz"):
            a, b = np.load(prepared / sid / name), np.load(out / sid / name)
            assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files)
