"""Report layout for a reader: paper columns first and the rest in a details table, the best
method (and ties under the paired test) marked, the t_c claim worded from its p-values, one
panel per metric in the t_c figure, the per-method figure with reference rows as bands, and the
HTML page's table of contents."""

from __future__ import annotations

import copy
import json
import re

import numpy as np
import pandas as pd
from matplotlib.patches import Polygon, Rectangle

from eval.bootstrap import SignFlip
from eval.schema import parse_metrics
from harness import report as rp
from harness import report_figures as rf
from harness import report_layout as lay
from harness.report_rows import categories_of, row_label
from harness.report_sweep import sweep_claim
from harness.report_tables import table1
from tests.harness.test_report import FIXTURE, make_run


def _flip(value: float, p: float) -> SignFlip:
    """A sign-flip result whose two-sided p is `p` (exact, 100 patterns)."""
    k = int(round(p * 100))
    null = np.r_[np.full(k, abs(value) + 1.0), np.zeros(100 - k)]
    t = SignFlip(value, null, True)
    assert abs(t.p_two_sided() - p) < 1e-9
    return t


def _metrics(with_reference: bool = True):
    d = json.loads(FIXTURE.read_text())
    if with_reference:
        ref = copy.deepcopy(d["methods"]["pointuv"])
        ref.update(
            description="mean texel colour",
            stages={},
            knobs={},
            lpips=None,
            role="reference",
            sample_seconds_per_mesh=None,
            features=None,
        )
        d["methods"]["mean-colour"] = ref
    return parse_metrics(d)


def test_paper_columns_first_and_the_rest_in_details():
    df = pd.DataFrame(
        [
            {
                "method": "A",
                "chair FID": "1",
                "chair KID x1e2": "2",
                "chair N": "3 meshes",
                "chair FID (paper)": "9.9",
                "vs Point-UV: all Δ FID [95% CI], p": "+1",
                "flag": "",
                "new diagnostic": "x",
            }
        ]
    )
    compact, details = lay.split_columns(df)
    assert list(compact.columns) == ["method", "chair FID", "chair KID x1e2", "chair FID (paper)"]
    assert list(details.columns) == [
        "method",
        "chair N",
        "vs Point-UV: all Δ FID [95% CI], p",
        "flag",
        "new diagnostic",
    ]
    assert lay.split_columns(df[["method", "chair FID"]])[1] is None
    # a table without the paper's columns (Table 1b) keeps its values, its tests go to the details
    diag = pd.DataFrame(
        {"method": ["a"], "SWD": ["0.1"], "SWD vs Point-UV: Δ, p": ["+0.1, p 0.5"], "style TV": ["0.2"]}
    )
    c, d = lay.split_columns(diag)
    assert list(c.columns) == ["method", "SWD", "style TV"] and list(d.columns) == ["method", "SWD vs Point-UV: Δ, p"]


def test_best_and_ties_come_from_the_paired_test():
    m = _metrics()
    t = table1(m, {"table1": {}})
    main = categories_of(m)[-1]
    best = lay.best_key(m, t.long, main)
    fids = {
        k: r.categories[main].fid.value
        for k, r in m.methods.items()
        if r.role != "reference" and k in set(t.long.method)
    }
    assert best == min(fids, key=fids.get) and best != "mean-colour"
    others = sorted(k for k in fids if k != best)
    tests = {others[0]: _flip(3.0, 0.40), others[1]: _flip(9.0, 0.01), "mean-colour": _flip(1.0, 0.9)}
    marked = lay.mark_best(t, m, main, tests)
    cell = dict(zip(marked.wide.method, marked.wide.best))
    label = lambda k: row_label(m, k, "comparison")  # noqa: E731
    assert cell[label(best)] == "best" and cell[label(others[0])] == "tied (p 0.40)" and cell[label(others[1])] == ""
    assert cell["mean-colour (reference)"] == ""  # reference rows are never ranked
    assert "two-sided p >= 0.05" in marked.notes[0]
    assert "ties are not tested" in lay.mark_best(t, m, main, None).notes[0]


def test_tc_claim_is_worded_from_p_values():
    m = _metrics(False)
    pts = sorted(m.t_c_sweep.points, key=lambda p: p.t_c)
    paper = next(p for p in pts if abs(p.t_c - 0.4) < 1e-9)
    none = sweep_claim(pts, paper, lambda p: _flip(-0.02, 0.98))
    assert none.startswith("no t_c differs in FID from t_c = 0.4 at p < 0.05 (smallest p 0.980")
    assert "lowest FID at" not in none and "within the noise" in none
    some = sweep_claim(pts, paper, lambda p: _flip(+5.0, 0.01) if p.t_c == 1.0 else _flip(0.1, 0.5))
    assert "for t_c = 1.00 (Δ FID +5.00, p 0.010); none is lower than at t_c = 0.4" in some
    assert "no paired test" in sweep_claim(pts, paper, None)


def test_tc_figure_has_one_panel_per_metric_with_references_in_its_units():
    m = _metrics()
    fig = rf.tc_sweep_figure(m)
    assert [a.get_title() for a in fig.axes] == ["FID", "KID x 10^2"]  # no twin axis
    fk = m.methods["mean-colour"].categories[m.t_c_sweep.category]
    for ax, value in zip(fig.axes, (fk.fid.value, 100 * fk.kid.value)):
        assert any(np.allclose(line.get_ydata(), value) for line in ax.get_lines() if len(line.get_ydata()) == 2)


def test_methods_figure_draws_intervals_and_reference_bands():
    m = _metrics()
    fig = rf.methods_figure(m)
    titles = [a.get_title() for a in fig.axes]
    assert titles == ["FID (lower is better)", "KID x 10^2 (lower is better)", "LPIPS diversity (higher is better)"]
    fid_ax = fig.axes[0]
    labels = [t.get_text() for t in fid_ax.get_xticklabels()]
    assert "mean-colour" not in " ".join(labels) and "Point-UV (ours)" in labels
    fk = m.methods["mean-colour"].categories["all"]
    bands = [p for p in fid_ax.patches if isinstance(p, (Polygon, Rectangle))]
    spans = [
        (b.get_y(), b.get_y() + b.get_height()) if isinstance(b, Rectangle) else tuple(np.asarray(b.get_xy())[:, 1])
        for b in bands
    ]
    ys = sorted({round(float(y), 6) for span in spans for y in span})
    assert ys == [round(fk.fid.ci_low, 6), round(fk.fid.ci_high, 6)]  # the reference's interval as a band
    pointuv = m.methods["pointuv"].categories["all"].fid
    i = labels.index("Point-UV (ours)")
    segments = [seg for c in fid_ax.collections for seg in c.get_segments()]
    assert any(np.allclose(seg, [[i, pointuv.ci_low], [i, pointuv.ci_high]]) for seg in segments)


def test_html_has_a_table_of_contents_and_expandable_details(tmp_path):
    run = make_run(tmp_path)
    rep = rp.build_report(run, tmp_path / "out")
    text = (rep.out_dir / "index.html").read_text()
    toc = re.search(r'<nav class="toc">(.*?)</nav>', text, re.S).group(1)
    for t in rep.tables:
        assert f'href="#{t.name}"' in toc and f'id="{t.name}"' in text
    assert all(f'href="#fig-{name}"' in toc for name in rep.figures)
    assert text.count("<details><summary>Details") >= 3 and "<details><summary>Notes" in text
    md = (rep.out_dir / "table1.md").read_text()
    assert md.index("| method | best |") < md.index("Details:") < md.index("_protocol ")
