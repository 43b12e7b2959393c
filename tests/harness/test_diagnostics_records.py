"""The diagnostics in metrics.json and Table 1b: schema round trip and version-1 reading, "not
defined" and the paired p in the table. The gate's diagnostic rows: tests/harness/test_gate.py."""

from __future__ import annotations

import copy
import json

import pytest

from eval.schema import Diagnostic, SchemaError, StyleRecord, parse_metrics, to_json
from tests.gate_fixtures import FIXTURE, synthetic_baseline


def _with_diagnostics():
    m = synthetic_baseline()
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
