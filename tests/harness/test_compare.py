"""`pointuv compare`: paired A - B between two runs' kept feature rows; refusals with the reason."""

import json
from pathlib import Path

import numpy as np
import pytest

from eval.api import FeatureSet
from eval.bootstrap import paired_delta_fid_kid, paired_delta_mean
from eval.metrics import fid_from_features
from harness.cli.main import main
from harness.paired import CompareError, compare_runs
from pointuv.io import sha1_file
from tests.locations import FIXTURES

FIXTURE = FIXTURES / "synthetic_metrics.json"
D, VIEWS = 12, 4


def _rows(ids, seed, shift=0.0):
    rng = np.random.default_rng(seed)
    g = np.repeat(np.array(ids), VIEWS)
    return FeatureSet(
        rng.normal(size=(len(g), D)).astype(np.float32) + np.float32(shift),
        g,
        np.tile(np.arange(VIEWS), len(ids)),
        np.zeros(len(g), np.int64),
    )


def _write_run(folder: Path, shifts: dict[str, float], seed: int, record: bool = False) -> Path:
    """A run folder: metrics.json (the synthetic fixture, FIDs made true) and features/*.npz."""
    data = json.loads(FIXTURE.read_text())
    data["methods"] = {m: data["methods"][m] for m in shifts}
    ids = [i for v in data["dataset"]["test_ids"].values() for i in v]
    real = _rows(ids, 0)  # the same real renders in every run
    real.save(folder / "features" / "real.npz")
    if record:
        data["real_features"] = {"file": "features/real.npz", "sha1": sha1_file(folder / "features" / "real.npz")}
    for k, (m, shift) in enumerate(shifts.items()):
        fake = _rows(ids, seed + k + 1, shift)
        fake.save(folder / "features" / f"{m}.npz")
        if record:
            data["methods"][m]["features"] = {
                "file": f"features/{m}.npz",
                "sha1": sha1_file(folder / "features" / f"{m}.npz"),
            }
        for cat, est in data["methods"][m]["categories"].items():
            keep = [i for c, v in data["dataset"]["test_ids"].items() for i in v if cat in ("all", c)]
            r, f = np.isin(real.groups, keep), np.isin(fake.groups, keep)
            est["fid"]["value"] = fid_from_features(real.features[r], fake.features[f])
    (folder / "metrics.json").write_text(json.dumps(data))
    return folder


@pytest.fixture()
def runs(tmp_path):
    a = _write_run(tmp_path / "a", {"pointuv": 0.0, "pvd-tex": 0.5}, seed=10)
    b = _write_run(tmp_path / "b", {"pointuv": 0.3}, seed=20, record=True)
    return a, b


def test_compare_is_the_paired_bootstrap_of_the_kept_rows(runs):
    a, b = runs
    res = compare_runs(a, b, n_boot=50, seed=2)
    rows = {(r["A"], r["category"], r["metric"]): r for r in res.rows}
    assert {k[0] for k in rows} == {"pointuv"}  # the one method both runs have
    assert {k[1] for k in rows} == {"chair", "table", "all", "-"}
    real = FeatureSet.load(a / "features" / "real.npz")
    fa, fb = FeatureSet.load(a / "features" / "pointuv.npz"), FeatureSet.load(b / "features" / "pointuv.npz")
    fid, kid = paired_delta_fid_kid(real.features, real.groups, fa.features, fa.groups, fb.features, fb.groups, 50, 2)
    assert (
        rows[("pointuv", "all", "FID")]["A - B [95% CI]"]
        == f"{fid.value:+.3f} [{fid.interval.low:+.3f}, {fid.interval.high:+.3f}]"
    )
    k = kid.scaled(100.0)
    assert (
        rows[("pointuv", "all", "KID x1e2")]["A - B [95% CI]"]
        == f"{k.value:+.3f} [{k.interval.low:+.3f}, {k.interval.high:+.3f}]"
    )
    per = json.loads((a / "metrics.json").read_text())["methods"]["pointuv"]["lpips"]["per_shape"]
    lp = paired_delta_mean(per, per, 50, 2)
    assert (
        rows[("pointuv", "-", "LPIPS")]["A - B [95% CI]"]
        == f"{lp.value:+.3f} [{lp.interval.low:+.3f}, {lp.interval.high:+.3f}]"
    )


def test_compare_cli_two_methods_of_one_run(runs, capsys, tmp_path):
    a, _ = runs
    out = tmp_path / "cmp.csv"
    assert (
        main(
            [
                "compare",
                str(a),
                str(a / "metrics.json"),
                "--methods",
                "pointuv,pvd-tex",
                "--bootstrap",
                "20",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "paired A - B" in text and "pvd-tex" in text
    assert out.read_text().startswith("A,B,category,metric")
    assert main(["compare", str(a), str(a), "--methods", "pointuv"]) == 2
    assert "expected A_NAME,B_NAME" in capsys.readouterr().err


def _edit(folder: Path, fn) -> Path:
    data = json.loads((folder / "metrics.json").read_text())
    fn(data)
    (folder / "metrics.json").write_text(json.dumps(data))
    return folder


def test_compare_refuses_runs_that_are_not_paired(runs, capsys):
    a, b = runs
    original = (b / "metrics.json").read_text()

    _edit(b, lambda d: d["protocol"].update(checksum="ffff"))
    with pytest.raises(
        CompareError,
        match=(
            r"are not paired: protocols differ: pointuv-v1 \(checksum 0123456789abcdef\) "
            r"vs pointuv-v1 \(checksum ffff\)"
        ),
    ):
        compare_runs(a, b)
    (b / "metrics.json").write_text(original)

    _edit(b, lambda d: d["dataset"]["test_ids"]["chair"].pop())
    assert main(["compare", str(a), str(b)]) == 2
    assert "test meshes differ (1 in only one run, e.g. chair/chair_002)" in capsys.readouterr().err
    (b / "metrics.json").write_text(original)

    _edit(b, lambda d: d["dataset"].update(checksum="0000"))
    with pytest.raises(CompareError, match="prepared differently"):
        compare_runs(a, b)
    (b / "metrics.json").write_text(original)

    with pytest.raises(CompareError, match="no method 'texturify'"):
        compare_runs(a, b, [("texturify", "pointuv")])


def test_compare_refuses_missing_stale_or_altered_rows(runs, tmp_path):
    a, b = runs
    report = tmp_path / "report"
    report.mkdir()
    (report / "metrics.json").write_text((a / "metrics.json").read_text())  # a report's copy: no rows
    with pytest.raises(CompareError, match="report/metrics.json: keeps no per-mesh feature rows for 'pointuv'"):
        compare_runs(report, b)
    _rows([f"x{i}" for i in range(3)], 5).save(a / "features" / "pointuv.npz")  # someone else's rows
    with pytest.raises(CompareError, match=r"rows kept for 'pointuv' give FID .* metrics.json records"):
        compare_runs(a, b)
    _rows(["chair/chair_000", "table/table_000"], 7).save(b / "features" / "pointuv.npz")
    with pytest.raises(CompareError, match=r"pointuv.npz: sha1 \w+ is not the \w+ .* records for 'pointuv'"):
        compare_runs(b, b)


def test_a_single_mesh_category_has_no_paired_interval():
    from harness.paired import paired_deltas

    ids = {"chair": ["c0"], "table": ["t0", "t1", "t2"]}
    every = [i for v in ids.values() for i in v]
    real, a, b = _rows(every, 0), _rows(every, 1), _rows(every, 2, shift=0.2)
    d = paired_deltas(real, a, b, ids, {i: 0.1 for i in every}, {i: 0.2 for i in every}, n_boot=10, seed=0)
    assert d[("chair", "fid")] is None and d[("chair", "kid")] is None
    assert {k for k, v in d.items() if v is not None} == {
        ("table", "fid"),
        ("table", "kid"),
        ("all", "fid"),
        ("all", "kid"),
        ("-", "lpips"),
    }
    assert d[("-", "lpips")].value == pytest.approx(-0.1) and d[("-", "lpips")].upper == pytest.approx(-0.1)


def test_compare_and_the_gate_draw_the_same_resamples(runs):
    """`compare A B` prints A - B with the gate's resamples: the interval `regress --baseline B
    --candidate A` prints for candidate - baseline, to the digit."""
    from eval.schema import load_metrics
    from harness.paired import gate_resamples
    from harness.regress import Tolerance, baseline_deltas

    a, b = runs
    res = compare_runs(a, b)
    ma, mb = load_metrics(a), load_metrics(b)
    n, seed = gate_resamples(ma)
    assert (n, seed) == (ma.config["bench"]["gate_bootstrap"], ma.seeds.bootstrap)  # recorded by its old name
    real, fa = FeatureSet.load(a / "features" / "real.npz"), FeatureSet.load(a / "features" / "pointuv.npz")
    gate = baseline_deltas(b, mb, "pointuv", ma.methods["pointuv"], real, fa, Tolerance(resamples=n, seed=seed))
    rows = {(r["category"], r["metric"]): r for r in res.rows}
    d = gate[("all", "fid")]
    assert rows[("all", "FID")]["A - B [95% CI]"] == f"{d.value:+.3f} [{d.interval.low:+.3f}, {d.interval.high:+.3f}]"
    assert rows[("all", "FID")]["n_boot"] == n and rows[("all", "FID")]["better"] == "lower"


def test_compare_rows_of_the_diagnostics():
    from eval.schema import Diagnostic, MethodResult, SetMetric
    from harness.paired import diagnostic_rows

    ids = [f"m{i}" for i in range(6)]

    def res(shift):
        per = {i: 0.03 + 0.001 * j + shift for j, i in enumerate(ids)}
        gt = {i: 0.035 for i in ids}
        return MethodResult(
            "x",
            {},
            {},
            {},
            diagnostics={"seam_jump": Diagnostic(sum(per.values()) / 6, per, "lower", 6, 1, 0.035, gt)},
            set_metrics={"swd": SetMetric(0.2 + shift, "lower", 6, 10, 10)},
        )

    rows = {r["metric"]: r for r in diagnostic_rows("a", "b", res(0.01), res(0.0), 64, 0, 0.95)}
    seam = rows["seam jump (>= GT's) (diagnostic)"]
    # read as the GT's seam jump where below it: b is 0.035 .. 0.035, a 0.040 .. 0.045 -> mean +0.0075
    assert seam["A - B [95% CI]"].startswith("+0.0075") and seam["better"] == "lower"
    assert seam["sign-flip p (two-sided)"] == f"{2 / 64:.4f}"  # every mesh worse: the exact floor of 2^6
    assert rows["SWD (diagnostic)"]["A - B [95% CI]"] == "+0.0100 (point)"
