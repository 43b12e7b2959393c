"""The reference rows and the paired columns wired into the bench and its report, checked on the
session's micro run (tests/micro_run.py): calibration rows in metrics.json with role reference,
in Tables 1-3 with footnotes; feature files recorded and copied; the "vs Point-UV" column equal
to `pointuv compare`; the training-curves figure."""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from eval.calibration import FOOTNOTES, REFERENCE_ROWS
from eval.feature_sets import FeatureSet
from eval.protocol import protocol_from_config
from eval.renders import fake_texture, render_views
from eval.resize import quantize
from eval.schema import load_metrics
from harness.paired import compare_runs, deltas_vs
from harness.plan import calibration_sets
from harness.registry import load_run_config
from harness.report_figures import MissingArtifact, training_curves_figure
from pointuv.config import load_config
from pointuv.data.samples import read_texture
from pointuv.data.shape import PreparedDataset
from pointuv.io import load_rgb, sha1_file
from tests.micro_run import MICRO, micro_run_dir


@pytest.fixture(scope="session")
def micro_run(tmp_path_factory) -> Path:
    return micro_run_dir(tmp_path_factory)


def _csv(path: Path) -> pd.DataFrame:
    return pd.read_csv(io.StringIO("".join(ln for ln in path.read_text().splitlines(True) if not ln.startswith("#"))))


def test_calibration_sets_follow_the_methods_n():
    cfg = load_run_config(MICRO)
    sets = calibration_sets(cfg)
    assert [s.name for s in sets] == list(REFERENCE_ROWS)
    # LPIPS is measured in this run, so every row gets the LPIPS sample count
    assert all(s.samples == cfg.eval.lpips_samples and s.knobs == () for s in sets)
    cfg = load_run_config(MICRO, ["bench.lpips_methods=[]"])
    assert all(s.samples == cfg.bench.samples_per_shape for s in calibration_sets(cfg))


def test_reference_rows_in_metrics(micro_run):
    cfg = load_run_config(MICRO)
    m = load_metrics(micro_run)
    for row in REFERENCE_ROWS:
        res = m.methods[row]
        assert res.role == "reference" and res.description == FOOTNOTES[row] and res.stages == {}
        assert set(res.categories) == {"chair", "table", "all"}
        for cat, fk in res.categories.items():
            ref = m.methods["pointuv"].categories[cat]  # same N and views as the methods
            assert (fk.n_meshes, fk.n_real, fk.n_fake) == (ref.n_meshes, ref.n_real, ref.n_fake), (row, cat)
        assert res.lpips is not None and res.lpips.samples == cfg.eval.lpips_samples
        assert res.features is not None and sha1_file(micro_run / res.features.file) == res.features.sha1
        for stage in ("sample", "render", "features"):  # cached and marked like the methods' sets
            assert (micro_run / ".stages" / f"{stage}:{row}.json").is_file(), (row, stage)
    for name in cfg.bench.methods:
        assert m.methods[name].role is None  # the registry's role
    # the oracle's GT renders come from an independent camera draw, not the real set's cameras
    real = FeatureSet.load(micro_run / m.real_features.file)
    oracle = FeatureSet.load(micro_run / m.methods["oracle"].features.file)
    first = oracle.samples == 0
    assert np.array_equal(oracle.groups[first], real.groups) and not np.allclose(oracle.features[first], real.features)
    all_fid = {r: m.methods[r].categories["all"].fid.value for r in REFERENCE_ROWS}
    assert all_fid["oracle"] < all_fid["noise"]
    # GT and the flat colour are the same texture for every sample: no diversity at all
    assert m.methods["oracle"].lpips.mean.value == pytest.approx(0.0, abs=1e-6)
    assert m.methods["mean-colour"].lpips.mean.value == pytest.approx(0.0, abs=1e-6)
    assert m.methods["noise"].lpips.mean.value > 0.0


def test_mean_colour_texture_is_constant_and_noise_varies_by_sample(micro_run):
    m = load_metrics(micro_run)
    sid = m.dataset.test_ids["chair"][0]
    flat, _ = read_texture(micro_run / "samples" / "mean-colour" / sid / "0.png")
    assert np.all(flat.numpy() == flat.numpy()[:, :1, :1])
    n0, _ = read_texture(micro_run / "samples" / "noise" / sid / "0.png")
    n1, _ = read_texture(micro_run / "samples" / "noise" / sid / "1.png")
    assert not np.array_equal(n0.numpy(), n1.numpy())


def test_real_and_method_feature_files_recorded(micro_run):
    m = load_metrics(micro_run)
    assert m.real_features.file == "features/real.npz"
    assert sha1_file(micro_run / m.real_features.file) == m.real_features.sha1
    for name in load_run_config(MICRO).bench.methods:
        rec = m.methods[name].features
        assert rec is not None and sha1_file(micro_run / rec.file) == rec.sha1, name


def test_tables_show_reference_rows_with_footnotes_and_flags(micro_run):
    m = load_metrics(micro_run)
    rep = micro_run / "report"
    for name in ("table1", "table2", "table3"):
        text = (rep / f"{name}.md").read_text()
        for row in REFERENCE_ROWS:
            assert f"| {row} (reference) |" in text, (name, row)
            assert f"{row} (reference): {FOOTNOTES[row]}." in text, (name, row)
    mean_fid = m.methods["mean-colour"].categories["all"].fid.value
    lines = (rep / "table1.md").read_text().splitlines()
    # the flag is a detail (harness.report_layout): the table whose header has a "flag" column
    start = next(i for i, ln in enumerate(lines) if ln.startswith("| method") and "| flag |" in ln)
    header = [c.strip() for c in lines[start].split("|")]
    flag_col = header.index("flag")
    end = next((i for i in range(start, len(lines)) if not lines[i].startswith("|")), len(lines))
    for ln in lines[start:end]:
        cells = [c.strip() for c in ln.split("|")]
        if ln.startswith("| Point-UV (ours)") or ln.startswith("| PVD-Tex"):
            key = "pointuv" if "Point-UV" in ln else "pvd-tex"
            worse = m.methods[key].categories["all"].fid.value > mean_fid
            assert ("all" in cells[flag_col] and "worse than mean colour" in cells[flag_col]) == worse, ln


def test_vs_pointuv_column_equals_compare(micro_run):
    m = load_metrics(micro_run)
    table = _csv(micro_run / "report" / "table1.csv")
    for name in ("pvd-tex", "texture-fields", "noise"):
        cmp = compare_runs(micro_run, micro_run, [(name, "pointuv")]).table()
        for metric, col in (("FID", "delta_fid_vs_pointuv"), ("KID x1e2", "delta_kid_x1e2_vs_pointuv")):
            want = cmp[(cmp.category == "all") & (cmp.metric == metric)]["A - B [95% CI]"].item()
            got = table[(table.method == name) & (table.category == "all") & (table.metric == col)].iloc[0]
            assert f"{got.value:+.3f} [{got.ci_low:+.3f}, {got.ci_high:+.3f}]" == want, (name, metric)
    # the wide column shows the "all" entry of the same deltas
    d = deltas_vs(micro_run, m, "pointuv")["pvd-tex"][("all", "fid")]
    assert (
        f"{d.value:+.2f} [{d.interval.low:+.2f}, {d.interval.high:+.2f}]"
        in (micro_run / "report" / "table1.md").read_text()
    )


def test_report_copies_feature_files_so_its_copy_stays_paired(micro_run):
    rep = micro_run / "report"
    m = load_metrics(rep)
    for rec in [m.real_features] + [r.features for r in m.methods.values()]:
        assert sha1_file(rep / rec.file) == rec.sha1
    # the report folder compares with the run it came from: identical rows, zero difference
    cmp = compare_runs(rep, micro_run, [("pointuv", "pointuv")]).table()
    assert set(cmp["A - B [95% CI]"][cmp.metric == "FID"]) <= {"+0.000 [+0.000, +0.000]", "-"}


def test_training_curves_figure(micro_run, tmp_path):
    rep = micro_run / "report"
    assert (rep / "figures" / "training_curves.png").is_file()
    assert "Training curves" in (rep / "report.md").read_text()
    m = load_metrics(micro_run)
    fig = training_curves_figure(m, micro_run)
    n_stages = len({st for r in m.methods.values() for st in r.stages})
    assert len(fig.axes) == n_stages
    keys = {rec.key for r in m.methods.values() for rec in r.stages.values()}
    assert sum(len(ax.lines) for ax in fig.axes) == len(keys)
    with pytest.raises(MissingArtifact, match="no training log"):
        training_curves_figure(m, tmp_path)


def test_sign_flip_p_values_in_tables_match_the_test(micro_run):
    """The tables' p-values are `sign_flip_fid_kid` on the kept rows, and the noise flag follows them."""
    from eval.bootstrap import sign_flip_fid_kid
    from harness.paired import subset

    m = load_metrics(micro_run)
    n_perm = int(m.config["eval"]["bootstrap"])
    real = FeatureSet.load(micro_run / m.real_features.file)
    rows = {k: FeatureSet.load(micro_run / m.methods[k].features.file) for k in ("pvd-tex", "pointuv", "noise")}
    ids = [i for v in m.dataset.test_ids.values() for i in v]
    r = subset(real, ids)

    def test(a, b):
        fa, fb = subset(rows[a], ids), subset(rows[b], ids)
        return sign_flip_fid_kid(
            r.features, r.groups, fa.features, fa.groups, fb.features, fb.groups, n_perm, m.seeds.bootstrap
        )[0]

    table = _csv(micro_run / "report" / "table1.csv")
    got = table[(table.method == "pvd-tex") & (table.metric == "p_better_than_noise")].iloc[0]
    t = test("pvd-tex", "noise")
    assert got.value == pytest.approx(t.p_better(), abs=1e-12) and got.permutations == len(t.null)
    assert t.exact and t.p_better() == np.count_nonzero(t.null <= t.value + 1e-9) / len(t.null)
    text = (micro_run / "report" / "table1.md").read_text()
    two = test("pvd-tex", "pointuv").p_two_sided()
    # the p-value is a detail (harness.report_layout): in the PVD-Tex row of the details table
    assert any(f"p {two:.3f}" in ln for ln in text.splitlines() if ln.startswith("| PVD-Tex"))
    flagged = any("not clearly better than noise" in ln for ln in text.splitlines() if ln.startswith("| PVD-Tex"))
    assert flagged == (t.p_better() > 0.05)
    # pointuv compare prints the same two-sided p
    cmp = compare_runs(micro_run, micro_run, [("pvd-tex", "pointuv")]).table()
    assert cmp[(cmp.category == "all") & (cmp.metric == "FID")]["sign-flip p (two-sided)"].item() == f"{two:.4f}"


def test_sweep_table_tests_each_point_against_the_papers_t_c(micro_run):
    from eval.bootstrap import sign_flip_fid_kid
    from harness.paired import subset

    m = load_metrics(micro_run)
    sw = m.t_c_sweep
    text = (micro_run / "report" / "tc_sweep.md").read_text()
    assert "vs t_c = 0.4: Δ FID, p" in text
    ids = [i for c, v in m.dataset.test_ids.items() for i in v if sw.category in ("all", c)]
    real = subset(FeatureSet.load(micro_run / m.real_features.file), ids)
    ref = subset(FeatureSet.load(micro_run / m.methods[sw.method].features.file), ids)
    other = next(p for p in sw.points if abs(p.t_c - 0.4) > 1e-9)
    pt = subset(FeatureSet.load(micro_run / "features" / f"{sw.method}_at_t_c-{other.t_c:g}.npz"), ids)
    t = sign_flip_fid_kid(
        real.features,
        real.groups,
        pt.features,
        pt.groups,
        ref.features,
        ref.groups,
        int(m.config["eval"]["bootstrap"]),
        m.seeds.bootstrap,
    )[0]
    paper = next(p for p in sw.points if abs(p.t_c - 0.4) < 1e-9)
    assert t.value == pytest.approx(other.fid.value - paper.fid.value, rel=1e-6, abs=1e-6)
    assert f"| {other.t_c:.2f} |" in text and f"{t.value:+.2f}, p {t.p_two_sided():.3f}" in text


def test_table3_pairs_lpips_with_point_uv(micro_run):
    from eval.bootstrap import paired_delta_mean, sign_flip_mean

    m = load_metrics(micro_run)
    n = int(m.config["eval"]["bootstrap"])
    ref = m.methods["pointuv"].lpips.per_shape
    table = _csv(micro_run / "report" / "table3.csv")
    checked = 0
    for name, res in m.methods.items():
        if name == "pointuv" or res.lpips is None:
            continue
        got = table[(table.method == name) & (table.metric == "delta_lpips_vs_pointuv")].iloc[0]
        d = paired_delta_mean(res.lpips.per_shape, ref, n, m.seeds.bootstrap)
        t = sign_flip_mean(res.lpips.per_shape, ref, n, m.seeds.bootstrap)
        assert (got.value, got.ci_low, got.ci_high) == pytest.approx((d.value, d.interval.low, d.interval.high))
        assert got.p_two_sided == pytest.approx(t.p_two_sided())
        checked += 1
    assert checked >= 2


def test_csv_keeps_the_two_sided_p_of_every_vs_point_uv_cell(micro_run):
    table = _csv(micro_run / "report" / "table1.csv")
    text = (micro_run / "report" / "table1.md").read_text()
    rows = table[table.metric == "p_fid_vs_pointuv"]
    assert set(rows.method) >= {"pvd-tex", "texture-fields", "noise"} and "pointuv" not in set(rows.method)
    for r in rows.itertuples():
        assert 0.0 < r.value <= 1.0 and f"p {r.value:.3f}" in text


def test_oracle_renders_are_the_gt_seen_from_its_own_cameras(micro_run):
    """The oracle row's renders are its GT textures rendered from the unpaired "fake:<sample>"
    camera stream, whatever cameras the real set used (here the run's paired "shared" stream)."""
    cfg = load_config(MICRO)
    m = load_metrics(micro_run)
    run_protocol = protocol_from_config(cfg.eval)
    assert run_protocol.paired_cameras  # the real set: one shared draw per (mesh, view)
    dataset = PreparedDataset(Path(m.dataset.root))
    sid = m.dataset.test_ids["chair"][0]
    shape = dataset[sid]
    own = dataclasses.replace(run_protocol, paired_cameras=False)
    cams = own.cameras(sid, "fake", 0)
    real_cams = run_protocol.cameras(sid, "real")
    assert all((a.azimuth, a.elevation) != (b.azimuth, b.elevation) for a, b in zip(cams, real_cams))
    gt, _ = read_texture(micro_run / "samples" / "oracle" / sid / "0.png")
    for protocol, same in ((own, True), (run_protocol, False)):
        imgs = quantize(
            render_views(shape, fake_texture(shape, gt, protocol)[None], protocol, role="fake", samples=[0])[0]
        )
        for v, img in enumerate(imgs):
            saved, _ = load_rgb(micro_run / "renders" / "oracle" / sid / f"s0_view{v}.png")
            assert np.array_equal(saved, img.permute(1, 2, 0).numpy()) is same, (protocol.paired_cameras, v)
