"""Regression gate: tolerance arithmetic, verdicts, refusals; end to end on the micro run
(passes on the baseline's own checkpoint, fails on a damaged one)."""
from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import pytest

from eval.regress import GateRow, RegressError, Tolerance, check_comparable, compare, gate_table, method_entry
from eval.schema import Estimate, parse_metrics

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
    tol = Tolerance(sigma=1.5, abs_fid=0.25)
    assert tol.allowed("fid", est, paired=False) == pytest.approx(1.5 * hw + 0.25)
    assert tol.allowed("fid", est) == 0.25                    # paired: the margin alone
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
    c.lpips.mean.value = b.lpips.mean.value + 1.0       # more diverse: fine
    assert not compare(b, c, Tolerance(), metrics=["lpips"])[0].worse


def test_missing_candidate_metric_fails(baseline):
    b = baseline.methods["pointuv"]
    c = copy.deepcopy(b)
    del c.categories["table"]
    c.lpips = None
    rows = compare(b, c, Tolerance(sigma=100.0))
    worse = {(r.category, r.metric) for r in rows if r.worse}
    assert worse == {("table", "fid"), ("table", "kid"), ("-", "lpips")}
    assert all(math.isinf(r.excess) for r in rows if r.worse)
    table = gate_table(rows)
    assert (table.candidate == "missing").sum() == 3 and (table.verdict == "WORSE").sum() == 3


def test_nan_candidate_fails():
    b = Estimate(1.0, 0.5, 1.5, 10)
    assert GateRow("all", "fid", b, Estimate(float("nan")), 1e9).worse


def test_gate_table_scales_kid(baseline):
    b = baseline.methods["pvd-tex"]
    rows = compare(b, _shift(b, "kid", "all", 0.01), Tolerance(sigma=0.0), metrics=["kid"])
    t = gate_table(rows)
    row = t[t.category == "all"].iloc[0]
    assert row.metric == "KID x1e2" and row["worse by (bound)"] == "+1.000" and row.verdict == "WORSE"
    assert row["cand - base [95% CI]"] == "unpaired"


def test_refusals(baseline):
    with pytest.raises(RegressError, match=r"protocol pointuv-v1 \(checksum 0123456789abcdef\).*pointuv-v2"):
        check_comparable(baseline, "pointuv-v2", "ffff", "base.json")
    with pytest.raises(RegressError, match=r"checksum 0123456789abcdef\), but this evaluation uses pointuv-v1 \(checksum beef"):
        check_comparable(baseline, "pointuv-v1", "beef", "base.json")
    check_comparable(baseline, "pointuv-v1", "0123456789abcdef", "base.json")
    with pytest.raises(RegressError, match=r"base.json: the baseline has no entry for method 'texturify'"):
        method_entry(baseline, "texturify", "base.json")
    with pytest.raises(RegressError, match="unknown metric"):
        compare(baseline.methods["pointuv"], baseline.methods["pointuv"], Tolerance(), metrics=["psnr"])


def test_tolerance_from_config():
    from pointuv.config import BenchConfig

    cfg = BenchConfig(tolerance_sigma=2.0, tolerance_abs_fid=0.5, gate_level=0.9, gate_bootstrap=50)
    tol = Tolerance.from_config(cfg, seed=7)
    assert (tol.sigma, tol.abs_fid, tol.abs_kid, tol.level, tol.n_boot, tol.seed) == (2.0, 0.5, 0.0005, 0.9, 50, 7)
    assert Tolerance.from_config(cfg, sigma=3.0).sigma == 3.0


# --------------------------------------------------------------------------- paired decisions


def _delta(value, lower, upper):
    from eval.bootstrap import Delta, Interval

    return Delta(value, Interval(lower, upper, value, 1.0, 100, 0.95, 0), lower, upper)


def test_paired_gate_decides_on_the_one_sided_bound_not_the_baselines_width(baseline):
    b = baseline.methods["pointuv"]
    c = _shift(b, "fid", "chair", 0.5)
    tol = Tolerance(abs_fid=1.0, sigma=100.0)          # sigma is ignored by paired rows
    pick = lambda rows: next(r for r in rows if (r.category, r.metric) == ("chair", "fid"))  # noqa: E731
    # point difference 0.5 < margin, but the data allow up to 1.2 worse: WORSE
    row = pick(compare(b, c, tol, deltas={("chair", "fid"): _delta(0.5, -0.1, 1.2)}))
    assert row.paired and row.excess == 0.5 and row.bound == 1.2 and row.allowed == 1.0 and row.worse
    # same point difference, a tight paired interval: ok, however wide the baseline's own interval
    row = pick(compare(b, c, tol, deltas={("chair", "fid"): _delta(0.5, 0.3, 0.9)}))
    assert not row.worse
    # unpaired, the same candidate passes on the baseline's (wide) interval
    assert not pick(compare(b, c, tol)).worse and not pick(compare(b, c, tol)).paired


def test_paired_lpips_bound_is_the_lower_one():
    from eval.regress import GateRow

    est = Estimate(0.08, 0.07, 0.09, 100)
    worse = GateRow("-", "lpips", est, Estimate(0.075), 0.005, _delta(-0.005, -0.012, 0.001))
    assert worse.bound == pytest.approx(0.012) and worse.worse
    ok = GateRow("-", "lpips", est, Estimate(0.079), 0.005, _delta(-0.001, -0.004, 0.002))
    assert ok.bound == pytest.approx(0.004) and not ok.worse


# --------------------------------------------------------------------------- end to end (micro run)

import dataclasses  # noqa: E402

import torch  # noqa: E402

from micro_run import REPO, micro_run_dir  # noqa: E402
from pointuv.cli import main  # noqa: E402

COMMITTED_BASELINE = REPO / "reports" / "micro" / "metrics.json"


@pytest.fixture(scope="session")
def micro_run(tmp_path_factory) -> Path:
    return micro_run_dir(tmp_path_factory)


@pytest.fixture(scope="session")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.getbasetemp() / "regress_work"


def _field_checkpoint(run: Path) -> Path:
    return next((run / "train").glob("field-*/checkpoint.pt"))


def _regress(baseline: Path, method: str, checkpoint: Path, work: Path, *extra: str) -> int:
    return main(["regress", "--baseline", str(baseline), "--method", method, "--checkpoint", str(checkpoint),
                 "--work", str(work), "--quiet", *extra])


def test_gate_passes_on_the_baselines_own_checkpoint(micro_run, work, tmp_path, capsys):
    out = tmp_path / "candidate.json"
    assert _regress(micro_run / "metrics.json", "texture-fields", _field_checkpoint(micro_run), work, "--out", str(out)) == 0
    assert "ok: no metric worse than the baseline" in capsys.readouterr().out
    cand = json.loads(out.read_text())["candidate"]
    base = parse_metrics(json.loads((micro_run / "metrics.json").read_text())).methods["texture-fields"]
    # same protocol, shapes, seeds and knobs: the very same numbers
    assert cand["categories"] == dataclasses.asdict(base)["categories"]
    assert cand["lpips"] == dataclasses.asdict(base.lpips)


def test_gate_fails_on_a_damaged_checkpoint(micro_run, work, tmp_path, capsys):
    state = torch.load(_field_checkpoint(micro_run), map_location="cpu", weights_only=True)
    g = torch.Generator().manual_seed(0)
    for part in ("ema", "model"):   # weights drowned in noise 100x their own spread
        state[part] = {k: v + 100.0 * v.float().std().nan_to_num(1.0) * torch.randn(v.shape, generator=g)
                       if v.is_floating_point() and v.numel() > 1 else v for k, v in state[part].items()}
    damaged = tmp_path / "damaged.pt"
    torch.save(state, damaged)
    assert _regress(micro_run / "metrics.json", "texture-fields", damaged, work) == 1
    out = capsys.readouterr().out
    assert "WORSE" in out and "metrics beyond tolerance" in out


def test_gate_refuses_what_it_cannot_compare(micro_run, work, tmp_path, capsys):
    data = json.loads((micro_run / "metrics.json").read_text())
    ckpt = _field_checkpoint(micro_run)

    no_method = copy.deepcopy(data)
    del no_method["methods"]["texture-fields"]
    (tmp_path / "no_method.json").write_text(json.dumps(no_method))
    assert _regress(tmp_path / "no_method.json", "texture-fields", ckpt, work) == 2
    assert "the baseline has no entry for method 'texture-fields'" in capsys.readouterr().err

    other_schema = dict(data, schema_version=99)
    (tmp_path / "v99.json").write_text(json.dumps(other_schema))
    assert _regress(tmp_path / "v99.json", "texture-fields", ckpt, work) == 2
    assert "metrics schema version 99, this pointuv reads version 1" in capsys.readouterr().err

    assert _regress(micro_run / "metrics.json", "texture-fields", ckpt, work, "--set", "eval.views=3") == 2
    assert "numbers from different protocols are not comparable" in capsys.readouterr().err

    assert _regress(micro_run / "metrics.json", "texture-fields", tmp_path / "nowhere.pt", work) == 2
    assert "nowhere.pt: checkpoint not found" in capsys.readouterr().err

    assert _regress(micro_run / "metrics.json", "pointuv", ckpt, work) == 2
    assert "one checkpoint given, but method 'pointuv' has stages coarse, fine" in capsys.readouterr().err

    assert _regress(micro_run / "metrics.json", "texture-fields", ckpt, work, "--metrics", "fid,psnr") == 2
    assert "unknown psnr" in capsys.readouterr().err


def test_gate_against_the_committed_micro_baseline(micro_run, work, capsys):
    """CI's gate: a fresh micro run's Point-UV checkpoints against reports/micro/metrics.json.

    When a change moves the micro numbers on purpose, regenerate the baseline with the command
    in reports/micro/README.md."""
    assert COMMITTED_BASELINE.is_file(), f"{COMMITTED_BASELINE} is missing (see reports/micro/README.md)"
    rc = _regress(COMMITTED_BASELINE, "pointuv", micro_run, work)
    out = capsys.readouterr()
    assert rc == 0, out.out + out.err


# --------------------------------------------------------------------------- paired gate on real features


@pytest.fixture(scope="module")
def gate_features(toy_prepared):
    """Real and generated Inception features of the 6 toy shapes (3 chairs, 3 tables; 2 views,
    128 px): the baseline generator is the retrieval row (seed 0), and the same textures blended
    10 % and 30 % towards the mean texel colour are the damaged checkpoints."""
    from eval.api import fake_features, real_features
    from eval.calibration import CalibrationTextures, blend_towards
    from eval.protocol import get_protocol

    ds, cfg = toy_prepared
    shapes = ds.shapes()
    protocol = get_protocol(resolution=128, views=2)
    cal = CalibrationTextures(shapes, seed=0, dilate_texels=cfg.data.dilate)   # never a shape's own GT
    base = cal.textures("retrieval", shapes)
    sets = {f: fake_features(shapes, {k: blend_towards(t, cal.mean_colour, f) for k, t in base.items()}, protocol,
                             progress=False) for f in (0.1, 0.3)}
    sets[0.0] = fake_features(shapes, base, protocol, progress=False)
    test_ids = {}
    for sh in shapes:
        test_ids.setdefault(sh.shape_id.split("/")[0], []).append(sh.shape_id)
    return real_features(shapes, protocol, progress=False), sets, test_ids


def _paired_gate(gate_features, fraction: float):
    from eval.compare import paired_deltas

    real, sets, test_ids = gate_features
    tol = Tolerance(n_boot=200, seed=0)                 # the bench defaults' margins
    deltas = paired_deltas(real, sets[fraction], sets[0.0], test_ids, None, None, tol.n_boot, tol.seed, tol.level)
    return [GateRow(cat, metric, Estimate(0.0), Estimate(d.value), tol.margin(metric), d, tol.level)
            for (cat, metric), d in deltas.items()]


def test_paired_gate_passes_an_identical_checkpoint(gate_features):
    rows = _paired_gate(gate_features, 0.0)
    assert {r.category for r in rows} == {"chair", "table", "all"}
    assert all(r.paired and r.delta.value == 0.0 and r.bound == 0.0 and not r.worse for r in rows)


@pytest.mark.parametrize("fraction", [0.1, 0.3])
def test_paired_gate_catches_textures_blended_towards_the_mean_colour(gate_features, fraction):
    rows = _paired_gate(gate_features, fraction)
    fid_all = next(r for r in rows if (r.category, r.metric) == ("all", "fid"))
    assert fid_all.delta.value > 0 and fid_all.delta.lower > 0      # worse beyond doubt ...
    assert fid_all.worse                                            # ... and beyond the margin
