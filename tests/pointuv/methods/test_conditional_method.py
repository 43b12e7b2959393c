"""pointuv-text / pointuv-image: Point-UV conditioned on precomputed CLIP embeddings."""

import shutil

import numpy as np
import pytest
import torch

from harness.registry import get_method
from pointuv.config import load_config
from pointuv.data.shape import DatasetError, PreparedDataset
from pointuv.methods.base import apply_overrides
from pointuv.train.checkpoint import load_models
from pointuv.train.loop import train_stage
from tests.method_checks import POINTUV_TINY, check_sample_valid_and_deterministic


@pytest.fixture(scope="module")
def clip_data(toy_prepared, tmp_path_factory):
    """The toy set with 2 random text embeddings and 1 image embedding per shape."""
    data, cfg = toy_prepared
    root = tmp_path_factory.mktemp("clip") / "prepared"
    shutil.copytree(data.root, root)
    rng = np.random.default_rng(0)
    for sid in data.prepared_ids:
        np.save(root / sid / "clip_text.npy", rng.standard_normal((2, 768)).astype(np.float32))
        np.save(root / sid / "clip_image.npy", rng.standard_normal(768).astype(np.float32))
    return PreparedDataset(root), apply_overrides(cfg, POINTUV_TINY)


@pytest.fixture(scope="module")
def trained_text(clip_data, tmp_path_factory):
    data, cfg = clip_data
    run = tmp_path_factory.mktemp("run")
    m = get_method("pointuv-text", cfg)
    for stage in m.stages():
        train_stage(m, stage, data, run, steps=2, progress=False)
    return run, m


def test_paper_sizes_and_separate_stage_keys():
    cfg = load_config("configs/paper/chair-text.yaml")
    from pointuv.methods.runs import count_stage_parameters

    text, image = get_method("pointuv-text", cfg), get_method("pointuv-image", cfg)
    assert [count_stage_parameters(text, s) for s in text.stages()] == [28_010_054, 53_369_379]
    assert text.stage_key("coarse") != image.stage_key("coarse") != get_method("pointuv", cfg).stage_key("coarse")
    assert not text.cfg.coarse.style_guidance and text.style_labels([1, 2]) is None
    from pointuv.methods.conditional import ConditionalPointUV

    with pytest.raises(ValueError, match="method 'pointuv-text' needs coarse.cond_dim = 768 .*got 512"):
        ConditionalPointUV(load_config(None, ["coarse.cond_dim=512", "fine.cond_dim=768"]), name="pointuv-text")
    with pytest.raises(ValueError, match="embedding='audio': expected one of text, image"):
        ConditionalPointUV(
            load_config(None, ["coarse.cond_dim=768", "fine.cond_dim=768", "methods.pointuv-text.embedding=audio"]),
            name="pointuv-text",
        )


@pytest.mark.numeric
def test_trains_and_samples_through_the_method_interface(clip_data, trained_text):
    data, _ = clip_data
    run, m = trained_text
    models = load_models(m, run)
    shapes = data.shapes("test")
    check_sample_valid_and_deterministic(m, models, shapes, seeds=[3, 4], steps=2 * 3)  # guided: 2 calls a step
    # the embedding drives the coarse stage: another row of the same file gives other colours
    fixed = [
        get_method("pointuv-text", apply_overrides(m.cfg, {"methods.pointuv-text.embedding_row": r})) for r in (0, 1)
    ]
    colors = []
    for f in fixed:
        f.sample(models, shapes[:1], [7])
        colors.append(f.sample_intermediates()["point_colors"][0])
    assert not torch.allclose(colors[0], colors[1])
    cond = m.sampling_condition(shapes[:1], [7])
    assert cond.shape == (1, 768) and cond.dtype == torch.float32
    assert any(torch.equal(cond[0], torch.from_numpy(m.embeddings(shapes[0])[r])) for r in (0, 1))


def test_missing_or_wrong_size_embeddings_are_named(clip_data, tmp_path):
    data, cfg = clip_data
    root = tmp_path / "prepared"
    shutil.copytree(data.root, root)
    sid = data.ids("test")[0]
    (root / sid / "clip_text.npy").unlink()
    np.save(root / sid / "clip_image.npy", np.zeros((2, 512), np.float32))
    broken = PreparedDataset(root)
    with pytest.raises(DatasetError, match=f"{sid}/clip_text.npy: missing \\(the CLIP text embeddings"):
        get_method("pointuv-text", cfg).sampling_condition([broken[sid]], [0])
    with pytest.raises(
        DatasetError,
        match=r"clip_image.npy: CLIP image embeddings must be \(768,\) or \(M, 768\) with M >= 1, got \(2, 512\)",
    ):
        get_method("pointuv-image", cfg).sampling_condition([broken[sid]], [0])
    row = get_method("pointuv-text", apply_overrides(cfg, {"methods.pointuv-text.embedding_row": 5}))
    with pytest.raises(DatasetError, match="has 2 rows, methods.pointuv-text.embedding_row is 5"):
        row.sampling_condition([data[sid]], [0])
