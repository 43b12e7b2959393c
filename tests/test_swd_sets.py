"""harness.swd_sets and the gate's SWD row: descriptors from a run's render PNGs."""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from eval.schema import MethodResult
from eval.swd import patch_descriptors, sign_flip_swd, swd
from harness.regress import Tolerance, compare, swd_tests
from harness.swd_sets import has_renders, render_paths, renders_digest, set_descriptors, swd_gate_test, swd_records
from pointuv.io import save_png

VIEWS, SIZE = 2, 64
IDS = [f"chair/m{i}" for i in range(4)]


def _views(seed: int, blur: float = 0.0) -> np.ndarray:
    """(V, H, W, 3) uint8: a striped, noisy disc on white."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:SIZE, :SIZE] / SIZE
    out = np.full((VIEWS, SIZE, SIZE, 3), 255, np.uint8)
    for v in range(VIEWS):
        disc = (xx - 0.5) ** 2 + (yy - 0.5) ** 2 < 0.09
        tex = 0.4 + 0.2 * (np.sin(2 * np.pi * rng.uniform(6, 10) * (xx + 0.3 * yy)) > 0)
        tex = np.clip(tex[..., None] + 0.05 * rng.standard_normal((SIZE, SIZE, 3)), 0, 1)
        if blur:
            tex = gaussian_filter(tex, (blur, blur, 0))
        out[v][disc] = np.round(tex[disc] * 255).astype(np.uint8)
    return out


def _write(run, set_name, seed0, blur=0.0, real=False):
    for i, sid in enumerate(IDS):
        for p, img in zip(render_paths(run, set_name, sid, VIEWS, None if real else 0), _views(seed0 + i, blur)):
            p.parent.mkdir(parents=True, exist_ok=True)
            save_png(p, img)


@pytest.fixture
def run(tmp_path):
    _write(tmp_path, "real", 0, real=True)
    _write(tmp_path, "pointuv", 10)
    _write(tmp_path, "blurry", 10, blur=1.5)
    return tmp_path


def test_descriptors_are_the_png_pixels(run):
    d = set_descriptors(run, "pointuv", IDS, VIEWS, 1)
    want = patch_descriptors(_views(11).transpose(0, 3, 1, 2).astype(np.float64) / 255.0, IDS[1])
    assert all(np.array_equal(a, b) for a, b in zip(d[IDS[1]], want))
    assert has_renders(run, "pointuv", IDS, VIEWS, 1) and not has_renders(run, "pointuv", IDS, VIEWS, 2)


def test_records_are_the_exact_swd_with_the_paired_test(run):
    real = set_descriptors(run, "real", IDS, VIEWS, None)
    sets = {k: set_descriptors(run, k, IDS, VIEWS, 1) for k in ("pointuv", "blurry")}
    rec = swd_records(real, sets, n_perm=100, seed=0, digests={"blurry": "abc"})
    assert rec["pointuv"].value == pytest.approx(swd(real, sets["pointuv"]).mean, rel=1e-12)
    assert rec["blurry"].value > 2 * rec["pointuv"].value
    assert len(rec["blurry"].per_level) == 3 and rec["blurry"].renders_sha1 == "abc"
    assert rec["pointuv"].p_vs_pointuv is None and rec["pointuv"].delta_vs_pointuv is None
    t = sign_flip_swd(real, sets["blurry"], sets["pointuv"], n_perm=100, seed=0)
    assert rec["blurry"].delta_vs_pointuv == t.value > 0 and rec["blurry"].p_vs_pointuv == t.p_two_sided()
    assert rec["blurry"].p_vs_pointuv == pytest.approx(2 / 16)  # 4 meshes: every pattern, the two extremes


def test_digest_follows_the_file_bytes(run):
    before = renders_digest(run, "pointuv", IDS, VIEWS, 1)
    assert renders_digest(run, "pointuv", IDS, VIEWS, 1) == before
    save_png(render_paths(run, "pointuv", IDS[2], VIEWS, 0)[1], _views(99)[0])
    assert renders_digest(run, "pointuv", IDS, VIEWS, 1) != before


def test_gate_row_flags_blur_and_not_itself(run, tmp_path):
    real = set_descriptors(run, "real", IDS, VIEWS, None)
    base, blur = (set_descriptors(run, k, IDS, VIEWS, 1) for k in ("pointuv", "blurry"))
    patterns = Tolerance(resamples=100).patterns(IDS)
    delta, t = swd_gate_test(real, blur, base, 0.0, patterns)
    assert delta > 0 and t.p == pytest.approx(1 / 16)
    same, t_same = swd_gate_test(real, base, base, 0.0, patterns)
    assert (same, t_same.p) == (0.0, 1.0)
    # a margin above the damage: not worse beyond it
    assert swd_gate_test(real, blur, base, 2 * delta, patterns)[1].p > 0.5


def test_swd_tests_read_the_runs_and_refuse_changed_baseline_renders(run, tmp_path):
    # the candidate run: the blurry set under the method's name
    cand = tmp_path / "cand"
    _write(cand, "real", 0, real=True)
    _write(cand, "pointuv", 10, blur=1.5)
    real = set_descriptors(run, "real", IDS, VIEWS, None)
    base_rec = swd_records(
        real,
        {"pointuv": set_descriptors(run, "pointuv", IDS, VIEWS, 1)},
        n_perm=10,
        seed=0,
        digests={"pointuv": renders_digest(run, "pointuv", IDS, VIEWS, 1)},
    )["pointuv"]
    baseline = MethodResult("x", {}, {}, {}, set_metrics={"swd": base_rec})
    tol = Tolerance(resamples=100).with_margins(swd=0.0)
    got = swd_tests(cand, cand, run, "pointuv", baseline, IDS, VIEWS, 1, tol)
    assert got["swd"][1].p == pytest.approx(1 / 16)
    cand_res = MethodResult(
        "x",
        {},
        {},
        {},
        set_metrics={
            "swd": swd_records(real, {"pointuv": set_descriptors(cand, "pointuv", IDS, VIEWS, 1)}, n_perm=10, seed=0)[
                "pointuv"
            ]
        },
    )
    rows = compare(baseline, cand_res, tol, ["swd"], diagnostics=got)
    # decided on its sign-flip p: every one of the 16 patterns of 4 meshes puts the blurry set
    # on top, the smallest p 4 meshes allow, which is above 0.05: tested, and not flagged at this N
    assert [r.metric for r in rows] == ["swd"] and rows[0].excess > 0
    assert rows[0].p_value == pytest.approx(1 / 16) and not rows[0].worse
    # the baseline's renders changed since its SWD was measured: no paired p (point difference)
    save_png(render_paths(run, "pointuv", IDS[0], VIEWS, 0)[0], _views(50)[0])
    assert swd_tests(cand, cand, run, "pointuv", baseline, IDS, VIEWS, 1, tol) == {"swd": (None, None)}
    # renders missing: the same
    assert swd_tests(cand, cand, tmp_path / "nowhere", "pointuv", baseline, IDS, VIEWS, 1, tol) == {"swd": (None, None)}


def test_a_mesh_the_swd_cannot_use_is_reported_not_dropped_silently(run):
    blank = render_paths(run, "pointuv", IDS[3], VIEWS, 0)[1]
    save_png(blank, np.full((SIZE, SIZE, 3), 255, np.uint8))  # a view that sees no surface
    skipped = {}
    d = set_descriptors(run, "pointuv", IDS, VIEWS, 1, skipped=skipped)
    assert sorted(d) == IDS[:3] and list(skipped) == [IDS[3]] and "no covered pixel" in skipped[IDS[3]]
    with pytest.raises(Exception, match="no covered pixel"):
        set_descriptors(run, "pointuv", IDS, VIEWS, 1)
    real = set_descriptors(run, "real", IDS, VIEWS, None)
    rec = swd_records(real, {"pointuv": d, "blurry": set_descriptors(run, "blurry", IDS, VIEWS, 1)}, n_perm=10, seed=0)
    assert rec["pointuv"].n_meshes == 3 and rec["blurry"].n_meshes == 4
    assert rec["blurry"].p_vs_pointuv is not None  # tested on the 3 meshes both hold
