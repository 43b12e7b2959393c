"""Evaluation API and CLI: protocol renders, paired cameras, caching, order / batch independence,
results as JSON, LPIPS diversity, folder inputs, and every documented bad input.

Most tests replace the Inception network by a cheap deterministic projection of the resized
images (`StubFeatures`), so they check the plumbing in milliseconds; one test runs the real
network on 2 images and checks the pipeline end to end.
"""

import json

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

import eval.extraction as extraction
from eval.api import (
    EvalInputError,
    FeatureSet,
    SampleFolderError,
    compute_metrics,
    evaluate_textures,
    fake_features,
    folder_features,
    load_image_folder,
    load_texture_folder,
    lpips_diversity,
    real_features,
    render_views,
)
from eval.features import InceptionFeatures, WeightsError
from eval.protocol import get_protocol
from eval.resize import quantize, resize_for_features
from eval.schema import load_metrics
from harness.cli.main import main as cli_main
from pointuv.data.shape import load_shape
from pointuv.io import save_png
from tests.shape_fixtures import R, icosphere_shape, write_prepared
from tests.tolerances import assert_float_close, layer_stats

PROTO = get_protocol(resolution=48, views=2)


@pytest.fixture(scope="module")
def shapes():
    return [icosphere_shape(i) for i in range(3)]


class StubFeatures:
    """Stands in for `InceptionFeatures`: a fixed projection of the protocol-resized images."""

    calls = 0

    def __init__(self, protocol, weights_path=None, device="cpu", batch_size=16):
        self.protocol = protocol
        self.proj = torch.from_numpy(np.random.default_rng(0).normal(size=(3 * 8 * 8, 2048))).float()

    def __call__(self, images):
        StubFeatures.calls += len(images)
        x = resize_for_features(images, self.protocol.resize)
        x = torch.nn.functional.adaptive_avg_pool2d(x, 8).reshape(len(x), -1) / 255.0
        return x @ self.proj


@pytest.fixture
def stub(monkeypatch):
    monkeypatch.setattr(extraction, "InceptionFeatures", StubFeatures)
    StubFeatures.calls = 0
    return StubFeatures


def _fake(shapes, seed=0, samples=(0,)):
    g = torch.Generator().manual_seed(seed)
    return {(s.shape_id, k): torch.rand(3, R, R, generator=g) for s in shapes for k in samples}


def _gt(shapes):
    return {(s.shape_id, 0): s.texture_tensor() for s in shapes}


# --------------------------------------------------------------------------- rendering


def test_render_views_shapes_background_and_paired_views(shapes):
    s = shapes[0]
    tex = torch.stack([s.texture_tensor(), torch.zeros(3, R, R)])
    out = render_views(s, tex, PROTO)
    assert out.shape == (2, 2, 3, 48, 48) and out.dtype == torch.float32
    real = render_views(s, s.texture_tensor()[None], PROTO, role="real")
    assert torch.equal(real[0], out[0])  # paired: the real render is the same image
    bg = (out[1] == 1.0).all(dim=1)  # black texture: white pixels = background
    assert 0.2 < bg.float().mean() < 0.95
    assert torch.equal(quantize(out[0]), quantize(real[0]))
    unpaired = get_protocol(resolution=48, views=2, paired_cameras=False)
    assert not torch.equal(render_views(s, tex[:1], unpaired, role="real"), render_views(s, tex[:1], unpaired))


def test_sparse_uint8_lookup_equals_quantised_dense_render(shapes):
    from eval.api import ViewLookup
    from pointuv.render.deferred import render_texture
    from pointuv.render.gbuffer import compute_gbuffer, sparse_gbuffer

    s = shapes[2]
    cams = PROTO.cameras(s.shape_id)
    grid = ViewLookup(sparse_gbuffer(s.vertices, s.faces, s.uv, cams, 48), 48)
    dense = compute_gbuffer(s.vertices, s.faces, s.uv, cams, 48)
    for seed in range(3):
        tex = torch.rand(3, R, R, generator=torch.Generator().manual_seed(seed))
        assert torch.equal(grid.render_uint8(tex, 1.0), quantize(render_texture(tex[None], dense)[0]))


# --------------------------------------------------------------------------- metrics through the API


def test_gt_textures_as_generated_give_zero_fid_when_cameras_are_paired(shapes, stub):
    res = evaluate_textures(shapes, _gt(shapes), PROTO, bootstrap=0, progress=False)
    assert np.array_equal(res.real.features, res.fake.features)
    assert abs(res.fid) < 1e-6
    assert res.kid.mean < 0  # identical sets: raw, never clamped
    unpaired = get_protocol(resolution=48, views=2, paired_cameras=False)
    assert evaluate_textures(shapes, _gt(shapes), unpaired, bootstrap=0, progress=False).fid > 1e-3


def test_numbers_do_not_depend_on_order_batch_size_or_the_other_shapes(shapes, stub):
    tex = _fake(shapes)
    a = evaluate_textures(shapes, tex, PROTO, bootstrap=10, progress=False, batch_size=4)
    rev = dict(reversed(list(tex.items())))
    b = evaluate_textures(shapes[::-1], rev, PROTO, bootstrap=10, progress=False, batch_size=1)
    assert a.fid == pytest.approx(b.fid, rel=1e-12) and a.kid.mean == pytest.approx(b.kid.mean, rel=1e-9)
    assert a.fid_interval.low == pytest.approx(b.fid_interval.low, rel=1e-9)
    only = fake_features(
        shapes[:1], {k: v for k, v in tex.items() if k[0] == shapes[0].shape_id}, PROTO, progress=False
    )
    rows = a.fake.groups == shapes[0].shape_id
    assert np.array_equal(only.features, a.fake.features[rows])


def test_cache_reuses_renders_and_features(shapes, stub, tmp_path):
    tex = _fake(shapes)
    first = evaluate_textures(shapes, tex, PROTO, cache_dir=tmp_path, bootstrap=0, progress=False)
    n_images = 2 * len(shapes) * PROTO.views
    assert stub.calls == n_images
    assert len(list((tmp_path / "real").glob("*.npz"))) == 1
    assert len(list((tmp_path / "gbuffer").rglob("*.npz"))) == len(shapes)  # real and fake share views
    again = evaluate_textures(shapes, tex, PROTO, cache_dir=tmp_path, bootstrap=0, progress=False)
    assert stub.calls == n_images and again.fid == first.fid
    other_kid = get_protocol(resolution=48, views=2, kid_subsets=7)  # KID setting: features reused
    res = evaluate_textures(shapes, tex, other_kid, cache_dir=tmp_path, bootstrap=0, progress=False)
    assert stub.calls == n_images and res.kid.subsets == 7 and res.protocol.checksum != first.protocol.checksum
    real = real_features(shapes, PROTO, cache_dir=tmp_path, progress=False)
    assert stub.calls == n_images and np.array_equal(real.features, first.real.features)


def test_unpaired_samples_of_one_texture_see_their_own_views(shapes, stub, tmp_path):
    """Unpaired cameras, two samples of one texture: sample k's features are those of its own
    stream's views ("fake:k"), so the two rows differ although the textures are the same."""
    unpaired = get_protocol(resolution=48, views=2, paired_cameras=False)
    s = shapes[0]
    t = torch.rand(3, R, R, generator=torch.Generator().manual_seed(9))
    got = fake_features(
        [s], {(s.shape_id, 0): t, (s.shape_id, 1): t.clone()}, unpaired, cache_dir=tmp_path, progress=False
    )
    net = StubFeatures(unpaired)
    rows = []
    for k in (0, 1):
        direct = net(quantize(render_views(s, t[None], unpaired, role="fake", samples=[k])[0])).numpy()
        rows.append(got.features[got.samples == k])
        np.testing.assert_array_equal(rows[-1], direct)
    assert not np.allclose(rows[0], rows[1])


def test_several_samples_per_mesh_and_json(shapes, stub):
    tex = _fake(shapes, samples=(0, 1))
    res = evaluate_textures(shapes, tex, PROTO, bootstrap=20, bootstrap_seed=4, progress=False)
    assert res.real.n_images == 6 and res.fake.n_images == 12 and res.samples_per_mesh == 2
    assert sorted(set(res.fake.samples.tolist())) == [0, 1]
    j = json.loads(json.dumps(res.to_json()))
    assert j["protocol"]["name"] == PROTO.label and j["protocol"]["checksum"] == PROTO.checksum
    assert j["weights"]["inception_sha1"] == PROTO.weights_sha1
    assert (j["n_meshes"], j["n_real"], j["n_fake"]) == (3, 6, 12)
    assert j["fid"]["value"] == res.fid and j["fid"]["bootstrap"] == 20
    assert j["kid"]["value"] == res.kid.mean and j["kid_x100"]["value"] == pytest.approx(100 * res.kid.mean)
    assert j["seeds"]["bootstrap_seed"] == 4 and "sha256" in j["seeds"]["camera_rule"]
    assert j["bootstrap"]["fid"]["level"] == 0.95
    assert any("< 2048" in w for w in j["warnings"]) and any("KID subsets of 6" in w for w in j["warnings"])
    fid, kid = res.estimates()
    assert fid.value == res.fid and kid.ci_low == res.kid_interval.low
    text = res.summary()
    assert PROTO.checksum in text and "3 meshes, 6 real images, 12 generated images" in text


def test_feature_sets_round_trip(tmp_path):
    fs = FeatureSet(
        np.random.rand(4, 2048).astype(np.float32),
        np.array(["a", "a", "b", "b"]),
        np.array([0, 1, 0, 1]),
        np.zeros(4, np.int64),
    )
    back = FeatureSet.load(fs.save(tmp_path / "f.npz"))
    assert np.array_equal(back.features, fs.features) and list(back.groups) == ["a", "a", "b", "b"]
    assert FeatureSet.concat([fs, back]).n_images == 8 and fs.n_groups == 2


@pytest.mark.numeric
def test_real_inception_end_to_end_on_two_images(shapes):
    proto = get_protocol(resolution=32, views=1)
    tex = _fake(shapes[:2])
    res = evaluate_textures(shapes[:2], tex, proto, bootstrap=0, progress=False)
    net = InceptionFeatures(proto)
    s = shapes[1]
    direct = net(quantize(render_views(s, tex[(s.shape_id, 0)][None], proto)[0])).numpy()
    fan_in, layers = layer_stats(net.model)  # one mesh's views alone against the batch of both meshes'
    assert_float_close(
        res.fake.features[res.fake.groups == s.shape_id], direct, terms=fan_in, depth=layers, what="features"
    )
    assert np.isfinite(res.fid) and res.fid > 0 and res.real.features.shape == (2, 2048)


# --------------------------------------------------------------------------- LPIPS diversity


def test_lpips_diversity_api(shapes):
    proto = get_protocol(resolution=32, views=1, lpips_samples=3, lpips_trunk="random")
    g = torch.Generator().manual_seed(1)
    per = {s.shape_id: torch.rand(3, 3, R, R, generator=g) for s in shapes[:2]}
    per[shapes[1].shape_id] = shapes[1].texture_tensor().expand(3, -1, -1, -1)  # identical samples
    res = lpips_diversity(shapes[:2], per, proto, trunk="random", bootstrap=10, progress=False)
    assert res.per_mesh[shapes[1].shape_id] == 0.0 and res.per_mesh[shapes[0].shape_id] > 0
    assert res.mean == pytest.approx(np.mean(list(res.per_mesh.values())))
    assert (res.samples, res.views, res.n_meshes, res.calibrated) == (3, 1, 2, False)
    assert "LPIPS uncalibrated (random trunk)" in res.notes and "uncalibrated" in res.summary()
    j = res.to_json()
    assert j["protocol"]["checksum"] == proto.checksum and j["mean"]["bootstrap"] == 10
    assert j["protocol"]["name"] == "pointuv-v1+lpips_samples=3,lpips_trunk=random,resolution=32,views=1"
    # the network is the protocol's: another one asked for is refused, not recorded under it
    with pytest.raises(EvalInputError, match="LPIPS network 'alexnet' is not the protocol's"):
        lpips_diversity(shapes[:2], per, proto, trunk="alexnet", progress=False)
    with pytest.raises(EvalInputError, match="no textures for shape id"):
        lpips_diversity(shapes[:3], per, proto, trunk="random", progress=False)
    with pytest.raises(EvalInputError, match="at least 2 textures"):
        lpips_diversity(
            shapes[:1], {shapes[0].shape_id: per[shapes[0].shape_id][:1]}, proto, trunk="random", progress=False
        )


# --------------------------------------------------------------------------- bad input


def test_bad_textures_are_named(shapes, stub):
    tex = _fake(shapes)
    bad = dict(tex)
    bad[(shapes[1].shape_id, 0)] = torch.rand(3, 8, 8)
    with pytest.raises(EvalInputError, match=r"shape 'cat/s1' sample 0: texture must be \(3, 16, 16\)"):
        evaluate_textures(shapes, bad, PROTO, progress=False)
    bad[(shapes[1].shape_id, 0)] = torch.full((3, R, R), float("nan"))
    with pytest.raises(EvalInputError, match="NaN"):
        evaluate_textures(shapes, bad, PROTO, progress=False)
    with pytest.raises(EvalInputError, match="no generated texture for shape id.*cat/s2"):
        evaluate_textures(shapes, {k: v for k, v in tex.items() if k[0] != "cat/s2"}, PROTO, progress=False)
    with pytest.raises(EvalInputError, match="not being evaluated: cat/zzz"):
        evaluate_textures(shapes, {**tex, ("cat/zzz", 0): tex[(shapes[0].shape_id, 0)]}, PROTO, progress=False)
    with pytest.raises(EvalInputError, match="more than once"):
        evaluate_textures(shapes + shapes[:1], tex, PROTO, progress=False)
    with pytest.raises(EvalInputError, match="at least 2 meshes"):
        evaluate_textures(shapes[:1], tex, PROTO, progress=False)
    with pytest.raises(EvalInputError, match="float in"):
        render_views(shapes[0], torch.zeros(1, 3, R, R, dtype=torch.uint8), PROTO)


def test_wrong_weights_file_is_named(shapes, tmp_path):
    bogus = tmp_path / "default_1.pt"
    bogus.write_bytes(b"\0" * 64)
    with pytest.raises(WeightsError, match=r"default_1\.pt: sha1 .* does not match"):
        evaluate_textures(shapes, _fake(shapes), PROTO, weights_path=bogus, progress=False)


def test_texture_folder_layouts_and_errors(shapes, tmp_path):
    s0, s1 = shapes[:2]
    save_png(tmp_path / f"{s0.shape_id}.png", s0.texture)
    for k in (0, 1):
        save_png(tmp_path / s1.shape_id / f"{k}.png", np.full((R, R, 3), 0.5 * k))
    tex, notes = load_texture_folder(tmp_path, [s0, s1])
    assert sorted(tex) == [(s0.shape_id, 0), (s1.shape_id, 0), (s1.shape_id, 1)] and notes == []
    np.testing.assert_allclose(tex[(s0.shape_id, 0)].numpy(), s0.texture_tensor().numpy(), atol=0.5 / 255 + 1e-6)
    with pytest.raises(
        SampleFolderError, match=r"no texture for shape 'cat/s2': expected .*cat/s2\.png or .*cat/s2/<sample>\.png"
    ):
        load_texture_folder(tmp_path, shapes)
    save_png(tmp_path / f"{s1.shape_id}.png", s0.texture)
    with pytest.raises(SampleFolderError, match="both layouts for shape 'cat/s1'"):
        load_texture_folder(tmp_path, [s1])
    (tmp_path / f"{s1.shape_id}.png").unlink()
    save_png(tmp_path / s1.shape_id / "best.png", s0.texture)
    with pytest.raises(SampleFolderError, match=r"best\.png: sample textures must be named <sample index>\.png"):
        load_texture_folder(tmp_path, [s1])
    save_png(tmp_path / f"{s0.shape_id}.png", np.zeros((8, 8, 3)))
    with pytest.raises(SampleFolderError, match=r"s0\.png: texture is 8x8, the atlas of shape 'cat/s0' is 16x16"):
        load_texture_folder(tmp_path, [s0])
    with pytest.raises(SampleFolderError, match="textures folder not found"):
        load_texture_folder(tmp_path / "nope", [s0])


def _write_images(folder, n, size=40, seed=0, mode="RGB"):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        a = rng.integers(0, 256, (size, size, 4 if mode == "RGBA" else 3)).astype(np.uint8)
        Image.fromarray(a, mode).save(folder / f"{i:03d}.png")


def test_image_folder_checks(tmp_path):
    _write_images(tmp_path / "one", 1)
    with pytest.raises(EvalInputError, match="1 image.*at least 2 per side"):
        load_image_folder(tmp_path / "one")
    _write_images(tmp_path / "mixed", 2)
    Image.fromarray(np.zeros((30, 30, 3), np.uint8)).save(tmp_path / "mixed" / "002.png")
    with pytest.raises(EvalInputError, match=r"002\.png: size 30x30 differs from 000\.png \(40x40\)"):
        load_image_folder(tmp_path / "mixed")
    _write_images(tmp_path / "grey", 2)
    Image.fromarray(np.zeros((40, 40), np.uint8)).save(tmp_path / "grey" / "002.png")
    with pytest.raises(EvalInputError, match=r"002\.png: image mode L is not RGB"):
        load_image_folder(tmp_path / "grey")
    _write_images(tmp_path / "alpha", 3, mode="RGBA")
    names, imgs, notes = load_image_folder(tmp_path / "alpha")
    assert names == ["000.png", "001.png", "002.png"] and imgs.shape == (3, 40, 40, 3)
    assert any("3 image(s) with alpha composited onto white" in n for n in notes)
    (tmp_path / "broken").mkdir()
    _write_images(tmp_path / "broken", 2)
    (tmp_path / "broken" / "009.png").write_bytes(b"garbage")
    with pytest.raises(EvalInputError, match=r"009\.png: not an image file \(PIL cannot identify it\)"):
        load_image_folder(tmp_path / "broken")
    with pytest.raises(EvalInputError, match="not a folder"):
        load_image_folder(tmp_path / "absent")


def test_folder_mode_resamples_images_independently(tmp_path, stub):
    _write_images(tmp_path / "a", 4, seed=1)
    _write_images(tmp_path / "b", 4, seed=2)  # same file names, different folders
    fa, _ = folder_features(tmp_path / "a", PROTO, progress=False)
    fb, _ = folder_features(tmp_path / "b", PROTO, progress=False)
    assert not set(fa.groups) & set(fb.groups)
    res = compute_metrics(fa, fb, PROTO, weights_sha1=PROTO.weights_sha1, bootstrap=5, group_unit="images")
    assert res.to_json()["n_meshes"] is None and res.fid_interval.n_boot == 5


# --------------------------------------------------------------------------- command line


def test_cli_metrics_and_evaluate(shapes, stub, tmp_path, capsys):
    _write_images(tmp_path / "real", 3, seed=1)
    _write_images(tmp_path / "fake", 3, seed=2)
    out = tmp_path / "m.json"
    assert (
        cli_main(
            [
                "metrics",
                "--real",
                str(tmp_path / "real"),
                "--fake",
                str(tmp_path / "fake"),
                "--json",
                str(out),
                "--bootstrap",
                "5",
            ]
        )
        == 0
    )
    j = json.loads(out.read_text())
    assert j["protocol"]["name"] == "pointuv-v1" and j["n_real"] == 3 and j["mode"] == "folders"
    assert "pointuv-v1 (checksum" in capsys.readouterr().out
    _write_images(tmp_path / "single", 1)
    assert cli_main(["metrics", "--real", str(tmp_path / "single"), "--fake", str(tmp_path / "fake")]) == 2
    assert "at least 2 per side" in capsys.readouterr().err

    data = tmp_path / "data"
    write_prepared(data, shapes)
    texdir = tmp_path / "tex"
    for s in shapes:
        for k in (0, 1):
            save_png(texdir / s.shape_id / f"{k}.png", np.random.default_rng(k).random((R, R, 3)))
    out = tmp_path / "e.json"
    args = [
        "evaluate",
        "--data",
        str(data),
        "--textures",
        str(texdir),
        "--json",
        str(out),
        "--bootstrap",
        "5",
        "--set",
        "eval.resolution=48",
        "--set",
        "eval.views=2",
        "--set",
        "eval.lpips_trunk=random",
        "--lpips",
    ]
    assert cli_main(args) == 0
    j = load_metrics(out)
    fk = j.methods["textures"].categories
    top = fk["all"] if "all" in fk else next(iter(fk.values()))
    assert j.protocol.name == "pointuv-v1+lpips_trunk=random,resolution=48,views=2"
    assert (top.n_real, top.n_fake) == (6, 12) and j.config["eval"]["lpips_trunk"] == "random"
    assert {
        "LPIPS uncalibrated (random trunk)",
        "textures per mesh [2] differ from the protocol's lpips_samples=5",
    } <= set(j.notes)
    assert j.methods["textures"].lpips.samples == 2 and not j.weights.lpips_calibrated
    assert (data / ".cache" / "eval" / "real").is_dir()
    save_png(texdir / shapes[0].shape_id / "0.png", np.zeros((4, 4, 3)))
    assert cli_main(args) == 2
    assert "texture is 4x4" in capsys.readouterr().err


def test_cli_render_prepared_shape_and_mesh_file(shapes, tmp_path):
    data = tmp_path / "data"
    write_prepared(data, shapes[:1])
    out = tmp_path / "views"
    assert cli_main(["render", str(data / shapes[0].shape_id), "--out", str(out), "--set", "eval.resolution=64"]) == 0
    cams = json.loads((out / "cameras.json").read_text())
    assert cams["protocol"]["name"] == "pointuv-v1+resolution=64" and len(cams["views"]) == 4
    ref = get_protocol(resolution=64).cameras(shapes[0].shape_id, "real")
    for v, c in zip(cams["views"], ref):
        assert v["azimuth"] == c.azimuth and v["radius"] == 1.2
        np.testing.assert_allclose(v["cam_to_world"], c.cam_to_world())
    img = np.asarray(Image.open(out / "view_00.png"))
    shape = load_shape(data / shapes[0].shape_id, shapes[0].shape_id)
    expect = quantize(render_views(shape, shape.texture_tensor()[None], get_protocol(resolution=64), role="real")[0, 0])
    assert np.array_equal(img, expect.permute(1, 2, 0).numpy())

    # a raw textured OBJ: normalised like preparation, rendered with its own material
    m = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    m.visual = trimesh.visual.TextureVisuals(
        uv=np.random.default_rng(0).random((len(m.vertices), 2)),
        image=Image.fromarray(np.full((8, 8, 3), (200, 30, 30), np.uint8)),
    )
    obj = tmp_path / "raw" / "box.obj"
    obj.parent.mkdir()
    m.export(obj)
    out2 = tmp_path / "views2"
    assert cli_main(["render", str(obj), "--out", str(out2), "--set", "eval.resolution=48"]) == 0
    img = np.asarray(Image.open(out2 / "view_00.png")).reshape(-1, 3)
    covered = (img != 255).any(1)
    assert covered.mean() > 0.05 and np.abs(img[covered].astype(int) - [200, 30, 30]).max() <= 1
    assert json.loads((out2 / "cameras.json").read_text())["shape_id"] == "box"
    assert cli_main(["render", str(tmp_path / "nothing.txt"), "--out", str(out2)]) == 2


def test_one_call_api_matches_the_stages(shapes, tmp_path):
    """`compute_fid_kid(dir1, dir2)` is folder_features + compute_metrics; `evaluate_dataset`
    is load_texture_folder + evaluate_textures; neither needs a weights checksum."""
    from eval.api import compute_fid_kid, evaluate_dataset

    _write_images(tmp_path / "real", 3, seed=1)
    _write_images(tmp_path / "fake", 3, seed=2)
    res = compute_fid_kid(tmp_path / "real", tmp_path / "fake")
    real, _ = folder_features(tmp_path / "real", progress=False)
    fake, _ = folder_features(tmp_path / "fake", progress=False)
    ref = compute_metrics(real, fake, get_protocol(), bootstrap=0, group_unit="images")
    assert res.fid == ref.fid and res.kid.mean == ref.kid.mean and res.fid > 0
    assert res.weights_sha1 == get_protocol().weights_sha1 and res.protocol.label == "pointuv-v1"

    data = tmp_path / "data"
    write_prepared(data, shapes)
    for s in shapes:
        save_png(tmp_path / "tex" / f"{s.shape_id}.png", np.random.default_rng(3).random((R, R, 3)))
    got = evaluate_dataset(data, textures=tmp_path / "tex", protocol=PROTO)
    tex, _ = load_texture_folder(tmp_path / "tex", shapes)
    want = evaluate_textures(shapes, tex, PROTO, progress=False, bootstrap=0)
    assert got.fid == want.fid and got.kid.mean == want.kid.mean
    with pytest.raises(ValueError, match="exactly one of textures= or meshes="):
        evaluate_dataset(data)
