"""harness.swd_sets: SWD descriptors and records from a run's render PNGs (the gate's SWD row:
tests/harness/test_gate.py)."""

import numpy as np
import pytest

from eval.swd import patch_descriptors, sign_flip_swd, swd
from harness.swd_sets import has_renders, render_paths, renders_digest, set_descriptors, swd_records
from pointuv.io import save_png
from tests.swd_fixtures import IDS, SIZE, VIEWS, striped_views, toy_run


@pytest.fixture
def run(tmp_path):
    return toy_run(tmp_path)


def test_descriptors_are_the_png_pixels(run):
    d = set_descriptors(run, "pointuv", IDS, VIEWS, 1)
    want = patch_descriptors(striped_views(11).transpose(0, 3, 1, 2).astype(np.float64) / 255.0, IDS[1])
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
    save_png(render_paths(run, "pointuv", IDS[2], VIEWS, 0)[1], striped_views(99)[0])
    assert renders_digest(run, "pointuv", IDS, VIEWS, 1) != before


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
