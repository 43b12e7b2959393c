"""Calibration textures (oracle, retrieval, mean colour, noise): properties and their FID order."""

import numpy as np
import pytest
import torch

from eval.calibration import REFERENCE_ROWS, CalibrationTextures, mean_texel_colour, oracle_protocol, transfer_texture
from eval.protocol import get_protocol


@pytest.fixture(scope="module")
def toy(toy_prepared):
    ds, cfg = toy_prepared
    return ds.shapes("train"), ds.shapes("test"), cfg


def test_mean_colour_is_constant_per_texel_and_the_pooled_texel_mean(toy):
    train, test, cfg = toy
    cal = CalibrationTextures(train, seed=0, dilate_texels=cfg.data.dilate)
    t = cal.texture("mean-colour", test[0])
    assert t.shape == (3, test[0].resolution, test[0].resolution) and t.dtype == torch.float32
    assert torch.equal(t, t[:, :1, :1].expand_as(t))
    pooled = np.concatenate([s.texture[s.mask] for s in train]).astype(np.float64).mean(0)
    np.testing.assert_allclose(t[:, 0, 0].numpy(), pooled, rtol=1e-6)
    np.testing.assert_allclose(mean_texel_colour(train), pooled, rtol=1e-12)


def test_retrieval_of_a_shape_onto_itself_is_its_own_gt(toy):
    """Exact wherever the nearest surface point is unique. Texels on a chart seam can share one
    surface point with another texel of a different GT colour; there the transfer takes one of
    those colours."""
    from scipy.spatial import cKDTree

    train, _, cfg = toy
    for sh in train:
        own = transfer_texture(sh, sh, dilate_texels=cfg.data.dilate)
        c, gt = sh.coord[sh.mask], sh.texture[sh.mask]
        tied = cKDTree(c).query_ball_point(c, r=0.0)
        ambiguous = np.array([len({tuple(gt[j]) for j in t}) > 1 for t in tied])
        np.testing.assert_array_equal(own[sh.mask][~ambiguous], gt[~ambiguous])
        for k in np.flatnonzero(ambiguous):
            assert any(np.array_equal(own[sh.mask][k], gt[j]) for j in tied[k])
        if not ambiguous.any():
            np.testing.assert_allclose(own, sh.texture, atol=1e-6)  # the dilated border too


def test_retrieval_takes_the_nearest_surface_point_of_another_training_shape(toy):
    train, test, cfg = toy
    cal = CalibrationTextures(train, seed=0, dilate_texels=cfg.data.dilate)
    sh = test[0]
    src = cal.retrieval_source(sh.shape_id, category=sh.category)
    assert src.shape_id in {s.shape_id for s in train} and src.shape_id != sh.shape_id
    assert src.category == sh.category  # the toy training split has both categories
    t = cal.texture("retrieval", sh).permute(1, 2, 0).numpy()
    # brute force: one texel's nearest valid source texel by exhaustive distance
    ys, xs = np.nonzero(sh.mask)
    for y, x in zip(ys[::37], xs[::37]):
        d = np.linalg.norm(src.coord[src.mask] - sh.coord[y, x], axis=1)
        np.testing.assert_allclose(t[y, x], src.texture[src.mask][np.argmin(d)], atol=1e-6)
    assert 0.0 <= t.min() and t.max() <= 1.0


def test_rows_are_seeded_per_shape_id_not_by_order(toy):
    train, test, cfg = toy
    a = CalibrationTextures(train, seed=3, dilate_texels=cfg.data.dilate)
    b = CalibrationTextures(list(reversed(train)), seed=3, dilate_texels=cfg.data.dilate)
    for row in REFERENCE_ROWS:
        fa = a.textures(row, test)
        fb = b.textures(row, list(reversed(test)))
        assert fa.keys() == fb.keys() and all(torch.equal(fa[k], fb[k]) for k in fa)
    noise = a.texture("noise", test[0])
    assert 0.0 <= float(noise.min()) and float(noise.max()) < 1.0 and abs(float(noise.mean()) - 0.5) < 0.05
    assert not torch.equal(noise, CalibrationTextures(train, seed=4).texture("noise", test[0]))
    assert not torch.equal(noise, a.texture("noise", test[1]))
    assert torch.equal(a.texture("oracle", test[0]), test[0].texture_tensor())
    with pytest.raises(ValueError, match="unknown reference row 'gt'; choose from oracle, retrieval"):
        a.texture("gt", test[0])


def test_oracle_cameras_are_an_independent_draw():
    p = get_protocol()
    o = oracle_protocol(p)
    real = p.cameras("chair/x", "real")
    oracle = o.cameras("chair/x", "fake", 0)
    assert len(real) == len(oracle) == p.views
    assert all((r.azimuth, r.elevation) != (q.azimuth, q.elevation) for r, q in zip(real, oracle))
    assert p.cameras("chair/x", "fake", 0) == real  # paired: methods share the real cameras
    assert (o.views, o.resolution, o.resize) == (p.views, p.resolution, p.resize)


def test_fid_order_oracle_below_retrieval_below_noise(toy):
    """On the suite's toy set (2 test meshes x 4 views, real Inception): the order the rows are
    meant to give. Mean colour is not asserted: on 8 images it lands below retrieval."""
    from eval.api import fake_features, real_features
    from eval.metrics import fid_from_features

    train, test, cfg = toy
    p = get_protocol(resolution=128)
    cal = CalibrationTextures(train, seed=0, dilate_texels=cfg.data.dilate)
    real = real_features(test, p, progress=False)
    fid = {}
    for row in ("oracle", "retrieval", "noise"):
        proto = oracle_protocol(p) if row == "oracle" else p
        fid[row] = fid_from_features(
            real.features, fake_features(test, cal.textures(row, test), proto, progress=False).features
        )
    assert fid["oracle"] < fid["retrieval"] < fid["noise"], fid
