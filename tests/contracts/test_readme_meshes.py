"""The README's "Score your own meshes" commands and Python example, run as written on
procedural meshes at a tiny size (64 x 64 atlases, 2 views at 64 x 64, no bootstrap): MESHES is
a toy set's textured OBJs, RESULTS those same meshes unchanged, RESULTS_AFTER the prepared GT
meshes; so no flag or call of that section can go stale."""

from __future__ import annotations

import re
import shlex
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import eval.protocol
from eval.meshes import FLOOR_NAME
from eval.schema import load_metrics
from harness.cli.main import main
from pointuv.config import load_config
from pointuv.data.toyset import generate_toyset
from pointuv.io import save_png
from tests.locations import REPO

README = REPO / "README.md"
SECTION = "## Score your own meshes"
TINY_EVAL = {"eval.views": 2, "eval.resolution": 64, "eval.bootstrap": 0}
TINY = {
    "prepare": [
        "data.resolution=64",
        "data.num_points=64",
        "data.workers=1",
        "data.style_clusters=2",
        "data.test_fraction=0.5",
    ],
    "evaluate": [f"{k}={v}" for k, v in TINY_EVAL.items()],
}


def readme_blocks() -> tuple[list[list[str]], str]:
    """(the shell commands, the Python example) of the section."""
    text = README.read_text()
    body = re.search(re.escape(SECTION) + r"\n(.*?)\n## ", text, re.S)
    assert body, f"README lacks the section {SECTION!r}"
    shell = re.search(r"```\n(.*?)```", body.group(1), re.S)
    python = re.search(r"```python\n(.*?)```", body.group(1), re.S)
    assert shell and python, "the section needs a command block and a ```python block"
    return [shlex.split(line) for line in shell.group(1).splitlines() if line.strip()], python.group(1)


@pytest.mark.slow
def test_readme_meshes_section_runs_as_written(tmp_path, monkeypatch, capsys):
    meshes, work = tmp_path / "meshes", tmp_path / "work"
    generate_toyset(
        load_config(None, ["toyset.shapes_per_category=2", "toyset.texture_resolution=64"]).toyset,
        meshes,
        progress=False,
    )
    paths = {"MESHES": str(meshes), "RESULTS_AFTER": str(work / "mine"), "RESULTS": str(meshes), "work/": f"{work}/"}

    pattern = re.compile("|".join(map(re.escape, paths)))  # one pass: a replacement is never re-read

    def place(a: str) -> str:
        return pattern.sub(lambda m: paths[m.group(0)], a)

    cmds, python = readme_blocks()
    assert [c[1] for c in cmds] == ["prepare", "evaluate", "evaluate", "compare", "regress", "cache"]
    for cmd in cmds:
        assert cmd[0] == "pointuv"
        args = [place(a) for a in cmd[1:]]
        args += [x for o in TINY.get(args[0], []) for x in ("--set", o)] + (
            ["--quiet"] if args[0] == "evaluate" else []
        )
        rc = main(args)
        if args[0] == "regress":  # the gate's verdict on the two scorings, either way
            suite = ET.parse(work / "junit.xml").getroot().find("testsuite")
            assert rc == (1 if int(suite.get("failures")) else 0), args
        else:
            assert rc == 0, args
    out = capsys.readouterr().out
    first, after = load_metrics(work / "scored.json"), load_metrics(work / "scored-after.json")
    assert first.evaluation["scored"] == first.evaluation["test_shapes"] == 2
    # unchanged source meshes score exactly their floor; the prepared GT meshes score (about) 0
    cats = lambda m, k: m.methods[k].categories  # noqa: E731
    top = "all" if "all" in cats(first, "meshes") else next(iter(cats(first, "meshes")))
    assert cats(first, "meshes")[top].fid.value == cats(first, FLOOR_NAME)[top].fid.value
    # the GT meshes render through their own UVs, the real set through the atlas: close, not identical
    assert 0 <= cats(after, "meshes")[top].fid.value < 0.25 * cats(first, "meshes")[top].fid.value
    assert "paired A - B" in out and "deleted" in out and not any((work / "mine" / ".cache" / "eval").rglob("*.np[yz]"))

    # the Python example, as written, at the same tiny protocol
    for seed, name in enumerate(("real-images", "fake-images")):
        rng = np.random.default_rng(seed)
        for i in range(3):
            save_png(work / name / f"{i}.png", rng.random((32, 32, 3)))
    tiny = eval.protocol.get_protocol
    monkeypatch.setattr(
        eval.protocol, "get_protocol", lambda name="pointuv-v1", **kw: tiny(name, views=2, resolution=64)
    )
    exec(compile(place(python), "README.md (Python example)", "exec"), {})
    out = capsys.readouterr().out
    assert re.search(r"FID \d+\.\d\d  KID x 10\^2 -?\d+\.\d\d", out) and "scored 2 of 2 test shapes" in out
