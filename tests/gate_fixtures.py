"""The synthetic baseline metrics file the gate's tests compare against (tests/fixtures), and
the paired differences they hand to `harness.regress.compare`."""

from __future__ import annotations

import copy
import json

from eval.schema import parse_metrics
from tests.locations import FIXTURES

FIXTURE = FIXTURES / "synthetic_metrics.json"


def synthetic_baseline():
    """The synthetic metrics file (`eval.schema.MetricsFile`) the gate's tests take as baseline."""
    return parse_metrics(json.loads(FIXTURE.read_text()))


def shifted(res, metric: str, category: str, delta: float):
    res = copy.deepcopy(res)
    est = getattr(res.categories[category], metric)
    est.value += delta
    return res


def delta(value, lower, upper):
    from eval.bootstrap import Delta, Interval

    return Delta(value, Interval(lower, upper, value, 1.0, 100, 0.95, 0), lower, upper)
