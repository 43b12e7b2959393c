"""Fuzz the command line's file inputs: random and mutated meshes, images, YAML and checkpoints.

Each case runs `harness.cli.main.main([...])` in-process and must end in one of two ways: accepted
(exit 0: a mutation that is still a valid input) or refused with a non-zero exit code and one
message that names the input file. Never a traceback (an exception escaping `main`), and no
file outside the case's output folder is created, changed or deleted.
"""

import io
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from harness.cli.main import main
from pointuv.train.checkpoint import FORMAT
from tests.locations import REPO
from tests.mesh_fixtures import textured_box, vertex_color_box

ROOT = REPO
CASES_PER_KIND = 60
RENDER = ["--set", "eval.resolution=16", "--set", "eval.views=1"]


def _mutations(valid: bytes, rng: np.random.Generator, n: int) -> list[bytes]:
    """Random bytes, truncations, byte flips, splices and repeats of `valid`, deterministic in `rng`."""
    out = []
    for i in range(n):
        kind = i % 5
        if kind == 0:
            out.append(rng.integers(0, 256, int(rng.integers(0, 2048)), dtype=np.uint8).tobytes())
        elif kind == 1:
            out.append(valid[: int(rng.integers(0, len(valid)))])
        elif kind == 2:
            b = bytearray(valid)
            for j in rng.integers(0, len(b), int(rng.integers(1, 16))):
                b[j] = int(rng.integers(0, 256))
            out.append(bytes(b))
        elif kind == 3:
            a, c = sorted(rng.integers(0, len(valid), 2))
            out.append(valid[:a] + rng.integers(0, 256, 64, dtype=np.uint8).tobytes() + valid[c:])
        else:
            a = int(rng.integers(0, len(valid)))
            out.append(valid[:a] + valid[a : a + 256] * int(rng.integers(2, 50)) + valid[a:])
    return out


def _snapshot(root: Path, skip: Path) -> dict[str, tuple[int, int]]:
    snap = {}
    for dirpath, dirnames, filenames in os.walk(root):
        if Path(dirpath) == skip or skip in Path(dirpath).parents:
            dirnames[:] = []
            continue
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            if p == skip:
                continue
            st = p.lstat()
            snap[str(p)] = (st.st_size, st.st_mtime_ns)
    return snap


@pytest.fixture(scope="module")
def valid_inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("valid")
    obj = textured_box(d / "box", "box")
    ply = vertex_color_box(d / "box.ply")
    glb = d / "box.glb"
    import trimesh

    glb.write_bytes(trimesh.load(str(ply), process=False).export(file_type="glb"))
    png = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (32, 32, 3), dtype=np.uint8)).save(png, format="PNG")
    ckpt = io.BytesIO()
    torch.save(
        {
            "format": FORMAT,
            "stage": "field",
            "method_class": "TextureFields",
            "variant": "texture-fields",
            "stage_key": "x",
            "step": 1,
            "ema": {"w": torch.zeros(4)},
            "model": {"w": torch.zeros(4)},
        },
        ckpt,
    )
    return {
        "obj": obj.read_bytes(),
        "ply": ply.read_bytes(),
        "glb": glb.read_bytes(),
        "png": png.getvalue(),
        "yaml": (ROOT / "configs" / "micro.yaml").read_bytes(),
        "pt": ckpt.getvalue(),
    }


def _command(kind: str, src: Path, out: Path, shape_dir: Path, data: Path) -> list[str]:
    if kind in ("obj", "ply", "glb"):
        return ["render", str(src), "--out", str(out), *RENDER]
    if kind == "png":
        return ["render", str(shape_dir), "--texture", str(src), "--out", str(out), *RENDER]
    if kind == "yaml":
        return [
            "train",
            "--config",
            str(src),
            "--data",
            str(data),
            "--method",
            "texture-fields",
            "--out",
            str(out),
            "--dry-run",
        ]
    return [
        "sample",
        "--config",
        str(ROOT / "configs" / "micro.yaml"),
        "--data",
        str(data),
        "--method",
        "texture-fields",
        "--checkpoint",
        str(src),
        "--out",
        str(out),
        "--quiet",
        "--no-mesh",
        "--device",
        "cpu",
    ]


@pytest.mark.parametrize("kind", ["obj", "ply", "glb", "png", "yaml", "pt"])
def test_cli_survives_hostile_input_files(kind, valid_inputs, toy_prepared, tmp_path, monkeypatch, capsys):
    dataset, _ = toy_prepared
    shape_dir = dataset.root / dataset.ids("test")[0]
    rng = np.random.default_rng(list(valid_inputs).index(kind))
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)  # a stray relative write would land here
    before = _snapshot(tmp_path, tmp_path / "out") | _snapshot(dataset.root, tmp_path / "out")
    refused = accepted = 0
    for i, data in enumerate(_mutations(valid_inputs[kind], rng, CASES_PER_KIND)):
        src = tmp_path / "in" / f"case{i:03d}.{kind}"
        src.parent.mkdir(exist_ok=True)
        src.write_bytes(data)
        out = tmp_path / "out" / f"case{i:03d}"
        argv = _command(kind, src, out, shape_dir, dataset.root)
        try:
            rc = main(argv)
        except SystemExit as e:  # argparse only; no case should get here
            rc = e.code
        except Exception as e:  # noqa: BLE001 - the finding: a traceback where one line is promised
            pytest.fail(f"case {i} ({len(data)} bytes, {kind}): {type(e).__name__}: {e}")
        err = capsys.readouterr().err
        assert "Traceback" not in err, f"case {i}: {err}"
        if rc == 0:
            accepted += 1
        else:
            refused += 1
            assert rc == 2, f"case {i}: rc {rc}: {err}"
            assert src.name in err, f"case {i}: the message does not name {src.name}: {err}"
            assert err.count("\n") == 1, f"case {i}: more than one line: {err}"
        src.unlink()
    after = _snapshot(tmp_path, tmp_path / "out") | _snapshot(dataset.root, tmp_path / "out")
    changed = sorted(set(before) ^ set(after) | {k for k in before if k in after and before[k] != after[k]})
    # the inputs folder itself (created, emptied) is ours
    changed = [c for c in changed if Path(c) != tmp_path / "in"]
    assert changed == [], f"files outside the output folders touched: {changed[:5]}"
    assert refused >= CASES_PER_KIND // 3, (accepted, refused)


def _hostile_box(folder: Path, vt: str | None) -> Path:
    """A cube OBJ whose MTL has a map_Kd, with one `vt` line for every corner (None: no vt)."""
    import trimesh

    folder.mkdir(parents=True)
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (8, 8, 3), dtype=np.uint8)).save(folder / "t.png")
    (folder / "box.mtl").write_text("newmtl m\nKd 0.2 0.4 0.6\nmap_Kd t.png\n")
    m = trimesh.creation.box()
    lines = ["mtllib box.mtl"] + [f"v {x} {y} {z}" for x, y, z in m.vertices]
    if vt is None:
        lines += ["usemtl m"] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in m.faces]
    else:
        lines += [f"vt {vt}"] * len(m.vertices) + ["usemtl m"]
        lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in m.faces]
    (folder / "box.obj").write_text("\n".join(lines) + "\n")
    return folder / "box.obj"


def _escaping_dataset(src: Path, dst: Path, where: str) -> Path:
    """A copy of a prepared dataset naming a test id that climbs out of it (`chair/../../x`)."""
    import json
    import shutil

    shutil.copytree(src, dst)
    bad = "chair/../../elsewhere/x"
    doc = json.loads((dst / where).read_text())
    if where == "manifest.json":
        doc[bad] = dict(next(iter(doc.values())), split="test")
    else:
        doc["test"].append(bad)
    (dst / where).write_text(json.dumps(doc))
    return dst / where


def _foreign_site(folder: Path, name: str) -> Path:
    folder.mkdir(parents=True)
    (folder / name).write_text("<title>my page</title>" if name.endswith(".html") else "# my notes\n")
    return folder


HOSTILE_CASES = [
    "no vt",
    "vt nan nan",
    "vt 1e30 -1e30",
    "no vt (fail)",
    "vt nan nan (fail)",
    "vt 1e30 -1e30 (fail)",
    "../ id in manifest.json",
    "../ id in splits.json",
    "foreign index.html",
    "foreign report.md",
]


@pytest.mark.parametrize("case", HOSTILE_CASES)
def test_cli_ends_cleanly_on_hostile_inputs_of_the_second_round(case, toy_prepared, tmp_path, monkeypatch, capsys):
    """Unusable UVs (a counted warning; a one-line failure under data.on_missing_texture=fail),
    ids that climb out of --data, and --out folders holding a user's index.html / report.md: rc 0
    with the warning said, or rc 2 with one line naming the file; nothing outside --out touched."""
    dataset, _ = toy_prepared
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    out = tmp_path / "out"
    strict = case.endswith("(fail)")
    if "vt" in case:
        vt = None if case.startswith("no vt") else case.split(" (")[0][3:]
        src = _hostile_box(tmp_path / "in", vt)
        argv = ["render", str(src), "--out", str(out), *RENDER] + (
            ["--set", "data.on_missing_texture=fail"] if strict else []
        )
        named = src.name
    elif case.startswith("../"):
        where = case.rsplit(" ", 1)[-1]
        named = str(_escaping_dataset(dataset.root, tmp_path / "data", where))
        argv = [
            "sample",
            "--config",
            str(ROOT / "configs" / "micro.yaml"),
            "--data",
            str(tmp_path / "data"),
            "--method",
            "texture-fields",
            "--checkpoint",
            str(tmp_path / "none.pt"),
            "--out",
            str(out),
            "--quiet",
            "--no-mesh",
            "--device",
            "cpu",
        ]
    else:
        out = _foreign_site(tmp_path / "out", case.split()[-1])
        named = str(out)
        argv = ["report", str(ROOT / "reports" / "micro" / "metrics.json"), "--out", str(out)]
    before = (
        _snapshot(tmp_path, tmp_path / "out")
        | _snapshot(dataset.root, tmp_path / "out")
        | ({str(p): p.read_bytes() for p in out.iterdir()} if out.is_dir() else {})
    )
    try:
        rc = main(argv)
    except Exception as e:  # noqa: BLE001 - the finding: a traceback where one line is promised
        pytest.fail(f"{case}: {type(e).__name__}: {e}")
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    if "vt" in case and not strict:
        assert rc == 0 and "cannot be applied" in err and named in err, err
    else:
        assert rc == 2 and named in err and err.count("\n") == 1, (rc, err)
    after = (
        _snapshot(tmp_path, tmp_path / "out")
        | _snapshot(dataset.root, tmp_path / "out")
        | ({str(p): p.read_bytes() for p in out.iterdir()} if out.is_dir() and case.startswith("foreign") else {})
    )
    assert {k: v for k, v in after.items() if k in before} == before and set(after) == set(before)
    assert not (tmp_path.parent / "elsewhere").exists()
