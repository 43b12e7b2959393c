"""`prepare --source authors` accepts what their loader accepts, each deviation a counted
warning; their released coarse maps and unmasked shape maps under the authors' settings; their
coarse VB term and per-batch hybrid drop (docs/authors.md, docs/data.md)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from harness.registry import get_method
from pointuv.config import DiffusionConfig, FineConfig, load_config
from pointuv.data.maps import smooth_map
from pointuv.data.prepare import prepare
from pointuv.data.shape import DatasetError, PreparedDataset, load_clip
from pointuv.diffusion.gaussian import (
    discretized_gaussian_log_likelihood,
    normal_kl,
    q_posterior,
    q_sample,
    training_loss,
)
from pointuv.diffusion.schedule import Schedule
from pointuv.stages.fine import ConditionCache, hybrid_keeps, release_conditions, training_conditions
from tests.authors_fixtures import CHAIR, write_variant_release
from tests.locations import REPO

ROOT = REPO
R = 32


@pytest.fixture(scope="module")
def variants(tmp_path_factory):
    root = tmp_path_factory.mktemp("variants") / "release"
    written = write_variant_release(root, R)
    out = root.parent / "prepared"
    summary = prepare(load_config(None, ["data.workers=1"]), "authors", root, out, "chair", progress=False)
    return root, written, out, summary


def test_every_variant_prepares_with_its_warning_counted(variants):
    root, _, out, s = variants
    assert s.ok and sorted(s.prepared) == ["a768", "clean", "lab7f", "nanpt", "notxt"] and not s.failed
    pts = root / "coarse_model" / CHAIR
    assert s.warnings == {
        "a768": [
            f"{root / 'clip_text_data' / CHAIR / 'a768.pt'}: a (768,) tensor, read as one embedding (1, 768) "
            "as their loader batches it"
        ],
        "nanpt": [
            f"{pts / 'save_4096' / 'nanpt.npz'}: 2 points have a non-finite normal; set to 0 as their loader does"
        ],
        "lab7f": [
            f"{pts / 'pca_json' / 'lab7f.json'}: style label 7.0 is a float; cast to 7 as their loader's "
            "astype(int) does"
        ],
        "notxt": [
            f"{root / 'clip_text_data' / CHAIR / 'notxt.pt'}: missing, but the shape is listed in test_text.lst; "
            "it prepares without clip_text.npy (pointuv-text names it if it needs it)"
        ],
    }
    text = s.format()
    assert "warnings 4 " in text and text.count("\n  warning ") == 4
    # a training shape without its released coarse map is a note of the summary
    assert any(
        n.startswith("1 of 3 prepared training shapes have no released coarse map") and "lab7f" in n for n in s.notes
    )


def test_variants_read_as_their_loader_reads_them(variants):
    root, written, out, _ = variants
    ds = PreparedDataset(out)
    np.testing.assert_array_equal(load_clip(out / "a768", "text"), written["clip_a768"][None])
    sh = ds["nanpt"]
    src = np.load(root / "coarse_model" / CHAIR / "save_4096" / "nanpt.npz")
    np.testing.assert_array_equal(sh.point_normals[[3, 17]], np.zeros((2, 3), np.float32))
    keep = np.setdiff1d(np.arange(len(src["normal"])), [3, 17])
    np.testing.assert_array_equal(sh.point_normals[keep], src["normal"][keep])
    assert [ds.style_label(i) for i in ("a768", "nanpt", "lab7f")] == [2, 5, 7]


def test_the_conditional_methods_name_a_shape_without_its_embeddings(variants):
    _, _, out, _ = variants
    ds = PreparedDataset(out)
    m = get_method("pointuv-text", load_config(ROOT / "configs" / "paper" / "chair-text.yaml"))
    assert m.sampling_condition([ds["clean"]], [0]).shape == (1, 768)
    with pytest.raises(DatasetError, match=r"notxt/clip_text.npy: missing \(the CLIP text embeddings of shape 'notxt'"):
        m.sampling_condition([ds["clean"], ds["notxt"]], [0, 1])
    # the unconditional method never reads them
    assert (
        get_method("pointuv", load_config(ROOT / "configs" / "paper" / "chair.yaml")).sampling_condition(
            [ds["notxt"]], [0]
        )
        is None
    )


def test_released_coarse_maps_are_the_fine_training_condition(variants):
    root, written, out, _ = variants
    ds = PreparedDataset(out)
    for sid, img in written["coarse_png"].items():
        sh = ds[sid]
        assert np.array_equal(np.asarray(Image.open(sh.root / "coarse_release.png")), img)
        coarse, smooth = release_conditions(sh)
        np.testing.assert_array_equal(coarse.permute(1, 2, 0).numpy(), img.astype(np.float32) / 255)
        np.testing.assert_array_equal(
            smooth.permute(1, 2, 0).numpy(), smooth_map(img.astype(np.float32) / 255, sh.mask)
        )
        assert not torch.equal(coarse, training_conditions(sh)[0])
    # without one (lab7f): the simulated map
    for got, want in zip(release_conditions(ds["lab7f"]), training_conditions(ds["lab7f"])):
        assert torch.equal(got, want)
    # the method's cache takes the source from fine.coarse_source (the paper configs: release)
    m = get_method("pointuv", load_config(ROOT / "configs" / "paper" / "chair.yaml"))
    assert m.cfg.fine.coarse_source == "release"
    assert load_config(ROOT / "configs" / "toy.yaml").fine.coarse_source == "simulated"
    cache = ConditionCache(fn=release_conditions)
    assert torch.equal(cache(ds["a768"])[0], release_conditions(ds["a768"])[0])


def test_shape_maps_off_the_charts_as_their_release_has_them(variants):
    _, _, out, _ = variants
    sh = PreparedDataset(out)["a768"]
    masked, release = sh.shape_map("masked"), sh.shape_map("release")
    on = torch.from_numpy(sh.mask)
    torch.testing.assert_close(masked[:, on], release[:, on], rtol=0, atol=0)
    assert not masked[:, ~on].any()
    # what their networks see: the junk positions the fixture wrote off the charts, NaN normals -> 0
    assert float(release[4:7][:, ~on].abs().max()) > 1.0
    assert torch.isfinite(release).all() and not release[0:3][:, ~on].any()
    # a shape without shape_release.npz (not from the authors' release) has only its prepared maps
    from tests.shape_fixtures import toy_sphere_shape

    toy = toy_sphere_shape()
    assert torch.equal(toy.shape_map("release"), toy.shape_map())
    with pytest.raises(ValueError, match="shape_map source 'raw'"):
        toy.shape_map("raw")


def test_position_off_chart_values_match_the_release_file(variants):
    root, _, out, _ = variants
    sh = PreparedDataset(out)["nanpt"]
    z = np.load(root / "uv_model_512" / CHAIR / "nanpt" / "uv_position_512.npz")
    pos = z["points"].reshape(R, R, 3)[::-1]  # their rows are bottom-up
    release = sh.shape_map("release")
    np.testing.assert_array_equal(release[4:7].permute(1, 2, 0).numpy(), pos.astype(np.float32))
    nrm = np.nan_to_num(z["normals"].reshape(R, R, 3)[::-1], nan=0.0).astype(np.float32)
    np.testing.assert_array_equal(release[0:3].permute(1, 2, 0).numpy(), nrm)


# --------------------------------------------------------------------------- training as theirs


def _vb_reference(x0, x_t, t, schedule, out):
    """improved-diffusion's VB term written out: KL of the posteriors in bits, the decoder NLL at t = 0."""
    pred, v = out.chunk(2, dim=1)
    frac = (v + 1) / 2
    min_log = schedule.posterior_log_variance_clipped[t].float().view(-1, 1, 1)
    max_log = torch.log(schedule.betas)[t].float().view(-1, 1, 1)
    log_var = frac * max_log + (1 - frac) * min_log
    mean, _, true_log = q_posterior(pred, x_t, t, schedule)
    true_mean, _, _ = q_posterior(x0, x_t, t, schedule)
    kl = normal_kl(true_mean, true_log, mean, log_var).mean(dim=(1, 2)) / np.log(2.0)
    nll = -discretized_gaussian_log_likelihood(x0, mean, 0.5 * log_var).mean(dim=(1, 2)) / np.log(2.0)
    return kl, nll


def test_the_authors_coarse_vb_term_is_unscaled_without_the_t0_term():
    sched = Schedule.from_config(DiffusionConfig(steps=64))
    g = torch.Generator().manual_seed(0)
    x0 = torch.rand(4, 3, 50, generator=g) * 2 - 1
    eps = torch.randn(4, 3, 50, generator=g)
    t = torch.tensor([0, 5, 31, 63])
    out = torch.randn(4, 6, 50, generator=g) * 0.5
    f = lambda x, ts: out  # noqa: E731
    ours = training_loss(f, x0, t, eps, sched, "x0", "learned_range")
    theirs = training_loss(f, x0, t, eps, sched, "x0", "learned_range", vb_terms="authors")
    kl, nll = _vb_reference(x0, q_sample(x0, t, eps, sched), t, sched, out)
    want_ours = torch.where(t == 0, nll, kl) * (64 / 1000)
    want_theirs = torch.where(t == 0, torch.zeros_like(kl), kl)
    # two float32 evaluations of the same formulas in another order: relative 1e-5 of values ~1
    torch.testing.assert_close(ours["vb"], want_ours, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(theirs["vb"], want_theirs, rtol=1e-5, atol=1e-6)
    assert float(theirs["vb"][0]) == 0.0 and float(ours["vb"][0]) > 0
    torch.testing.assert_close(theirs["mse"], ours["mse"], rtol=0, atol=0)
    with pytest.raises(ValueError, match="vb_terms='both'"):
        training_loss(f, x0, t, eps, sched, "x0", "learned_range", vb_terms="both")


def test_hybrid_drop_per_batch_keeps_or_drops_the_whole_batch():
    per_batch = FineConfig(hybrid_drop="batch")
    seen = set()
    for step in range(40):
        gens = [torch.Generator().manual_seed(1000 * step + j) for j in range(6)]
        keep = hybrid_keeps(per_batch, gens)
        assert keep.dtype == torch.bool and len(set(keep.tolist())) == 1
        # the batch's draw is its first sample's own draw; every generator drew once
        assert bool(keep[0]) == bool(torch.rand((), generator=torch.Generator().manual_seed(1000 * step)) < 0.3)
        assert all(torch.equal(g.get_state(), _after_one_draw(1000 * step + j)) for j, g in enumerate(gens))
        seen.add(bool(keep[0]))
        sample = hybrid_keeps(FineConfig(), [torch.Generator().manual_seed(1000 * step + j) for j in range(6)])
        assert sample.tolist() == [
            bool(torch.rand((), generator=torch.Generator().manual_seed(1000 * step + j)) < 0.3) for j in range(6)
        ]
    assert seen == {True, False}


def _after_one_draw(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    torch.rand((), generator=g)
    return g.get_state()


def test_the_paper_configs_train_as_the_authors_the_toy_configs_as_before():
    paper = load_config(ROOT / "configs" / "paper" / "chair.yaml")
    assert (paper.coarse.vb_terms, paper.fine.hybrid_drop, paper.coarse.shape_map, paper.fine.shape_map) == (
        "authors",
        "batch",
        "release",
        "release",
    )
    for name in ("toy", "micro"):
        cfg = load_config(ROOT / "configs" / f"{name}.yaml")
        assert (cfg.coarse.vb_terms, cfg.fine.hybrid_drop, cfg.fine.coarse_source, cfg.coarse.shape_map) == (
            "rescaled",
            "sample",
            "simulated",
            "masked",
        )
    # fields at their defaults stay out of the stage keys, so runs keyed before keep their keys
    m = get_method("pointuv", load_config(ROOT / "configs" / "micro.yaml"))
    for stage in ("coarse", "fine"):
        assert "vb_terms" not in str(m.stage_config(stage)) and "hybrid_drop" not in str(m.stage_config(stage))
    other = get_method("pointuv", load_config(ROOT / "configs" / "micro.yaml", ["fine.hybrid_drop=batch"]))
    assert other.stage_key("fine") != m.stage_key("fine") and other.stage_key("coarse") == m.stage_key("coarse")


@pytest.fixture(scope="module")
def edge_release(tmp_path_factory):
    """A release of one training and one test shape whose files sit on the loader's edges: the
    test shape's position normals all NaN, one masked texel of its mask exactly at the threshold
    and one just below, the training shape's style label 7.6."""
    from tests.authors_fixtures import write_shape, write_splits

    root = tmp_path_factory.mktemp("edges") / "release"
    shapes = {
        sid: write_shape(root, sid, off, R, 48, seed, label=lab)
        for sid, off, seed, lab in (("tr", 0.1, 3, 1), ("te", -0.1, 4, None))
    }
    d = root / "uv_model_512" / CHAIR / "te"
    z = dict(np.load(d / "uv_position_512.npz"))
    z["normals"][:] = np.nan
    np.savez(d / "uv_position_512.npz", **z)
    m8 = np.asarray(Image.open(d / "uv_mask_512.png")).copy()
    rows, cols = np.nonzero(shapes["te"]["mask"])
    at, below = (rows[0], cols[0]), (rows[1], cols[1])
    m8[at], m8[below] = 128, 127
    Image.fromarray(m8).save(d / "uv_mask_512.png")
    (root / "coarse_model" / CHAIR / "pca_json" / "tr.json").write_text('{"label": 7.6, "weight": 0.5}')
    write_splits(root, {"train": ["tr"], "test": ["te"]})
    out = root.parent / "prepared"
    summary = prepare(load_config(None, ["data.workers=1"]), "authors", root, out, "chair", progress=False)
    return root, out, summary, at, below


def test_all_nan_position_normals_are_a_counted_warning(edge_release):
    root, out, s, _, _ = edge_release
    pos = root / "uv_model_512" / CHAIR / "te" / "uv_position_512.npz"
    n = int(np.asarray(PreparedDataset(out)["te"].mask).sum())
    assert s.warnings["te"] == [
        f"{pos}: {n} of {n} masked texels have a non-finite normal; set to 0 as their loader does"
    ]
    assert not np.asarray(PreparedDataset(out)["te"].normal).any()


def test_a_mask_texel_at_exactly_the_threshold_is_inside(edge_release):
    _, out, _, at, below = edge_release
    mask = np.asarray(PreparedDataset(out)["te"].mask)
    assert mask[at] and not mask[below]


def test_a_float_style_label_is_truncated_with_a_warning(edge_release):
    root, out, s, _, _ = edge_release
    assert PreparedDataset(out).style_label("tr") == 7
    assert s.warnings["tr"] == [
        f"{root / 'coarse_model' / CHAIR / 'pca_json' / 'tr.json'}: style label 7.6 is a float; cast to 7 as "
        "their loader's astype(int) does"
    ]
