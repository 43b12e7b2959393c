"""The diagnostics in metrics.json, the gate and Table 1b: schema round trip and version-1
reading, per-diagnostic gate rows (direction, margin, family-wise level, exact sign-flip p),
"not defined" in the table."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from eval.diagnostics import DIAGNOSTICS
from eval.schema import Diagnostic, MethodResult, SchemaError, StyleRecord, parse_metrics, to_json
from harness.regress import Tolerance, compare, diagnostic_tests, gate_table

FIXTURE = Path(__file__).parent / "fixtures" / "synthetic_metrics.json"
IDS = [f"chair/chair_{i:03d}" for i in range(8)]
BASE = {
    "seam_jump": 0.03,
    "gt_detail": 0.2,
    "gt_colour": 2.0,
    "part_colour": 0.01,
    "detail_energy": 0.9,
    "style_match": 0.5,
}


def _result(shift: dict[str, float] | None = None, drop: tuple[str, ...] = ()) -> MethodResult:
    shift = shift or {}
    diags = {}
    for k, better in DIAGNOSTICS.items():
        if k in drop:
            continue
        per = {sid: BASE[k] + 0.001 * i + shift.get(k, 0.0) for i, sid in enumerate(IDS)}
        diags[k] = Diagnostic(sum(per.values()) / len(per), per, better, len(per), 1)
    return MethodResult("x", {}, {}, {}, diagnostics=diags)


def _rows(base, cand, tol=Tolerance(resamples=1000)):
    rows = compare(base, cand, tol, DIAGNOSTICS, diagnostics=diagnostic_tests(base, cand, tol))
    return {r.metric: r for r in rows}


def test_identical_diagnostics_pass_with_p_one():
    rows = _rows(_result(), _result())
    assert set(rows) == set(DIAGNOSTICS)
    assert all(r.p_value == 1.0 and not r.worse for r in rows.values())


def test_each_diagnostic_is_flagged_in_its_worse_direction_only():
    # 8 meshes: 256 swap patterns, all enumerated; a shift on every mesh gives its own p = 1/256.
    # The unchanged rows' per-mesh excess is -margin on every mesh, whose null is largest at the
    # pattern that swaps every mesh: the family-wise p counts that pattern too, 2/256.
    worse = {
        "seam_jump": +0.02,
        "gt_detail": +0.2,
        "gt_colour": +1.0,
        "part_colour": +0.02,
        "detail_energy": -0.2,
        "style_match": -0.25,
    }
    for k, d in worse.items():
        rows = _rows(_result(), _result({k: d}))
        assert rows[k].worse and rows[k].p_raw == pytest.approx(1 / 256), k
        assert rows[k].p_value == pytest.approx(2 / 256), k
        assert not any(r.worse for m, r in rows.items() if m != k)
        better = _rows(_result(), _result({k: -d}))[k]
        assert not better.worse and better.p_value == 1.0


def test_diagnostic_margin_and_family_level():
    tol = Tolerance(resamples=1000)
    rows = _rows(_result(), _result({"seam_jump": 0.9 * tol.margin("seam_jump")}))
    assert not rows["seam_jump"].worse  # within its margin on every mesh
    assert all(r.level == tol.level and r.p_value >= r.p_raw for r in rows.values())
    # 4 meshes: the smallest p is 1/16 > 0.05: the gate cannot flag a diagnostic there
    short = [
        MethodResult(
            "x",
            {},
            {},
            {},
            diagnostics={
                k: Diagnostic(v.value, dict(list(v.per_shape.items())[:4]), v.better, 4, 1)
                for k, v in r.diagnostics.items()
            },
        )
        for r in (_result(), _result({"seam_jump": 0.05}))
    ]
    assert not _rows(*short)["seam_jump"].worse


def test_missing_or_undefined_diagnostics():
    rows = compare(_result(), _result(drop=("part_colour",)), Tolerance(), DIAGNOSTICS)
    assert "part_colour" not in {r.metric for r in rows} and not any(r.worse for r in rows)
    assert [(u.metric, u.reason) for u in rows.untested] == [
        ("part_colour", "absent from the candidate (measured in the baseline only)")
    ]
    both = compare(_result(drop=("style_match",)), _result(drop=("style_match",)), Tolerance(), DIAGNOSTICS)
    assert both.untested[0].reason.startswith("absent from both files (a toy-set row")
    cand = _result({"seam_jump": 0.02})
    cand.diagnostics["seam_jump"].per_shape[IDS[0]] = None  # not defined on one mesh
    base, c = _result(), cand
    d, t = diagnostic_tests(base, c, Tolerance())["seam_jump"]
    assert t.p == pytest.approx(1 / 128)  # 7 common meshes, on their columns of the 8 meshes' 256 patterns
    table = gate_table(list(_rows(base, c).values()))
    assert "seam jump (>= GT's) (diagnostic)" in set(table["metric"]) and "WORSE" in set(table["verdict"])
    assert set(table["better"]) == {"lower", "higher"}


def test_noisy_detail_energy_is_worse_and_the_gt_ratio_best():
    # noise raises the ratio above 1: read as |ln ratio| it is worse, not an improvement
    base = _result({"detail_energy": 0.1})  # 1.0 .. 1.007: at the GT's detail
    rows = _rows(base, _result({"detail_energy": 0.6}))  # 1.5: noisy
    assert rows["detail_energy"].worse and rows["detail_energy"].candidate.value > rows["detail_energy"].baseline.value
    assert not _rows(_result({"detail_energy": 0.6}), base)["detail_energy"].worse


def _with_gt_seams(res: MethodResult, gt: float) -> MethodResult:
    rec = res.diagnostics["seam_jump"]
    rec.gt_per_shape = {i: gt for i in rec.per_shape}
    return res


def test_seam_jump_below_the_gt_reads_as_the_gt():
    # the baseline sits at the GT's seam jump; a blurred candidate halves it: no credit, the row reads equal
    base = _with_gt_seams(_result(), 0.04)
    blur = _with_gt_seams(_result({"seam_jump": -0.02}), 0.04)
    row = _rows(base, blur)["seam_jump"]
    assert row.gt == pytest.approx(0.04) and row.baseline.value == pytest.approx(0.04)
    assert row.candidate.value == pytest.approx(0.04) and row.delta.value == 0.0 and not row.worse
    worse = _with_gt_seams(_result({"seam_jump": +0.03}), 0.04)
    assert _rows(base, worse)["seam_jump"].worse
    assert "GT" in gate_table([row]).columns


def _with_diagnostics():
    m = parse_metrics(json.loads(FIXTURE.read_text()))
    ids = [i for v in m.dataset.test_ids.values() for i in v]
    for j, (name, res) in enumerate(m.methods.items()):
        per = {sid: 0.02 + 0.01 * j + 0.001 * i for i, sid in enumerate(ids)}
        res.diagnostics = {
            "seam_jump": Diagnostic(sum(per.values()) / len(per), per, "lower", len(per), 1),
            "part_colour": Diagnostic(None, {sid: None for sid in ids}, "lower", 0, 1),
        }
        res.style = StyleRecord({ids[0]: ["white"]}, {"white": 1.0}, {"white": 0.5, "red": 0.5}, 0.5, 0.0, 1)
    return m


def test_schema_round_trip_and_version_one_reads_without_diagnostics():
    m = _with_diagnostics()
    back = parse_metrics(json.loads(json.dumps(to_json(m))))
    assert (
        back.methods["pointuv"].diagnostics["seam_jump"].per_shape
        == m.methods["pointuv"].diagnostics["seam_jump"].per_shape
    )
    assert back.methods["pointuv"].diagnostics["part_colour"].value is None
    old = json.loads(FIXTURE.read_text())
    old["schema_version"] = 1
    assert parse_metrics(old).methods["pointuv"].diagnostics == {}
    bad = to_json(m)
    bad["methods"]["pointuv"]["diagnostics"]["seam_jump"]["per_shape"]["chair/chair_000"] = float("nan")
    with pytest.raises(SchemaError, match="diagnostics.seam_jump: a value is not finite"):
        parse_metrics(bad)


def test_table_1b_prints_not_defined_and_paired_p():
    from harness.report_diagnostics import diagnostics_table

    m = _with_diagnostics()
    t = diagnostics_table(m)
    text = t.wide.to_string()
    assert "nan" not in text.lower()
    row = t.wide[t.wide["method"] == t.wide["method"].iloc[1]].iloc[0]
    assert row["part colour (lower better)"] == "not defined"
    assert "seam jump (lower better)" in t.wide.columns
    # every mesh is 0.01 above Point-UV (or below): the sign-flip p is the exact floor 2 / 2^6
    assert row["seam jump vs Point-UV: Δ, p"].startswith(("+0.0100", "-0.0100"))
    assert "0.031" in row["seam jump vs Point-UV: Δ, p"]
    assert any("seam jump:" in n for n in t.notes) and any("rare-style recall" in n for n in t.notes)
    m1 = copy.deepcopy(m)
    for r in m1.methods.values():
        r.diagnostics, r.style = {}, None
    assert diagnostics_table(m1) is None


def test_set_metric_rows_flag_a_candidate_off_the_real_distribution():
    """Precision / recall / density / coverage rows: features far from the real ones lose all
    four (p at the exact floor 1/256 over 8 meshes); the baseline's own rows pass."""
    import numpy as np

    from eval.feature_sets import FeatureSet
    from eval.schema import SetMetric
    from harness.regress import set_metric_tests

    rng = np.random.default_rng(0)
    groups = np.repeat(np.array(IDS), 4)
    views = np.tile(np.arange(4), len(IDS))

    def fs(x):
        return FeatureSet(x, groups, views, np.zeros(len(x), np.int64))

    real, base = fs(rng.normal(size=(32, 8))), fs(rng.normal(size=(32, 8)))
    far = fs(rng.normal(size=(32, 8)) + 6.0)
    tol = Tolerance(resamples=1000)
    same = set_metric_tests(real, base, base, IDS, tol)
    assert all(t.p == 1.0 for _, t in same.values())
    worse = set_metric_tests(real, far, base, IDS, tol)
    assert all(t.p == pytest.approx(1 / 256) for _, t in worse.values())
    b = MethodResult("x", {}, {}, {}, set_metrics={k: SetMetric(0.9, "higher", 8, 32, 32) for k in worse})
    c = MethodResult("x", {}, {}, {}, set_metrics={k: SetMetric(0.0, "higher", 8, 32, 32) for k in worse})
    rows = compare(b, c, tol, list(worse), diagnostics=worse)
    assert len(rows) == 4 and all(r.worse for r in rows)
