"""The pointuv-v1 and authors-v1 protocols: paper values, pinned checksums, variants, seeded cameras, texture rules."""

import math

import numpy as np
import pytest

from eval.protocol import INCEPTION_SHA1, PROTOCOLS, Protocol, ProtocolError, get_protocol, protocol_from_config
from pointuv.config import EvalConfig


def test_pointuv_v1_is_the_papers_protocol():
    p = get_protocol("pointuv-v1")
    assert p is PROTOCOLS["pointuv-v1"]
    assert (p.views, p.resolution, p.radius, p.background) == (4, 512, 1.2, 1.0)
    assert p.fovy_deg == pytest.approx(2 * math.degrees(math.atan(16 / 35)))
    assert (p.azimuth_deg, p.elevation_deg) == ((0.0, 360.0), (0.0, 30.0))
    assert (p.resize, p.feature_size, p.feature_dim, p.weights_sha1) == ("clean", 299, 2048, INCEPTION_SHA1)
    assert (p.kid_subsets, p.kid_subset_size, p.kid_degree, p.kid_coef0) == (100, 1000, 3, 1.0)
    assert (p.lpips_net, p.lpips_samples, p.paired_cameras, p.gbuffer_backend) == ("alex", 5, True, "raycast")
    assert p.label == "pointuv-v1" and p.variant == ()


def test_checksum_is_pinned():
    # Changing any field of pointuv-v1 changes what its numbers mean: make a new protocol instead.
    assert get_protocol().checksum == "31c258ed2497"
    assert get_protocol().feature_checksum == "bf9f58c5d908"
    j = get_protocol().to_json()
    assert j["name"] == "pointuv-v1" and j["checksum"] == "31c258ed2497" and j["spec"]["views"] == 4


def test_variants_are_labelled_and_change_the_checksum():
    base = get_protocol()
    leg = get_protocol(resize="legacy", kid_seed=3)
    assert leg.label == "pointuv-v1+kid_seed=3,resize=legacy"
    assert leg.checksum != base.checksum and leg.feature_checksum != base.feature_checksum
    kid_only = get_protocol(kid_subsets=10)
    assert kid_only.checksum != base.checksum and kid_only.feature_checksum == base.feature_checksum
    assert get_protocol(views=4) == base  # unchanged value: no variant
    assert str(base) == f"pointuv-v1 (checksum {base.checksum})"


def test_protocol_from_config():
    assert protocol_from_config(EvalConfig()) == get_protocol()
    p = protocol_from_config(EvalConfig(paired_cameras=False, gbuffer_backend="pyrender"))
    assert p.label == "pointuv-v1+gbuffer_backend=pyrender,paired_cameras=false"


def test_the_lpips_network_is_in_the_label_and_checksum_not_the_feature_key(tmp_path, monkeypatch):
    base = get_protocol()
    assert base.lpips_trunk == "alexnet" and "lpips_trunk" not in base.spec()  # the pinned checksum kept
    st, rnd = get_protocol(lpips_trunk="st-alex"), get_protocol(lpips_trunk="random")
    assert (st.label, rnd.label) == ("pointuv-v1+lpips_trunk=st-alex", "pointuv-v1+lpips_trunk=random")
    assert len({base.checksum, st.checksum, rnd.checksum}) == 3
    assert st.feature_checksum == rnd.feature_checksum == base.feature_checksum  # renders and features alike
    with pytest.raises(ProtocolError, match="lpips_trunk must be one of"):
        get_protocol(lpips_trunk="vgg")
    # auto: resolved when the protocol is made (no AlexNet file here: the calibrated ST network)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.delenv("POINTUV_LPIPS_TRUNK", raising=False)
    assert protocol_from_config(EvalConfig(lpips_trunk="auto")) == st
    assert protocol_from_config(EvalConfig(lpips_trunk="random")) == rnd


def test_protocol_errors():
    with pytest.raises(ProtocolError, match="unknown evaluation protocol 'pointuv-v9'"):
        get_protocol("pointuv-v9")
    with pytest.raises(ProtocolError, match="unknown protocol field.*resise"):
        get_protocol(resise="clean")
    with pytest.raises(ProtocolError, match="resize must be one of"):
        get_protocol(resize="bicubic")
    with pytest.raises(ProtocolError, match="gbuffer_backend must be one of"):
        get_protocol(gbuffer_backend="nvdiffrast")
    with pytest.raises(ProtocolError, match="views must be >= 1"):
        Protocol(views=0)
    with pytest.raises(ProtocolError, match="lpips_samples must be >= 2"):
        get_protocol(lpips_samples=1)
    with pytest.raises(ProtocolError, match="camera role"):
        get_protocol().cameras("a", role="gt")


def test_cameras_are_seeded_per_mesh_and_view_golden():
    p = get_protocol()
    cams = p.cameras("chair/abc")
    assert cams[0].azimuth == pytest.approx(152.02462199771304, abs=1e-12)
    assert cams[0].elevation == pytest.approx(11.444334891634016, abs=1e-12)
    assert [c.azimuth for c in p.cameras("chair/abc")] == [c.azimuth for c in cams]
    assert p.cameras("chair/abd")[0].azimuth != cams[0].azimuth
    assert get_protocol(camera_seed=1).cameras("chair/abc")[0].azimuth != cams[0].azimuth
    # paired: real and every generated sample share the views
    assert p.cameras("chair/abc", "real") == cams == p.cameras("chair/abc", "fake", sample=3)


def test_cameras_of_every_view_golden():
    """All four views of one mesh, paired and in two unpaired streams: (azimuth, elevation)."""
    golden = {
        ("fake", 0, True): [
            (152.02462199771304, 11.444334891634016),
            (315.54906920817405, 10.238804149887788),
            (86.21510608968414, 3.4484726040363123),
            (357.8426818171571, 12.958113291502132),
        ],
        ("real", 0, False): [
            (85.92179102864168, 17.350999271120823),
            (224.7038388955714, 2.2805702312984657),
            (48.8227027483399, 19.64193234159356),
            (77.45258343887986, 26.127239426442593),
        ],
        ("fake", 1, False): [
            (119.7786820411572, 15.726619858991276),
            (204.6977070387663, 16.039975911630748),
            (342.1260955163061, 8.643844268361288),
            (305.6887463414233, 3.7358433696698023),
        ],
    }
    for (role, sample, paired), want in golden.items():
        cams = get_protocol(paired_cameras=paired).cameras("chair/abc", role, sample)
        assert len(cams) == 4
        for c, (az, el) in zip(cams, want):
            assert c.azimuth == pytest.approx(az, abs=1e-12) and c.elevation == pytest.approx(el, abs=1e-12)


def test_unpaired_cameras_are_independent_but_still_seeded():
    p = get_protocol(paired_cameras=False)
    real, fake0, fake1 = p.cameras("m", "real"), p.cameras("m", "fake", 0), p.cameras("m", "fake", 1)
    assert real[0] != fake0[0] and fake0[0] != fake1[0]
    assert p.cameras("m", "fake", 1) == fake1


def test_cameras_follow_the_protocol_geometry():
    p = get_protocol()
    az, el = [], []
    for i in range(60):
        for c in p.cameras(f"shape{i}"):
            az.append(c.azimuth)
            el.append(c.elevation)
            pos = c.position
            assert np.linalg.norm(pos) == pytest.approx(1.2)
            assert math.degrees(math.asin(pos[1] / 1.2)) == pytest.approx(c.elevation)
            m = c.cam_to_world()
            np.testing.assert_allclose(m[:3, 3], pos)
            np.testing.assert_allclose(-m[:3, 2], -pos / 1.2, atol=1e-12)  # looks at the origin
            assert m[1, 1] > 0  # +y up
            np.testing.assert_allclose(m[:3, :3].T @ m[:3, :3], np.eye(3), atol=1e-12)
            assert c.fovy == pytest.approx(p.fovy_deg)
    az, el = np.array(az), np.array(el)
    assert az.min() >= 0 and az.max() < 360 and el.min() >= 0 and el.max() < 30
    assert abs(az.mean() - 180) < 25 and abs(el.mean() - 15) < 2.5  # uniform draws (240 views)


def test_authors_v1_is_their_texture_handling_with_independent_cameras():
    p = get_protocol("authors-v1")
    assert (p.paired_cameras, p.real_texture, p.fake_texture) == (False, "gt_dilated", "mask_dilate")
    assert p.label == "authors-v1" and p.checksum == "54b170585ab1" and p.feature_checksum == "2a463fadc6b4"
    ours = get_protocol()
    # everything else is pointuv-v1's
    same = {k: v for k, v in p.spec().items() if k not in ("name", "paired_cameras", "real_texture", "fake_texture")}
    assert same == {k: v for k, v in ours.spec().items() if k not in ("name", "paired_cameras")}
    assert "real_texture" not in ours.spec() and "fake_texture" not in ours.spec()  # pointuv-v1's checksum kept
    assert p.cameras("m", "real")[0] != p.cameras("m", "fake", 0)[0]
    assert protocol_from_config(EvalConfig(protocol="authors-v1")) is p
    assert (
        protocol_from_config(EvalConfig(protocol="authors-v1", paired_cameras=True)).label
        == "authors-v1+paired_cameras=true"
    )
    mixed = get_protocol(fake_texture="mask_dilate")
    assert mixed.label == "pointuv-v1+fake_texture=mask_dilate" and mixed.checksum not in (ours.checksum, p.checksum)
    with pytest.raises(ProtocolError, match="fake_texture must be one of"):
        get_protocol(fake_texture="dilate")
    with pytest.raises(ProtocolError, match="real_texture must be one of"):
        get_protocol(real_texture="hom")


def test_texture_rules_of_the_two_protocols():
    import torch

    from pointuv.render.deferred import mask_and_dilate

    g = torch.Generator().manual_seed(0)
    tex, gt, twin = (torch.rand(3, 9, 9, generator=g) for _ in range(3))
    mask = torch.zeros(1, 9, 9, dtype=torch.bool)
    mask[:, 2:6, 3:7] = True
    ours, theirs = get_protocol(), get_protocol("authors-v1")
    assert ours.prepare_fake(tex, mask) is tex and ours.prepare_real(gt, twin) is gt
    assert theirs.prepare_real(gt, twin) is twin and theirs.prepare_real(gt, None) is gt
    fake = theirs.prepare_fake(tex, mask)
    assert torch.equal(fake, mask_and_dilate(tex[None], mask[None])[0])
    assert torch.equal(fake[:, mask[0]], tex[:, mask[0]])
    ring = torch.nn.functional.max_pool2d(mask[None].float(), 3, 1, 1)[0].bool() & ~mask
    assert torch.all(fake[:, ~(mask | ring)[0]] == 0) and torch.all(fake[:, ring[0]] > 0)
    assert torch.equal(theirs.prepare_fake(tex[None], mask[None])[0], fake)
