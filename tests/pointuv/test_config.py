"""Config schema: unknown keys rejected, types checked, base inheritance, overrides, hashing."""

import pytest

from locations import REPO
from pointuv.config import (
    Config,
    ConfigError,
    apply_overrides,
    config_hash,
    from_dict,
    load_config,
    save_config,
    to_dict,
)

ROOT = REPO


def test_defaults_are_paper_values():
    cfg = Config()
    assert cfg.data.resolution == 512 and cfg.data.num_points == 4096
    assert cfg.fine.channels == [32, 64, 128, 192, 384]
    assert cfg.fine.p_hybrid == 0.3 and cfg.fine.t_c == 0.4
    assert cfg.fine.diffusion.steps == 1024 and cfg.fine.diffusion.schedule == "cosine"
    assert cfg.train.lr == 2e-4 and cfg.train.ema_decay == 0.9995


@pytest.mark.parametrize("path", sorted((ROOT / "configs").rglob("*.yaml")))
def test_every_shipped_config_loads(path):
    if path.name == "published.yaml":
        pytest.skip("published numbers are data, not a run config")
    cfg = load_config(path)
    assert isinstance(cfg, Config)


def test_unknown_key_is_rejected_with_its_path():
    with pytest.raises(ConfigError, match=r"config\.fine: unknown key\(s\) 'p_hybird'"):
        from_dict(Config, {"fine": {"p_hybird": 0.5}})


def test_wrong_type_is_rejected():
    with pytest.raises(ConfigError, match=r"data\.resolution: expected an integer"):
        from_dict(Config, {"data": {"resolution": "big"}})
    with pytest.raises(ConfigError, match=r"fine\.use_coarse: expected true/false"):
        from_dict(Config, {"fine": {"use_coarse": 1}})


def test_base_inheritance_and_overrides(tmp_path):
    (tmp_path / "a.yaml").write_text("name: a\ndata:\n  resolution: 32\n  num_points: 100\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\nname: b\ndata:\n  num_points: 50\n")
    cfg = load_config(tmp_path / "b.yaml", overrides=["fine.t_c=0.7", "data.resolution=16"])
    assert (cfg.name, cfg.data.resolution, cfg.data.num_points, cfg.fine.t_c) == ("b", 16, 50, 0.7)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.yaml")
    (tmp_path / "bad.yaml").write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config(tmp_path / "bad.yaml")


def test_save_roundtrip_and_hash(tmp_path):
    cfg = load_config(ROOT / "configs" / "toy.yaml")
    save_config(cfg, tmp_path / "resolved.yaml")
    again = load_config(tmp_path / "resolved.yaml")
    assert to_dict(again) == to_dict(cfg)
    assert config_hash(again) == config_hash(cfg)
    assert config_hash(load_config(overrides=["fine.t_c=0.5"])) != config_hash(Config())


def test_partial_nested_section_keeps_the_fields_own_defaults():
    # coarse.diffusion defaults to learned-range variance; naming one key must not reset it
    cfg = from_dict(Config, {"coarse": {"diffusion": {"sample_steps": 50}}})
    assert cfg.coarse.diffusion.variance == "learned_range"
    assert cfg.coarse.diffusion.sample_steps == 50
    assert cfg.fine.diffusion.variance == "beta"


def test_literal_choices_are_checked_on_load():
    with pytest.raises(
        ConfigError, match=r"config\.fine\.diffusion\.sampler: expected one of 'ancestral', 'ddim', got 'dpm'"
    ):
        load_config(None, ["fine.diffusion.sampler=dpm"])
    with pytest.raises(ConfigError, match=r"config\.data\.normals: expected one of 'face', 'smooth', got 'vertex'"):
        from_dict(Config, {"data": {"normals": "vertex"}})
    assert load_config(None, ["eval.resize=legacy"]).eval.resize == "legacy"


def test_overrides_one_path_for_mappings_and_command_line():
    cfg = Config()
    a = apply_overrides(cfg, {"fine.p_hybrid": 1.0, "methods.pointuv-no-fine.fine_stage": False})
    b = apply_overrides(cfg, ["fine.p_hybrid=1.0", "methods.pointuv-no-fine.fine_stage=false"])
    c = load_config(None, ["fine.p_hybrid=1.0", "methods.pointuv-no-fine.fine_stage=false"])
    assert a == b == c
    assert a.fine.p_hybrid == 1.0 and a.methods == {"pointuv-no-fine": {"fine_stage": False}}
    # later overrides win, earlier unrelated keys stay
    d = apply_overrides(cfg, ["fine.t_c=0.2", "fine.t_c=0.6", "coarse.dropout=0.0"])
    assert (d.fine.t_c, d.coarse.dropout) == (0.6, 0.0)


@pytest.mark.parametrize(
    "override, why",
    [
        ("bench.gate_level=1.5", r"bench.gate_level: 1.5 \(must be in \(0, 1\)\)"),
        ("bench.gate_level=0", r"bench.gate_level: 0.0 \(must be in \(0, 1\)\)"),
        ("bench.tolerance_abs_fid=-1", r"bench.tolerance_abs_fid: -1.0 \(must be >= 0\)"),
        ("bench.tolerance_sigma=-2", r"bench.tolerance_sigma: -2.0 \(must be >= 0\)"),
        ("fine.p_hybrid=1.2", r"fine.p_hybrid: 1.2 \(must be in \[0, 1\]\)"),
        ("train.lr=0", r"train.lr: 0.0 \(must be > 0\)"),
        ("eval.t_c_sweep=[0.2, 1.5]", r"eval.t_c_sweep: 1.5 \(must be in \[0, 1\]\)"),
        ("bench.tolerance_abs_fid=.nan", r"bench.tolerance_abs_fid: nan \(must be a finite number\)"),
    ],
)
def test_margins_levels_and_rates_outside_their_interval_are_refused(override, why):
    from pointuv.config import ConfigError, config_from_mapping, load_config, to_dict

    with pytest.raises(ConfigError, match=why):
        load_config(None, [override])
    with pytest.raises(ConfigError, match=rf"^baseline: invalid value\(s\): {why}"):
        config_from_mapping(to_dict(load_config(None)), [override], where="baseline")
