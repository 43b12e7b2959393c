"""The metrics file states how to read it: which direction is better, and that KID is stored
unscaled with the tables' x 10^2 scale (`eval.schema.Conventions`)."""

from __future__ import annotations

import json

import pytest

from eval.paper import KID_SCALE
from eval.schema import BETTER, KID_TABLE_SCALE, SchemaError, parse_metrics, to_json
from harness.regress import DIRECTION
from tests.locations import FIXTURES

FIXTURE = FIXTURES / "synthetic_metrics.json"


def test_every_file_says_which_direction_is_better_and_the_kid_scale():
    raw = json.loads(FIXTURE.read_text())
    assert "conventions" not in raw  # a file written before the field: defaults apply
    m = parse_metrics(raw)
    c = to_json(m)["conventions"]
    assert {k: c["better"][k] for k in ("fid", "kid", "lpips")} == {"fid": "lower", "kid": "lower", "lpips": "higher"}
    assert c["better"] == BETTER and c["kid_stored"] == "unscaled"  # the diagnostics' directions too
    assert c["kid_table_scale"] == KID_TABLE_SCALE == KID_SCALE == 100.0
    # the gate's direction is the schema's; a "nearer 1" ratio is gated as |ln ratio|, lower is better
    gated = {k: ("lower" if b == "nearer 1" else b) for k, b in BETTER.items()}
    assert {k: ("lower" if v > 0 else "higher") for k, v in DIRECTION.items()} == gated
    assert [k for k, b in BETTER.items() if b == "nearer 1"] == ["detail_energy"]
    assert parse_metrics(json.loads(json.dumps(to_json(m)))).conventions == m.conventions


def test_conventions_are_checked():
    raw = json.loads(FIXTURE.read_text())
    raw["conventions"] = {"better": {"fid": "sideways"}}
    with pytest.raises(SchemaError, match=r"conventions\.better"):
        parse_metrics(raw)
    raw["conventions"] = {"kid_stored": "x100"}
    with pytest.raises(SchemaError, match=r"conventions\.kid_stored"):
        parse_metrics(raw)
