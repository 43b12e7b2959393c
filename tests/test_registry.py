"""Method metadata lives in the registry: a new method's label and role put it in the right
table with no report edit; the registry's lines are consistent with their classes."""
from __future__ import annotations

import copy
import inspect
import json
from pathlib import Path

import pytest

from harness import report as rp
from harness import report_figures as rf
from eval.paper import load_published
from eval.schema import parse_metrics
from pointuv.config import Config
from pointuv.methods import registry
from pointuv.methods.registry import METHODS, MethodSpec, ablation_pairs, get_method, label_of, role_of

FIXTURE = Path(__file__).parent / "fixtures" / "synthetic_metrics.json"


def _metrics_with(extra: dict[str, str]):
    """The synthetic metrics file plus a copy of pvd-tex's results under each new name."""
    data = json.loads(FIXTURE.read_text())
    for name, source in extra.items():
        data["methods"][name] = copy.deepcopy(data["methods"][source])
    return parse_metrics(data)


def _rows(table) -> list[str]:
    return list(table.wide["method"])


def test_a_registered_method_appears_in_its_table_without_report_edits(monkeypatch):
    monkeypatch.setitem(METHODS, "dummy-gan", MethodSpec("baselines.pvd_tex:PvdTex", "a dummy comparison", "Dummy GAN"))
    monkeypatch.setitem(METHODS, "pointuv-dummy", MethodSpec(
        "pointuv.methods.pointuv:PointUV", "a dummy ablation", "w/o dummy", "ablation", {"fine.p_hybrid": 0.5},
        ablation_of="pointuv", ablates="dummy"))
    m = _metrics_with({"dummy-gan": "pvd-tex", "pointuv-dummy": "pointuv"})
    pub = load_published()
    t1, t2 = rp.table1(m, pub), rp.table2(m, pub)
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
    t1, t2 = rp.table1(m, pub), rp.table2(m, pub)
    measured = set(m.methods)
    expect1 = [label_of(k) for k in rp.TABLE1_ORDER if k in measured or role_of(k) == "reference"]
    expect2 = [label_of(k, "ablation") for k in rp.TABLE2_ORDER if k in measured]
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
        MethodSpec("x:Y", "d", "L", role="baseline")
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
