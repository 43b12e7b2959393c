"""Config schema: unknown keys rejected, types checked, base inheritance, overrides, hashing."""

import pytest
import yaml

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
from tests.locations import REPO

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
        ("gate.level=1.5", r"gate.level: 1.5 \(must be in \(0, 1\)\)"),
        ("gate.level=0", r"gate.level: 0.0 \(must be in \(0, 1\)\)"),
        ("gate.margins.fid=-1", r"gate.margins.fid: -1.0 \(must be >= 0\)"),
        ("gate.margins.gt_colour=-0.5", r"gate.margins.gt_colour: -0.5 \(must be >= 0\)"),
        ("gate.sigma=-2", r"gate.sigma: -2.0 \(must be >= 0\)"),
        ("gate.resamples=-1", r"gate.resamples: -1 \(must be >= 0\)"),
        ("fine.p_hybrid=1.2", r"fine.p_hybrid: 1.2 \(must be in \[0, 1\]\)"),
        ("train.lr=0", r"train.lr: 0.0 \(must be > 0\)"),
        ("eval.t_c_sweep=[0.2, 1.5]", r"eval.t_c_sweep: 1.5 \(must be in \[0, 1\]\)"),
        ("gate.margins.fid=.nan", r"gate.margins.fid: nan \(must be a finite number\)"),
        # the old names of the gate's keys are checked as the new ones
        ("bench.gate_level=1.5", r"gate.level: 1.5 \(must be in \(0, 1\)\)"),
        ("bench.tolerance_abs_fid=.nan", r"gate.margins.fid: nan \(must be a finite number\)"),
    ],
)
@pytest.mark.filterwarnings("ignore::pointuv.config.DeprecatedKeyWarning")
def test_margins_levels_and_rates_outside_their_interval_are_refused(override, why):
    from pointuv.config import ConfigError, config_from_mapping, load_config, to_dict

    with pytest.raises(ConfigError, match=why):
        load_config(None, [override])
    with pytest.raises(ConfigError, match=rf"^baseline: invalid value\(s\): {why}"):
        config_from_mapping(to_dict(load_config(None)), [override], where="baseline")


# every old key of the gate and its value in the test below
OLD_GATE_KEYS = {
    "tolerance_abs_fid": 0.25,
    "tolerance_abs_kid": 0.001,
    "tolerance_abs_lpips": 0.01,
    "tolerance_abs_seam_jump": 0.002,
    "tolerance_abs_gt_detail": 0.1,
    "tolerance_abs_gt_colour": 0.75,
    "tolerance_abs_part_colour": 0.003,
    "tolerance_abs_detail_energy": 0.07,
    "tolerance_abs_style_match": 0.2,
    "tolerance_abs_prdc": 0.04,
    "tolerance_abs_swd": 0.001,
    "gate_level": 0.9,
    "gate_bootstrap": 64,
    "tolerance_sigma": 0.5,
}


def test_the_gates_old_bench_keys_read_as_the_gate_section_and_warn(tmp_path):
    """Each `bench.` key the gate had before its `gate:` section is read as its new key (the
    same `GateConfig`, from a file and from --set) with one `DeprecatedKeyWarning` naming the
    file and the new key; a file may not give both names; a recorded config (a metrics file's)
    migrates quietly, so the config saved from it has the new keys only."""
    import warnings

    from pointuv.config import MOVED_KEYS, DeprecatedKeyWarning, GateConfig, config_from_mapping, from_dict

    assert set(MOVED_KEYS) == {f"bench.{k}" for k in OLD_GATE_KEYS}
    new = {}
    for k, v in OLD_GATE_KEYS.items():
        section, _, leaf = MOVED_KEYS[f"bench.{k}"].partition(".")
        node = new
        for part in leaf.split(".")[:-1]:
            node = node.setdefault(part, {})
        node[leaf.split(".")[-1]] = v
    want = from_dict(GateConfig, new)
    assert want.margins.gt_colour == 0.75 and want.resamples == 64 and want.level == 0.9
    old_file = tmp_path / "old.yaml"
    old_file.write_text(yaml.safe_dump({"bench": {"workers": 2, **OLD_GATE_KEYS}}))
    with pytest.warns(DeprecatedKeyWarning) as caught:
        from_file = load_config(old_file)
    assert from_file.gate == want and from_file.bench.workers == 2
    lines = sorted(str(w.message) for w in caught)
    assert len(lines) == len(OLD_GATE_KEYS) and all(w.filename == str(old_file) for w in caught)
    assert "bench.tolerance_abs_gt_colour is deprecated: it is gate.margins.gt_colour now" in "\n".join(lines)
    with pytest.warns(DeprecatedKeyWarning) as caught:
        from_set = load_config(None, [f"bench.{k}={v}" for k, v in OLD_GATE_KEYS.items()])
    assert from_set.gate == want and len(caught) == len(OLD_GATE_KEYS)
    assert "--set bench.gate_bootstrap=64" in {w.filename for w in caught}
    assert "bench.gate_bootstrap is deprecated: it is gate.resamples now" in "\n".join(str(w.message) for w in caught)
    # a child file's new key overrides its base's old one (each file is read on its own)
    child = tmp_path / "child.yaml"
    child.write_text("base: old.yaml\ngate:\n  margins: {fid: 3.0}\n")
    with pytest.warns(DeprecatedKeyWarning):
        assert load_config(child).gate.margins.fid == 3.0
    both = tmp_path / "both.yaml"
    both.write_text("bench: {gate_level: 0.9}\ngate: {level: 0.8}\n")
    with pytest.raises(ConfigError, match=r"both.yaml: both bench.gate_level and gate.level are given"):
        load_config(both)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a recorded config: no warning
        recorded = config_from_mapping({"bench": dict(OLD_GATE_KEYS)}, where="metrics.json")
        assert recorded.gate == want and "tolerance_abs_fid" not in to_dict(recorded)["bench"]
        # and the new keys never warn
        assert load_config(None, ["gate.level=0.9"]).gate.level == 0.9
