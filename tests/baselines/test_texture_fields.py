"""Texture Fields baseline: shapes of the networks, ELBO terms, overfitting, checkpoints, sampling."""

import numpy as np
import pytest
import torch

from baselines.texels import texels_to_atlas
from baselines.texture_fields import TextureFieldsConfig, TextureFieldsNet, kl_standard_normal
from harness.registry import UnknownMethodError, get_method
from pointuv.config import Config, ConfigError
from pointuv.data.shape import PreparedShape
from pointuv.methods.base import apply_overrides
from pointuv.train.checkpoint import CheckpointError, load_stage_model
from tests.method_checks import (
    check_checkpoint_roundtrip,
    check_overfits,
    check_resume_exact,
    check_sample_valid_and_deterministic,
    write_synthetic_dataset,
)

SMALL = {"c_dim": 32, "z_dim": 16, "hidden_size": 32, "encoder_hidden": 32, "query_points": 128}


def tiny_shape(shape_id="cube", r=24, k=64, seed=0):
    """A box in an xatlas atlas at R x R with a smooth solid texture (real mesh geometry)."""
    import trimesh
    import xatlas

    from pointuv.ops.sampling import farthest_point_sample

    mesh = trimesh.creation.box(extents=(0.8, 0.6, 0.9))
    vmap, faces, uv = xatlas.parametrize(mesh.vertices, mesh.faces)
    verts = mesh.vertices[vmap].astype(np.float32)
    rows, cols = np.meshgrid(np.arange(r), np.arange(r), indexing="ij")
    p = np.stack([(cols + 0.5) / r, 1 - (rows + 0.5) / r], -1).reshape(-1, 2)
    coord = np.zeros((r * r, 3), np.float32)
    normal = np.zeros((r * r, 3), np.float32)
    mask = np.zeros(r * r, bool)
    for f, tri in enumerate(faces):
        a, b, c = uv[tri]
        m = np.array([b - a, c - a]).T
        if abs(np.linalg.det(m)) < 1e-12:
            continue
        l12 = np.linalg.solve(m, (p - a).T).T
        bary = np.concatenate([1 - l12.sum(1, keepdims=True), l12], 1)
        inside = (bary >= -1e-9).all(1) & ~mask
        coord[inside] = bary[inside] @ verts[tri]
        normal[inside] = mesh.face_normals[f]
        mask |= inside
    phase = np.random.default_rng(seed).uniform(0, np.pi, 3)
    texture = np.where(mask[:, None], 0.5 + 0.4 * np.sin(6 * coord + phase), 0.0).astype(np.float32)
    valid = np.flatnonzero(mask)
    pick = valid[farthest_point_sample(torch.from_numpy(coord[valid]), k).numpy()]
    return PreparedShape(
        shape_id=shape_id,
        coord=coord.reshape(r, r, 3),
        normal=normal.reshape(r, r, 3),
        mask=mask.reshape(r, r),
        texture=texture.reshape(r, r, 3),
        points=coord[pick],
        point_normals=normal[pick],
        point_colors=texture[pick],
        point_texels=np.stack([pick // r, pick % r], 1).astype(np.int64),
        vertices=verts,
        faces=faces.astype(np.int64),
        uv=uv.astype(np.float32),
        category="toy",
    )


@pytest.fixture(scope="module")
def shapes():
    return [tiny_shape("a", seed=0), tiny_shape("b", seed=1), tiny_shape("c", r=20, seed=2)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("tf_data"), num_shapes=3, resolution=12, num_points=32)


def make_method(train=None, **options):
    overrides = {
        "train.batch_size": 2,
        "train.log_every": 1,
        "train.checkpoint_every": 5,
        "train.ema_decay": 0.9,
        "train.cosine_cycle_steps": 1000,
        **{f"train.{k}": v for k, v in (train or {}).items()},
    }
    cfg = apply_overrides(Config(methods={"texture-fields": {**SMALL, **options}}), overrides)
    return get_method("texture-fields", cfg)


def build(method, seed=0):
    torch.manual_seed(seed)
    return method.build_model("field")


def gens(n, base=0):
    return [torch.Generator().manual_seed(base + i) for i in range(n)]


def test_registry_lists_known_methods_on_typo():
    with pytest.raises(UnknownMethodError, match="known methods: .*texture-fields"):
        get_method("texture-feilds", Config())


def test_options_validated():
    with pytest.raises(ConfigError, match="unknown key.*'zdim'"):
        get_method("texture-fields", Config(methods={"texture-fields": {"zdim": 3}}))
    with pytest.raises(ConfigError, match="z_dim=0: must be >= 1"):
        TextureFieldsConfig(z_dim=0)


def test_paper_defaults_and_parameter_layout():
    opt = TextureFieldsConfig()
    assert (opt.c_dim, opt.z_dim, opt.num_blocks, opt.hidden_size, opt.loss_weight) == (512, 512, 5, 128, 10.0)
    assert opt.kl_weight == pytest.approx(1 / 49152)
    net = TextureFieldsNet(opt)
    assert len(net.field.blocks) == 5 and len(net.field.fc_cz) == 5
    assert net.field.fc_cz[0].in_features == 512 + 512
    # Zero-initialised output layer: a constant grey field before training (sigmoid(bias)).
    assert torch.count_nonzero(net.field.conv_out.weight) == 0


def test_kl_golden():
    mu = torch.tensor([[0.0, 1.0]])
    log_sigma = torch.tensor([[0.0, np.log(2.0)]])
    # 0.5 * (mu^2 + s^2 - 1 - log s^2) per dim: 0 and 0.5 * (1 + 4 - 1 - log 4).
    assert kl_standard_normal(mu, log_sigma).item() == pytest.approx(0.5 * (4 - np.log(4.0)), rel=1e-6)


def test_loss_terms_per_sample_and_reproducible(shapes):
    m = make_method()
    net = build(m)
    a = m.training_loss("field", net, shapes[:2], gens(2))
    b = m.training_loss("field", net, shapes[:2], gens(2))
    assert set(a) == {"loss", "recon", "kl"} and all(v.shape == (2,) for v in a.values())
    assert torch.equal(a["loss"], b["loss"])
    assert torch.allclose(a["loss"], m.options.loss_weight * (a["recon"] + m.options.kl_weight * a["kl"]))
    # Sample i depends only on (shape i, generator i): the same pair alone gives the same terms.
    alone = m.training_loss("field", net, shapes[1:2], gens(1, base=1))
    assert torch.allclose(alone["loss"], a["loss"][1:], rtol=1e-5)
    a["loss"].mean().backward()
    assert all(p.grad is not None for p in net.parameters())
    with pytest.raises(ValueError, match=r"method 'texture-fields' has no stage 'coarse' \(stages: field\)"):
        m.training_loss("coarse", net, shapes[:1], gens(1))


def test_overfits_one_shape(dataset, tmp_path):
    m = make_method(train={"lr": 3e-3}, query_points=64)
    before, after = check_overfits(m, "field", dataset, tmp_path, steps=80)
    print(f"texture-fields overfit: loss {before:.4g} -> {after:.4g}")


def test_checkpoint_round_trip_resume_and_refusal(dataset, tmp_path):
    m = make_method()
    check_checkpoint_roundtrip(m, "field", dataset, tmp_path / "rt", steps=2)
    check_resume_exact(m, "field", dataset, tmp_path / "resume", steps=4)
    # A checkpoint trained at another config (z_dim) is refused with the differing key named.
    path = tmp_path / "rt" / m.stage_key("field") / "checkpoint.pt"
    with pytest.raises(CheckpointError, match="another config.*z_dim: 16 -> 8"):
        load_stage_model(make_method(z_dim=8), "field", path)


@pytest.mark.numeric
def test_samples_valid_deterministic_batch_independent(shapes, dataset):
    m = make_method()
    net = build(m, seed=1)
    # Perturb away from the zero-initialised output so textures vary with z.
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
    out = check_sample_valid_and_deterministic(m, {"field": net}, shapes, [5, 6, 7])
    check_sample_valid_and_deterministic(m, {"field": net}, dataset.shapes(), [1, 2, 3])
    # Batch-size independence for every element, exactly.
    single = [m.sample({"field": net}, [s], [seed])[0] for s, seed in zip(shapes, [5, 6, 7])]
    assert all(torch.equal(a, b) for a, b in zip(out, single))
    # Outside the mask the texture is the GT's dilation of the chart colours.
    tex, shape = out[0], shapes[0]
    valid = np.flatnonzero(shape.mask.reshape(-1))
    inside = tex.permute(1, 2, 0).reshape(-1, 3)[torch.from_numpy(valid)]
    assert torch.equal(tex, texels_to_atlas(inside, valid, shape.mask, m.cfg.data.dilate))


def test_sample_errors(shapes):
    m = make_method()
    with pytest.raises(KeyError, match="no trained 'field' network"):
        m.sample({}, shapes[:1], [0])
    with pytest.raises(TypeError, match="expects a TextureFieldsNet"):
        m.sample({"field": torch.nn.Linear(2, 2)}, shapes[:1], [0])
    with pytest.raises(ValueError, match="1 shapes but 2 seeds"):
        m.sample({"field": build(m)}, shapes[:1], [0, 1])
    with pytest.raises(TypeError, match="unexpected keyword argument 't_c'"):
        m.sample({"field": build(m)}, shapes[:1], [0], t_c=0.4)
    empty = tiny_shape("hollow")
    empty = PreparedShape(**{**empty.__dict__, "mask": np.zeros_like(empty.mask)})
    with pytest.raises(ValueError, match="hollow: atlas mask has no valid texel"):
        m.sample({"field": build(m)}, [empty], [0])


def test_texels_to_atlas_writes_valid_texels_and_dilates_like_gt():

    mask = np.zeros((6, 6), bool)
    mask[1:3, 1:3] = True
    valid = np.flatnonzero(mask)
    rgb = np.array([[0.2, 0.4, 0.6], [1.5, -1.0, 0.5], [0.1, 0.1, 0.1], [0.9, 0.8, 0.7]], np.float32)
    tex = texels_to_atlas(rgb, valid, mask, dilate_texels=1)
    assert tex.shape == (3, 6, 6) and tex.dtype == torch.float32
    assert torch.allclose(tex.permute(1, 2, 0)[torch.from_numpy(mask)], torch.from_numpy(np.clip(rgb, 0, 1)))
    # One ring beyond the mask holds the 8-neighbour mean of the chart; beyond it stays 0.
    assert torch.allclose(tex[:, 0, 0], torch.from_numpy(np.clip(rgb[0], 0, 1)))
    assert torch.allclose(tex[:, 0, 1], torch.from_numpy(np.clip(rgb[:2], 0, 1).mean(0)))
    assert torch.all(tex[:, 4:, :] == 0) and torch.all(tex[:, :, 4:] == 0)


def test_cli_train_sample_and_bad_input(dataset, tmp_path, capsys):
    from harness.cli.main import main
    from pointuv.config import save_config
    from pointuv.io import load_rgb

    config = save_config(make_method().cfg, tmp_path / "tf.yaml")
    common = ["--config", str(config), "--data", str(dataset.root), "--method", "texture-fields"]
    run, out = tmp_path / "run", tmp_path / "samples"
    assert main(["train", *common, "--out", str(run), "--steps", "2", "--quiet"]) == 0
    sid = dataset.ids("test")[0]
    assert (
        main(
            ["sample", *common, "--checkpoint", str(run), "--out", str(out), "--ids", sid, "--samples", "2", "--quiet"]
        )
        == 0
    )
    for k in range(2):
        img, _ = load_rgb(out / sid / f"{k}.png")
        assert img.shape == (12, 12, 3)
    capsys.readouterr()
    assert (
        main(["sample", *common, "--checkpoint", str(run), "--out", str(out), "--ids", "no_such_shape", "--quiet"]) == 2
    )
    assert "no prepared shape(s) 'no_such_shape'" in capsys.readouterr().err
    assert main(["sample", *common, "--checkpoint", str(run), "--out", str(out), "--t-c", "0.4", "--quiet"]) == 2
    assert "method 'texture-fields' has no sampling knob --t-c" in capsys.readouterr().err
    # The checkpoint of another config (z_dim 16 -> 8) is refused, naming what differs.
    ckpt = run / make_method().stage_key("field") / "checkpoint.pt"
    assert (
        main(
            [
                "sample",
                *common,
                "--set",
                "methods.texture-fields.z_dim=8",
                "--checkpoint",
                str(ckpt),
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 2
    )
    assert "another config" in capsys.readouterr().err
