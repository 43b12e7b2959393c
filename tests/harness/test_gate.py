"""The regression gate's tests, row by row (`harness.regress`): its settings (`Tolerance`, the
`gate:` config section); the sign-flip tests of the FID / KID rows on real features and the
family-wise level they share; the per-mesh diagnostics' sign-flip rows (direction, margin,
meshes where a value is not defined); the set metrics' rows (precision ... coverage); the SWD
row on a run's render PNGs. The gate's flow, its table and its refusals: tests/harness/test_regress.py."""

from __future__ import annotations

import numpy as np
import pytest

from eval.api import fake_features, real_features
from eval.bootstrap import MarginTest, SharedPatterns, SignFlip
from eval.calibration import CalibrationTextures, blend_towards, oracle_protocol
from eval.diagnostics import DIAGNOSTICS, PRDC_METRICS
from eval.feature_sets import FeatureSet
from eval.protocol import get_protocol
from eval.schema import Diagnostic, Estimate, MethodResult, SetMetric
from harness.paired import paired_deltas
from harness.regress import (
    DIRECTION,
    GateRow,
    Tolerance,
    compare,
    diagnostic_tests,
    family_p,
    gate_table,
    set_metric_tests,
    sign_flip_p_values,
    swd_tests,
)
from harness.swd_sets import render_paths, renders_digest, set_descriptors, swd_gate_test, swd_records
from pointuv.config import DeprecatedKeyWarning, GateConfig, GateMargins, config_from_mapping
from pointuv.io import save_png
from tests.gate_fixtures import delta, shifted, synthetic_baseline
from tests.swd_fixtures import IDS as SWD_IDS
from tests.swd_fixtures import VIEWS, striped_views, toy_run, write_renders

IDS = [f"chair/chair_{i:03d}" for i in range(8)]
BASE = {
    "seam_jump": 0.03,
    "gt_detail": 0.2,
    "gt_colour": 2.0,
    "part_colour": 0.01,
    "detail_energy": 0.9,
    "style_match": 0.5,
}


@pytest.fixture()
def baseline():
    return synthetic_baseline()


@pytest.fixture
def run(tmp_path):
    return toy_run(tmp_path)


# --------------------------------------------------------------------------- settings


def test_tolerance_is_the_gate_config_section():
    """`Tolerance.from_config` reads the `gate:` section whole: margins, level, resamples, sigma
    (`--sigma` overriding it) and the bootstrap seed it is given."""
    gate = GateConfig(level=0.9, resamples=50, sigma=2.0, margins=GateMargins(fid=0.5))
    tol = Tolerance.from_config(gate, seed=7)
    assert (tol.sigma, tol.level, tol.resamples, tol.seed) == (2.0, 0.9, 50, 7)
    assert (tol.margin("fid"), tol.margin("kid"), tol.margin("coverage")) == (0.5, 0.0005, 0.05)
    assert Tolerance.from_config(gate, sigma=3.0).sigma == 3.0
    assert Tolerance() == Tolerance.from_config(GateConfig())  # the defaults are the config's
    # every gated metric has its margin (precision ... coverage share one)
    assert {m: tol.margin(m) for m in DIRECTION} == {
        m: getattr(gate.margins, "prdc" if m in PRDC_METRICS else m) for m in DIRECTION
    }
    assert Tolerance().with_margins(swd=0.0).margin("swd") == 0.0 and Tolerance().margin("swd") == 0.002


def test_a_config_with_the_old_bench_keys_gates_as_one_with_the_gate_section():
    """`bench.tolerance_abs_fid` ... `bench.gate_level` (the keys before the `gate:` section) give
    the same Tolerance as their new names, from --set and from a file, with a warning naming the
    new key."""
    old = [
        "bench.tolerance_abs_fid=0.3",
        "bench.tolerance_abs_swd=0.01",
        "bench.gate_level=0.9",
        "bench.gate_bootstrap=64",
        "bench.tolerance_sigma=0.5",
    ]
    new = ["gate.margins.fid=0.3", "gate.margins.swd=0.01", "gate.level=0.9", "gate.resamples=64", "gate.sigma=0.5"]
    with pytest.warns(DeprecatedKeyWarning) as caught:
        cfg_old = config_from_mapping({}, old)
    assert [str(w.message).split(" is deprecated: it is ") for w in caught] == [
        [o.split("=")[0], n.split("=")[0] + " now (docs/regression-gate.md)"] for o, n in zip(old, new)
    ]
    assert Tolerance.from_config(cfg_old.gate) == Tolerance.from_config(config_from_mapping({}, new).gate)
    assert Tolerance.from_config(cfg_old.gate) == Tolerance(resamples=64, level=0.9, sigma=0.5).with_margins(
        fid=0.3, swd=0.01
    )


def test_compare_reads_the_gates_resamples_from_a_recorded_config_by_either_name():
    """`pointuv compare` draws the gate's resamples of run A: `gate.resamples`, or the
    `bench.gate_bootstrap` an earlier version recorded, else `eval.bootstrap`."""
    from types import SimpleNamespace

    from harness.paired import gate_resamples

    def run(config):
        return SimpleNamespace(config=config, seeds=SimpleNamespace(bootstrap=3))

    assert gate_resamples(run({"gate": {"resamples": 64}, "eval": {"bootstrap": 200}})) == (64, 3)
    assert gate_resamples(run({"bench": {"gate_bootstrap": 32}, "eval": {"bootstrap": 200}})) == (32, 3)
    assert gate_resamples(run({"eval": {"bootstrap": 200}})) == (200, 3)


# --------------------------------------------------------------------------- FID / KID: sign-flip rows on real features


@pytest.fixture(scope="module")
def gate_features(toy_prepared):
    """Real and generated Inception features of the 6 toy shapes (3 chairs, 3 tables; 2 views,
    128 px). The baseline generator is the oracle row (the GT seen from an independent camera
    draw); the damaged checkpoints give the same renders with the textures blended towards the
    mean texel colour."""

    ds, cfg = toy_prepared
    shapes = ds.shapes()
    protocol = get_protocol(resolution=128, views=2)
    colour = CalibrationTextures(ds.shapes("train")).mean_colour
    sets = {
        f: fake_features(
            shapes,
            {(sh.shape_id, 0): blend_towards(sh.texture_tensor(), colour, f) for sh in shapes},
            oracle_protocol(protocol),
            progress=False,
        )
        for f in (0.0, 1.0)
    }
    test_ids = {}
    for sh in shapes:
        test_ids.setdefault(sh.shape_id.split("/")[0], []).append(sh.shape_id)
    return real_features(shapes, protocol, progress=False), sets, test_ids


def _paired_gate(gate_features, fraction: float):

    real, sets, test_ids = gate_features
    tol = Tolerance(resamples=200, seed=0)  # the bench defaults' margins
    deltas = paired_deltas(real, sets[fraction], sets[0.0], test_ids, None, None, tol.resamples, tol.seed, tol.level)
    return [
        GateRow(cat, metric, Estimate(0.0), Estimate(d.value), tol.margin(metric), d, tol.level)
        for (cat, metric), d in deltas.items()
    ]


def test_paired_gate_passes_an_identical_checkpoint(gate_features):
    rows = _paired_gate(gate_features, 0.0)
    assert {r.category for r in rows} == {"chair", "table", "all"}
    assert all(r.paired and r.delta.value == 0.0 and r.bound == 0.0 and not r.worse for r in rows)


def test_paired_gate_catches_flat_mean_colour_textures(gate_features):
    """Textures blended 100 % towards the mean colour are caught on every FID row. At this N
    (12 images) blends of 10 % and 30 % are not: their FID deltas are within the paired
    interval's noise; benchmarks/gate_power.py measures the power at a larger N."""
    rows = _paired_gate(gate_features, 1.0)
    fid = [r for r in rows if r.metric == "fid"]
    assert len(fid) == 3 and all(r.delta.value > 0 and r.bound > r.allowed and r.worse for r in fid)


def _test_with_p(p: float, n: int = 100):
    """A one-row sign-flip test whose own p-value is `p` (exact, `n` patterns)."""

    null = np.where(np.arange(n) < round(p * n), 1.0, -1.0)
    return MarginTest(SignFlip(0.5, null, True), 0.0, SharedPatterns(("a",), np.zeros((n, 1), np.int64), True))


def test_sign_flip_rule_decides_on_the_p_value(baseline):

    b = baseline.methods["pointuv"]
    c = shifted(b, "fid", "chair", 1.5)
    tol = Tolerance(sigma=100.0).with_margins(fid=1.0)
    pick = lambda rows: next(r for r in rows if (r.category, r.metric) == ("chair", "fid"))  # noqa: E731
    d = {("chair", "fid"): delta(1.5, 1.2, 1.8)}  # the bootstrap bound alone says WORSE
    assert pick(compare(b, c, tol, deltas=d)).worse
    row = pick(compare(b, c, tol, deltas=d, tests={("chair", "fid"): _test_with_p(0.2)}))
    assert row.p_value == row.p_raw == pytest.approx(0.2) and not row.worse  # one test: its own p
    assert pick(compare(b, c, tol, deltas=d, tests={("chair", "fid"): _test_with_p(0.01)})).worse
    table = gate_table(compare(b, c, tol, deltas=d, tests={("chair", "fid"): _test_with_p(0.01)}))
    assert {"p (own)", "p (family-wise)"} <= set(table.columns)
    # identical candidate rows: every swap pattern gives Delta = 0, p = 1 at any margin >= 0

    rng = np.random.default_rng(0)
    ids = {"chair": ["a", "b", "c"], "table": ["d", "e"]}
    g = np.repeat([i for v in ids.values() for i in v], 2)
    fs = lambda x: FeatureSet(x, g, np.tile([0, 1], 5), np.zeros(10, np.int64))  # noqa: E731
    real, base = fs(rng.normal(size=(10, 4))), fs(rng.normal(size=(10, 4)))
    p = sign_flip_p_values(real, base, base, ids, Tolerance(resamples=64))
    assert set(p) == {(c, m) for c in ("chair", "table", "all") for m in ("fid", "kid")} and all(
        v == 1.0 for v in p.values()
    )
    # flat (mean-colour-like) candidate rows far from the real set: caught on "all" at 5 meshes (32 patterns)
    worse = fs(np.full((10, 4), 5.0) + rng.normal(scale=0.01, size=(10, 4)))
    assert sign_flip_p_values(real, worse, base, ids, Tolerance(resamples=64))[("all", "fid")] <= 1 / 32


def test_the_gate_splits_its_level_between_the_fid_kid_rows_and_the_diagnostics():
    """One FID row and one diagnostic row: each its family's only row, so its family-wise p
    is twice its own (Bonferroni over the two families); a family on its own keeps its p."""

    ids = [f"chair/c{i}" for i in range(4)]
    tests = {0: _test_with_p(0.02), 1: _test_with_p(0.3)}
    assert family_p(tests, {0: "fid", 1: "seam_jump"}) == pytest.approx({0: 0.04, 1: 0.6})
    # one family: min-P of two rows on the same 100 patterns, whose nulls are nested
    assert family_p(tests, {0: "fid", 1: "kid"}) == pytest.approx({0: 0.02, 1: 0.3})
    b = MethodResult(
        "x", {}, {}, {}, diagnostics={"seam_jump": Diagnostic(0.1, dict.fromkeys(ids, 0.1), "lower", 4, 1)}
    )
    c = MethodResult(
        "x", {}, {}, {}, diagnostics={"seam_jump": Diagnostic(0.2, dict.fromkeys(ids, 0.2), "lower", 4, 1)}
    )
    (row,) = compare(b, c, Tolerance(), ["seam_jump"], diagnostics={"seam_jump": (None, _test_with_p(0.03))})
    assert row.p_value == pytest.approx(0.03) and row.worse


def test_a_p_value_at_exactly_one_minus_the_level_is_not_worse():
    b = Estimate(10.0)
    at = GateRow("all", "fid", b, Estimate(11.0), 1.0, None, 0.95, p_value=0.05, p_raw=0.05)
    below = GateRow("all", "fid", b, Estimate(11.0), 1.0, None, 0.95, p_value=0.0499, p_raw=0.0499)
    assert not at.worse and below.worse


# --------------------------------------------------------------------------- diagnostics and set metrics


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


def test_set_metric_rows_flag_a_candidate_off_the_real_distribution():
    """Precision / recall / density / coverage rows: features far from the real ones lose all
    four (p at the exact floor 1/256 over 8 meshes); the baseline's own rows pass."""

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


# --------------------------------------------------------------------------- SWD of the renders


def test_gate_row_flags_blur_and_not_itself(run, tmp_path):
    real = set_descriptors(run, "real", SWD_IDS, VIEWS, None)
    base, blur = (set_descriptors(run, k, SWD_IDS, VIEWS, 1) for k in ("pointuv", "blurry"))
    patterns = Tolerance(resamples=100).patterns(SWD_IDS)
    delta, t = swd_gate_test(real, blur, base, 0.0, patterns)
    assert delta > 0 and t.p == pytest.approx(1 / 16)
    same, t_same = swd_gate_test(real, base, base, 0.0, patterns)
    assert (same, t_same.p) == (0.0, 1.0)
    # a margin above the damage: not worse beyond it
    assert swd_gate_test(real, blur, base, 2 * delta, patterns)[1].p > 0.5


def test_swd_tests_read_the_runs_and_refuse_changed_baseline_renders(run, tmp_path):
    # the candidate run: the blurry set under the method's name
    cand = tmp_path / "cand"
    write_renders(cand, "real", 0, real=True)
    write_renders(cand, "pointuv", 10, blur=1.5)
    real = set_descriptors(run, "real", SWD_IDS, VIEWS, None)
    base_rec = swd_records(
        real,
        {"pointuv": set_descriptors(run, "pointuv", SWD_IDS, VIEWS, 1)},
        n_perm=10,
        seed=0,
        digests={"pointuv": renders_digest(run, "pointuv", SWD_IDS, VIEWS, 1)},
    )["pointuv"]
    baseline = MethodResult("x", {}, {}, {}, set_metrics={"swd": base_rec})
    tol = Tolerance(resamples=100).with_margins(swd=0.0)
    got = swd_tests(cand, cand, run, "pointuv", baseline, SWD_IDS, VIEWS, 1, tol)
    assert got["swd"][1].p == pytest.approx(1 / 16)
    cand_res = MethodResult(
        "x",
        {},
        {},
        {},
        set_metrics={
            "swd": swd_records(
                real, {"pointuv": set_descriptors(cand, "pointuv", SWD_IDS, VIEWS, 1)}, n_perm=10, seed=0
            )["pointuv"]
        },
    )
    rows = compare(baseline, cand_res, tol, ["swd"], diagnostics=got)
    # decided on its sign-flip p: every one of the 16 patterns of 4 meshes puts the blurry set
    # on top, the smallest p 4 meshes allow, which is above 0.05: tested, and not flagged at this N
    assert [r.metric for r in rows] == ["swd"] and rows[0].excess > 0
    assert rows[0].p_value == pytest.approx(1 / 16) and not rows[0].worse
    # the baseline's renders changed since its SWD was measured: no paired p (point difference)
    save_png(render_paths(run, "pointuv", SWD_IDS[0], VIEWS, 0)[0], striped_views(50)[0])
    assert swd_tests(cand, cand, run, "pointuv", baseline, SWD_IDS, VIEWS, 1, tol) == {"swd": (None, None)}
    # renders missing: the same
    assert swd_tests(cand, cand, tmp_path / "nowhere", "pointuv", baseline, SWD_IDS, VIEWS, 1, tol) == {
        "swd": (None, None)
    }
