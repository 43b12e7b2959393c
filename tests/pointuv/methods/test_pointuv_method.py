"""Point-UV behind the Method interface: variants, shared stage keys, training, checkpoints, cascade."""

import numpy as np
import pytest
import torch

from harness.registry import get_method
from pointuv.config import Config, from_dict
from pointuv.data.maps import region_labels
from pointuv.methods.base import apply_overrides
from pointuv.train.checkpoint import load_models
from pointuv.train.loop import read_log, train_stage
from tests.method_checks import POINTUV_TINY as TINY
from tests.method_checks import (
    check_checkpoint_roundtrip,
    check_overfits,
    check_resume_exact,
    check_sample_valid_and_deterministic,
)
from tests.tolerances import assert_float_close

VARIANTS = ["pointuv", "pointuv-no-fine", "pointuv-coarse-cond", "pointuv-phybrid1", "pointuv-no-style"]


@pytest.fixture(scope="module")
def tiny_cfg(toy_prepared):
    _, cfg = toy_prepared
    return apply_overrides(cfg, TINY)


@pytest.fixture(scope="module")
def trained(toy_prepared, tiny_cfg, tmp_path_factory):
    """`pointuv` trained 2 steps per stage into one run folder."""
    data, _ = toy_prepared
    run = tmp_path_factory.mktemp("run")
    m = get_method("pointuv", tiny_cfg)
    for stage in m.stages():
        train_stage(m, stage, data, run, steps=2, progress=False)
    return run, m


# --------------------------------------------------------------------------- variants


def test_variants_resolve_to_their_ablation_configs():
    cfg = Config()
    m = {name: get_method(name, cfg) for name in VARIANTS}
    assert m["pointuv"].stages() == ["coarse", "fine"] and m["pointuv-no-fine"].stages() == ["coarse"]
    assert m["pointuv-no-fine"].options.fine_stage is False
    f = m["pointuv-coarse-cond"].cfg.fine
    assert (f.use_coarse, f.use_smooth, f.p_hybrid, f.t_c) == (True, False, 1.0, 1.0)
    assert m["pointuv-phybrid1"].cfg.fine.p_hybrid == 1.0 and m["pointuv-phybrid1"].cfg.fine.use_smooth
    assert m["pointuv-no-style"].cfg.coarse.style_guidance is False
    assert m["pointuv"].cfg.fine.p_hybrid == 0.3 and m["pointuv"].cfg.coarse.style_guidance


def test_stage_keys_are_shared_exactly_as_designed():
    cfg = Config()
    key = {(n, s): get_method(n, cfg).stage_key(s) for n in VARIANTS for s in get_method(n, cfg).stages()}
    coarse = {n: key[(n, "coarse")] for n in VARIANTS}
    assert coarse["pointuv"] == coarse["pointuv-no-fine"] == coarse["pointuv-phybrid1"] == coarse["pointuv-coarse-cond"]
    assert coarse["pointuv-no-style"] != coarse["pointuv"]
    assert key[("pointuv", "fine")] == key[("pointuv-no-style", "fine")]
    assert len({key[(n, "fine")] for n in ("pointuv", "pointuv-phybrid1", "pointuv-coarse-cond")}) == 3


def test_sampling_knobs_and_run_length_do_not_change_stage_keys():
    base = get_method("pointuv", Config())
    other = get_method(
        "pointuv",
        apply_overrides(
            Config(),
            {"fine.t_c": 0.7, "fine.diffusion.sample_steps": 50, "coarse.diffusion.sampler": "ddim", "train.steps": 7},
        ),
    )
    assert all(base.stage_key(s) == other.stage_key(s) for s in ("coarse", "fine"))
    changed = get_method("pointuv", apply_overrides(Config(), {"coarse.dropout": 0.0, "fine.render_loss_weight": 0.0}))
    assert all(base.stage_key(s) != changed.stage_key(s) for s in ("coarse", "fine"))


def test_equivalent_configs_share_stage_keys():
    # a YAML that re-specifies one coarse.diffusion key keeps the section's learned-range
    # default, and a sampling-only key leaves the stage (and its checkpoint key) unchanged
    yaml_like = from_dict(Config, {"coarse": {"diffusion": {"sample_steps": 100}}})
    assert yaml_like.coarse.diffusion.variance == "learned_range"
    assert get_method("pointuv", yaml_like).stage_key("coarse") == get_method("pointuv", Config()).stage_key("coarse")


def test_paper_config_parameter_counts():
    from pointuv.methods.runs import count_stage_parameters

    m = get_method("pointuv", Config())
    coarse, fine = count_stage_parameters(m, "coarse"), count_stage_parameters(m, "fine")
    assert (coarse, fine) == (27_799_302, 53_254_435)  # the authors' networks (docs/authors.md)


def test_unknown_stage_is_refused(tiny_cfg):
    with pytest.raises(ValueError, match=r"method 'pointuv-no-fine' has no stage 'fine' \(stages: coarse\)"):
        get_method("pointuv-no-fine", tiny_cfg).build_model("fine")


def test_style_labels_uniform_per_seed_or_fixed(tiny_cfg):
    m = get_method("pointuv", tiny_cfg)
    labels = m.style_labels(list(range(200)))
    assert labels == m.style_labels(list(range(200))) and set(labels) == {0, 1}
    assert m.style_labels([1, 2], style=1) == [1, 1]
    with pytest.raises(ValueError, match=r"style=5 outside \[0, 2\)"):
        m.style_labels([1], style=5)
    assert get_method("pointuv-no-style", tiny_cfg).style_labels([1, 2]) is None


# --------------------------------------------------------------------------- training


def test_both_stages_train_and_log(trained):
    run, m = trained
    for stage, terms in (("coarse", {"loss", "mse", "vb"}), ("fine", {"loss", "mse", "render"})):
        log = read_log(run / m.stage_key(stage))
        assert [e["step"] for e in log] == [1, 2]
        assert terms <= set(log[0]) and all(np.isfinite(e["loss"]) for e in log)


@pytest.mark.slow
@pytest.mark.parametrize("stage, steps, term", [("coarse", 60, "mse"), ("fine", 150, "loss")])
def test_overfits_one_shape(toy_prepared, tiny_cfg, tmp_path, stage, steps, term):
    # Coarse: "mse" (its learned-variance "vb" term starts near 150 bits/dim at init and would make
    # the check trivial). Measured: coarse mse 0.72 -> 0.008, fine loss 0.40 -> 0.027.
    cfg = apply_overrides(
        tiny_cfg,
        {
            "train.lr": 3e-3,
            "train.cosine_cycle_steps": 10_000,
            "train.log_every": 50,
            "train.checkpoint_every": 10_000,
            "coarse.dropout": 0.0,
            "fine.dropout": 0.0,
        },
    )
    check_overfits(get_method("pointuv", cfg), stage, toy_prepared[0], tmp_path, steps=steps, term=term)


@pytest.mark.parametrize("stage", ["coarse", "fine"])
def test_checkpoint_roundtrip(toy_prepared, tiny_cfg, tmp_path, stage):
    check_checkpoint_roundtrip(get_method("pointuv", tiny_cfg), stage, toy_prepared[0], tmp_path, steps=1)


def test_coarse_resume_is_exact(toy_prepared, tiny_cfg, tmp_path):
    check_resume_exact(get_method("pointuv", tiny_cfg), "coarse", toy_prepared[0], tmp_path, steps=2)


def test_variant_reuses_the_shared_coarse_checkpoint(toy_prepared, tiny_cfg, trained):
    run, m = trained
    no_fine = get_method("pointuv-no-fine", tiny_cfg)
    path = run / m.stage_key("coarse") / "checkpoint.pt"
    mtime = path.stat().st_mtime_ns
    assert train_stage(no_fine, "coarse", toy_prepared[0], run, steps=2, progress=False) == path
    assert path.stat().st_mtime_ns == mtime
    assert set(load_models(no_fine, run)) == {"coarse"}
    with pytest.raises(FileNotFoundError, match="no checkpoint for stage 'fine' of method 'pointuv-phybrid1'"):
        load_models(get_method("pointuv-phybrid1", tiny_cfg), run)


# --------------------------------------------------------------------------- sampling


@pytest.mark.numeric
def test_cascade_samples_valid_deterministic_batch_independent(toy_prepared, trained):
    data, _ = toy_prepared
    run, m = trained
    models = load_models(m, run)
    shapes = data.shapes("test")
    check_sample_valid_and_deterministic(m, models, shapes, [11, 12], steps=3, t_c=0.4)  # 3 steps a stage


@pytest.mark.numeric
def test_intermediates_are_the_coarse_and_smooth_maps(toy_prepared, tiny_cfg, trained):
    data, _ = toy_prepared
    run, _ = trained
    shapes = data.shapes("test")
    no_fine = get_method("pointuv-no-fine", tiny_cfg)
    models = load_models(no_fine, run)
    textures = no_fine.sample(models, shapes, [5, 6])
    inter = no_fine.sample_intermediates()
    assert set(inter) == {"coarse", "smooth", "point_colors"}
    for tex, coarse, smooth, colors, shape in zip(
        textures, inter["coarse"], inter["smooth"], inter["point_colors"], shapes
    ):
        assert torch.equal(tex, coarse)  # w/o fine stage: the coarse map is the texture
        assert colors.shape == (len(shape.points), 3) and 0 <= colors.min() and colors.max() <= 1
        mask = torch.from_numpy(shape.mask)
        assert (coarse[:, ~mask] == 0).all() and (smooth[:, ~mask] == 0).all()
        labels = region_labels(shape.mask)
        for r in np.unique(labels[labels > 0])[:5]:
            region = smooth[:, torch.from_numpy(labels == r)]
            assert torch.allclose(region, region[:, :1].expand_as(region), atol=1e-6)
            inside = coarse[:, torch.from_numpy(labels == r)]
            assert_float_close(region[:, 0], inside.mean(dim=1), terms=inside.shape[1], what="region mean")
    # the full cascade starts from the same coarse stage for the same seeds
    full = get_method("pointuv", tiny_cfg)
    full.sample(load_models(full, run), shapes, [5, 6])
    for a, b in zip(full.sample_intermediates()["coarse"], inter["coarse"]):
        assert torch.equal(a, b)


def test_t_c_changes_the_fine_texture(toy_prepared, trained):
    data, _ = toy_prepared
    run, m = trained
    models = load_models(m, run)
    shapes = data.shapes("test")[:1]
    a = m.sample(models, shapes, [3], t_c=0.0)[0]
    b = m.sample(models, shapes, [3], t_c=1.0)[0]
    assert not torch.equal(a, b)


def test_a_coarse_only_texture_is_written_at_the_configured_levels(toy_prepared, tiny_cfg, trained):
    """Without the fine stage the coarse map is the texture, at the fine sampler's 8-bit levels:
    under the shipped presets this changes nothing (pointuv: nearest levels, written by the PNG;
    authors: the coarse map already comes through their 8-bit PNG), so the knobs are set apart
    here (floor levels, a float coarse map) to make the rule observable."""
    from pointuv.stages.sampling import floor_levels

    data, _ = toy_prepared
    run, _ = trained
    shapes = data.shapes("test")
    cfg = apply_overrides(tiny_cfg, {"fine.sampler.levels": "floor", "fine.sampler.coarse_png": False})
    no_fine = get_method("pointuv-no-fine", cfg)
    textures = no_fine.sample(load_models(no_fine, run), shapes, [5, 6])
    for tex, coarse in zip(textures, no_fine.sample_intermediates()["coarse"]):
        assert torch.equal(tex, floor_levels(coarse)) and not torch.equal(tex, coarse)
