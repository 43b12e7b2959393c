"""Family-wise p-values of the gate's sign-flip rows (`eval.bootstrap.family_p_values`):
against a direct min-P computation, its limits (one test, identical tests), the shared
patterns' subsets, and its false-alarm rate under exchangeability."""

from __future__ import annotations

import numpy as np
import pytest

from eval.bootstrap import MarginTest, SharedPatterns, family_p_values, sign_flip_mean

IDS = [f"m{i}" for i in range(8)]


def _tests(diffs: dict[str, np.ndarray], patterns: SharedPatterns, margin: float = 0.0) -> dict:
    """key -> MarginTest of the per-mesh differences `diffs[key]` (over IDS)."""
    out = {}
    for k, d in diffs.items():
        t = sign_flip_mean(dict(zip(IDS, d)), dict.fromkeys(IDS, 0.0), patterns=patterns)
        out[k] = MarginTest(t, margin, patterns)
    return out


def _direct_min_p(tests: dict) -> dict:
    """Single-step min-P written out pattern by pattern, loops only."""
    nulls = {k: list(t.test.null) for k, t in tests.items()}
    n = len(next(iter(nulls.values())))
    exact = next(iter(tests.values())).test.exact

    def share(hits: int) -> float:
        return hits / n if exact else (1 + hits) / (1 + n)

    min_q = []
    for b in range(n):
        qs = []
        for null in nulls.values():
            x = null[b]
            qs.append(share(sum(1 for y in null if y >= x - 1e-12 * max(1.0, abs(x)))))
        min_q.append(min(qs))
    return {k: max(t.p, share(sum(1 for q in min_q if q <= t.p + 1e-12))) for k, t in tests.items()}


@pytest.mark.parametrize("n_perm", [1000, 100])  # 2^8 = 256 patterns: all (exact), or 100 drawn
def test_matches_the_direct_computation(n_perm):
    rng = np.random.default_rng(0)
    patterns = SharedPatterns.draw(IDS, n_perm, seed=3)
    assert patterns.exact == (n_perm >= 256)
    diffs = {
        "a": rng.normal(size=8) + 0.8,
        "b": rng.normal(size=8),
        "c": rng.normal(size=8) - 0.3,
    }
    tests = _tests(diffs, patterns, margin=0.1)
    got, want = family_p_values(tests), _direct_min_p(tests)
    assert got.keys() == want.keys()
    for k in got:
        assert got[k] == pytest.approx(want[k], abs=1e-15)
        assert got[k] >= tests[k].p


def test_one_test_keeps_its_own_p_and_identical_tests_cost_nothing():
    """Perfectly dependent rows (the same statistic twice) are one test: no 1/k penalty."""
    rng = np.random.default_rng(1)
    patterns = SharedPatterns.draw(IDS, 1000, 0)
    d = rng.normal(size=8) + 1.0
    one = _tests({"a": d}, patterns)
    assert family_p_values(one)["a"] == one["a"].p
    twice = _tests({"a": d, "b": d.copy()}, patterns)
    assert family_p_values(twice) == {"a": one["a"].p, "b": one["a"].p}


def test_subsets_of_shared_patterns_stay_exact():
    """A test over 5 of the 8 meshes, on the 8 meshes' 256 patterns, gives the p of its own 32."""
    patterns = SharedPatterns.draw(IDS, 1000, 0)
    sub = IDS[:5]
    a = dict(zip(sub, [0.3, 0.1, 0.5, -0.05, 0.2]))
    zero = dict.fromkeys(sub, 0.0)
    shared = sign_flip_mean(a, zero, patterns=patterns)
    own = sign_flip_mean(a, zero, n_perm=1000)
    assert shared.exact and own.exact and len(shared.null) == 256 and len(own.null) == 32
    assert shared.p_worse() == pytest.approx(own.p_worse())
    with pytest.raises(ValueError, match="do not cover mesh"):
        patterns.over(["m0", "elsewhere"])


def test_tests_on_other_patterns_are_refused():
    rng = np.random.default_rng(2)
    p1, p2 = SharedPatterns.draw(IDS, 100, 0), SharedPatterns.draw(IDS, 100, 1)
    tests = {**_tests({"a": rng.normal(size=8)}, p1), **_tests({"b": rng.normal(size=8)}, p2)}
    with pytest.raises(ValueError, match="same swap patterns"):
        family_p_values(tests)


def test_false_alarm_rate_of_the_family_is_the_level():
    """Six independent null rows over 8 meshes (exact patterns): any own p < 0.05 happens in
    about 1 - 0.95^6 = 26 % of trials; any family-wise p < 0.05 in at most 5 % (binomial 3 sigma
    over 400 trials: 8.3 %)."""
    rng = np.random.default_rng(4)
    patterns = SharedPatterns.draw(IDS, 1000, 0)
    trials, own, family = 400, 0, 0
    for _ in range(trials):
        tests = _tests({k: rng.normal(size=8) for k in "abcdef"}, patterns)
        own += any(t.p < 0.05 for t in tests.values())
        family += any(p < 0.05 for p in family_p_values(tests).values())
    assert own / trials > 0.15
    assert family / trials <= 0.05 + 3 * np.sqrt(0.05 * 0.95 / trials)
