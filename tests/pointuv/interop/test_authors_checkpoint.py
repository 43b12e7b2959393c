"""Importing and exporting the authors' released checkpoints (pointuv.interop).

Synthetic checkpoints in their layout are random tensors with every key, shape and dtype of
`pointuv/interop/authors_keys.json` (the listing of their four released networks).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from harness.cli.main import main
from harness.registry import get_method
from pointuv.config import load_config
from pointuv.interop.authors import (
    KEYS_FILE,
    NETWORKS,
    authors_layout,
    authors_parameter_count,
    authors_to_pointuv,
    detect_network,
    map_key,
)
from pointuv.interop.checkpoints import check_wiring, export_authors_checkpoint, import_authors_checkpoint
from pointuv.train.checkpoint import CheckpointError, load_checkpoint, load_stage_model
from tests.locations import REPO
from tests.tolerances import assert_float_close, layer_stats

PAPER = REPO / "configs" / "paper"
CONFIG = {"unconditional": PAPER / "chair.yaml", "clip": PAPER / "chair-text.yaml"}


def synthetic_state(network: str, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tensors in the authors' layout of `network` (their key order)."""
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(shape, generator=g, dtype=getattr(torch, dt)) for k, shape, dt in authors_layout(network)}


def config_of(network: str):
    return load_config(CONFIG[network.split("_")[1]])


@pytest.fixture(scope="module")
def coarse_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("authors") / "coarse.pth"
    state = synthetic_state("coarse_unconditional", seed=1)
    torch.save({"model_ema": state}, path)
    return path, state


def close(got: torch.Tensor, want: torch.Tensor, theirs_weights: list[torch.Tensor]) -> bool:
    """Equal up to float32 rounding (tests/tolerances.py): the widest fan-in of the weights used,
    one reduction stage per weight."""
    fan_in = max(w[0].numel() for w in theirs_weights)
    assert_float_close(got, want, terms=fan_in, depth=len(theirs_weights), what=f"fan-in {fan_in}")
    return True


def _bytes(t: torch.Tensor) -> bytes:
    return t.contiguous().view(torch.uint8).numpy().tobytes()


def test_layout_listing_matches_the_release_counts():
    data = json.loads(KEYS_FILE.read_text())
    assert "CVMI-Lab/Point-UV-Diffusion" in data["_origin"]
    counts = {n: authors_parameter_count(n) for n in NETWORKS}
    assert counts == {
        "coarse_unconditional": 27_799_302,
        "coarse_clip": 28_010_054,
        "fine_unconditional": 53_254_435,
        "fine_clip": 53_369_379,
    }
    for n in NETWORKS:
        keys = authors_layout(n)
        assert sum(torch.Size(s).numel() for _, s, _ in keys) == counts[n] and len(keys) == data[n]["tensors"]


@pytest.mark.parametrize("network", NETWORKS)
def test_every_key_maps_strictly_and_back_bit_identically(network, tmp_path):
    """import-checkpoint then export-checkpoint through the CLI gives back the same file contents."""
    state = synthetic_state(network, seed=NETWORKS.index(network))
    src = tmp_path / "ckpt.pth"
    torch.save({"model_ema": state}, src)
    stage = network.split("_")[0]
    cfg = CONFIG[network.split("_")[1]]
    run = tmp_path / "run"
    name = "pointuv-text" if network.endswith("_clip") else "pointuv"  # their conditional ones are our pointuv-text
    assert (
        main(
            [
                "import-checkpoint",
                str(src),
                "--format",
                "authors",
                "--stage",
                stage,
                "--config",
                str(cfg),
                "--out",
                str(run),
                "--method",
                name,
            ]
        )
        == 0
    )
    method = get_method(name, load_config(cfg))
    ckpt = run / method.stage_key(stage) / "checkpoint.pt"
    saved = load_checkpoint(ckpt)
    assert saved["imported"]["network"] == network and saved["num_parameters"] == authors_parameter_count(network)
    with torch.device("meta"):
        ours = method.build_model(stage).state_dict()
    assert list(saved["ema"]) == list(ours) and saved["model"].keys() == ours.keys()
    assert all(saved["ema"][k].shape == v.shape for k, v in ours.items())
    out = tmp_path / "back.pth"
    assert main(["export-checkpoint", str(ckpt), "--format", "authors", "--out", str(out)]) == 0
    back = torch.load(out, weights_only=True)
    assert list(back) == ["model_ema"]
    back = back["model_ema"]
    assert list(back) == list(state)
    assert all(
        back[k].dtype == state[k].dtype and back[k].shape == state[k].shape and _bytes(back[k]) == _bytes(state[k])
        for k in state
    )


@pytest.mark.numeric
def test_imported_checkpoint_loads_strictly_and_computes_their_layers(coarse_file, tmp_path):
    """Layer by layer against an independent reading of their tensors: the input-column
    permutations and the Conv1d -> Conv2d / Linear reshapes."""
    src, theirs = coarse_file
    cfg = config_of("coarse_unconditional")
    path = import_authors_checkpoint(src, stage="coarse", method=get_method("pointuv", cfg), out=tmp_path / "coarse.pt")
    method = get_method("pointuv", cfg)
    net = load_stage_model(method, "coarse", path)  # strict stage key and load_state_dict
    g = torch.Generator().manual_seed(5)

    # shape encoder: their map is [position, normal, mask], ours [normal, mask, coord]
    position, normal, mask = (
        torch.randn(2, 3, 6, 6, generator=g),
        torch.randn(2, 3, 6, 6, generator=g),
        torch.rand(2, 1, 6, 6, generator=g),
    )
    x = torch.cat([position, normal, mask], 1).flatten(2)
    h = F.relu(F.conv1d(x, theirs["shape_encoder.fc1.weight"], theirs["shape_encoder.fc1.bias"]))
    h = F.relu(F.conv1d(h, theirs["shape_encoder.fc2.weight"], theirs["shape_encoder.fc2.bias"]))
    h = F.conv1d(h, theirs["shape_encoder.fc3.weight"], theirs["shape_encoder.fc3.bias"])
    pooled = torch.cat([h.amax(2), h.mean(2)], 1)[:, :, None]
    want = F.conv1d(pooled, theirs["shape_encoder.fc_final.weight"], theirs["shape_encoder.fc_final.bias"])[:, :, 0]
    with torch.no_grad():
        got = net.shape_encoder(torch.cat([normal, mask, position], 1))
    assert close(got, want, [theirs[f"shape_encoder.{n}.weight"] for n in ("fc1", "fc2", "fc3", "fc_final")])

    # first PVConv: their per-point input is [z_t, xyz, normal, f_g], ours [xyz, normal, z_t, f_g]
    z_t, xyz, nrm, f_g = (torch.randn(2, c, 10, generator=g) for c in (3, 3, 3, 64))
    conv = net.backbone.sa_convs[0][0]
    with torch.no_grad():
        got = conv.point_features[0](torch.cat([xyz, nrm, z_t, f_g], 1))
        want = F.conv1d(
            torch.cat([z_t, xyz, nrm, f_g], 1),
            theirs["sa_layers.0.0.point_features.layers.0.weight"],
            theirs["sa_layers.0.0.point_features.layers.0.bias"],
        )
        assert close(got, want, [theirs["sa_layers.0.0.point_features.layers.0.weight"]])
        vox = [torch.randn(1, c, 4, 4, 4, generator=g) for c in (3, 3, 3, 64)]
        got = conv.voxel_layers[0](torch.cat([vox[1], vox[2], vox[0], vox[3]], 1))
        want = F.conv3d(
            torch.cat(vox, 1),
            theirs["sa_layers.0.0.voxel_layers.0.weight"],
            theirs["sa_layers.0.0.voxel_layers.0.bias"],
            padding=1,
        )
        assert close(got, want, [theirs["sa_layers.0.0.voxel_layers.0.weight"]])
        # the level-0 FP skip [xyz, normal, f_g] is in their order already: copied as is
        assert torch.equal(net.backbone.fp_mlps[3][0].weight, theirs["fp_layers.3.0.mlp.layers.0.weight"])
        # style guidance is their embedding alone
        inputs = net.prepare(
            torch.rand(2, 10, 3) - 0.5,
            torch.randn(2, 10, 3),
            [torch.zeros(7, 4, 4)] * 2,
            style_label=torch.tensor([3, 39]),
        )
        assert torch.equal(net.condition_embedding(inputs), theirs["label_emb.weight"][[3, 39]])


@pytest.mark.numeric
def test_clip_coarse_input_is_their_mlp(tmp_path):
    theirs = synthetic_state("coarse_clip", seed=7)
    cfg = config_of("coarse_clip")
    method = get_method("pointuv", cfg)
    with torch.device("meta"):
        expected = method.build_model("coarse").state_dict()
    net = method.build_model("coarse")
    net.load_state_dict(authors_to_pointuv(theirs, "coarse_clip", expected, "synthetic"))
    c = torch.randn(2, 768)
    want = F.linear(
        F.silu(F.linear(c, theirs["fc1.weight"], theirs["fc1.bias"])), theirs["fc2.weight"], theirs["fc2.bias"]
    )
    with torch.no_grad():
        assert close(net.cond_mlp(c), want, [theirs["fc1.weight"], theirs["fc2.weight"]])


@pytest.fixture(scope="module")
def fine_import():
    """(their synthetic fine state, our paper-config fine network loaded from its mapping); weights
    scaled to 0.05 so that 50 blocks of random layers keep finite activations."""
    theirs = {k: 0.05 * v for k, v in synthetic_state("fine_unconditional", seed=3).items()}
    method = get_method("pointuv", config_of("fine_unconditional"))
    with torch.device("meta"):
        expected = method.build_model("fine").state_dict()
    net = method.build_model("fine").eval()
    net.load_state_dict(authors_to_pointuv(theirs, "fine_unconditional", expected, "synthetic"))
    return theirs, net


@pytest.mark.numeric
def test_fine_shape_encoder_reads_their_channel_order(fine_import):
    theirs, net = fine_import
    enc = net.shape_encoder
    g = torch.Generator().manual_seed(2)
    position, normal, mask = (
        torch.randn(1, 3, 4, 4, generator=g),
        torch.randn(1, 3, 4, 4, generator=g),
        torch.rand(1, 1, 4, 4, generator=g),
    )
    x = torch.cat([position, normal, mask], 1).flatten(2)
    local = F.relu(
        F.conv1d(
            F.relu(F.conv1d(x, theirs["shape_encoder.fc1.weight"], theirs["shape_encoder.fc1.bias"])),
            theirs["shape_encoder.fc2.weight"],
            theirs["shape_encoder.fc2.bias"],
        )
    )
    code = F.conv1d(local, theirs["shape_encoder.fc3.weight"], theirs["shape_encoder.fc3.bias"]).amax(2, keepdim=True)
    want = F.conv1d(
        torch.cat([local, code.expand(-1, -1, 16)], 1),
        theirs["shape_encoder.fc_final.weight"],
        theirs["shape_encoder.fc_final.bias"],
    )
    with torch.no_grad():
        got = enc(torch.cat([normal, mask, position], 1)).flatten(2)
    assert close(got, want, [theirs[f"shape_encoder.{n}.weight"] for n in ("fc1", "fc2", "fc3", "fc_final")])
    assert map_key("fine_unconditional", "output_blocks.4.2.conv.weight").ours == "unet.decoder.4.resample.conv.weight"
    assert map_key("fine_unconditional", "input_blocks.12.1.qkv.weight").ours == "unet.encoder.11.attn.qkv.weight"


@pytest.mark.slow
def test_imported_checkpoints_sample_through_the_cli(toy_prepared, tmp_path):
    """A paper-config run folder made of imported checkpoints is what `pointuv sample` takes
    (tiny shapes, 2 reverse steps: only the plumbing is under test)."""
    data, _ = toy_prepared
    run = tmp_path / "run"
    for i, stage in enumerate(("coarse", "fine")):
        src = tmp_path / f"{stage}.pth"
        torch.save(
            {"model_ema": {f"module.{k}": v * 0.02 for k, v in synthetic_state(f"{stage}_unconditional", i).items()}},
            src,
        )
        assert (
            main(
                [
                    "import-checkpoint",
                    str(src),
                    "--format",
                    "authors",
                    "--stage",
                    stage,
                    "--config",
                    str(CONFIG["unconditional"]),
                    "--out",
                    str(run),
                ]
            )
            == 0
        )
    sid = data.ids("test")[0]
    out = tmp_path / "samples"
    assert (
        main(
            [
                "sample",
                "--config",
                str(CONFIG["unconditional"]),
                "--data",
                str(data.root),
                "--method",
                "pointuv",
                "--checkpoint",
                str(run),
                "--out",
                str(out),
                "--ids",
                sid,
                "--sample-steps",
                "2",
                "--no-mesh",
                "--quiet",
            ]
        )
        == 0
    )
    assert (out / sid / "0.png").is_file()
    assert load_checkpoint(next(run.glob("coarse-*/checkpoint.pt")))["imported"]["stripped_prefix"] is True


# --------------------------------------------------------------------------- refusals


def _import(src, stage="coarse", network="coarse_unconditional", out=None):
    return import_authors_checkpoint(
        src, stage=stage, method=get_method("pointuv", config_of(network)), out=out or Path(src).with_suffix(".out.pt")
    )


def test_wrong_stage_is_refused(coarse_file):
    with pytest.raises(
        CheckpointError, match="holds the authors' coarse network \\(coarse_unconditional\\), but stage 'fine'"
    ):
        _import(coarse_file[0], stage="fine")


def test_truncated_file_is_refused(coarse_file, tmp_path):
    cut = tmp_path / "cut.pth"
    cut.write_bytes(coarse_file[0].read_bytes()[:100_000])
    with pytest.raises(CheckpointError, match="cut.pth: not a loadable checkpoint"):
        _import(cut)


class NotATensor:
    pass


def test_pickles_that_are_not_plain_tensors_are_refused(tmp_path):
    obj = tmp_path / "obj.pth"
    torch.save({"model_ema": {"label_emb.weight": NotATensor()}}, obj)
    with pytest.raises(CheckpointError, match="obj.pth: not a loadable checkpoint .*refused by weights_only=True"):
        _import(obj)
    mixed = tmp_path / "mixed.pth"
    torch.save({"model_ema": {"label_emb.weight": torch.zeros(40, 64), "step": 7, "names": ["a"]}}, mixed)
    with pytest.raises(
        CheckpointError, match="holds entries that are not plain tensors: names \\(list\\), step \\(int\\)"
    ):
        _import(mixed)
    other = tmp_path / "other.pth"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(
        CheckpointError,
        match="not an authors' checkpoint \\(expected a dict with 'model_ema', found \\['state_dict'\\]\\)",
    ):
        _import(other)


def test_missing_extra_and_misshaped_keys_are_listed(coarse_file, tmp_path):
    _, state = coarse_file
    bad = dict(state)
    del bad["global_att.q.bias"]
    bad["sa_layers.9.mlps.0.layers.0.weight"] = torch.zeros(1)  # a rule maps it, our network has no such key
    bad["ema_decay"] = torch.tensor(0.9995)  # no rule at all
    bad["embedf.0.weight"] = torch.zeros(64, 32)
    path = tmp_path / "bad.pth"
    torch.save({"model_ema": bad}, path)
    with pytest.raises(CheckpointError) as e:
        _import(path)
    msg = str(e.value)
    assert "keys no rule maps: ema_decay" in msg
    assert (
        "keys the config's network does not have: "
        "sa_layers.9.mlps.0.layers.0.weight -> backbone.sa_modules.9.mlp.0.weight" in msg
    )
    assert (
        "shape mismatches: embedf.0.weight (64, 32) -> backbone.embedf.0.weight (64, 32), "
        "the config's network has (64, 64)" in msg
    )
    assert "pointuv keys left without a tensor: backbone.global_attention.q.bias" in msg  # a mis-shaped key counts once


def test_configs_of_other_wiring_or_conditioning_are_refused(coarse_file, tmp_path):
    src = coarse_file[0]
    cfg = load_config(CONFIG["unconditional"], ["coarse.level0_skip=z_t", "coarse.style_projection=true"])
    with pytest.raises(
        CheckpointError,
        match="not wired as the authors' .*coarse.level0_skip is 'z_t', theirs 'xyz'; "
        "coarse.style_projection is True, theirs False",
    ):
        import_authors_checkpoint(src, stage="coarse", method=get_method("pointuv", cfg), out=tmp_path / "x.pt")
    with pytest.raises(CheckpointError, match="fine.norm_groups is 32, theirs 16"):
        check_wiring(load_config(CONFIG["unconditional"], ["fine.norm_groups=32"]), "fine", "cfg")
    with pytest.raises(CheckpointError, match="holds an unconditional network, but coarse.cond_dim is 768"):
        import_authors_checkpoint(
            src, stage="coarse", method=get_method("pointuv", config_of("coarse_clip")), out=tmp_path / "x.pt"
        )
    assert not (tmp_path / "x.pt").exists()


def test_existing_output_is_not_overwritten(coarse_file, tmp_path):
    out = tmp_path / "mine.pt"
    out.write_bytes(b"not ours")
    with pytest.raises(CheckpointError, match="mine.pt: exists; pass --overwrite"):
        _import(coarse_file[0], out=out)
    assert out.read_bytes() == b"not ours"


def test_export_refuses_networks_their_layout_cannot_hold(coarse_file, tmp_path):
    path = _import(coarse_file[0], out=tmp_path / "c.pt")
    state = load_checkpoint(path)
    state["ema"] = {**state["ema"], "style_embed.1.weight": torch.zeros(64, 64)}
    odd = tmp_path / "odd.pt"
    torch.save(state, odd)
    with pytest.raises(
        CheckpointError, match="pointuv keys with no counterpart in their network: style_embed.1.weight"
    ):
        export_authors_checkpoint(odd, tmp_path / "odd.pth")
    assert (
        detect_network(torch.load(export_authors_checkpoint(path, tmp_path / "c.pth"), weights_only=True)["model_ema"])
        == "coarse_unconditional"
    )


def test_a_checkpoint_saved_with_the_gate_keys_under_bench_still_exports(coarse_file, tmp_path):
    """A checkpoint trained before the gate's settings moved to `gate:` records them as
    `bench.tolerance_abs_*` / `bench.gate_level`: its saved config still reads, as the new keys."""
    path = _import(coarse_file[0], out=tmp_path / "c.pt")
    state = load_checkpoint(path)
    raw = json.loads(state["config"])
    gate = raw.pop("gate")
    raw["bench"].update(
        gate_level=gate["level"],
        gate_bootstrap=gate["resamples"],
        tolerance_sigma=gate["sigma"],
        **{f"tolerance_abs_{k}": v for k, v in gate["margins"].items()},
    )
    state["config"] = json.dumps(raw)
    old = tmp_path / "old.pt"
    torch.save(state, old)
    a = torch.load(export_authors_checkpoint(old, tmp_path / "old.pth"), weights_only=True)["model_ema"]
    b = torch.load(export_authors_checkpoint(path, tmp_path / "new.pth"), weights_only=True)["model_ema"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# --------------------------------------------------------------------------- the fine U-Net, block by block


def _their_resblock(p: str, s: dict, x: torch.Tensor, emb: torch.Tensor, groups: int) -> torch.Tensor:
    """guided diffusion's ResBlock (use_scale_shift_norm=True) read from their key names."""
    h = F.conv2d(
        F.silu(F.group_norm(x, groups, s[f"{p}in_layers.0.weight"], s[f"{p}in_layers.0.bias"])),
        s[f"{p}in_layers.2.weight"],
        s[f"{p}in_layers.2.bias"],
        padding=1,
    )
    scale, shift = F.linear(F.silu(emb), s[f"{p}emb_layers.1.weight"], s[f"{p}emb_layers.1.bias"])[
        ..., None, None
    ].chunk(2, 1)
    h = F.group_norm(h, groups, s[f"{p}out_layers.0.weight"], s[f"{p}out_layers.0.bias"]) * (1 + scale) + shift
    h = F.conv2d(F.silu(h), s[f"{p}out_layers.3.weight"], s[f"{p}out_layers.3.bias"], padding=1)
    skip = (
        F.conv2d(x, s[f"{p}skip_connection.weight"], s[f"{p}skip_connection.bias"])
        if f"{p}skip_connection.weight" in s
        else x
    )
    return skip + h


def _their_attention(p: str, s: dict, x: torch.Tensor, groups: int) -> torch.Tensor:
    """Their AttentionBlock with one head (where the legacy and the new qkv order agree)."""
    b, c, hh, ww = x.shape
    flat = x.reshape(b, c, hh * ww)
    q, k, v = F.conv1d(
        F.group_norm(flat, groups, s[f"{p}norm.weight"], s[f"{p}norm.bias"]), s[f"{p}qkv.weight"], s[f"{p}qkv.bias"]
    ).chunk(3, 1)
    w = torch.softmax(torch.einsum("bct,bcs->bts", q, k) / c**0.5, dim=-1)
    out = F.conv1d(torch.einsum("bts,bcs->bct", w, v), s[f"{p}proj_out.weight"], s[f"{p}proj_out.bias"])
    return (flat + out).reshape(x.shape)


def _their_block(p: str, s: dict, h: torch.Tensor, emb: torch.Tensor, groups: int) -> torch.Tensor:
    """One TimestepEmbedSequential: its layers in index order, each known by its keys."""
    layers = sorted({int(k[len(p) :].split(".")[0]) for k in s if k.startswith(p)})
    for j in layers:
        q = f"{p}{j}."
        if f"{q}op.weight" in s:  # Downsample
            h = F.conv2d(h, s[f"{q}op.weight"], s[f"{q}op.bias"], stride=2, padding=1)
        elif f"{q}conv.weight" in s:  # Upsample
            h = F.conv2d(
                F.interpolate(h, scale_factor=2, mode="nearest"), s[f"{q}conv.weight"], s[f"{q}conv.bias"], padding=1
            )
        elif f"{q}qkv.weight" in s:
            h = _their_attention(q, s, h, groups)
        else:
            h = _their_resblock(q, s, h, emb, groups)
    return h


@pytest.mark.numeric
def test_fine_unet_computes_their_network_block_by_block(fine_import):
    """Their U-Net evaluated from their tensors by their key names, each block's output against our
    imported network's: every mapped block (a relabelling of two same-shaped blocks shows here,
    where an import-export round trip cannot see it)."""
    from pointuv.models.unet import timestep_embedding

    theirs, net = fine_import
    cfg = config_of("fine_unconditional")
    assert cfg.fine.num_heads == 1 and cfg.fine.norm_groups == 16
    unet, groups = net.unet, 16
    g = torch.Generator().manual_seed(4)
    x = torch.randn(1, theirs["input_blocks.0.0.weight"].shape[1], 16, 16, generator=g)
    t = torch.tensor([800])
    fan_in, layers = layer_stats(unet)
    ours_out: list[torch.Tensor] = []
    hooks = [
        m.register_forward_hook(lambda _m, _i, out: ours_out.append(out))
        for m in [unet.input_conv, *unet.encoder, *unet.middle, *unet.decoder, unet.out]
    ]
    with torch.no_grad():
        got = unet(x, t)
        for hk in hooks:
            hk.remove()
        emb = F.linear(
            F.silu(
                F.linear(
                    timestep_embedding(t, theirs["time_embed.0.weight"].shape[1]),
                    theirs["time_embed.0.weight"],
                    theirs["time_embed.0.bias"],
                )
            ),
            theirs["time_embed.2.weight"],
            theirs["time_embed.2.bias"],
        )
        n_in = 1 + max(int(k.split(".")[1]) for k in theirs if k.startswith("input_blocks."))
        n_out = 1 + max(int(k.split(".")[1]) for k in theirs if k.startswith("output_blocks."))
        h = F.conv2d(x, theirs["input_blocks.0.0.weight"], theirs["input_blocks.0.0.bias"], padding=1)
        want, skips = [h], [h]
        for i in range(1, n_in):
            h = _their_block(f"input_blocks.{i}.", theirs, h, emb, groups)
            want.append(h)
            skips.append(h)
        # their middle block is one sequence [ResBlock, attention, ResBlock]; ours two stages
        h = _their_block(
            "middle_block.",
            {k: v for k, v in theirs.items() if k.startswith("middle_block.0.") or k.startswith("middle_block.1.")},
            h,
            emb,
            groups,
        )
        want.append(h)
        h = _their_resblock("middle_block.2.", theirs, h, emb, groups)
        want.append(h)
        for i in range(n_out):
            h = _their_block(f"output_blocks.{i}.", theirs, torch.cat([h, skips.pop()], 1), emb, groups)
            want.append(h)
        want.append(
            F.conv2d(
                F.silu(F.group_norm(h, groups, theirs["out.0.weight"], theirs["out.0.bias"])),
                theirs["out.2.weight"],
                theirs["out.2.bias"],
                padding=1,
            )
        )
    assert len(ours_out) == len(want) == n_in + 2 + n_out + 1
    names = (
        ["input_blocks.0"]
        + [f"input_blocks.{i}" for i in range(1, n_in)]
        + ["middle_block.0-1", "middle_block.2"]
        + [f"output_blocks.{i}" for i in range(n_out)]
        + ["out"]
    )
    for k, (name, a, b) in enumerate(zip(names, ours_out, want)):
        # block k of the chain: the rounding of the k blocks before it
        assert_float_close(a, b, terms=fan_in, depth=max(1, layers * (k + 1) // len(want)), what=name)
    assert_float_close(got, want[-1], terms=fan_in, depth=layers, what="output")
