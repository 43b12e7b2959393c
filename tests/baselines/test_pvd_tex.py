"""PVD-Tex baseline: PVD's diffusion settings, texel clouds, grouping, overfitting, checkpoints, sampling."""

import numpy as np
import pytest
import torch

from baselines.pvd_tex import PvdTexConfig, PvdTexNet, TexelCloud, cat_structures
from baselines.texels import texels_to_atlas
from harness.registry import UnknownMethodError, get_method
from pointuv.config import Config, ConfigError
from pointuv.data.shape import PreparedShape
from pointuv.methods.base import apply_overrides
from pointuv.train.checkpoint import CheckpointError, load_stage_model
from tests.method_checks import (
    check_checkpoint_roundtrip,
    check_overfits,
    check_resume_exact,
    check_sample_valid_and_deterministic,
    write_synthetic_dataset,
)
from tests.tolerances import assert_float_close, layer_stats

# PVCNN2 shrunk for the CPU: same code as the paper config, only sizes differ.
SMALL = {
    "width_multiplier": 0.125,
    "voxel_resolution_multiplier": 0.25,
    "center_multiplier": 0.0625,
    "embed_dim": 8,
    "dropout": 0.0,
    "attention": False,
    "diffusion": {"sample_steps": 4},
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("pvd_data"), num_shapes=3, resolution=10, num_points=16)


def make_method(train=None, **options):
    overrides = {
        "train.batch_size": 2,
        "train.log_every": 1,
        "train.checkpoint_every": 5,
        "train.ema_decay": 0.9,
        "train.cosine_cycle_steps": 1000,
        **{f"train.{k}": v for k, v in (train or {}).items()},
    }
    return get_method("pvd-tex", apply_overrides(Config(methods={"pvd-tex": {**SMALL, **options}}), overrides))


def build(method, seed=0):
    torch.manual_seed(seed)
    return method.build_model("points")


def gens(n, base=0):
    return [torch.Generator().manual_seed(base + i) for i in range(n)]


def test_registry_names_known_methods():
    with pytest.raises(UnknownMethodError, match="unknown method 'pvd'; known methods: .*pvd-tex"):
        get_method("pvd", Config())


def test_pvd_defaults():
    opt = PvdTexConfig()
    d = opt.diffusion
    assert (d.steps, d.schedule, d.beta_start, d.beta_end, d.parameterization, d.variance, d.sample_steps) == (
        1000,
        "linear",
        1e-4,
        0.02,
        "eps",
        "beta_tilde",
        1000,
    )
    assert (opt.width_multiplier, opt.embed_dim, opt.dropout, opt.attention, opt.use_normals, opt.train_points) == (
        1.0,
        64,
        0.1,
        True,
        False,
        0,
    )
    m = get_method("pvd-tex", Config())
    assert m.schedule.betas[0].item() == pytest.approx(1e-4) and m.schedule.betas[-1].item() == pytest.approx(0.02)
    net = PvdTexNet(opt).pvcnn
    assert net.in_channels == 6 and net.classifier[-1].out_channels == 3  # [xyz, rgb] -> eps
    assert make_method(use_normals=True).build_model("points").pvcnn.in_channels == 9


def test_partial_diffusion_section_keeps_pvd_settings():
    d = get_method("pvd-tex", Config(methods={"pvd-tex": {"diffusion": {"sample_steps": 50}}})).options.diffusion
    assert (d.steps, d.schedule, d.parameterization, d.variance, d.sample_steps) == (
        1000,
        "linear",
        "eps",
        "beta_tilde",
        50,
    )


def test_options_validated():
    with pytest.raises(ConfigError, match="train_points and structure_cache must be >= 0"):
        PvdTexConfig(train_points=-1)
    with pytest.raises(ConfigError, match="unknown key.*'points'"):
        get_method("pvd-tex", Config(methods={"pvd-tex": {"points": 3}}))
    with pytest.raises(
        ConfigError, match=r"methods\.pvd-tex\.diffusion\.sampler: expected one of 'ancestral', 'ddim', got 'euler'"
    ):
        get_method("pvd-tex", Config(methods={"pvd-tex": {"diffusion": {"sampler": "euler"}}}))


def test_stage_key_ignores_sampling_knobs():
    a = make_method()
    b = make_method(
        clip_x0=False, structure_cache=2, diffusion={**SMALL["diffusion"], "sample_steps": 9, "sampler": "ddim"}
    )
    c = make_method(use_normals=True)
    assert a.stage_key("points") == b.stage_key("points") != c.stage_key("points")


def test_texel_cloud_is_every_valid_texel(dataset):
    shape = dataset.shapes()[0]
    cloud = TexelCloud.of(shape)
    rows, cols = np.nonzero(shape.mask)
    assert len(cloud.texels) == shape.mask.sum() == 64
    np.testing.assert_array_equal(cloud.texels, rows * shape.resolution + cols)
    np.testing.assert_array_equal(cloud.xyz, shape.coord[rows, cols])
    np.testing.assert_array_equal(cloud.color, shape.texture[rows, cols])
    m = make_method(train_points=20)
    sub = m.training_clouds([shape, shape], gens(2))
    assert all(
        len(c.texels) == 20 and np.all(np.diff(c.texels) > 0) and np.isin(c.texels, cloud.texels).all() for c in sub
    )
    assert not np.array_equal(sub[0].texels, sub[1].texels)
    assert len(m.training_clouds([shape], gens(1))[0].texels) == 20


@pytest.mark.numeric
def test_grouped_batch_equals_per_shape(dataset):
    """Equal-size clouds are stacked into one PVCNN2 call; results match one call per shape."""
    m = make_method()
    net = build(m).eval()
    s = dataset.shapes()[0]
    cloud = TexelCloud.of(s)
    xyz = torch.from_numpy(cloud.xyz)[None]
    st = m.structure(net, s, cloud, torch.device("cpu"))
    assert m.structure(net, s, cloud, torch.device("cpu")) is st  # cached
    x = torch.randn(2, 3, xyz.shape[1], generator=torch.Generator().manual_seed(0))
    t = torch.tensor([5, 700])
    one = torch.cat([net.denoise(x[i : i + 1], t[i : i + 1], xyz, None, st) for i in range(2)])
    fan_in, layers = layer_stats(net)
    for order in ([0, 1], [1, 0]):  # either batch order
        both = net.denoise(x[order], t[order], xyz.expand(2, -1, -1), None, cat_structures([st, st]))
        assert_float_close(both, one[order], terms=max(fan_in, xyz.shape[1]), depth=layers, what=f"stacked {order}")
    # Per-sample terms: a sample's loss does not depend on the rest of its batch.
    shapes = dataset.shapes()
    batch = m.training_loss("points", net, shapes[:2], gens(2))
    alone = m.training_loss("points", net, shapes[1:2], gens(1, base=1))
    assert set(batch) == {"loss", "mse"} and batch["loss"].shape == (2,)
    # The loss is a mean over the cloud's texels of squared network errors: the network's bound
    # again, on the loss's own scale.
    assert_float_close(alone["loss"], batch["loss"][1:], terms=max(fan_in, xyz.shape[1]), depth=layers + 1, what="loss")


def test_learned_variance_adds_vb_term(dataset):
    m = make_method(diffusion={**SMALL["diffusion"], "variance": "learned_range"})
    net = build(m)
    assert net.pvcnn.classifier[-1].out_channels == 6
    terms = m.training_loss("points", net, dataset.shapes()[:2], gens(2))
    assert set(terms) == {"loss", "mse", "vb"}
    assert torch.allclose(terms["loss"], terms["mse"] + terms["vb"])


def test_overfits_one_shape(dataset, tmp_path):
    """Through the training loop, on one shape. With x0 as the target the loss of a memorised
    shape goes to ~0; PVD's eps target cannot: at small t it asks for x_t - sqrt(abar) x0 to a
    precision of sqrt(1 - abar_t) ~ 1e-2, so its fixed-noise loss plateaus near 0.15 on CPU
    budgets (measured 1.12 -> 0.12 in 150 steps). Same code path otherwise."""
    x0 = {**SMALL["diffusion"], "parameterization": "x0"}
    m = make_method(train={"lr": 1e-2, "batch_size": 1}, diffusion=x0)
    before, after = check_overfits(m, "points", dataset, tmp_path, steps=25)
    print(f"pvd-tex (x0 target) overfit: loss {before:.4g} -> {after:.4g}")


def test_checkpoint_round_trip_resume_and_refusal(dataset, tmp_path):
    m = make_method()
    check_checkpoint_roundtrip(m, "points", dataset, tmp_path / "rt", steps=1)
    check_resume_exact(m, "points", dataset, tmp_path / "resume", steps=2)
    path = tmp_path / "rt" / m.stage_key("points") / "checkpoint.pt"
    with pytest.raises(CheckpointError, match="another config.*use_normals: False -> True"):
        load_stage_model(make_method(use_normals=True), "points", path)
    tf = get_method("texture-fields", Config())
    with pytest.raises(CheckpointError, match="holds stage 'points' of method 'pvd-tex'.*expected stage 'field'"):
        load_stage_model(tf, "field", path)


@pytest.mark.numeric
def test_samples_valid_deterministic_batch_independent(dataset):
    m = make_method()
    net = build(m, seed=3)
    shapes = dataset.shapes()
    out = check_sample_valid_and_deterministic(m, {"points": net}, shapes, [4, 5, 6])
    # The sampled colours live on the valid texels; the rest is the GT-style dilation.
    s, tex = shapes[0], out[0]
    valid = np.flatnonzero(s.mask.reshape(-1))
    inside = tex.permute(1, 2, 0).reshape(-1, 3)[torch.from_numpy(valid)]
    assert torch.equal(tex, texels_to_atlas(inside, valid, s.mask, m.cfg.data.dilate))
    ddim = m.sample({"points": net}, shapes[:1], [4], sample_steps=2, sampler="ddim")[0]
    assert ddim.shape == tex.shape and not torch.equal(ddim, tex)


def test_sample_errors(dataset):
    m = make_method()
    net = build(m)
    s = dataset.shapes()[:1]
    with pytest.raises(KeyError, match="no trained 'points' network"):
        m.sample({"field": net}, s, [0])
    with pytest.raises(TypeError, match="expects a PvdTexNet, got Linear"):
        m.sample({"points": torch.nn.Linear(1, 1)}, s, [0])
    with pytest.raises(ValueError, match="1 shapes but 2 seeds"):
        m.sample({"points": net}, s, [0, 1])
    with pytest.raises(ValueError, match="sample_steps=5000 must be in \\[1, 1000\\]"):
        m.sample({"points": net}, s, [0], sample_steps=5000)
    with pytest.raises(TypeError, match="unexpected keyword argument 'style'"):
        m.sample({"points": net}, s, [0], style=1)
    empty = PreparedShape(**{**s[0].__dict__, "shape_id": "hollow", "mask": np.zeros_like(s[0].mask)})
    with pytest.raises(ValueError, match="hollow: atlas mask has no valid texel"):
        m.sample({"points": net}, [empty], [0])


def _ddp_grads(rank: int, world: int, port: int, data_root: str, out: str) -> None:
    import os

    from pointuv.data.shape import PreparedDataset
    from pointuv.train import distributed

    os.environ.update(
        RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port)
    )
    torch.set_num_threads(1)
    distributed.init_distributed()
    try:
        m = make_method()
        model = distributed.wrap_ddp(build(m), torch.device("cpu"))
        shapes = PreparedDataset(data_root).shapes()[:world]
        m.training_loss("points", model, shapes[rank : rank + 1], gens(1, base=rank))["loss"].mean().backward()
        if rank == 0:
            torch.save({k: p.grad for k, p in distributed.unwrap(model).named_parameters()}, out)
    finally:
        distributed.shutdown()


@pytest.mark.slow
def test_ddp_gradients_equal_one_process(dataset, tmp_path):
    """The list-of-groups forward under DistributedDataParallel: the gradient averaged over 2 gloo
    ranks, one shape each, is the single-process gradient of the 2-shape batch."""
    import socket

    import torch.multiprocessing as mp

    m = make_method()
    net = build(m)
    m.training_loss("points", net, dataset.shapes()[:2], gens(2))["loss"].mean().backward()
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    mp.spawn(_ddp_grads, args=(2, port, str(dataset.root), str(tmp_path / "grads.pt")), nprocs=2, join=True)
    grads = torch.load(tmp_path / "grads.pt", weights_only=True)
    # Batched and unbatched kernels round differently (~1e-5 relative; biases feeding a
    # GroupNorm have gradients that are 0 up to rounding), so compare per-tensor norms.
    for k, p in net.named_parameters():
        assert (grads[k] - p.grad).norm() <= 1e-4 * p.grad.norm() + 1e-6, k


class OracleNet(PvdTexNet):
    """Predicts the exact noise of the chain towards a known texture (tests the sampler wiring)."""

    def __init__(self, opt, method, x0):
        super().__init__(opt)
        self.abar, self.x0 = method.schedule.alphas_cumprod, x0

    def denoise(self, x_t, t, xyz, normals, structure):
        abar = self.abar[t].float()[:, None, None]
        return (x_t - abar.sqrt() * self.x0) / (1 - abar).sqrt()


@pytest.mark.parametrize("sampler,steps", [("ancestral", 4), ("ancestral", 1000), ("ddim", 3)])
def test_sampler_given_the_true_noise_returns_the_gt_texture(dataset, sampler, steps):
    """An oracle denoiser makes sampling return the GT colours, written at the right texels."""
    m = make_method()
    s = dataset.shapes()[0]
    cloud = TexelCloud.of(s)
    net = OracleNet(m.options, m, torch.from_numpy(cloud.color.T.copy())[None] * 2 - 1)
    tex = m.sample({"points": net}, [s], [0], sample_steps=steps, sampler=sampler)[0]
    gt = torch.from_numpy(s.texture).permute(2, 0, 1)
    mask = torch.from_numpy(s.mask)
    assert torch.allclose(tex[:, mask], gt[:, mask], atol=1e-4)
    valid = np.flatnonzero(s.mask.reshape(-1))
    assert torch.equal(tex, texels_to_atlas(tex[:, mask].T, valid, s.mask, m.cfg.data.dilate))
