"""LPIPS diversity: offline construction, trunk loading, identity and symmetry, agreement with
`lpips.LPIPS.forward`, per-mesh mean over pairs and views, the uncalibrated note."""

import numpy as np
import pytest
import torch

from eval import lpips_diversity as ld
from eval.lpips_diversity import LPIPSWeightsError, alexnet_trunk_path, build_lpips, load_trunk, mesh_diversity
from eval.schema import LPIPS_RANDOM_NOTE
from tolerances import assert_float_close, layer_stats


def _trunk_present() -> bool:
    try:
        alexnet_trunk_path()
        return True
    except LPIPSWeightsError:
        return False


@pytest.fixture(scope="module")
def model():
    return build_lpips("random", seed=0)


def _images(n, seed, size=48):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, size, size, generator=g) * 255).round().to(torch.uint8)


def test_alexnet_trunk_is_required_unless_random_is_asked_for(tmp_path, monkeypatch):
    if _trunk_present():
        m = build_lpips("alexnet")
        assert m.calibrated and m.note is None and m.trunk_sha256.startswith(ld.ALEXNET_SHA256_PREFIX)
    else:
        with pytest.raises(LPIPSWeightsError, match=r"alexnet-owt-7be5be79\.pth.*--set eval\.lpips_trunk=random"):
            build_lpips("alexnet")
    wrong = tmp_path / ld.ALEXNET_FILE
    wrong.write_bytes(b"not alexnet")
    monkeypatch.setenv(ld.TRUNK_ENV, str(wrong))
    with pytest.raises(LPIPSWeightsError, match="is not torchvision's"):
        build_lpips("alexnet")
    with pytest.raises(ValueError, match="lpips trunk must be one of"):
        build_lpips("vgg")


def test_random_trunk_never_downloads_and_is_seeded(monkeypatch):
    def no_download(*a, **k):
        raise AssertionError("tried to download weights")

    import torchvision.models._api as tv_api

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", no_download)
    monkeypatch.setattr(tv_api, "load_state_dict_from_url", no_download)
    a, b = build_lpips("random", seed=3), build_lpips("random", seed=3)
    assert not a.calibrated and a.note == LPIPS_RANDOM_NOTE and a.trunk_sha256 is None
    for (k, x), y in zip(a.net.state_dict().items(), b.net.state_dict().values()):
        assert torch.equal(x, y), k


def test_load_trunk_maps_torchvision_alexnet_weights():
    import torchvision

    torch.manual_seed(1)
    tv = torchvision.models.alexnet(weights=None).state_dict()
    m = build_lpips("random", seed=0)
    load_trunk(m.net.net, tv)
    assert torch.equal(m.net.net.slice1[0].weight, tv["features.0.weight"])
    assert torch.equal(m.net.net.slice5._modules["10"].bias, tv["features.10.bias"])
    with pytest.raises(LPIPSWeightsError, match="not a torchvision AlexNet"):
        load_trunk(m.net.net, {"classifier.1.weight": torch.zeros(1)})


@pytest.mark.numeric
def test_identity_zero_symmetry_and_agreement_with_lpips_forward(model):
    imgs = _images(3, 0)
    d = model.pairwise(imgs)
    assert d.shape == (3, 3) and np.all(np.diag(d) == 0)
    np.testing.assert_array_equal(d, d.T)
    assert (d[np.triu_indices(3, 1)] > 0).all()
    same = model.pairwise(torch.stack([imgs[0], imgs[0]]))
    assert same[0, 1] == 0.0
    x = imgs.float() / 255 * 2 - 1
    with torch.inference_mode():
        ref = model.net(x[0:1], x[2:3]).item()
    fan_in, layers = layer_stats(model.net)  # three images a forward against two; then a spatial mean
    assert_float_close(np.float32(d[0, 2]), np.float32(ref), terms=fan_in, depth=layers + 1, what="pairwise")


@pytest.mark.numeric
def test_mesh_diversity_is_the_mean_over_pairs_and_views(model):
    renders = torch.stack([_images(2, s) for s in range(4)])  # (S=4, V=2, 3, H, W)
    brute = []
    for v in range(2):
        for i in range(4):
            for j in range(i + 1, 4):
                brute.append(model.pairwise(torch.stack([renders[i, v], renders[j, v]]))[0, 1])
    fan_in, layers = layer_stats(model.net)  # all pairs a forward against one pair a forward
    assert_float_close(
        np.float32(mesh_diversity(model, renders)),
        np.float32(np.mean(brute)),
        terms=fan_in,
        depth=layers + 1,
        what="mean over pairs",
    )
    with pytest.raises(ValueError, match="at least 2 samples"):
        mesh_diversity(model, renders[:1])
    with pytest.raises(ValueError, match="uint8"):
        mesh_diversity(model, renders.float())
