"""The sample folder (`pointuv.data.samples`), the textured-mesh export, the content hash and
the bench's worker jobs: round trips at the byte level, one manifest schema, clear errors."""

from __future__ import annotations

import hashlib
import json
import pickle

import numpy as np
import pytest
import torch
import trimesh

from eval.feature_sets import FeatureSet, estimate
from harness.runner import StageJob, StageRunner
from pointuv.data import samples as sf
from pointuv.data.textured_mesh import MTL_TEXT, obj_text, write_textured_mesh
from pointuv.io import content_hash, load_rgb


def test_content_hash_is_sha1_of_canonical_json():
    obj = {"b": 1, "a": [1, 2.5, None], "c": {"y": "x"}}
    blob = b'{"a":[1,2.5,null],"b":1,"c":{"y":"x"}}'
    assert content_hash(obj, None) == hashlib.sha1(blob).hexdigest()
    assert content_hash(obj) == hashlib.sha1(blob).hexdigest()[:16]
    assert content_hash({"c": {"y": "x"}, "a": [1, 2.5, None], "b": 1}) == content_hash(obj)  # key order free


def test_texture_round_trip_is_the_8_bit_levels(tmp_path):
    tex = torch.rand(3, 5, 5, generator=torch.Generator().manual_seed(0)) * 1.2 - 0.1  # some out of [0, 1]
    path = sf.write_texture(tmp_path, "chair/a", 3, tex)
    assert path == tmp_path / "chair" / "a" / "3.png"
    back, had_alpha = sf.read_texture(path)
    want = torch.from_numpy(np.rint(tex.clamp(0, 1).numpy() * 255.0)) / 255.0
    assert not had_alpha and back.dtype == torch.float32 and back.shape == (3, 5, 5)
    assert torch.equal(back, want.float())


def test_manifest_one_schema_sorted_and_checked(tmp_path):
    entries = [sf.manifest_entry("b", 1, 7, {"coarse": 0}), sf.manifest_entry("a", 0, 5)]
    sf.write_manifest(tmp_path, {"method": "m"}, entries, checkpoint=["run"], data=tmp_path / "data")
    m = sf.read_manifest(tmp_path)
    assert m["fingerprint"] == {"method": "m"} and m["checkpoint"] == ["run"] and m["data"] == str(tmp_path / "data")
    assert [(e["shape_id"], e["sample"], e["seed"], e["texture"], e["intermediates"]) for e in m["textures"]] == [
        ("a", 0, 5, "a/0.png", []),
        ("b", 1, 7, "b/1.png", ["coarse"]),
    ]
    assert sf.read_manifest(tmp_path / "none") is None
    (tmp_path / sf.SAMPLES_FILE).write_text("{broken")
    with pytest.raises(sf.SampleFolderError, match=r"samples\.json: not valid JSON"):
        sf.read_manifest(tmp_path)
    (tmp_path / sf.SAMPLES_FILE).write_text(json.dumps({"textures": []}))
    with pytest.raises(sf.SampleFolderError, match="not a samples manifest"):
        sf.read_manifest(tmp_path)


def test_textured_mesh_obj_golden_and_glb(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    uv = np.array([[0, 0], [1, 0], [0, 1]], np.float32)
    f = np.array([[0, 1, 2]], np.int64)
    assert obj_text(v, uv, f) == (
        "# pointuv prepared shape\nmtllib model.mtl\no shape\nusemtl material0\n"
        "v 0.0000000 0.0000000 0.0000000\nv 1.0000000 0.0000000 0.0000000\n"
        "v 0.0000000 1.0000000 0.0000000\nvt 0.0000000 0.0000000\nvt 1.0000000 0.0000000\n"
        "vt 0.0000000 1.0000000\ns off\nf 1/1 2/2 3/3\n"
    )
    tex = np.zeros((4, 4, 3))
    tex[0] = 1.0  # row 0 = top of the PNG
    written = write_textured_mesh(tmp_path / "m", v, f, uv, tex, glb=False)
    assert [p.name for p in written] == ["model.obj", "model.mtl", "texture.png"]
    assert (tmp_path / "m" / "model.mtl").read_text() == MTL_TEXT
    img, _ = load_rgb(tmp_path / "m" / "texture.png")
    assert img[0].min() == 255 and img[1:].max() == 0
    written = write_textured_mesh(tmp_path / "g", v, f, uv, torch.from_numpy(tex).permute(2, 0, 1).float())
    assert written[-1].name == "model.glb" and np.array_equal(load_rgb(written[2])[0], img)
    mesh = trimesh.load(written[-1], force="mesh")
    assert len(mesh.faces) == 1 and np.allclose(np.sort(mesh.vertices, axis=0), np.sort(v, axis=0))


def test_stage_runner_one_marker_for_in_process_and_batched_stages(tmp_path):
    a, b = StageRunner(tmp_path / "a", quiet=True), StageRunner(tmp_path / "b", quiet=True)
    a.run("s", "k", {"x": 1}, lambda: {"v": 1})
    b.run_all([StageJob("s", "k", {"x": 1}, lambda: {"v": 1})])
    ma, mb = (json.loads(r.marker("s").read_text()) for r in (a, b))
    assert set(ma) == set(mb) == {"stage", "kind", "input_hash", "seconds", "finished", "result"}
    assert {k: ma[k] for k in ("stage", "kind", "input_hash", "result")} == {
        k: mb[k] for k in ("stage", "kind", "input_hash", "result")
    }


def test_worker_jobs_are_frozen_and_picklable():
    import dataclasses
    from functools import partial

    from harness.tasks import SampleJob, sample_task
    from pointuv.config import Config

    job = SampleJob(
        Config(), "pointuv", (("t_c", 0.2),), ("a", "b"), 2, "/data", None, "/out", (("fine", "/c.pt"),), {"m": 1}
    )
    with pytest.raises(dataclasses.FrozenInstanceError):
        job.samples = 3
    fn = pickle.loads(pickle.dumps(partial(sample_task, job)))
    assert fn.args[0] == job


def test_feature_subset_and_estimate():
    fs = FeatureSet(
        np.arange(8, dtype=np.float32).reshape(4, 2),
        np.array(["a", "b", "a", "c"]),
        np.array([0, 0, 1, 0]),
        np.zeros(4, np.int64),
    )
    sub = fs.subset(["a", "c"])
    assert sub.groups.tolist() == ["a", "a", "c"] and sub.features[:, 0].tolist() == [0.0, 4.0, 6.0]
    from eval.bootstrap import Interval

    iv = Interval(low=0.01, high=0.03, mean=0.02, std=0.005, n_boot=200, level=0.95, seed=0)
    e = estimate(0.02, iv, 100.0)
    assert (e.value, e.ci_low, e.ci_high, e.bootstrap) == (0.02 * 100.0, 0.01 * 100.0, 0.03 * 100.0, 200)
    assert estimate(1.5, None) == type(e)(1.5, None, None, 0)
