"""Regression gate, its flow (`harness.regress.gate`): tolerance arithmetic, verdicts, the table,
refusals; the paired bound's decision; end to end on the micro run (its own checkpoints pass,
and the rows 2 meshes cannot flag are named) and on an evaluation file. The row-by-row tests
(sign-flip, diagnostics, set metrics, SWD): tests/harness/test_gate.py."""

from __future__ import annotations

import copy
import json

import pytest

from eval.schema import Estimate
from harness.regress import GateRow, RegressError, Tolerance, check_comparable, compare, gate_table, method_entry
from tests.gate_fixtures import FIXTURE, delta, shifted, synthetic_baseline


@pytest.fixture()
def baseline():
    return synthetic_baseline()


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
    inside = compare(b, shifted(b, "fid", "chair", 1.5 * hw + 0.24), tol)
    outside = compare(b, shifted(b, "fid", "chair", 1.5 * hw + 0.26), tol)
    pick = lambda rows: next(r for r in rows if (r.category, r.metric) == ("chair", "fid"))  # noqa: E731
    assert not pick(inside).worse and pick(outside).worse
    assert [r for r in outside if r.worse] == [pick(outside)]
    # better (lower FID) never fails, however large
    assert not any(r.worse for r in compare(b, shifted(b, "fid", "chair", -1e6), Tolerance(sigma=0.0)))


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
    rows = compare(b, shifted(b, "kid", "all", 0.01), Tolerance(sigma=0.0), metrics=["kid"])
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


# --------------------------------------------------------------------------- paired decisions


def test_paired_gate_decides_on_the_one_sided_bound_not_the_baselines_width(baseline):
    b = baseline.methods["pointuv"]
    c = shifted(b, "fid", "chair", 1.5)
    tol = Tolerance(sigma=100.0).with_margins(fid=1.0)  # sigma is ignored by paired rows
    pick = lambda rows: next(r for r in rows if (r.category, r.metric) == ("chair", "fid"))  # noqa: E731
    # worse by 1.5 and by at least 1.2 at 95 %: beyond the margin of 1.0 -> WORSE, however wide
    # the baseline's own interval (unpaired, sigma = 100 half-widths would let it pass)
    row = pick(compare(b, c, tol, deltas={("chair", "fid"): delta(1.5, 1.2, 1.8)}))
    assert row.paired and row.excess == 1.5 and row.bound == 1.2 and row.allowed == 1.0 and row.worse
    assert not pick(compare(b, c, tol)).worse and not pick(compare(b, c, tol)).paired
    # the same point difference, but the data do not show more than 1.0 worse: ok
    row = pick(compare(b, c, tol, deltas={("chair", "fid"): delta(1.5, 0.4, 2.6)}))
    assert row.bound == 0.4 and not row.worse


def test_paired_lpips_bound_is_the_upper_one_negated():
    from harness.regress import GateRow

    est = Estimate(0.08, 0.07, 0.09, 100)
    worse = GateRow("-", "lpips", est, Estimate(0.07), 0.005, delta(-0.01, -0.014, -0.007))
    assert worse.bound == pytest.approx(0.007) and worse.worse
    ok = GateRow("-", "lpips", est, Estimate(0.075), 0.005, delta(-0.005, -0.012, 0.001))
    assert ok.bound == pytest.approx(-0.001) and not ok.worse


# --------------------------------------------------------------------------- paired gate on real features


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
    from tests.micro_run import micro_run_dir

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


def test_an_evaluate_file_of_the_runs_own_textures_is_gated_on_every_row(tmp_path_factory, capsys):
    """`pointuv evaluate --textures --json` of the micro run's own Point-UV textures (sample 0, as
    the bench measured) records the bench's diagnostics, precision ... coverage and SWD to the
    bit, and `regress --candidate` against the run tests every row both have (exit 0), naming
    what it could not test instead of calling it worse."""
    import shutil

    from eval.schema import load_metrics
    from harness.cli.main import main
    from tests.micro_run import micro_run_dir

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
    out = work / "gate.json"
    code = main(["regress", "--baseline", str(run), "--candidate", str(cand), "--method", "pointuv", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "WORSE" not in text and "missing" not in text and " inf " not in text
    assert "not tested (3 of the requested rows): LPIPS: absent from" in text  # bench LPIPS, 2 samples
    # --out holds the decision of either candidate: here the file's entry and its paired rows
    written = json.loads(out.read_text())
    assert written["method"] == "pointuv" and written["worse"] == [] and written["baseline"] == str(run)
    assert written["candidate"]["categories"]["all"]["fid"]["value"] == c.categories["all"].fid.value
    assert {"all fid", "all kid"} <= set(written["deltas"])  # paired: 2 meshes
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
