"""Stage keys follow the content of what a stage reads, on copies of the session's micro run:
one input byte changed redoes exactly the stages that read it, and the numbers then equal a
fresh evaluation's (`harness.dataset_view.content_key`, `harness.bench.Bench.sample_upstream`)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from eval.calibration import CalibrationTextures, oracle_protocol
from eval.extraction import fake_features, real_features
from eval.feature_sets import FeatureSet, compute_metrics
from eval.features import file_sha1, resolve_inception_weights
from eval.protocol import protocol_from_config
from eval.schema import load_metrics, to_json
from harness.dataset_view import CategoryDataset
from pointuv.config import load_config
from pointuv.io import file_record
from tests.micro_run import MICRO, micro_run_dir, run_bench

# what reads a test shape's ground truth: the real renders and the oracle row (its textures, renders,
# features), every set's diagnostics (they score against the GT), and the figures
GT_READERS = {
    "sample:oracle",
    "render:real",
    "features:real",
    "render:oracle",
    "features:oracle",
    "artifacts",
    "metrics",
}


def _gt_readers(run: Path) -> set[str]:
    return GT_READERS | {p.stem for p in (run / ".stages").glob("diagnostics:*.json")}


@pytest.fixture(scope="module")
def micro(tmp_path_factory) -> Path:
    return micro_run_dir(tmp_path_factory)


def _ran(proc) -> set[str]:
    rows = [ln.split() for ln in proc.stdout.splitlines() if ln.rstrip().endswith(("ran", "cached"))]
    assert rows, proc.stdout
    return {r[0] for r in rows if r[-1] == "ran"}


def _comparable(m) -> dict:
    d = to_json(m)
    for k in ("created", "timings", "code"):
        d.pop(k)
    d["dataset"].pop("root")
    return d


def _fresh_oracle(data: Path, test_ids: list[str]) -> tuple[float, FeatureSet]:
    """The oracle row's FID over all test meshes, evaluated from scratch (no cache) on `data`,
    and the real set's features."""
    cfg = load_config(MICRO)
    protocol = protocol_from_config(cfg.eval)
    weights = resolve_inception_weights(cfg.eval.inception_weights or None, protocol.weights_sha1)
    ds = CategoryDataset(data)
    shapes = [ds[i] for i in test_ids]
    n = max(cfg.bench.samples_per_shape, cfg.eval.lpips_samples)
    calib = CalibrationTextures(ds.shapes("train"), cfg.seed, cfg.data.dilate)
    oracle = {(s.shape_id, k): _as_png(calib.texture("oracle", s, sample=k)) for s in shapes for k in range(n)}
    kw = dict(cache_dir=None, progress=False, weights_path=weights, batch_size=cfg.eval.batch_size)
    real = real_features(shapes, protocol=protocol, **kw)
    fake = fake_features(
        shapes,
        {key: t for key, t in oracle.items() if key[1] < cfg.bench.samples_per_shape},
        protocol=oracle_protocol(protocol),
        **kw,
    )
    res = compute_metrics(
        real,
        fake,
        protocol,
        weights_sha1=file_sha1(weights),
        bootstrap=cfg.eval.bootstrap,
        bootstrap_seed=cfg.eval.bootstrap_seed,
    )
    return res.estimates()[0].value, real


def _as_png(texture: torch.Tensor) -> torch.Tensor:
    """A (3, R, R) texture as the sample folder holds it: 8-bit levels (`pointuv.io.save_png`)."""
    levels = np.clip(np.rint(texture.permute(1, 2, 0).numpy().astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    return torch.from_numpy(levels.transpose(2, 0, 1).astype(np.float32) / 255.0)


def _all_fid(m, name: str) -> float:
    cats = m.methods[name].categories
    return (cats["all"] if "all" in cats else next(iter(cats.values()))).fid.value


def _test_ids(m) -> list[str]:
    return [i for ids in m.dataset.test_ids.values() for i in ids]


def test_content_parts_and_edits_after_preparation(tmp_path):
    """Geometry and ground truth hash apart; an edit after preparation is told from what meta.json
    recorded; the index reads a folder again once its files changed."""
    from pointuv.data.content import ContentIndex, recorded_content, shape_content
    from pointuv.data.shape_folder import write_shape_dir

    r, k = 4, 5
    rng = np.random.default_rng(0)
    arrays = dict(
        coord=rng.random((r, r, 3), np.float32),
        normal=rng.random((r, r, 3), np.float32),
        mask=np.ones((r, r), bool),
        texture=rng.random((r, r, 3), np.float32),
        xyz=rng.random((k, 3), np.float32),
        point_normal=rng.random((k, 3), np.float32),
        color=rng.random((k, 3), np.float32),
        texel=np.zeros((k, 2), np.int64),
        vertices=np.eye(3, dtype=np.float32),
        faces=np.array([[0, 1, 2]]),
        uv=np.eye(3, 2, dtype=np.float32),
    )
    d = tmp_path / "shape"
    write_shape_dir(d, arrays, {"shape_id": "chair/a", "category": "chair"})
    first = shape_content(d)
    assert recorded_content(d) == {p: first[p] for p in ("geometry", "texture")}  # parts: not recorded
    index = ContentIndex(tmp_path / "index.json")
    assert index.content(d) == first and not index.edited
    maps = dict(np.load(d / "maps.npz"))
    np.savez_compressed(d / "maps.npz", **{**maps, "texture": 1.0 - maps["texture"]})
    again = ContentIndex(tmp_path / "index.json")
    now = again.content(d)
    assert now["geometry"] == first["geometry"] and now["texture"] != first["texture"]
    assert again.edited == {str(d.resolve())}
    np.savez_compressed(d / "maps.npz", **{**maps, "normal": -maps["normal"]})
    assert ContentIndex(tmp_path / "index.json").content(d)["geometry"] != first["geometry"]


def test_changed_ground_truth_in_a_copied_dataset(micro, tmp_path):
    """Invert one test shape's GT (maps.npz only, manifest untouched) in a copy of the prepared
    data, rerun with --data on the copy: the GT readers rerun, nothing else; the numbers equal a
    fresh evaluation of the copy and metrics.json names the copy."""
    run, data = tmp_path / "run", tmp_path / "data2"
    shutil.copytree(micro, run)
    shutil.copytree(micro / "data", data)
    original = load_metrics(micro)
    sid = _test_ids(original)[0]
    maps = data / sid / "maps.npz"
    arrays = dict(np.load(maps))
    arrays["texture"] = 1.0 - arrays["texture"]
    np.savez_compressed(maps, **arrays)

    assert _ran(run_bench(run, "--data", str(data))) == _gt_readers(run)
    m = load_metrics(run)
    assert m.dataset.root == str(data.resolve())
    assert [n for n in m.notes if "changed after preparation" in n and sid in n], m.notes
    fid, real = _fresh_oracle(data, _test_ids(m))
    # the same computation; only the order of the float64 feature sums may differ (rel. 1e-13)
    assert _all_fid(m, "oracle") == pytest.approx(fid, rel=1e-9)
    assert np.array_equal(FeatureSet.load(run / "features" / "real.npz").features, real.features)
    assert _all_fid(m, "oracle") != _all_fid(original, "oracle")
    for name in ("pointuv", "retrieval"):  # not reading the GT: same features
        assert m.methods[name].features.sha1 == original.methods[name].features.sha1


def test_edited_source_texture_is_prepared_again_and_measured(micro, tmp_path):
    """Edit a test shape's source texture in the run's toy set: the bench prepares it again
    (1 shape), and exactly the stages reading its GT rerun, measured as a fresh evaluation."""
    run = tmp_path / "run"
    shutil.copytree(micro, run)
    original = load_metrics(micro)
    sid = _test_ids(original)[0]
    png = run / "toyset" / f"{sid}.png"
    img = np.asarray(Image.open(png).convert("RGB"))
    Image.fromarray(255 - img).save(png)

    ran = _ran(run_bench(run))
    assert ran == _gt_readers(run) | {"prepare"}
    meta = json.loads((run / "data" / "manifest.json").read_text())
    assert meta[sid]["source_hash"] != json.loads((micro / "data" / "manifest.json").read_text())[sid]["source_hash"]
    m = load_metrics(run)
    fid, _ = _fresh_oracle(run / "data", _test_ids(m))
    assert _all_fid(m, "oracle") == pytest.approx(fid, rel=1e-9)
    assert _all_fid(m, "oracle") != _all_fid(original, "oracle")


def test_render_and_metrics_follow_the_sample_files(micro, tmp_path):
    """A sample set whose files changed under a marker that still vouches for them (a set left
    stale by an earlier run) is rendered and measured anew; once the stale files are deleted, the
    set is remade and every number equals the original run's again."""
    run = tmp_path / "run"
    shutil.copytree(micro, run)
    original = load_metrics(micro)
    sid = _test_ids(original)[0]
    png = run / "samples" / "oracle" / sid / "0.png"
    Image.fromarray(255 - np.asarray(Image.open(png).convert("RGB"))).save(png)
    marker_path = run / ".stages" / "sample:oracle.json"
    marker = json.loads(marker_path.read_text())
    rel = str(png.relative_to(run))
    assert rel in marker["files"]
    marker["files"][rel] = file_record(png)  # the marker vouches for the stale file
    marker_path.write_text(json.dumps(marker))

    # the diagnostics read the sample files too
    assert _ran(run_bench(run)) == {"render:oracle", "features:oracle", "diagnostics:oracle", "metrics"}
    assert _all_fid(load_metrics(run), "oracle") != _all_fid(original, "oracle")

    png.unlink()  # the stale sample deleted
    assert _ran(run_bench(run)) == {
        "sample:oracle",
        "render:oracle",
        "features:oracle",
        "diagnostics:oracle",
        "metrics",
    }
    assert _comparable(load_metrics(run)) == _comparable(original)


# ------------------------------------------------------------------ every input of every stage, in turn

# a bench of one cheap method and the reference rows on 1 test + 4 training chairs: every stage kind runs
MINI = (
    "--set",
    "bench.methods=[texture-fields]",
    "--set",
    "bench.lpips_methods=[]",
    "--set",
    "eval.t_c_sweep=[]",
    "--set",
    "toyset.categories=[chair]",
)
ROWS = ("oracle", "retrieval", "mean-colour", "noise")
SETS = ("texture-fields", *ROWS)


def _per_set(*kinds: str, sets=SETS) -> set[str]:
    return {f"{k}:{s}" for k in kinds for s in sets}


@pytest.fixture(scope="module")
def mini(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("mini") / "run"
    run_bench(run, *MINI)
    return run


def _edit_npz(path: Path, key: str, change) -> None:
    arrays = dict(np.load(path))
    arrays[key] = change(arrays[key])
    np.savez_compressed(path, **arrays)


def _edit_toy(path: Path, change) -> None:
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


def test_each_input_of_each_stage_reruns_exactly_its_readers(mini):
    """The audit of docs/outputs.md ("What each stage reads"), edit by edit on one run: each edit of a
    prepared file reruns exactly the stages whose key holds it."""
    data = mini / "data"
    splits = json.loads((data / "splits.json").read_text())
    test, train = splits["test"][0], splits["train"][0]
    train_key = {p.stem for p in (mini / ".stages").glob("train:*.json")}
    every = {p.stem for p in (mini / ".stages").glob("*.json")}

    # a test shape's toy.json (a part's colour): what the diagnostics score against
    _edit_toy(
        data / test / "toy.json",
        lambda d: d["parts"][0].update(color="red" if d["parts"][0]["color"] != "red" else "blue"),
    )
    assert _ran(run_bench(mini, *MINI)) == _per_set("diagnostics") | {"metrics"}

    # a training shape's toy.json (its style family): the style-coverage record only
    _edit_toy(data / train / "toy.json", lambda d: d.update(style=d["style"] + "-edited"))
    assert _ran(run_bench(mini, *MINI)) == {"metrics"}

    # a test shape's GT texture: the real renders, the oracle row and every set's diagnostics
    _edit_npz(data / test / "maps.npz", "texture", lambda t: 1.0 - t)
    assert _ran(run_bench(mini, *MINI)) == {
        "render:real",
        "features:real",
        *_per_set("sample", "render", "features", sets=("oracle",)),
        *_per_set("diagnostics"),
        "artifacts",
        "metrics",
    }

    # a test shape's geometry (its atlas coordinates): everything measured on the test shapes
    _edit_npz(data / test / "maps.npz", "coord", lambda c: c * 0.5)
    assert _ran(run_bench(mini, *MINI)) == every - {"toyset", "prepare", *train_key}

    # a training shape's GT texture: training, every set (they read the training split or a
    # checkpoint trained on it) and what follows; not the real renders
    _edit_npz(data / train / "maps.npz", "texture", lambda t: 1.0 - t)
    assert _ran(run_bench(mini, *MINI)) == every - {"toyset", "prepare", "render:real", "features:real"}
