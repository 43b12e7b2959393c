"""2D UV diffusion baseline: the fine stage without coarse / smooth conditions, through the loop."""

import pytest
import torch

from harness.registry import get_method
from pointuv.config import Config
from pointuv.methods.base import apply_overrides
from pointuv.models.unet import FineUNet
from pointuv.train.checkpoint import CheckpointError, load_models, load_stage_model
from pointuv.train.loop import read_log, train_stage
from tests.method_checks import (
    POINTUV_TINY,
    check_checkpoint_roundtrip,
    check_overfits,
    check_sample_valid_and_deterministic,
)


@pytest.fixture(scope="module")
def tiny_cfg(toy_prepared):
    _, cfg = toy_prepared
    return apply_overrides(cfg, {k: v for k, v in POINTUV_TINY.items() if not k.startswith("coarse.")})


@pytest.fixture(scope="module")
def trained(toy_prepared, tiny_cfg, tmp_path_factory):
    data, _ = toy_prepared
    run = tmp_path_factory.mktemp("uv_run")
    m = get_method("uv-diffusion", tiny_cfg)
    train_stage(m, "fine", data, run, steps=2, progress=False)
    return run, m


def test_is_the_fine_stage_without_conditions():
    # The YAML may say anything about the conditions: the method forces them off.
    cfg = apply_overrides(Config(), {"fine.use_coarse": True, "fine.use_smooth": True, "fine.p_hybrid": 0.5})
    m = get_method("uv-diffusion", cfg)
    assert m.stages() == ["fine"]
    assert (m.cfg.fine.use_coarse, m.cfg.fine.use_smooth) == (False, False)
    net = m.build_model("fine")
    assert isinstance(net, FineUNet) and not net.use_coarse and not net.use_smooth
    # Noisy texture (3) + shape encoding (32) = 35 input channels at the paper config.
    assert FineUNet.input_channels(m.cfg.fine.shape_encoding_dim, False, False) == 35
    assert net.unet.input_conv.in_channels == 35
    # Its fine stage is not Point-UV's: different conditions, different checkpoint key.
    assert m.stage_key("fine") != get_method("pointuv", cfg).stage_key("fine")
    with pytest.raises(ValueError, match=r"method 'uv-diffusion' has no stage 'coarse' \(stages: fine\)"):
        m.build_model("coarse")


def test_trains_with_mse_and_render_terms(trained):
    run, m = trained
    log = read_log(run / m.stage_key("fine"))
    assert [e["step"] for e in log] == [1, 2]
    assert {"loss", "mse", "render"} <= set(log[0])


def test_overfits_one_shape(toy_prepared, tiny_cfg, tmp_path):
    cfg = apply_overrides(
        tiny_cfg, {"train.lr": 3e-3, "train.batch_size": 2, "fine.render_loss_weight": 0.0, "fine.dropout": 0.0}
    )
    before, after = check_overfits(get_method("uv-diffusion", cfg), "fine", toy_prepared[0], tmp_path, steps=120)
    print(f"uv-diffusion overfit: loss {before:.4g} -> {after:.4g}")


def test_checkpoint_round_trip_and_refusals(toy_prepared, tiny_cfg, trained, tmp_path):
    m = get_method("uv-diffusion", tiny_cfg)
    check_checkpoint_roundtrip(m, "fine", toy_prepared[0], tmp_path, steps=1)
    run, _ = trained
    path = run / m.stage_key("fine") / "checkpoint.pt"
    # Point-UV's fine stage is another method's network, even at the same fine config.
    with pytest.raises(
        CheckpointError, match="holds stage 'fine' of method 'uv-diffusion'.*class UVDiffusion.*class PointUV"
    ):
        load_stage_model(get_method("pointuv", tiny_cfg), "fine", path, strict_config=False)
    with pytest.raises(CheckpointError, match="another config.*fine.dropout"):
        load_stage_model(get_method("uv-diffusion", apply_overrides(tiny_cfg, {"fine.dropout": 0.0})), "fine", path)


@pytest.mark.numeric
def test_samples_valid_deterministic_batch_independent(toy_prepared, trained):
    data, _ = toy_prepared
    run, m = trained
    models = load_models(m, run)
    shapes = data.shapes("test")
    out = check_sample_valid_and_deterministic(m, models, shapes, [21, 22], steps=3)
    ddim = m.sample(models, shapes[:1], [21], sample_steps=2, sampler="ddim")[0]
    assert ddim.shape == out[0].shape and not torch.equal(ddim, out[0])


def test_sample_errors(toy_prepared, tiny_cfg, trained):
    data, _ = toy_prepared
    run, m = trained
    models = load_models(m, run)
    shapes = data.shapes("test")[:1]
    with pytest.raises(TypeError, match="unexpected keyword argument 't_c'"):
        m.sample(models, shapes, [0], t_c=0.4)
    with pytest.raises(KeyError, match="no trained 'fine' network"):
        m.sample({}, shapes, [0])
    pointuv_fine = get_method("pointuv", tiny_cfg).build_model("fine")
    with pytest.raises(TypeError, match="without coarse / smooth inputs, got FineUNet with use_coarse and use_smooth"):
        m.sample({"fine": pointuv_fine}, shapes, [0])
    with pytest.raises(ValueError, match="1 seeds for 2 shapes"):
        m.sample(models, data.shapes("test"), [0])
