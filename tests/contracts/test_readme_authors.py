"""The README's "Regenerate Table 1 from the authors' release" commands, run as written on a
synthetic release (tests/authors_fixtures.py) at a tiny size: random weights in their
checkpoint layout, 32 x 32 atlases, 2 reverse steps, 1 view at 64 x 64, no bootstrap."""

from __future__ import annotations

import re
import shlex
import shutil
from pathlib import Path

import pytest
import torch

from eval.schema import load_metrics
from harness.cli.main import main
from pointuv.interop.authors import authors_layout
from tests.authors_fixtures import CHAIR, write_release, write_shape, write_splits
from tests.locations import REPO

README = REPO / "README.md"
SECTION = "## Regenerate Table 1 from the authors' release"
# sizing only: none of these changes a network, so the imported stage keys still fit
TINY = {
    "import-checkpoint": ["coarse.diffusion.sample_steps=2", "fine.diffusion.sample_steps=2"],
    "bench": [
        "coarse.diffusion.sample_steps=2",
        "fine.diffusion.sample_steps=2",
        "eval.views=1",
        "eval.resolution=64",
        "eval.bootstrap=0",
        "bench.lpips_methods=[]",
        "bench.workers=1",
    ],
    "evaluate": ["eval.views=1", "eval.resolution=64", "eval.bootstrap=0"],
    "prepare": ["data.workers=1"],
}


def readme_commands() -> list[list[str]]:
    text = README.read_text()
    block = re.search(re.escape(SECTION) + r".*?```\n(.*?)```", text, re.S)
    assert block, f"README lacks the section {SECTION!r} with a command block"
    return [shlex.split(line) for line in block.group(1).replace("\\\n", " ").splitlines() if line.strip()]


def _release(root: Path) -> None:
    write_release(root, 32, 64)
    write_shape(root, "7a8b", 0.35, 32, 64, 4, label=3)
    write_splits(root, {"train": ["1a2b", "3c4d"], "test": ["5e6f", "7a8b"], "train_text": ["1a2b"]})
    g = torch.Generator().manual_seed(0)
    for stage in ("coarse", "fine"):
        state = {
            k: torch.randn(shape, generator=g, dtype=getattr(torch, dt)) * 0.02
            for k, shape, dt in authors_layout(f"{stage}_unconditional")
        }
        path = root / f"chair_{stage}" / "ckpt" / "ckpt.pth"
        path.parent.mkdir(parents=True)
        torch.save({"model_ema": state}, path)


@pytest.mark.slow
def test_readme_sequence_runs_on_a_synthetic_release(tmp_path, capsys):
    download, work, results = tmp_path / "download", tmp_path / "work", tmp_path / "results"
    _release(download)
    for sid in ("5e6f", "7a8b"):  # "their generated meshes": the release's own textured meshes
        shutil.copytree(download / "uv_model_512" / CHAIR / sid, results / "chair" / sid)
    cmds = readme_commands()
    assert [c[1] for c in cmds] == [
        "prepare",
        "import-checkpoint",
        "import-checkpoint",
        "bench",
        "bench",
        "compare",
        "evaluate",
    ]
    for cmd in cmds:
        assert cmd[0] == "pointuv"
        args = [
            a.replace("DOWNLOAD", str(download)).replace("RESULTS", str(results)).replace("work/", f"{work}/")
            for a in cmd[1:]
        ]
        args += [x for o in TINY.get(args[0], []) for x in ("--set", o)] + (["--quiet"] if args[0] == "bench" else [])
        assert main(args) == 0, args
    a, b = load_metrics(work / "table1-authors-v1"), load_metrics(work / "table1-pointuv-v1")
    assert a.protocol.name.startswith("authors-v1") and b.protocol.name.startswith("pointuv-v1")
    assert a.dataset.normalisation == "none" and a.dataset.paper_comparable
    for m in (a, b):
        assert all(r.checkpoint.startswith(str(work / "ckpt")) for r in m.methods["pointuv"].stages.values())
    assert a.methods["pointuv"].categories["chair"].fid.value != b.methods["pointuv"].categories["chair"].fid.value
    table = (work / "table1-side-by-side.md").read_text()
    assert "FID authors-v1" in table and "FID pointuv-v1" in table and "FID (paper)" in table
    res = load_metrics(work / "released-meshes-authors-v1.json")
    assert sorted(res.evaluation["meshes"]) == ["5e6f", "7a8b"] and res.protocol.name.startswith("authors-v1")
