"""LPIPS diversity: offline construction, trunk loading, identity and symmetry, agreement with
`lpips.LPIPS.forward`, per-mesh mean over pairs and views, the uncalibrated note; the st-alex
network (ST-LPIPS) against the reference package's distances, its 2AFC sense, its file checks,
and how "auto" picks a network."""

import json
import re

import numpy as np
import pytest
import torch

from eval import lpips_weights as lw
from eval.lpips_diversity import build_lpips, load_trunk, mesh_diversity
from eval.lpips_weights import LPIPSWeightsError, alexnet_trunk_path
from eval.schema import LPIPS_RANDOM_NOTE, LPIPS_ST_NOTE
from eval.st_alexnet import BlurDownsample, ShiftTolerantAlexNet, STWeightsError, binomial_filter, load_st_lpips
from tests.fixtures.make_st_lpips_golden import golden_pairs
from tests.locations import FIXTURES
from tests.tolerances import EPS32, assert_float_close, layer_stats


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
        assert m.calibrated and m.note is None and m.trunk_sha256.startswith(lw.ALEXNET_SHA256_PREFIX)
    else:
        with pytest.raises(LPIPSWeightsError, match=r"alexnet-owt-7be5be79\.pth.*--set eval\.lpips_trunk=random"):
            build_lpips("alexnet")
    wrong = tmp_path / lw.ALEXNET_FILE
    wrong.write_bytes(b"not alexnet")
    monkeypatch.setenv(lw.TRUNK_ENV, str(wrong))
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


# --------------------------------------------------------------------------- ST-LPIPS (st-alex)


GOLDEN = FIXTURES / "st_lpips_golden.json"


def _st_model():
    """The st-alex network from the pinned wheel's file; skipped (naming the wheel) without it."""
    try:
        lw.st_alex_weights_path()
    except LPIPSWeightsError as e:
        pytest.skip(f"ST-LPIPS weights not installed ({lw.ST_ALEX_WHEEL}): {e}")
    return build_lpips("st-alex")


def _pair(a: np.ndarray, b: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.stack([a, b])).permute(0, 3, 1, 2).contiguous()


@pytest.mark.numeric
def test_st_alex_equals_the_reference_package_on_golden_pairs():
    """Our st-alex distances against `stlpips_pytorch.stlpips.LPIPS(net="alex",
    variant="shift_tolerant")` on the same pairs (tests/fixtures/make_st_lpips_golden.py, run
    with the wheel's own code). The reference ran one image per forward, we run the pair as a
    batch, on whatever CPU runs the test: the same sums in other orders."""
    m = _st_model()
    assert (m.trunk, m.calibrated, m.trunk_sha256, m.note) == ("st-alex", True, lw.ST_ALEX_SHA256, LPIPS_ST_NOTE)
    golden = {r["pair"]: r["distance"] for r in json.loads(GOLDEN.read_text())["pairs"]}
    pairs = golden_pairs()
    assert sorted(golden) == sorted(name for name, _, _ in pairs)
    ours = np.array([m.pairwise(_pair(a, b))[0, 1] for _, a, b in pairs], dtype=np.float32)
    ref = np.array([golden[name] for name, _, _ in pairs], dtype=np.float32)
    fan_in, layers = layer_stats(m.net)  # 5 convolutions + 5 heads; + 3 blurs and the spatial mean
    assert_float_close(ours, ref, terms=fan_in, depth=layers + 4, what="st-alex vs stlpips_pytorch")
    assert ours[[i for i, (n, _, _) in enumerate(pairs) if n.endswith("same")]].max() == 0.0


def test_st_alex_2afc_slight_changes_are_closer_than_the_colour_inverse():
    """Human 2AFC sense on hand-made pairs: a one-pixel shift and, for images without pixel
    noise, a 3 x 3 box blur are closer to the image than its colour inverse. (With 0-19 levels of
    pixel noise the blur removes the whole noise texture: on the 64 x 64 "noisy1" image it scores
    0.190 against 0.187 for the inverse, so the noisy images are held to the shift only.)"""
    m = _st_model()
    d = {name: m.pairwise(_pair(a, b))[0, 1] for name, a, b in golden_pairs()}
    images = sorted({n.rsplit(" ", 1)[0] for n in d if n.endswith("invert")})
    assert len(images) == 8
    for img in images:
        assert d[f"{img} shift"] < d[f"{img} invert"], img
        assert d[f"{img} shift"] < 0.1 * d[f"{img} invert"], img  # shift tolerance: an order apart
        if " clean" in img:
            assert d[f"{img} blur"] < d[f"{img} invert"], img


def test_st_alex_weights_missing_or_wrong_name_the_file_and_the_wheel(tmp_path, monkeypatch):
    missing = tmp_path / "none" / "alex_shift_tolerant.pth"
    monkeypatch.setenv(lw.ST_ALEX_ENV, str(missing))
    with pytest.raises(LPIPSWeightsError, match=rf"{re.escape(str(missing))}.*pip install stlpips-pytorch==0\.0\.2"):
        build_lpips("st-alex")
    wrong = tmp_path / "alex_shift_tolerant.pth"
    wrong.write_bytes(b"not the ST-LPIPS file")
    with pytest.raises(LPIPSWeightsError, match=r"is not stlpips-pytorch==0\.0\.2's"):
        build_lpips("st-alex", weights_path=wrong)
    monkeypatch.delenv(lw.ST_ALEX_ENV)
    monkeypatch.setattr(lw.importlib.util, "find_spec", lambda name: None)  # the wheel not installed
    with pytest.raises(LPIPSWeightsError, match=r"stlpips-pytorch==0\.0\.2 wheel, which is not installed"):
        lw.st_alex_weights_path()


@pytest.mark.filterwarnings("ignore:.*(pretrained|weight enum).*:UserWarning")  # torchvision, inside lpips
def test_load_st_lpips_maps_every_tensor_and_refuses_other_files():
    import lpips

    net = lpips.LPIPS(net="alex", pretrained=False, pnet_rand=True, verbose=False)
    net.net = ShiftTolerantAlexNet()
    torch.manual_seed(0)
    own = {k: torch.randn_like(v) for k, v in net.state_dict().items() if not k.startswith("lins.")}
    own.update({k: binomial_filter(v.shape[0]) for k, v in own.items() if k.endswith(".filt")})
    load_st_lpips(net, own)
    assert torch.equal(net.lins[3].model[1].weight, own["lin3.model.1.weight"])
    assert torch.equal(net.net.slice5._modules["13"].bias, own["net.slice5.13.bias"])
    with pytest.raises(STWeightsError, match="has no 'lin4.model.1.weight'"):
        load_st_lpips(net, {k: v for k, v in own.items() if k != "lin4.model.1.weight"})
    with pytest.raises(STWeightsError, match="does not have: net.slice6.0.weight"):
        load_st_lpips(net, {**own, "net.slice6.0.weight": torch.zeros(1)})
    with pytest.raises(STWeightsError, match="not the binomial"):
        load_st_lpips(net, {**own, "net.slice1.1.filt": torch.full((64, 1, 3, 3), 1 / 9)})


@pytest.mark.numeric
def test_blur_downsample_is_the_reflect_padded_binomial_subsample():
    """Against a float64 brute force: reflect-pad 2, 3 x 3 [1 2 1]^2 / 16 at every second pixel."""
    x = torch.randn(2, 3, 9, 12, generator=torch.Generator().manual_seed(0))
    got = BlurDownsample(3)(x)
    p = np.pad(x.double().numpy(), ((0, 0), (0, 0), (2, 2), (2, 2)), mode="reflect")
    k = np.outer([1, 2, 1], [1, 2, 1]) / 16.0
    ho, wo = (p.shape[2] - 3) // 2 + 1, (p.shape[3] - 3) // 2 + 1
    want = np.zeros((2, 3, ho, wo))
    for i in range(ho):
        for j in range(wo):
            want[:, :, i, j] = (p[:, :, 2 * i : 2 * i + 3, 2 * j : 2 * j + 3] * k).sum(axis=(2, 3))
    assert got.shape == (2, 3, 6, 7) == want.shape
    assert_float_close(got, want, terms=9, eps=EPS32, what="blur-subsample")


def test_auto_is_the_paper_network_when_its_file_is_found_else_st_alex(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))  # an empty hub cache
    monkeypatch.delenv(lw.TRUNK_ENV, raising=False)
    assert lw.resolve_trunk("auto") == "st-alex"
    assert [lw.resolve_trunk(t) for t in ("alexnet", "st-alex", "random")] == ["alexnet", "st-alex", "random"]
    with pytest.raises(ValueError, match="lpips trunk must be one of"):
        lw.resolve_trunk("vgg")
    wrong = tmp_path / lw.ALEXNET_FILE
    wrong.write_bytes(b"not alexnet")
    monkeypatch.setenv(lw.TRUNK_ENV, str(wrong))  # found but wrong: an error, not a quiet fallback
    with pytest.raises(LPIPSWeightsError, match="is not torchvision's"):
        lw.resolve_trunk("auto")
    with pytest.raises(LPIPSWeightsError, match="is neither torchvision's"):
        lw.resolve_trunk("auto", wrong)  # an explicit file is told apart by its checksum
    try:
        st = lw.st_alex_weights_path()
    except LPIPSWeightsError:
        return
    assert lw.resolve_trunk("auto", st) == "st-alex"
