"""Hostile-input hardening (issue 13): one test per numbered item, each reproducing the failure.

Before / after per item is in the test's docstring. Items 5 and 6 (locks, workers dying with
their parent) are in test_outdir.py; the CLI fuzz test is in test_fuzz_cli.py.
"""

import errno
import os
import struct
import time
import zlib

import numpy as np
import pytest
import torch
from PIL import Image

from harness.cli.main import expected_failure, main
from harness.registry import load_run_config
from pointuv.config import ConfigError, load_config
from pointuv.data.mesh import MeshError, load_mesh, source_files
from pointuv.data.prepare import prepare
from pointuv.io import ImageReadError, atomic_path, image_to_rgb, load_rgb, read_image
from pointuv.outdir import MARKER_FILE, OutputDirError, claim_output_dir
from pointuv.train.checkpoint import CheckpointError, load_checkpoint, load_stage_model, save_checkpoint
from pointuv.train.loop import train_stage
from tests.locations import FIXTURES
from tests.mesh_fixtures import box_soup, planar_uv, textured_box, write_mtl, write_obj
from tests.method_checks import TinyMethod, tiny_method, write_synthetic_dataset

SMALL = ["data.resolution=32", "data.num_points=64", "data.workers=1", "data.style_clusters=2", "data.dilate=2"]


def _png_claiming(path, width, height):
    """A valid-looking PNG header that claims width x height pixels (a decompression bomb)."""

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")
    )
    return path


def _textured(folder, texture_ref, name="m"):
    v, f = box_soup()
    folder.mkdir(parents=True, exist_ok=True)
    write_mtl(folder / f"{name}.mtl", {"mat": {"Kd": (0.2, 0.4, 0.6), "map_Kd": texture_ref}})
    return write_obj(folder / f"{name}.obj", v, f, uv=planar_uv(v), mtl=f"{name}.mtl", material="mat")


# --------------------------------------------------------------------------- 1 data loss


def test_1_prepare_refuses_a_folder_that_is_not_ours(tmp_path, capsys):
    """Before: rc 0 and victim/chair/m/thesis.txt deleted (moved to .trash), top-level files
    overwritten. After: rc 2, a message naming the folder, every file untouched."""
    victim = tmp_path / "victim"
    (victim / "chair" / "m").mkdir(parents=True)
    (victim / "chair" / "m" / "thesis.txt").write_text("x")
    (victim / "config.yaml").write_text("mine: 1\n")
    textured_box(tmp_path / "flatroot" / "chair", "m")
    rc = main(
        [
            "prepare",
            "--root",
            str(tmp_path / "flatroot"),
            "--out",
            str(victim),
            "--category",
            "all",
            *sum((["--set", s] for s in SMALL), []),
        ]
    )
    assert rc == 2
    assert f"{victim}: folder is not empty and was not written by pointuv" in capsys.readouterr().err
    assert (victim / "chair" / "m" / "thesis.txt").read_text() == "x"
    assert (victim / "config.yaml").read_text() == "mine: 1\n"
    assert sorted(p.name for p in victim.rglob("*")) == ["chair", "config.yaml", "m", "thesis.txt"]


def test_1_ours_is_reused_and_a_users_folder_inside_a_dataset_is_never_replaced(tmp_path):
    src = tmp_path / "src"
    textured_box(src / "chair", "a")
    out = tmp_path / "out"
    s = prepare(load_config(None, SMALL), "meshes", src, out, "all", progress=False)
    assert s.prepared == ["chair/a"] and (out / MARKER_FILE).is_file()
    # a later run on our own folder is fine (resumed), and a folder a user put where a shape
    # goes is reported as a failure, not deleted
    (out / "chair" / "a" / "notes.txt").write_text("mine")
    (src / "chair" / "a.png").write_bytes((src / "chair" / "a.png").read_bytes() + b"\0")  # force a recompute
    s = prepare(load_config(None, SMALL), "meshes", src, out, "all", progress=False)
    assert "not a prepared shape folder; not replaced" in s.failed["chair/a"]
    assert (out / "chair" / "a" / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize("kind", ["samples", "train", "render", "report"])
def test_1_every_output_folder_is_claimed_the_same_way(tmp_path, kind):
    user = tmp_path / "user"
    user.mkdir()
    (user / "keep.txt").write_text("k")
    with pytest.raises(OutputDirError, match=rf"{user}: folder is not empty and was not written by pointuv"):
        claim_output_dir(user, kind)
    assert sorted(p.name for p in user.iterdir()) == ["keep.txt"]
    afile = tmp_path / "afile"
    afile.write_text("f")
    with pytest.raises(OutputDirError, match=rf"{afile}: exists and is not a folder"):
        claim_output_dir(afile, kind)
    assert claim_output_dir(tmp_path / "new" / "deep", kind).is_dir()


def test_1_report_and_render_refuse_a_users_folder(tmp_path, capsys):

    from harness.report import build_report

    other = tmp_path / "other"
    other.mkdir()
    (other / "a.txt").write_text("a")
    with pytest.raises(OutputDirError, match="was not written by pointuv"):
        build_report(FIXTURES / "synthetic_metrics.json", other)
    mesh = textured_box(tmp_path / "mesh", "box")
    rc = main(["render", str(mesh), "--out", str(other), "--set", "eval.resolution=32", "--set", "eval.views=1"])
    assert rc == 2 and "was not written by pointuv" in capsys.readouterr().err
    assert sorted(p.name for p in other.iterdir()) == ["a.txt"]


# --------------------------------------------------------------------------- 2 16-bit images

MODES = {  # mode: (fill, expected 8-bit RGB, had_alpha)
    "1": (1, (255, 255, 255), False),
    "L": (128, (128, 128, 128), False),
    "P": (0, (200, 100, 50), False),
    "RGB": ((200, 100, 50), (200, 100, 50), False),
    "RGBA": ((200, 100, 50, 0), (255, 255, 255), True),
    "RGBX": ((200, 100, 50, 0), (200, 100, 50), False),
    "RGBa": ((200, 100, 50, 255), (200, 100, 50), True),
    "LA": ((128, 0), (255, 255, 255), True),
    "La": ((64, 128), (191, 191, 191), True),
    "PA": ((0, 0), (255, 255, 255), True),
    "CMYK": ((0, 0, 0, 0), (255, 255, 255), False),
    "YCbCr": ((128, 128, 128), (128, 128, 128), False),
    "HSV": ((0, 0, 255), (255, 255, 255), False),
    "I": (32768, (127.5,) * 3, False),
    "I;16": (32768, (127.5,) * 3, False),
    "I;16B": (32768, (127.5,) * 3, False),
    "I;16L": (65535, (255,) * 3, False),
    "F": (0.25, (63.75,) * 3, False),
}


@pytest.mark.parametrize("mode", sorted(MODES))
def test_2_every_pil_mode_converts_with_16_bit_scaled(mode):
    fill, expected, alpha = MODES[mode]
    im = Image.new(mode, (3, 2), fill)
    if mode in ("P", "PA"):
        im.putpalette([200, 100, 50])
    rgb, had_alpha = image_to_rgb(im)
    assert rgb.shape == (2, 3, 3) and rgb.dtype == np.float32 and had_alpha == alpha
    np.testing.assert_allclose(rgb * 255.0, np.broadcast_to(expected, (2, 3, 3)), atol=0.51)


def test_2_16_bit_png_is_scaled_not_saturated(tmp_path):
    """Before: load_rgb clipped 16-bit grey at 255 (every pixel white, FID 407 instead of 131).
    After: value / 65535, the same image as its 8-bit version."""
    ramp = (np.arange(64, dtype=np.uint32).reshape(8, 8) * 1040).astype(np.uint16)  # 0 .. 65520
    Image.fromarray(ramp).save(tmp_path / "g16.png")
    Image.fromarray((ramp >> 8).astype(np.uint8)).save(tmp_path / "g8.png")
    assert Image.open(tmp_path / "g16.png").mode == "I;16"
    got16, _ = load_rgb(tmp_path / "g16.png")
    got8, _ = load_rgb(tmp_path / "g8.png")
    assert got16.shape == (8, 8, 3) and got16.max() == 255 and got16.min() == 0 and len(np.unique(got16)) == 64
    assert np.abs(got16.astype(int) - got8.astype(int)).max() <= 1
    np.testing.assert_allclose(read_image(tmp_path / "g16.png")[0][..., 0], ramp / 65535.0, atol=1e-6)
    with pytest.raises(ValueError, match="LAB .* not supported"):
        image_to_rgb(Image.new("LAB", (2, 2)))


# --------------------------------------------------------------------------- 3 unreadable textures


def test_3_unreadable_images_raise_a_typed_error_naming_the_file(tmp_path):
    (tmp_path / "text.png").write_text("not an image")
    good = tmp_path / "good.png"
    Image.new("RGB", (64, 64), (10, 20, 30)).save(good)
    (tmp_path / "trunc.png").write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    _png_claiming(tmp_path / "bomb.png", 100_000, 100_000)
    os.symlink(tmp_path / "loop.png", tmp_path / "loop.png")
    for name, why in [
        ("text.png", "not an image file"),
        ("trunc.png", "unreadable image"),
        ("bomb.png", "decompression bomb"),
        ("loop.png", "symbolic link loop"),
        ("absent.png", "file not found"),
    ]:
        with pytest.raises(ImageReadError, match=rf"{name}: .*{why}"):
            read_image(tmp_path / name)


@pytest.mark.parametrize("bad", ["text", "bomb", "truncated"])
def test_3_an_unreadable_texture_warns_or_fails_per_on_missing_texture(tmp_path, bad):
    """Before: the mesh silently got its flat material colour, no warning. After: a warning
    (fallback) or a MeshError (fail), naming the texture and the reason."""
    folder = tmp_path / "src"
    folder.mkdir()
    if bad == "text":
        (folder / "t.png").write_text("hello")
    elif bad == "bomb":
        _png_claiming(folder / "t.png", 100_000, 100_000)
    else:
        Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(
            folder / "full.png"
        )
        (folder / "t.png").write_bytes((folder / "full.png").read_bytes()[:400])
    path = _textured(folder, "t.png")
    mesh = load_mesh(path)
    assert mesh.materials[0].image is None
    assert len(mesh.warnings) == 1 and mesh.warnings[0].startswith("texture image t.png of material 'mat' ")
    assert mesh.warnings[0].endswith("; used its colour")
    with pytest.raises(MeshError, match=r"m\.obj: texture image t\.png of material 'mat' "):
        load_mesh(path, on_missing_texture="fail")


def test_3_textures_outside_the_source_root_are_refused_and_never_opened(tmp_path):
    """Before: `map_Kd ../../secret` was opened, hashed and (trimesh permitting) read.
    After: the mesh is refused naming the reference, and the file is in no hash."""
    secret = tmp_path / "secret.png"
    Image.new("RGB", (4, 4), (255, 0, 0)).save(secret)
    path = _textured(tmp_path / "root" / "chair", "../../secret.png")
    with pytest.raises(MeshError, match=r"texture image \.\./\.\./secret\.png .* lies outside the texture root"):
        load_mesh(path)
    assert secret.resolve() not in [p.resolve() for p in source_files(path)]
    # ShapeNet keeps textures in <id>/images/ beside <id>/models/: inside the shape, so read
    shape = tmp_path / "shapenet" / "03001627" / "abc"
    (shape / "images").mkdir(parents=True)
    Image.new("RGB", (4, 4), (0, 255, 0)).save(shape / "images" / "t.png")
    sn = _textured(shape / "models", "../images/t.png", name="model_normalized")
    img = load_mesh(sn).materials[0].image
    assert img is not None and np.allclose(img, [0.0, 1.0, 0.0])


# --------------------------------------------------------------------------- 4 NaN weights


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    synth = write_synthetic_dataset(tmp_path_factory.mktemp("synth"), num_shapes=3, num_test=1)
    run = tmp_path_factory.mktemp("run")
    return synth, train_stage(tiny_method(), "main", synth, run, steps=2, progress=False)


def test_4_non_finite_weights_are_an_error_naming_the_checkpoint(tiny_run, tmp_path, monkeypatch, capsys):
    """Before: `sample` with NaN weights wrote black textures, rc 0. After: rc 2 naming the file."""
    synth, ckpt = tiny_run
    state = load_checkpoint(ckpt)
    first = next(iter(state["ema"]))
    state["ema"][first] = torch.full_like(state["ema"][first], float("nan"))
    bad = save_checkpoint(tmp_path / "nan.pt", state)
    with pytest.raises(CheckpointError, match=rf"nan\.pt: 'ema' weights hold NaN or infinite values \({first}"):
        load_stage_model(tiny_method(), "main", bad)
    from harness.cli import sample

    monkeypatch.setattr(sample, "get_method", lambda name, cfg: TinyMethod(tiny_method().cfg))
    args = [
        "sample",
        "--config",
        "configs/micro.yaml",
        "--data",
        str(synth.root),
        "--method",
        "tiny",
        "--checkpoint",
        str(bad),
        "--out",
        str(tmp_path / "s"),
        "--quiet",
        "--no-mesh",
    ]
    assert main(args) == 2
    assert "nan.pt: 'ema' weights hold NaN" in capsys.readouterr().err
    # finite weights whose outputs are not finite: refused too, nothing written for them
    monkeypatch.setattr(
        TinyMethod, "sample", lambda self, m, shapes, seeds, **k: [torch.full((3, 8, 8), float("nan"))] * len(shapes)
    )
    args[args.index(str(bad))] = str(ckpt)
    assert main(args) == 2
    assert "sampling gave NaN or infinite texels" in capsys.readouterr().err
    assert not list((tmp_path / "s").rglob("*.png"))


# --------------------------------------------------------------------------- 9 relative checkpoint


def test_9_regress_checkpoint_paths_are_absolute(tiny_run, tmp_path, monkeypatch):
    """Before: a relative --checkpoint came back relative and the bench joined it to --work
    (always "not found"). After: resolved against the working directory."""
    from harness.regress import resolve_checkpoints

    _, ckpt = tiny_run
    monkeypatch.chdir(ckpt.parent.parent)
    rel = os.path.relpath(ckpt)
    assert not os.path.isabs(rel)
    got = resolve_checkpoints(tiny_method(), [rel])["main"]
    assert got.is_absolute() and got == ckpt.resolve()
    monkeypatch.chdir(tmp_path)
    assert not (tmp_path / rel).exists()  # the bench's cwd may differ: an absolute path still works
    assert got.is_file()


# --------------------------------------------------------------------------- 10 warnings printed


def test_10_prepare_prints_every_warning_counted(tmp_path, capsys):
    """Before: a missing texture was noted only in manifest.json. After: counted and listed."""
    src = tmp_path / "src" / "chair"
    _textured(src, "gone.png", name="a")
    textured_box(src, "b")
    rc = main(
        [
            "prepare",
            "--root",
            str(tmp_path / "src"),
            "--out",
            str(tmp_path / "out"),
            "--category",
            "all",
            *sum((["--set", s] for s in SMALL), []),
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0
    assert "failed 0, skipped 0, warnings 1 in" in out
    assert "  warning chair/a: texture image gone.png of material 'mat' is missing; used its colour" in out


# --------------------------------------------------------------------------- 11 unknown sections, YAML bounds


def test_11_unknown_method_sections_are_rejected(tmp_path):
    """Before: `methods: {pointuvv: ...}` (a typo) was silently ignored."""
    (tmp_path / "c.yaml").write_text("methods:\n  pointuvv:\n    x: 1\n")
    with pytest.raises(
        ConfigError, match=r"c\.yaml: methods: unknown method section\(s\) 'pointuvv'; registered methods: pointuv,"
    ):
        load_run_config(tmp_path / "c.yaml")


def test_11_yaml_alias_bomb_and_huge_files_are_refused_fast(tmp_path):
    """Before: a 357-byte alias bomb under methods: took 70 s and 1.2 GB. After: refused in ms."""
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 9)]
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text("methods:\n  pointuv:\n" + "\n".join("    " + ln for ln in lines) + "\n")
    assert bomb.stat().st_size < 600
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match=r"bomb\.yaml: YAML expands to more than 100000 values"):
        load_config(bomb)
    assert time.perf_counter() - t0 < 2.0
    (tmp_path / "self.yaml").write_text("a: &a [1, *a]\n")
    with pytest.raises(ConfigError, match="self.yaml"):
        load_config(tmp_path / "self.yaml")
    big = tmp_path / "big.yaml"
    big.write_text("# " + "x" * (1 << 20) + "\n")
    with pytest.raises(ConfigError, match=r"big\.yaml: \d+ bytes, more than the 1048576"):
        load_config(big)
    with pytest.raises(ConfigError, match="expands to more than"):
        load_config(None, ["name=" + "[" + ",".join(["&b [1,1,1,1,1,1,1,1,1,1]"] + ["*b"] * 20000) + "]"])


# --------------------------------------------------------------------------- 12 one line, not a traceback


def test_12_truncated_and_non_image_pngs_in_metrics_are_one_line(tmp_path, capsys):
    real, fake = tmp_path / "real", tmp_path / "fake"
    for d in (real, fake):
        d.mkdir()
        for i in range(2):
            noise = np.random.default_rng(i).integers(0, 255, (32, 32, 3), dtype=np.uint8)
            Image.fromarray(noise).save(d / f"{i}.png")
    data = (real / "1.png").read_bytes()
    (real / "1.png").write_bytes(data[: len(data) // 2])
    assert main(["metrics", "--real", str(real), "--fake", str(fake)]) == 2
    err = capsys.readouterr().err
    assert f"{real / '1.png'}: unreadable image" in err and "Traceback" not in err


def test_12_os_errors_become_one_line_naming_the_path(tmp_path, capsys, monkeypatch):
    # --json that is a folder
    (tmp_path / "j").mkdir()
    assert main(["info", "--methods", "texture-fields", "--json", str(tmp_path / "j")]) == 2
    assert (
        capsys.readouterr()
        .err.strip()
        .endswith(f"error: --json {tmp_path / 'j'}: exists and is not a regular file; give a new file name")
    )
    # --out that is a file
    (tmp_path / "f").write_text("")
    mesh = textured_box(tmp_path / "mesh", "box")
    assert (
        main(
            ["render", str(mesh), "--out", str(tmp_path / "f"), "--set", "eval.resolution=16", "--set", "eval.views=1"]
        )
        == 2
    )
    assert f"{tmp_path / 'f'}: exists and is not a folder" in capsys.readouterr().err
    # a full disk while writing: torch.save through a file object raises ENOSPC (real /dev/full) ...
    with open("/dev/full", "wb", buffering=0) as f, pytest.raises(OSError) as e:
        torch.save({"w": torch.zeros(100_000)}, f)
    assert e.value.errno == errno.ENOSPC
    # ... and atomic writes report it against the target, not a temporary name
    with pytest.raises(OSError) as e, atomic_path(tmp_path / "ckpt.pt"):
        raise OSError(errno.ENOSPC, "No space left on device")
    assert expected_failure(e.value) == f"{tmp_path / 'ckpt.pt'}: No space left on device (ENOSPC)"
    assert not list(tmp_path.glob(".ckpt*"))
    # a read-only folder (simulated: the suite may run as root, which ignores permissions)
    import tempfile

    def denied(*a, dir=None, **k):
        raise PermissionError(errno.EACCES, "Permission denied", os.path.join(dir, ".x.tmp"))

    monkeypatch.setattr(tempfile, "mkstemp", denied)
    assert main(["info", "--methods", "texture-fields", "--json", str(tmp_path / "ro" / "x.json")]) == 2
    assert capsys.readouterr().err.strip().endswith(f"{tmp_path / 'ro' / 'x.json'}: Permission denied (EACCES)")


def test_12_a_bug_is_not_hidden_behind_one_line():
    """cli.main used to turn every KeyError into `error: 'x'`; a KeyError or a library's
    ValueError is a bug and keeps its traceback; our own errors print one line."""
    assert expected_failure(KeyError("ema")) is None
    assert expected_failure(np.linalg.LinAlgError("x")) is None
    try:
        np.zeros(2).reshape(3)
    except ValueError as e:
        assert expected_failure(e) is None
    assert expected_failure(ConfigError("c.yaml: bad")) == "c.yaml: bad"
    assert (
        expected_failure(FileNotFoundError(errno.ENOENT, "No such file or directory", "/x"))
        == "/x: No such file or directory (ENOENT)"
    )


def test_12_base_list_and_checkpoint_every_zero_are_one_line(tmp_path, capsys):
    (tmp_path / "b.yaml").write_text("base: [a.yaml, b.yaml]\n")
    with pytest.raises(ConfigError, match=r"b\.yaml: 'base:' must be one file name"):
        load_config(tmp_path / "b.yaml")
    (tmp_path / "z.yaml").write_text("train:\n  checkpoint_every: 0\n")
    assert (
        main(
            [
                "train",
                "--config",
                str(tmp_path / "z.yaml"),
                "--data",
                "x",
                "--method",
                "texture-fields",
                "--out",
                str(tmp_path / "run"),
                "--dry-run",
            ]
        )
        == 2
    )
    assert "train.checkpoint_every: 0 (must be >= 1)" in capsys.readouterr().err


# --------------------------------------------------------------------------- 13 misleading messages


def test_13_sizes_are_validated_at_load_time_dry_run_included(tmp_path, capsys):
    """Before: `train.steps: -1` said "checkpoint not found". After: the key and its minimum."""
    rc = main(
        [
            "train",
            "--config",
            "configs/micro.yaml",
            "--data",
            "x",
            "--method",
            "texture-fields",
            "--out",
            str(tmp_path / "run"),
            "--dry-run",
            "--set",
            "train.steps=-1",
            "--set",
            "eval.bootstrap=-5",
            "--set",
            "data.resolution=0",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2
    for part in (
        "train.steps: -1 (must be >= 1)",
        "eval.bootstrap: -5 (must be >= 0)",
        "data.resolution: 0 (must be >= 8)",
    ):
        assert part in err
    assert not (tmp_path / "run").exists()


def test_13_checkpoint_messages_say_what_is_wrong(tiny_run, tmp_path):
    import os as _os

    _, ckpt = tiny_run
    state = load_checkpoint(ckpt)
    del state["ema"]
    no_ema = save_checkpoint(tmp_path / "noema.pt", state)
    with pytest.raises(
        CheckpointError, match=r"noema\.pt: checkpoint has no 'ema' entry \(the EMA weights sampling uses\)"
    ):
        load_stage_model(tiny_method(), "main", no_ema)

    class Evil:
        def __reduce__(self):
            return (_os.system, ("echo pwned",))

    torch.save({"x": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(tmp_path / "evil.pt")
    msg = str(e.value)
    assert "evil.pt" in msg and "contains code and is refused" in msg and "GLOBAL posix.system" in msg
    assert "weights_only=False" not in msg and "Re-running" not in msg and "add_safe_globals" not in msg
    os.symlink(tmp_path / "loop.pt", tmp_path / "loop.pt")
    with pytest.raises(CheckpointError, match=r"loop\.pt: checkpoint symbolic link loop \(ELOOP\)"):
        load_checkpoint(tmp_path / "loop.pt")
    os.symlink(tmp_path / "m.obj", tmp_path / "m.obj")
    with pytest.raises(MeshError, match=r"m\.obj: symbolic link loop"):
        load_mesh(tmp_path / "m.obj")
    os.symlink(tmp_path / "c.yaml", tmp_path / "c.yaml")
    with pytest.raises(ConfigError, match=r"c\.yaml: config symbolic link loop"):
        load_config(tmp_path / "c.yaml")
