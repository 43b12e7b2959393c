"""Method metadata lives in the registry: a new method's label and role put it in the right
table with no report edit; the registry's lines are consistent with their classes; a benchmarked
method is one registry line away from the bench plan, the tables and Table 3."""

from __future__ import annotations

import copy
import inspect
import json
from pathlib import Path

import pytest
import torch

from baselines.pvd_tex import PvdTex
from eval.paper import TABLE1_ORDER, TABLE2_ORDER, load_published
from eval.protocol import protocol_from_config
from eval.schema import parse_metrics
from harness import registry
from harness import report_figures as rf
from harness.plan import calibration_sets, check_config, describe_plan, plan_sample_sets
from harness.registry import (
    METHODS,
    MethodSpec,
    RegistryError,
    ablation_pairs,
    get_method,
    label_of,
    load_run_config,
    register,
    resolve_bench,
    role_of,
)
from harness.report_lpips import table3
from harness.report_tables import table1, table2
from pointuv.config import Config, load_config
from pointuv.methods.base import Method
from pointuv.methods.pointuv import PointUV
from tests.locations import FIXTURES
from tests.micro_run import MICRO

FIXTURE = FIXTURES / "synthetic_metrics.json"


def _metrics_with(extra: dict[str, str]):
    """The synthetic metrics file plus a copy of pvd-tex's results under each new name."""
    data = json.loads(FIXTURE.read_text())
    for name, source in extra.items():
        data["methods"][name] = copy.deepcopy(data["methods"][source])
    return parse_metrics(data)


def _rows(table) -> list[str]:
    return list(table.wide["method"])


def test_a_registered_method_appears_in_its_table_without_report_edits(monkeypatch):
    monkeypatch.setitem(METHODS, "dummy-gan", MethodSpec(PvdTex, "a dummy comparison", "Dummy GAN"))
    monkeypatch.setitem(
        METHODS,
        "pointuv-dummy",
        MethodSpec(
            PointUV,
            "a dummy ablation",
            "w/o dummy",
            "ablation",
            {"fine.p_hybrid": 0.5},
            ablation_of="pointuv",
            ablates="dummy",
        ),
    )
    m = _metrics_with({"dummy-gan": "pvd-tex", "pointuv-dummy": "pointuv"})
    pub = load_published()
    t1, t2 = table1(m, pub), table2(m, pub)
    # comparison -> Table 1 only, after the paper's rows; ablation -> Table 2 only, after its rows
    assert _rows(t1)[-1] == "Dummy GAN" and "w/o dummy" not in _rows(t1)
    assert _rows(t2)[-1] == "w/o dummy" and "Dummy GAN" not in _rows(t2)
    # its numbers are the measured ones (copied from pvd-tex's)
    row = t1.wide[t1.wide["method"] == "Dummy GAN"].iloc[0]
    assert row["chair FID"] == t1.wide[t1.wide["method"] == "PVD-Tex"].iloc[0]["chair FID"]
    assert rf.method_label("dummy-gan") == "Dummy GAN"
    assert ("pointuv", "pointuv-dummy") in ablation_pairs("dummy")
    # and the variant is the registered class under its overrides
    assert get_method("pointuv-dummy", Config()).cfg.fine.p_hybrid == 0.5


def test_table_membership_comes_from_roles():
    m = _metrics_with({})
    pub = load_published()
    t1, t2 = table1(m, pub), table2(m, pub)
    measured = set(m.methods)
    expect1 = [label_of(k) for k in TABLE1_ORDER if k in measured or role_of(k) == "reference"]
    expect2 = [label_of(k, "ablation") for k in TABLE2_ORDER if k in measured]
    assert _rows(t1) == expect1 and _rows(t2) == expect2
    # Point-UV is "ours" in the ablation table; UV diffusion is "w/o coarse stage" there
    assert "Point-UV (ours)" in _rows(t1) and "ours" in _rows(t2)
    assert "UV diffusion" in _rows(t1) and "w/o coarse stage" in _rows(t2)
    assert "Texturify" in _rows(t1) and role_of("texturify") == "reference"


def test_unregistered_methods_count_as_comparisons():
    assert role_of("from-an-older-run") == "comparison" and label_of("from-an-older-run") == "from-an-older-run"


def test_style_pair_is_read_from_the_registry():
    assert ablation_pairs(rf.STYLE_GUIDANCE) == [("pointuv", "pointuv-no-style")]
    assert rf.style_pair(_metrics_with({})) == ("pointuv", "pointuv-no-style")


def test_registry_lines_are_consistent():
    with pytest.raises(ValueError, match="method role 'baseline': expected one of comparison, ablation, reference"):
        MethodSpec(PointUV, "d", "L", role="baseline")
    with pytest.raises(ValueError, match="reference row has no target"):
        MethodSpec(None, "d", "L")
    for name, spec in METHODS.items():
        assert spec.role != "reference" and spec.label, name
        if spec.ablation_of is not None:
            assert spec.ablation_of in METHODS, name
    assert all(s.role == "reference" for s in registry.REFERENCES.values())


@pytest.mark.parametrize("name", list(METHODS))
def test_declared_sampling_knobs_match_sample_signature(name):
    """SAMPLING_KNOBS is the declaration the harness reads; it must be what `sample` accepts."""
    method = get_method(name, Config())
    params = inspect.signature(method.sample).parameters
    accepted = tuple(n for n in params if n not in ("self", "models", "shapes", "seeds", "progress"))
    assert tuple(sorted(method.SAMPLING_KNOBS)) == tuple(sorted(accepted))


# --------------------------------------------------------------------------- a new benchmarked method


class DummyMethod(Method):
    """A method with no stage to train: every texture mid-grey (the whole of a method file)."""

    SAMPLING_KNOBS = ()

    def stages(self):
        return []

    def build_model(self, stage):
        self.check_stage(stage)

    def training_loss(self, stage, model, batch, generators):
        self.check_stage(stage)

    def sample(self, models, shapes, seeds, progress=False):
        return [torch.full((3, s.resolution, s.resolution), 0.5) for s in shapes]


@pytest.fixture
def dummy():
    """The registry line of the new method, removed again after the test."""
    register("dummy", MethodSpec(DummyMethod, "a dummy benchmarked method", "Dummy", bench=True, table3=True))
    yield "dummy"
    del METHODS["dummy"]


def test_a_benchmarked_method_is_its_file_one_registry_line_and_its_config(dummy):
    """Nothing else is edited: no list in pointuv/config.py, the report or the tests names it."""
    cfg = load_run_config(MICRO, ["methods.dummy={}"])  # its config section (no options here)
    assert cfg.bench.methods[-1] == dummy and dummy in cfg.bench.lpips_methods
    m = get_method(dummy, cfg)
    assert isinstance(m, DummyMethod) and m.variant == dummy and m.stages() == []
    # the bench plan: checked, sampled eval.lpips_samples times per shape (LPIPS: Table 3), described
    check_config(cfg, protocol_from_config(cfg.eval))
    sets, _ = plan_sample_sets(cfg, lambda n: get_method(n, cfg))
    mine = [s for s in sets if s.method == dummy]
    assert [(s.name, s.samples) for s in mine] == [(dummy, cfg.eval.lpips_samples)]
    assert all(s.samples == mine[0].samples for s in calibration_sets(cfg))
    plan = describe_plan(cfg, lambda n: get_method(n, cfg), {})
    assert f", {dummy} x{cfg.eval.lpips_samples}," in next(line for line in plan if "sample sets" in line)
    # the tables: a comparison row of Table 1 (after the paper's rows) and a row of Table 3
    m = _metrics_with({dummy: "pointuv"})
    pub = load_published()
    assert _rows(table1(m, pub))[-1] == "Dummy" and "Dummy" not in _rows(table2(m, pub))
    t3 = table3(m, pub)
    row = t3.wide[t3.wide["method"] == "Dummy"].iloc[0]
    assert row["LPIPS"] == t3.wide[t3.wide["method"] == label_of("pointuv")].iloc[0]["LPIPS"]
    # a config that lists the methods itself keeps its lists
    own = load_run_config(MICRO, ["bench.methods=[pointuv]", "bench.lpips_methods=[]"])
    assert (own.bench.methods, own.bench.lpips_methods) == (["pointuv"], [])


def test_default_lists_are_the_registry_lines():
    raw = load_config(MICRO)
    assert raw.bench.methods is None and raw.bench.lpips_methods is None  # config.py names no method
    cfg = resolve_bench(raw)
    assert cfg.bench.methods == [n for n, s in METHODS.items() if s.bench]
    assert cfg.bench.lpips_methods == sorted(n for n, s in METHODS.items() if s.table3)
    assert resolve_bench(cfg) is cfg
    assert set(cfg.bench.lpips_methods) <= set(cfg.bench.methods)


def test_the_registry_refuses_bad_lines(monkeypatch):
    with pytest.raises(RegistryError, match="target <class 'pathlib.Path'> is not a pointuv.methods.base.Method"):
        MethodSpec(Path, "a class that is no Method")
    with pytest.raises(RegistryError, match="is not a pointuv.methods.base.Method"):
        MethodSpec("pointuv.methods.pointuv:PointUV", "a name, not the class")
    with pytest.raises(RegistryError, match="registered already"):
        register("pointuv", MethodSpec(PointUV, "again"))
    with pytest.raises(RegistryError, match="lower-case words joined by '-'"):
        register("Point UV", MethodSpec(PointUV, "bad name"))
    with pytest.raises(RegistryError, match="ablation_of 'nope' is not a registered method"):
        register(
            "nope-ablation",
            MethodSpec(PointUV, "d", role="ablation", ablation_of="nope", ablates="x"),
        )
    with pytest.raises(RegistryError, match="needs a one-line description"):
        MethodSpec(PointUV, " ")
    with pytest.raises(RegistryError, match="table3 without bench"):
        MethodSpec(PointUV, "d", table3=True)
    with pytest.raises(RegistryError, match="no implementation to benchmark"):
        MethodSpec(None, "d", role="reference", bench=True)
    assert "nope-ablation" not in METHODS and "Point UV" not in METHODS
