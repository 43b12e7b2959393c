"""Report builder on a synthetic metrics file: every table and figure, numbers carried exactly,
protocol / N / calibration / comparability stated everywhere, paper numbers beside measured
ones only on ShapeNet; and the metrics schema's validation."""

from __future__ import annotations

import copy
import html
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from eval.protocol import get_protocol, protocol_from_config
from eval.schema import (
    LPIPS_RANDOM_NOTE,
    LPIPS_ST_NOTE,
    SCHEMA_VERSION,
    TOY_NOTE,
    SchemaError,
    load_metrics,
    parse_metrics,
    save_metrics,
    to_json,
)
from harness import report as rp
from pointuv.config import config_from_mapping
from pointuv.io import save_png
from tests.locations import FIXTURES, REPO

FIXTURE = FIXTURES / "synthetic_metrics.json"
TABLES = ["table1", "table2", "table3", "tc_sweep", "speed"]
FIGURES = [
    "methods",
    "tc_sweep",
    "lpips_style",
    "gallery",
    "varieties",
    "style_clusters",
    "style_samples",
    "training_curves",
]


def _artifact_paths(m) -> list[str]:
    a = m.artifacts
    out = [p for v in a.real.values() for p in v]
    out += [p for d in a.gallery.values() for v in d.values() for p in v]
    out += [v[k] for v in a.varieties for k in ("original", "coarse", "smooth")]
    out += [p for v in a.style_clusters.values() for p in v]
    out += [p for d in a.style_samples.values() for v in d.values() for p in v]
    return sorted(set(out))


def make_run(tmp: Path, data: dict | None = None, images: bool = True) -> Path:
    """A run folder with the synthetic metrics and a small solid-colour PNG per artifact."""
    run = tmp / "run"
    run.mkdir(parents=True, exist_ok=True)
    (run / "metrics.json").write_text(json.dumps(data if data is not None else json.loads(FIXTURE.read_text())))
    if images:
        m = load_metrics(run)
        for i, rel in enumerate(_artifact_paths(m)):
            colour = np.array([(i * 37) % 256, (i * 91) % 256, (i * 53) % 256], np.uint8)
            save_png(run / rel, np.broadcast_to(colour, (24, 24, 3)))
        # a training log per stage key (pointuv.train.loop's JSONL): the training-curves figure
        for key in {rec.key for r in m.methods.values() for rec in r.stages.values()}:
            (run / "train" / key).mkdir(parents=True, exist_ok=True)
            (run / "train" / key / "log.jsonl").write_text(
                "".join(json.dumps({"step": s, "loss": 1.0 / s, "lr": 1e-4}) + "\n" for s in (10, 20, 30))
            )
    return run


def shapenet_chair(data: dict) -> dict:
    """The synthetic file relabelled as a ShapeNet chair run with the calibrated LPIPS trunk."""
    d = copy.deepcopy(data)
    d["dataset"].update(
        kind="shapenet",
        categories=["chair"],
        paper_comparable=True,
        test_ids={"chair": d["dataset"]["test_ids"]["chair"]},
    )
    d["weights"].update(lpips_trunk="alexnet", lpips_calibrated=True)
    for res in d["methods"].values():
        res["categories"] = {"chair": res["categories"]["chair"]}
    d["t_c_sweep"]["category"] = "chair"
    return d


@pytest.fixture(scope="module")
def toy_report(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("toyreport")
    run = make_run(tmp)
    return run, rp.build_report(run, tmp / "out")


def test_every_table_and_figure_is_written(toy_report):
    run, rep = toy_report
    out = rep.out_dir
    for t in TABLES:
        for ext in ("md", "csv", "tex"):
            assert (out / f"{t}.{ext}").stat().st_size > 0, f"{t}.{ext}"
    assert rep.missing == {}
    for f in FIGURES:
        with Image.open(out / "figures" / f"{f}.png") as im:
            assert im.format == "PNG" and im.width >= 300 and im.height >= 200
    assert (out / "index.html").is_file() and (out / "report.md").is_file()
    # the copy of metrics.json is byte-identical (it is the regression gate's baseline)
    assert (out / "metrics.json").read_bytes() == (run / "metrics.json").read_bytes()


def test_numbers_are_carried_exactly(toy_report):
    run, rep = toy_report
    m = load_metrics(run)
    t1 = pd.read_csv(rep.out_dir / "table1.csv", comment="#")
    row = t1[(t1.method == "pointuv") & (t1.category == "chair") & (t1.metric == "fid")].iloc[0]
    fk = m.methods["pointuv"].categories["chair"]
    assert row.value == pytest.approx(fk.fid.value, abs=1e-9)
    assert (row.ci_low, row.ci_high) == pytest.approx((fk.fid.ci_low, fk.fid.ci_high), abs=1e-9)
    assert row.n_meshes == fk.n_meshes and row.n_fake == fk.n_fake
    kid = t1[(t1.method == "pvd-tex") & (t1.category == "all") & (t1.metric == "kid_x1e2")].iloc[0]
    assert kid.value == pytest.approx(100 * m.methods["pvd-tex"].categories["all"].kid.value, rel=1e-12)
    # Table 1 holds the comparison methods (+ Texturify) in the paper's order, no ablations
    md = (rep.out_dir / "table1.md").read_text()
    order = [
        md.index(f"| {label} |")
        for label in ("Texture Fields", "Texturify", "PVD-Tex", "UV diffusion", "Point-UV (ours)")
    ]
    assert order == sorted(order)
    assert "w/o fine stage" not in md and "p_hybrid" not in md
    # Table 2 holds the ablations, uv-diffusion relabelled as the paper's "w/o coarse stage"
    t2 = (rep.out_dir / "table2.md").read_text()
    rows = ["w/o fine stage", "w/o coarse stage", "coarse condition", "p_hybrid = 1.0", "ours"]
    assert [t2.index(f"| {r} |") for r in rows] == sorted(t2.index(f"| {r} |") for r in rows)
    # the formatted cell: value [ci_low, ci_high] with two decimals
    e = m.methods["pointuv-no-fine"].categories["table"].fid
    assert f"{e.value:.2f} [{e.ci_low:.2f}, {e.ci_high:.2f}]" in t2


def test_sweep_and_lpips_tables(toy_report):
    run, rep = toy_report
    m = load_metrics(run)
    sw = pd.read_csv(rep.out_dir / "tc_sweep.csv", comment="#")
    assert list(sw.t_c) == pytest.approx([0.1 * i for i in range(11)])
    assert list(sw.fid) == pytest.approx([p.fid.value for p in m.t_c_sweep.points])
    assert "lowest FID point estimate at t_c = 0.40" in (rep.out_dir / "tc_sweep.md").read_text()
    t3 = pd.read_csv(rep.out_dir / "table3.csv", comment="#")
    got = dict(zip(t3.method, t3.value))
    assert got["pointuv"] == pytest.approx(m.methods["pointuv"].lpips.mean.value)
    assert set(got) == {k for k, r in m.methods.items() if r.lpips is not None}
    assert "not measurable (user study)" in (rep.out_dir / "table3.md").read_text()


def test_every_output_states_protocol_and_caveats(toy_report):
    _, rep = toy_report
    out = rep.out_dir
    files = [out / f"{t}.{ext}" for t in TABLES for ext in ("md", "csv", "tex")] + [
        out / "report.md",
        out / "index.html",
    ]
    for f in files:
        text = f.read_text()
        assert "pointuv-v1" in text and "0123456789abcdef" in text, f
        assert LPIPS_RANDOM_NOTE in text, f
        assert "not comparable" in text, f
    # toy set: no paper columns anywhere
    assert "(paper)" not in (out / "table1.md").read_text()
    assert TOY_NOTE in (out / "report.md").read_text()


def test_shapenet_puts_published_numbers_beside_measured(tmp_path):
    data = shapenet_chair(json.loads(FIXTURE.read_text()))
    run = make_run(tmp_path, data)
    rep = rp.build_report(run, tmp_path / "out")
    t1 = pd.read_csv(rep.out_dir / "table1.csv", comment="#")
    paper = {(r.method, r.metric): r.paper for r in t1.itertuples()}
    assert paper[("pointuv", "fid")] == 9.88 and paper[("pointuv", "kid_x1e2")] == 0.22
    assert paper[("texturify", "fid")] == 27.80 and paper[("texture-fields", "kid_x1e2")] == 1.07
    tex = t1[t1.method == "texturify"].iloc[0]
    assert pd.isna(tex.value)  # reference row: nothing measured
    t2 = pd.read_csv(rep.out_dir / "table2.csv", comment="#")
    p2 = {(r.method, r.metric): r.paper for r in t2.itertuples()}
    assert p2[("uv-diffusion", "fid")] == 15.11 and p2[("pointuv-phybrid1", "kid_x1e2")] == 0.59
    t3 = pd.read_csv(rep.out_dir / "table3.csv", comment="#")
    assert dict(zip(t3.method, t3.paper))["texture-fields"] == 0.005
    assert dict(zip(t3.method, t3.paper_preference))["pointuv"] == 49.8
    md = (rep.out_dir / "table1.md").read_text()
    assert "chair FID (paper)" in md and "not comparable" not in md and LPIPS_RANDOM_NOTE not in md


def test_st_alex_run_says_so_everywhere_and_leaves_out_the_papers_lpips(tmp_path):
    """A ShapeNet chair run measured with ST-LPIPS: every table and page carries its note, and
    Table 3 sets no paper LPIPS beside it (another metric), the preference column stays."""
    data = shapenet_chair(json.loads(FIXTURE.read_text()))
    data["weights"].update(lpips_trunk="st-alex", lpips_calibrated=True)
    rep = rp.build_report(make_run(tmp_path, data, images=False), tmp_path / "out")
    out = rep.out_dir
    for f in [out / f"{t}.{ext}" for t in TABLES for ext in ("md", "csv", "tex")] + [out / "report.md"]:
        text = f.read_text()
        assert LPIPS_ST_NOTE in text and LPIPS_RANDOM_NOTE not in text, f
    assert f'<div class="warn">{html.escape(LPIPS_ST_NOTE)}</div>' in (out / "index.html").read_text()
    t3 = pd.read_csv(out / "table3.csv", comment="#")
    assert t3.paper.isna().all() and dict(zip(t3.method, t3.paper_preference))["pointuv"] == 49.8
    md = (out / "table3.md").read_text()
    assert "LPIPS (paper)" not in md and "preference (paper)" in md and "LPIPS network 'st-alex'" in md
    assert "chair FID (paper)" in (out / "table1.md").read_text()  # FID / KID stay comparable


def test_missing_image_is_reported_not_fatal(tmp_path):
    run = make_run(tmp_path)
    m = load_metrics(run)
    victim = run / m.artifacts.varieties[0]["coarse"]
    victim.unlink()
    rep = rp.build_report(run, tmp_path / "out")
    assert set(rep.missing) == {"varieties"} and str(victim) in rep.missing["varieties"]
    assert "not drawn" in (rep.out_dir / "report.md").read_text()
    assert (rep.out_dir / "table1.md").is_file() and (rep.out_dir / "figures" / "gallery.png").is_file()


def test_cli_report(tmp_path, capsys):
    from harness.cli.main import main

    run = make_run(tmp_path, images=False)
    assert main(["report", str(run), "--out", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out
    assert "figure gallery not drawn" in out and (tmp_path / "r" / "table1.tex").is_file()
    assert main(["report", str(tmp_path / "nowhere")]) == 2
    assert "the `metrics` stage of `pointuv bench` writes it" in capsys.readouterr().err


# --------------------------------------------------------------------------- schema


def test_schema_round_trip(tmp_path):
    data = json.loads(FIXTURE.read_text())
    m = parse_metrics(data)
    # a file written before the conventions / evaluation records reads with their defaults
    data.update(conventions=to_json(m)["conventions"], evaluation=None)
    assert to_json(m) == data
    save_metrics(m, tmp_path / "m.json")
    assert json.loads((tmp_path / "m.json").read_text()) == data
    assert m.methods["pointuv"].categories["all"].fid.half_width == pytest.approx(
        0.5 * (m.methods["pointuv"].categories["all"].fid.ci_high - m.methods["pointuv"].categories["all"].fid.ci_low)
    )


def test_a_file_from_before_the_lpips_network_field_names_its_network():
    """The protocol record of a file written before `lpips_trunk` was a protocol field reads
    with the network its weights record names, so it pairs with a new run of its config."""
    data = json.loads(FIXTURE.read_text())
    old = get_protocol(resolution=128, views=2)
    data["protocol"] = old.to_json()
    m = parse_metrics(copy.deepcopy(data))  # random trunk (the fixture's)
    want = get_protocol(resolution=128, views=2, lpips_trunk="random")
    assert (m.protocol.name, m.protocol.checksum) == (want.label, want.checksum)
    assert m.protocol.name == "pointuv-v1+lpips_trunk=random,resolution=128,views=2"
    data["weights"].update(lpips_trunk="alexnet", lpips_calibrated=True)  # the paper's: as written
    assert parse_metrics(copy.deepcopy(data)).protocol.checksum == old.checksum
    data["weights"].update(lpips_trunk="random", lpips_calibrated=False)
    data["protocol"]["checksum"] = "0123456789ab"  # not what its fields give: left as it is
    assert parse_metrics(copy.deepcopy(data)).protocol.checksum == "0123456789ab"
    # the committed micro report (the CI gate's baseline) pairs with its own config's protocol
    micro = load_metrics(REPO / "reports" / "micro")
    p = protocol_from_config(config_from_mapping(micro.config).eval)
    assert (micro.protocol.name, micro.protocol.checksum) == (p.label, p.checksum)


@pytest.mark.parametrize(
    "edit, match",
    [
        (
            lambda d: d.update(schema_version=SCHEMA_VERSION + 1),
            r"schema version 4, this pointuv reads versions 1, 2, 3",
        ),
        (lambda d: d.pop("schema_version"), r"schema version None"),
        (lambda d: d["methods"]["pointuv"].update(colour="red"), r"methods\.pointuv: unknown key\(s\) 'colour'"),
        (
            lambda d: d["methods"]["pointuv"]["categories"]["chair"]["fid"].update(value="9.9"),
            r"methods\.pointuv\.categories\.chair\.fid\.value: expected a number",
        ),
        (lambda d: d["protocol"].pop("checksum"), r"protocol: missing key\(s\) 'checksum'"),
        (lambda d: d["dataset"].update(test_ids=["a"]), r"dataset\.test_ids: expected a mapping"),
    ],
)
def test_schema_rejects(edit, match):
    data = json.loads(FIXTURE.read_text())
    edit(data)
    with pytest.raises(SchemaError, match=match):
        parse_metrics(data)


def test_schema_rejects_non_finite(tmp_path):
    data = json.loads(FIXTURE.read_text())
    data["methods"]["pvd-tex"]["categories"]["all"]["kid"]["value"] = float("nan")
    with pytest.raises(SchemaError, match=r"pvd-tex\.categories\.all\.kid: value is not finite"):
        parse_metrics(data)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(SchemaError, match=r"bad\.json: not valid JSON \(line 1, column 2"):
        load_metrics(tmp_path / "bad.json")


def test_load_published_rejects_malformed(tmp_path):
    pub = rp.load_published()
    assert pub["table1"]["car"]["texture-fields"] == {"fid": 156.38, "kid": 13.64}
    assert pub["table2"]["chair"]["pointuv-no-fine"] == {"fid": 17.88, "kid": 0.76}
    (tmp_path / "p.yaml").write_text("table1: {}\ntable2: {}\n")
    with pytest.raises(ValueError, match="missing mapping 'table3'"):
        rp.load_published(tmp_path / "p.yaml")
