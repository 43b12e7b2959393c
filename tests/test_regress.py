"""Regression gate: tolerance arithmetic, verdicts, refusals; both decision rules on real
features (an identical checkpoint passes, flat mean-colour textures are caught); end to end on
the micro run (its own checkpoints pass, and the rows 2 meshes cannot flag are named)."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from eval.schema import Estimate, parse_metrics
from harness.regress import GateRow, RegressError, Tolerance, check_comparable, compare, gate_table, method_entry

FIXTURE = Path(__file__).parent / "fixtures" / "synthetic_metrics.json"


@pytest.fixture()
def baseline():
    return parse_metrics(json.loads(FIXTURE.read_text()))


def _shift(res, metric: str, category: str, delta: float):
    res = copy.deepcopy(res)
    est = getattr(res.categories[category], metric)
    est.value += delta
    return res


def test_identical_candidate_passes(baseline):
    b = baseline.methods["pointuv"]
    rows = compare(b, copy.deepcopy(b), Tolerance(sigma=0.0))
    # one row per (category, fid/kid) plus LPIPS
    assert len(rows) == 2 * len(b.categories) + 1
    assert all(r.excess == 0.0 and not r.worse for r in rows)


def test_unpaired_fallback_tolerance_is_sigma_half_widths_plus_margin(baseline):
    b = baseline.methods["pointuv"]
    est = b.categories["chair"].fid
    hw = 0.5 * (est.ci_high - est.ci_low)
    tol = Tolerance(sigma=1.5).with_margins(fid=0.25)
    assert tol.allowed("fid", est, paired=False) == pytest.approx(1.5 * hw + 0.25)
    assert tol.allowed("fid", est) == 0.25  # paired: the margin alone
    # just inside, just outside
    inside = compare(b, _shift(b, "fid", "chair", 1.5 * hw + 0.24), tol)
    outside = compare(b, _shift(b, "fid", "chair", 1.5 * hw + 0.26), tol)
    pick = lambda rows: next(r for r in rows if (r.category, r.metric) == ("chair", "fid"))  # noqa: E731
    assert not pick(inside).worse and pick(outside).worse
    assert [r for r in outside if r.worse] == [pick(outside)]
    # better (lower FID) never fails, however large
    assert not any(r.worse for r in compare(b, _shift(b, "fid", "chair", -1e6), Tolerance(sigma=0.0)))


def test_lpips_is_worse_when_lower(baseline):
    b = baseline.methods["pointuv"]
    c = copy.deepcopy(b)
    c.lpips.mean.value = b.lpips.mean.value - 10 * b.lpips.mean.half_width
    rows = compare(b, c, Tolerance(sigma=1.0), metrics=["lpips"])
    assert len(rows) == 1 and rows[0].worse and rows[0].excess == pytest.approx(10 * b.lpips.mean.half_width)
    c.lpips.mean.value = b.lpips.mean.value + 1.0  # more diverse: fine
    assert not compare(b, c, Tolerance(), metrics=["lpips"])[0].worse


def test_missing_candidate_metric_is_a_named_skip(baseline):
    b = baseline.methods["pointuv"]
    c = copy.deepcopy(b)
    del c.categories["table"]
    c.lpips = None
    rows = compare(b, c, Tolerance(sigma=100.0), names=("base.json", "cand.json"))
    assert not any(r.worse for r in rows)
    assert {(r.category, r.metric) for r in rows} == {
        (cat, m) for cat in b.categories if cat != "table" for m in ("fid", "kid")
    }
    skipped = {(u.category, u.metric): u.reason for u in rows.untested}
    assert set(skipped) == {("table", "fid"), ("table", "kid"), ("-", "lpips")}
    assert all(r.startswith("absent from cand.json (measured in base.json only)") for r in skipped.values())
    assert (gate_table(rows).candidate == "missing").sum() == 0
    # asked for by name: a clear error instead
    with pytest.raises(RegressError, match=r"--metrics asks for LPIPS: absent from cand.json"):
        compare(b, c, Tolerance(), metrics=["fid", "lpips"], required=["lpips"], names=("base.json", "cand.json"))
    with pytest.raises(RegressError, match="nothing to test"):
        compare(b, c, Tolerance(), metrics=["lpips"])


def test_nan_candidate_fails():
    b = Estimate(1.0, 0.5, 1.5, 10)
    assert GateRow("all", "fid", b, Estimate(float("nan")), 1e9).worse


def test_gate_table_scales_kid(baseline):
    b = baseline.methods["pvd-tex"]
    rows = compare(b, _shift(b, "kid", "all", 0.01), Tolerance(sigma=0.0), metrics=["kid"])
    t = gate_table(rows)
    row = t[t.category == "all"].iloc[0]
    assert row.metric == "KID x1e2" and row.verdict == "WORSE" and row.better == "lower"
    assert row["decided by"] == f"point +1.000 > {row.margin}"
    assert row["cand - base [95% CI]"] == "unpaired"


def test_refusals(baseline):
    with pytest.raises(RegressError, match=r"protocol pointuv-v1 \(checksum 0123456789abcdef\).*pointuv-v2"):
        check_comparable(baseline, "pointuv-v2", "ffff", "base.json")
    with pytest.raises(
        RegressError, match=r"checksum 0123456789abcdef\), but this evaluation uses pointuv-v1 \(checksum beef"
    ):
        check_comparable(baseline, "pointuv-v1", "beef", "base.json")
    check_comparable(baseline, "pointuv-v1", "0123456789abcdef", "base.json")
    with pytest.raises(RegressError, match=r"base.json: no entry for method 'texturify'"):
        method_entry(baseline, "texturify", "base.json")
    with pytest.raises(RegressError, match="unknown metric"):
        compare(baseline.methods["pointuv"], baseline.methods["pointuv"], Tolerance(), metrics=["psnr"])


def test_tolerance_from_config():
    from pointuv.config import GateConfig, GateMargins

    gate = GateConfig(level=0.9, resamples=50, sigma=2.0, margins=GateMargins(fid=0.5))
    tol = Tolerance.from_config(gate, seed=7)
    assert (tol.sigma, tol.margin("fid"), tol.margin("kid"), tol.level, tol.resamples, tol.seed) == (
        2.0,
        0.5,
        0.0005,
        0.9,
        50,
        7,
    )
    assert Tolerance.from_config(gate, sigma=3.0).sigma == 3.0


# --------------------------------------------------------------------------- paired decisions


def _delta(value, lower, upper):
    from eval.bootstrap import Delta, Interval

    return Delta(value, Interval(lower, upper, value, 1.0, 100, 0.95, 0), lower, upper)


def test_paired_gate_decides_on_the_one_sided_bound_not_the_baselines_width(baseline):
    b = baseline.methods["pointuv"]
    c = _shift(b, "fid", "chair", 1.5)
    tol = Tolerance(sigma=100.0).with_margins(fid=1.0)  # sigma is ignored by paired rows
    pick = lambda rows: next(r for r in rows if (r.category, r.metric) == ("chair", "fid"))  # noqa: E731
    # worse by 1.5 and by at least 1.2 at 95 %: beyond the margin of 1.0 -> WORSE, however wide
    # the baseline's own interval (unpaired, sigma = 100 half-widths would let it pass)
    row = pick(compare(b, c, tol, deltas={("chair", "fid"): _delta(1.5, 1.2, 1.8)}))
    assert row.paired and row.excess == 1.5 and row.bound == 1.2 and row.allowed == 1.0 and row.worse
    assert not pick(compare(b, c, tol)).worse and not pick(compare(b, c, tol)).paired
    # the same point difference, but the data do not show more than 1.0 worse: ok
    row = pick(compare(b, c, tol, deltas={("chair", "fid"): _delta(1.5, 0.4, 2.6)}))
    assert row.bound == 0.4 and not row.worse


def test_paired_lpips_bound_is_the_upper_one_negated():
    from harness.regress import GateRow

    est = Estimate(0.08, 0.07, 0.09, 100)
    worse = GateRow("-", "lpips", est, Estimate(0.07), 0.005, _delta(-0.01, -0.014, -0.007))
    assert worse.bound == pytest.approx(0.007) and worse.worse
    ok = GateRow("-", "lpips", est, Estimate(0.075), 0.005, _delta(-0.005, -0.012, 0.001))
    assert ok.bound == pytest.approx(-0.001) and not ok.worse


# --------------------------------------------------------------------------- paired gate on real features


@pytest.fixture(scope="module")
def gate_features(toy_prepared):
    """Real and generated Inception features of the 6 toy shapes (3 chairs, 3 tables; 2 views,
    128 px). The baseline generator is the oracle row (the GT seen from an independent camera
    draw); the damaged checkpoints give the same renders with the textures blended towards the
    mean texel colour."""
    from eval.api import fake_features, real_features
    from eval.calibration import CalibrationTextures, blend_towards, oracle_protocol
    from eval.protocol import get_protocol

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
    from harness.paired import paired_deltas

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
    from eval.bootstrap import MarginTest, SharedPatterns, SignFlip

    null = np.where(np.arange(n) < round(p * n), 1.0, -1.0)
    return MarginTest(SignFlip(0.5, null, True), 0.0, SharedPatterns(("a",), np.zeros((n, 1), np.int64), True))


def test_sign_flip_rule_decides_on_the_p_value(baseline):
    from harness.regress import sign_flip_p_values

    b = baseline.methods["pointuv"]
    c = _shift(b, "fid", "chair", 1.5)
    tol = Tolerance(sigma=100.0).with_margins(fid=1.0)
    pick = lambda rows: next(r for r in rows if (r.category, r.metric) == ("chair", "fid"))  # noqa: E731
    d = {("chair", "fid"): _delta(1.5, 1.2, 1.8)}  # the bootstrap bound alone says WORSE
    assert pick(compare(b, c, tol, deltas=d)).worse
    row = pick(compare(b, c, tol, deltas=d, tests={("chair", "fid"): _test_with_p(0.2)}))
    assert row.p_value == row.p_raw == pytest.approx(0.2) and not row.worse  # one test: its own p
    assert pick(compare(b, c, tol, deltas=d, tests={("chair", "fid"): _test_with_p(0.01)})).worse
    table = gate_table(compare(b, c, tol, deltas=d, tests={("chair", "fid"): _test_with_p(0.01)}))
    assert {"p (own)", "p (family-wise)"} <= set(table.columns)
    # identical candidate rows: every swap pattern gives Delta = 0, p = 1 at any margin >= 0
    from eval.feature_sets import FeatureSet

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
    from eval.schema import Diagnostic, MethodResult
    from harness.regress import family_p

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


def test_default_rule_is_the_sign_flip_test():
    from harness import regress
    from harness.cli.main import build_parser

    args = build_parser().parse_args(["regress", "--baseline", "b", "--method", "pointuv", "--checkpoint", "c"])
    assert args.rule == "sign-flip" == regress.GateRequest(baseline="b", method="pointuv").rule
    assert regress.sign_flip_floor(2, 1000) == 0.25 and regress.sign_flip_floor(5, 1000) == 1 / 32
    assert regress.sign_flip_floor(12, 1000) == 1 / 1001  # 4096 patterns > 1000: random ones


def test_regress_end_to_end_passes_the_baselines_own_checkpoints(tmp_path_factory, capsys):
    """`pointuv regress` on the micro run with that run's checkpoints: the same seeds and cameras
    give Delta = 0 on every row (exit 0), and the gate says which rows 2 meshes cannot flag."""
    from harness.cli.main import main
    from micro_run import micro_run_dir

    run = micro_run_dir(tmp_path_factory)
    work = tmp_path_factory.mktemp("regress-work") / "work"
    out = work.parent / "candidate.json"
    code = main(
        [
            "regress",
            "--baseline",
            str(run),
            "--method",
            "pointuv",
            "--checkpoint",
            str(run),
            "--work",
            str(work),
            "--out",
            str(out),
            "--quiet",
        ]
    )
    text = capsys.readouterr().out
    assert code == 0, text
    assert "sign-flip permutation test" in text and "ok: no metric worse" in text
    # 2 meshes: own p >= 1/4; the FID / KID family and the diagnostics each get half of the level
    assert "cannot be flagged at this N" in text and "all fid (2 meshes: p >= 0.5)" in text
    deltas = json.loads(out.read_text())["deltas"]
    assert deltas and all(d["value"] == 0.0 for d in deltas.values())


def test_a_p_value_at_exactly_one_minus_the_level_is_not_worse():
    b = Estimate(10.0)
    at = GateRow("all", "fid", b, Estimate(11.0), 1.0, None, 0.95, p_value=0.05, p_raw=0.05)
    below = GateRow("all", "fid", b, Estimate(11.0), 1.0, None, 0.95, p_value=0.0499, p_raw=0.0499)
    assert not at.worse and below.worse


def test_an_evaluate_file_of_the_runs_own_textures_is_gated_on_every_row(tmp_path_factory, capsys):
    """`pointuv evaluate --textures --json` of the micro run's own Point-UV textures (sample 0, as
    the bench measured) records the bench's diagnostics, precision ... coverage and SWD to the
    bit, and `regress --candidate` against the run tests every row both have (exit 0), naming
    what it could not test instead of calling it worse."""
    import shutil

    from eval.schema import load_metrics
    from harness.cli.main import main
    from micro_run import micro_run_dir

    run = micro_run_dir(tmp_path_factory)
    work = tmp_path_factory.mktemp("evaluate-candidate")
    base = load_metrics(run)
    for sid in (i for v in base.dataset.test_ids.values() for i in v):
        (work / "tex" / sid).mkdir(parents=True)
        shutil.copy(run / "samples" / "pointuv" / sid / "0.png", work / "tex" / sid / "0.png")
    cand = work / "cand.json"
    args = ["--data", str(run / "data"), "--textures", str(work / "tex"), "--config", str(run / "config.yaml")]
    assert main(["evaluate", *args, "--name", "pointuv", "--json", str(cand), "--quiet"]) == 0
    b, c = base.methods["pointuv"], load_metrics(cand).methods["pointuv"]
    assert set(c.diagnostics) == set(b.diagnostics) and set(c.set_metrics) == set(b.set_metrics)
    for k, rec in b.diagnostics.items():
        assert c.diagnostics[k].per_shape == rec.per_shape, k
        assert c.diagnostics[k].gt_per_shape == rec.gt_per_shape, k
    for k, rec in b.set_metrics.items():
        assert c.set_metrics[k].value == rec.value, k
    assert c.set_metrics["swd"].renders_sha1 == b.set_metrics["swd"].renders_sha1  # the same PNG bytes
    capsys.readouterr()
    code = main(["regress", "--baseline", str(run), "--candidate", str(cand), "--method", "pointuv"])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "WORSE" not in text and "missing" not in text and " inf " not in text
    assert "not tested (3 of the requested rows): LPIPS: absent from" in text  # bench LPIPS, 2 samples
    # asked for by name, a metric the candidate lacks stops the gate (exit 2) instead
    capsys.readouterr()
    assert (
        main(
            [
                "regress",
                "--baseline",
                str(run),
                "--candidate",
                str(cand),
                "--method",
                "pointuv",
                "--metrics",
                "fid,lpips",
            ]
        )
        == 2
    )
    assert "--metrics asks for LPIPS" in capsys.readouterr().err


@pytest.mark.parametrize("mode", ["--candidate", "--checkpoint"])
def test_an_older_schema_baseline_is_refused_with_the_command_that_regenerates_it(tmp_path, capsys, mode):
    """A schema-1 file still reads, but lacks every diagnostic row: the gate refuses it (exit 2)
    instead of gating fewer rows, on both candidate sources, and names the regenerating command."""
    from eval.schema import SCHEMA_VERSION
    from harness.cli.main import main

    old = json.loads(FIXTURE.read_text())
    old["schema_version"] = 1
    base = tmp_path / "reports" / "old" / "metrics.json"
    base.parent.mkdir(parents=True)
    base.write_text(json.dumps(old))
    cand = tmp_path / "cand.json"
    cand.write_text(json.dumps({**json.loads(FIXTURE.read_text()), "schema_version": SCHEMA_VERSION}))
    other = [str(cand)] if mode == "--candidate" else [str(tmp_path / "no-run"), "--work", str(tmp_path / "w")]
    code = main(["regress", "--baseline", str(base), "--method", "pointuv", mode, *other, "--quiet"])
    err = capsys.readouterr()
    text = err.out + err.err
    assert code == 2, text
    assert f"{base}: the baseline is metrics schema version 1, this pointuv writes version" in text
    name = old["run_name"]
    assert f"pointuv bench --config CONFIG --out runs/{name} --report {base.parent}" in text
    # the current version passes this check (and a candidate of an older version is refused too)
    if mode == "--candidate":
        code = main(["regress", "--baseline", str(cand), "--method", "pointuv", mode, str(base), "--quiet"])
        err = capsys.readouterr()
        assert code == 2 and f"{base}: the candidate is metrics schema version 1" in err.out + err.err
