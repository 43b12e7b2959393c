"""`pointuv methods | train | sample | info` end to end on a tiny registered method."""

import json

import numpy as np
import pytest
import trimesh
import yaml

from harness.cli.main import main
from harness.registry import METHODS, MethodSpec
from pointuv.io import load_rgb
from pointuv.seeds import texture_seed
from pointuv.train.checkpoint import load_checkpoint
from tests.method_checks import TinyMethod, write_synthetic_dataset

TINY = [
    "--set",
    "train.batch_size=2",
    "--set",
    "train.log_every=1",
    "--set",
    "train.checkpoint_every=2",
    "--set",
    "train.cosine_cycle_steps=4",
    "--set",
    "methods.tiny.hidden=8",
]


@pytest.fixture
def tiny_registered(monkeypatch):
    monkeypatch.setitem(METHODS, "tiny", MethodSpec(TinyMethod, "tiny per-point denoiser (tests only)"))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("data"), num_shapes=4, num_test=2)


@pytest.fixture
def config(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"name": "cli-test", "train": {"lr": 1e-2}}))
    return path


def _train(config, data, out, *extra):
    return main(
        [
            "train",
            "--config",
            str(config),
            "--data",
            str(data.root),
            "--method",
            "tiny",
            "--out",
            str(out),
            "--steps",
            "3",
            "--quiet",
            *TINY,
            *extra,
        ]
    )


def test_methods_lists_names_and_descriptions(tiny_registered, capsys):
    assert main(["methods"]) == 0
    out = capsys.readouterr().out
    assert "tiny" in out and "[main]" in out and "tiny per-point denoiser (tests only)" in out


def test_train_dry_run_prints_the_resolved_config(tiny_registered, config, data, tmp_path, capsys):
    assert _train(config, data, tmp_path / "run", "--dry-run") == 0
    out = capsys.readouterr().out
    resolved = yaml.safe_load(out)
    assert resolved["name"] == "cli-test" and resolved["train"]["batch_size"] == 2 and resolved["train"]["lr"] == 0.01
    assert "# stage main:" in out and "(new)" in out
    assert not (tmp_path / "run").exists()


def test_train_then_sample(tiny_registered, config, data, tmp_path, capsys):
    run = tmp_path / "run"
    assert _train(config, data, run) == 0
    saved = yaml.safe_load((run / "methods" / "tiny.yaml").read_text())
    assert saved["train"]["batch_size"] == 2
    keys = json.loads((run / "methods" / "tiny.json").read_text())["stages"]
    assert load_checkpoint(run / keys["main"] / "checkpoint.pt")["step"] == 3
    assert _train(config, data, run, "--steps", "5") == 0  # resumes 3 -> 5
    assert load_checkpoint(run / keys["main"] / "checkpoint.pt")["step"] == 5

    out = tmp_path / "samples"
    args = [
        "sample",
        "--config",
        str(config),
        "--data",
        str(data.root),
        "--method",
        "tiny",
        "--checkpoint",
        str(run),
        "--out",
        str(out),
        "--samples",
        "2",
        "--seed",
        "3",
        "--quiet",
        *TINY,
    ]
    assert main(args) == 0
    test_ids = data.ids("test")
    manifest = json.loads((out / "samples.json").read_text())
    assert len(manifest["textures"]) == 4
    entry = manifest["textures"][0]
    assert entry["seed"] == texture_seed(3, entry["shape_id"], entry["sample"])
    for sid in test_ids:
        for k in range(2):
            img, _ = load_rgb(out / sid / f"{k}.png")
            assert img.shape == (8, 8, 3)
            folder = out / sid / str(k)
            assert {"model.obj", "model.mtl", "texture.png", "model.glb"} <= {p.name for p in folder.iterdir()}
            assert "map_Kd texture.png" in (folder / "model.mtl").read_text()
    glb = trimesh.load(out / test_ids[0] / "0" / "model.glb", force="mesh")
    assert len(glb.faces) == 1

    # batch size and id selection do not change a texture
    out2 = tmp_path / "samples2"
    assert (
        main(
            args[: -len(TINY) - 1]
            + ["--quiet", *TINY, "--batch-size", "1", "--ids", test_ids[1]]
            + ["--out", str(out2)]
        )
        == 0
    )
    for k in range(2):
        a, _ = load_rgb(out / test_ids[1] / f"{k}.png")
        b, _ = load_rgb(out2 / test_ids[1] / f"{k}.png")
        np.testing.assert_array_equal(a, b)

    # a second run skips what is there; another seed into the same folder is refused
    assert main(args) == 0
    assert "0 textures written, 4 already there" in capsys.readouterr().out
    assert main(args[: -len(TINY) - 1] + ["--quiet", *TINY, "--seed", "4"]) == 2
    assert "holds samples of another method, checkpoint, seed or knobs" in capsys.readouterr().err


def test_sample_errors_are_one_line(tiny_registered, config, data, tmp_path, capsys):
    run = tmp_path / "run"
    base = ["sample", "--config", str(config), "--data", str(data.root), "--out", str(tmp_path / "s"), "--quiet", *TINY]
    assert main(base + ["--method", "nope", "--checkpoint", str(run)]) == 2
    err = capsys.readouterr().err
    assert "unknown method 'nope'; known methods:" in err and "tiny" in err
    assert main(base + ["--method", "tiny", "--checkpoint", str(run)]) == 2
    assert "run folder not found" in capsys.readouterr().err
    assert _train(config, data, run) == 0
    assert main(base + ["--method", "tiny", "--checkpoint", str(run), "--ids", "no_such_shape"]) == 2
    assert "no prepared shape(s) 'no_such_shape'" in capsys.readouterr().err
    assert main(base + ["--method", "tiny", "--checkpoint", str(run), "--t-c", "0.4"]) == 2
    assert "method 'tiny' has no sampling knob --t-c; it accepts: steps" in capsys.readouterr().err
    assert main(base + ["--method", "tiny", "--checkpoint", str(run), "--set", "methods.tiny.hidden=4"]) == 2
    assert "trained stages here" in capsys.readouterr().err


def test_train_unknown_stage(tiny_registered, config, data, tmp_path, capsys):
    assert _train(config, data, tmp_path / "run", "--stage", "fine") == 2
    assert "method 'tiny' has no stage 'fine'; its stages: main" in capsys.readouterr().err


def test_info_counts_parameters(tiny_registered, tmp_path, capsys):
    out = tmp_path / "info.json"
    assert main(["info", "--methods", "tiny", "--set", "methods.tiny.hidden=8", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["networks"]
    # Linear(10, 8) + Linear(8, 8) + Linear(8, 3)
    assert rows == [{"method": "tiny", "stage": "main", "stage_key": rows[0]["stage_key"], "parameters": 88 + 72 + 27}]
    assert "         187  " in capsys.readouterr().out  # exact counts, thousands separated


def test_pointuv_train_and_sample_through_the_cli(toy_prepared, tmp_path):
    from pointuv.config import save_config
    from pointuv.methods.base import apply_overrides
    from tests.method_checks import POINTUV_TINY

    data, cfg = toy_prepared
    config = save_config(apply_overrides(cfg, POINTUV_TINY), tmp_path / "tiny.yaml")
    run, out = tmp_path / "run", tmp_path / "samples"
    common = ["--config", str(config), "--data", str(data.root), "--method", "pointuv"]
    assert main(["train", *common, "--out", str(run), "--steps", "1", "--quiet"]) == 0
    sid = data.ids("test")[0]
    assert (
        main(
            [
                "sample",
                *common,
                "--checkpoint",
                str(run),
                "--out",
                str(out),
                "--ids",
                sid,
                "--t-c",
                "0.5",
                "--sample-steps",
                "2",
                "--quiet",
            ]
        )
        == 0
    )
    folder = out / sid / "0"
    assert {"coarse.png", "smooth.png", "point_colors.npz", "model.obj", "model.glb"} <= {
        p.name for p in folder.iterdir()
    }
    manifest = json.loads((out / "samples.json").read_text())
    assert manifest["fingerprint"]["knobs"] == {"t_c": 0.5, "sample_steps": 2}
    assert np.load(folder / "point_colors.npz")["point_colors"].shape == (len(data[sid].points), 3)
    img, _ = load_rgb(out / sid / "0.png")
    assert img.shape == (data[sid].resolution,) * 2 + (3,)
