"""The coarse -> fine hand-off under the authors' sampler knobs, byte for byte against a
re-statement of their pipeline written out here (docs/samplers.md, the semantics table).

Their order, as their evaluator runs it: the coarse chain's point colours are spread to the
texels *unclipped* (k-NN), the map is clipped only when `<id>_ori.png` is written with
`(img * 255).astype(uint8)`; the fine stage reads that PNG back (level / 255), builds the smooth
map from it, samples, and its texture is written the same flooring way (after x mask and one
3 x 3 `cv2.dilate` outside the mask). One noise sequence (the same texture seed) is replayed
through the project's `PointUV.sample` and through the re-statement; the PNGs must agree byte
for byte. The spread and the smooth map are the project's own functions in both (they are
checked against references in test_maps.py), so both sides compute the same floats and a
byte comparison is fair: what is under test is the order, the clipping and the quantisation.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from harness.registry import get_method
from pointuv.config import load_config
from pointuv.data import samples as sample_folder
from pointuv.data.maps import coarse_map, smooth_map
from pointuv.diffusion.schedule import Schedule, sampling_schedule
from pointuv.models.coarse import CoarseNet
from pointuv.seeds import FINE_NOISE, derive_seed
from pointuv.stages.fine import sample_fine
from tests.locations import REPO
from tests.shape_fixtures import toy_sphere_shape

ROOT = REPO
SEED = 5
AUTHORS = ["coarse.sampler.preset=authors", "fine.sampler.preset=authors"]
SIZE = ["coarse.diffusion.sample_steps=6", "fine.diffusion.sample_steps=6", "data.style_clusters=4"]


class OutOfRangeCoarse(CoarseNet):
    """A coarse net whose x0 prediction of point j reaches +-s_j, s from 0.5 to 1.3 over the
    points, so a part of the unclipped point colours leaves [0, 1] and the clamp order shows
    (zero variance channels)."""

    def forward(self, z_t, t, inputs):
        s = torch.linspace(0.5, 1.3, z_t.shape[-1])
        return torch.cat([s * torch.tanh(3.0 * z_t), torch.zeros_like(z_t)], dim=1)


def _method(overrides):
    cfg = load_config(ROOT / "configs" / "micro.yaml", [*SIZE, *overrides])
    m = get_method("pointuv", cfg)
    torch.manual_seed(0)
    fine = m.build_model("fine").eval()
    with torch.no_grad():  # its output layer starts at 0: give every weight a value
        for p in fine.parameters():
            p.add_(0.2 * torch.randn_like(p))
    return m, {"coarse": OutOfRangeCoarse(cfg.coarse, m.num_styles).eval(), "fine": fine}


def _ours(tmp: Path, overrides) -> tuple[np.ndarray, np.ndarray, torch.Tensor]:
    """(coarse PNG pixels, fine PNG pixels, point colours) as `pointuv sample` writes them."""
    m, models = _method(overrides)
    shape = toy_sphere_shape(k=128, r=16)
    tex = m.sample(models, [shape], [SEED])[0]
    inter = m.sample_intermediates()
    sample_folder.write_texture(tmp, shape.shape_id, 0, tex)
    extras = sample_folder.extras_dir(tmp, shape.shape_id, 0)
    sample_folder.write_intermediate(extras, "coarse", inter["coarse"][0], shape.resolution)
    read = lambda p: np.asarray(Image.open(p))  # noqa: E731
    return (
        read(extras / "coarse.png"),
        read(sample_folder.texture_path(tmp, shape.shape_id, 0)),
        inter["point_colors"][0],
    )


def _to_uint8(img01: np.ndarray) -> np.ndarray:
    """Their write: `(img * 255).astype(np.uint8)` of a float32 image already clipped to [0, 1]."""
    return (img01.astype(np.float32) * 255).astype(np.uint8)


def _theirs(tmp: Path, point_colors: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Their hand-off, re-stated from their evaluator's steps; the denoiser chain is the project's."""
    m, models = _method(AUTHORS)
    shape = toy_sphere_shape(k=128, r=16)
    # coarse: spread the unclipped colours, clip when writing <id>_ori.png
    spread = coarse_map(shape.points, point_colors.numpy(), shape.coord, shape.mask, 3)
    Image.fromarray(_to_uint8(np.clip(spread, 0.0, 1.0))).save(tmp / "ori.png")
    # fine: the condition is that PNG read back, the smooth map built from it
    coarse01 = np.asarray(Image.open(tmp / "ori.png")).astype(np.float32) / 255
    smooth01 = smooth_map(coarse01, shape.mask)
    raw_cfg = load_config(
        ROOT / "configs" / "micro.yaml", [*SIZE, *AUTHORS, "fine.sampler.output=raw", "fine.sampler.levels=round"]
    ).fine
    x = sample_fine(models["fine"], [shape], [coarse01], [smooth01], [derive_seed(SEED, FINE_NOISE)], raw_cfg)[0]
    # their finishing: x mask, floor to uint8, one 3 x 3 dilation written outside the mask
    img = x.permute(1, 2, 0).numpy().clip(0.0, 1.0) * shape.mask[..., None]
    img8 = _to_uint8(img)
    dil = cv2.dilate(img8, np.ones((3, 3), np.uint8), iterations=1)
    out = np.where(shape.mask[..., None], img8, dil)
    Image.fromarray(out).save(tmp / "fine.png")
    return np.asarray(Image.open(tmp / "ori.png")), np.asarray(Image.open(tmp / "fine.png"))


@pytest.fixture(scope="module")
def theirs_and_ours(tmp_path_factory):
    ours = _ours(tmp_path_factory.mktemp("ours"), AUTHORS)
    theirs = _theirs(tmp_path_factory.mktemp("theirs"), ours[2])
    return ours, theirs


def test_authors_knobs_write_their_coarse_and_fine_pngs_byte_for_byte(theirs_and_ours):
    (coarse, fine, colors), (their_coarse, their_fine) = theirs_and_ours
    off = float(((colors < 0) | (colors > 1)).float().mean())
    assert 0.05 < off < 0.5  # the clamp order is exercised
    assert coarse.dtype == np.uint8 and coarse.shape == (16, 16, 3) and fine.shape == (16, 16, 3)
    np.testing.assert_array_equal(coarse, their_coarse)
    np.testing.assert_array_equal(fine, their_fine)


@pytest.mark.parametrize(
    "knob, which",
    [
        ("coarse.sampler.clamp_points=true", "coarse"),  # clamp, then spread: another coarse map
        ("fine.sampler.coarse_png=false", "fine"),  # float hand-off: another fine texture
        ("fine.sampler.levels=round", "fine"),  # nearest levels: another fine PNG
    ],
)
def test_each_hand_off_knob_changes_the_written_bytes(theirs_and_ours, tmp_path, knob, which):
    (coarse, fine, _), _ = theirs_and_ours
    c2, f2, _ = _ours(tmp_path, [*AUTHORS, knob])
    a, b = (coarse, c2) if which == "coarse" else (fine, f2)
    assert (a != b).any()
    if knob.endswith("levels=round"):  # rounding is never below flooring, at most one level above
        d = b.astype(int) - a.astype(int)
        assert d.min() >= 0 and d.max() <= 1 and (d == 1).mean() > 0.2


def test_the_pointuv_preset_keeps_its_own_hand_off(theirs_and_ours, tmp_path):
    (_, fine_authors, _), _ = theirs_and_ours
    coarse, fine, colors = _ours(tmp_path, [])
    assert float(colors.min()) >= 0 and float(colors.max()) <= 1  # clamped before the spread
    assert (fine != fine_authors).any()


def test_the_authors_fine_schedule_is_their_float32_buffers():
    cfg = load_config(ROOT / "configs" / "paper" / "chair.yaml").fine
    ours = sampling_schedule(cfg.diffusion).to_dtype(torch.float32)
    # their buffers: the cosine alpha_bar normalised by its first value, betas capped at 0.999,
    # every constant computed in float64 and stored as float32
    T = 1024
    x = np.linspace(0, T, T + 1, dtype=np.float64)
    abar_t = np.cos((x / T + 0.008) / 1.008 * math.pi * 0.5) ** 2
    abar_t = abar_t / abar_t[0]
    betas = np.clip(1 - abar_t[1:] / abar_t[:-1], 0, 0.999)
    abar = np.cumprod(1 - betas)
    abar_prev = np.concatenate([[1.0], abar[:-1]])
    want = {
        "betas": betas,
        "alphas_cumprod": abar,
        "alphas_cumprod_prev": abar_prev,
        "posterior_variance": betas * (1 - abar_prev) / (1 - abar),
        "posterior_mean_coef1": betas * np.sqrt(abar_prev) / (1 - abar),
        "posterior_mean_coef2": (1 - abar_prev) * np.sqrt(1 - betas) / (1 - abar),
    }
    for name, value in want.items():
        got = getattr(ours, name)
        assert got.dtype == torch.float32, name
        # two float64 computations of one formula, each rounded once to float32: one float32 ulp
        np.testing.assert_allclose(got.numpy(), value.astype(np.float32), rtol=2.0**-23, atol=0, err_msg=name)
    # entry 0 of the log-variance is theirs log(1e-20), ours borrows entry 1: no noise is added there
    np.testing.assert_allclose(
        ours.posterior_log_variance_clipped[1:].numpy(),
        np.log(want["posterior_variance"][1:]).astype(np.float32),
        rtol=2.0**-22,
    )
    assert Schedule.from_config(cfg.diffusion).betas.dtype == torch.float64  # the pointuv preset's


def test_floor_levels_is_their_uint8_write_and_keeps_levels():
    from pointuv.stages.sampling import floor_levels, texture_levels

    x = torch.rand(4, 3, 32, 32, generator=torch.Generator().manual_seed(3))
    x[0, 0, 0, :4] = torch.tensor([0.0, 1.0, 128 / 255, np.nextafter(np.float32(0.5), np.float32(0))])
    got = floor_levels(x)
    np.testing.assert_array_equal(np.rint(got.numpy() * 255).astype(np.uint8), _to_uint8(x.numpy()))
    levels = torch.arange(256, dtype=torch.float32) / 255
    assert torch.equal(floor_levels(levels), levels) and torch.equal(floor_levels(got), got)  # idempotent
    assert texture_levels(x, "round") is x
    with pytest.raises(ValueError, match="levels='up'"):
        texture_levels(x, "up")
