"""`pointuv sample` and `pointuv evaluate` under torchrun (`harness.shards`): 2 CPU processes
(gloo) give the one-process textures, manifest and FID / KID file. Apart from tests/harness/test_shards.py
so that pytest-xdist's file-at-a-time workers can run the two long torchrun files side by side."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from eval.schema import load_metrics
from pointuv.config import load_config
from tests.micro_run import MICRO, REPO, bench_env, micro_run_dir


@pytest.fixture(scope="session")
def micro_run(tmp_path_factory) -> Path:
    return micro_run_dir(tmp_path_factory)


def _cli(n: int, *args: str) -> subprocess.CompletedProcess:
    cmd = (
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(n)]
        if n > 1
        else [sys.executable]
    ) + ["-m", "harness.cli", *args]
    proc = subprocess.run(cmd, cwd=REPO, env=bench_env(), capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-5000:]
    return proc


@pytest.mark.slow
def test_sample_and_evaluate_under_torchrun_match_one_process(micro_run, tmp_path):
    """`pointuv sample` and `pointuv evaluate` on 2 processes: the 1-process textures, manifest
    and FID / KID file."""
    common = ["--config", str(MICRO), "--data", str(micro_run / "data")]
    outs = {}
    for n in (1, 2):
        out = tmp_path / f"n{n}"
        _cli(
            n,
            "sample",
            *common,
            "--method",
            "pointuv",
            "--checkpoint",
            str(micro_run / "train"),
            "--out",
            str(out / "tex"),
            "--samples",
            "2",
            "--batch-size",
            "1",
            "--no-mesh",
            "--quiet",
        )
        _cli(
            n,
            "evaluate",
            *common[2:],
            "--config",
            str(MICRO),
            "--textures",
            str(out / "tex"),
            "--json",
            str(out / "eval.json"),
            "--cache",
            str(out / "cache"),
        )
        outs[n] = out
    one, two = outs[1], outs[2]
    pngs = sorted(p.relative_to(one / "tex") for p in (one / "tex").rglob("*.png"))
    n_ids = sum(len(v) for v in load_metrics(micro_run).dataset.test_ids.values())
    assert len([p for p in pngs if p.stem.isdigit()]) == 2 * n_ids  # <shape id>/<k>.png; the rest intermediates
    assert pngs == sorted(p.relative_to(two / "tex") for p in (two / "tex").rglob("*.png"))
    for p in pngs:
        assert (one / "tex" / p).read_bytes() == (two / "tex" / p).read_bytes(), p
    m1, m2 = (json.loads((o / "tex" / "samples.json").read_text()) for o in (one, two))
    assert m1 == m2 and len(m1["textures"]) == 2 * n_ids
    e1, e2 = (load_metrics(o / "eval.json") for o in (one, two))
    assert e1.evaluation.pop("textures") == str(one / "tex") and e2.evaluation.pop("textures") == str(two / "tex")
    assert e1.evaluation == e2.evaluation and e1.methods["textures"].categories == e2.methods["textures"].categories
    assert e1.methods["textures"].categories["all"].n_fake == len(m1["textures"]) * load_config(MICRO).eval.views
    for rows in ("real.npz", "textures.npz"):
        assert (one / "eval.features" / rows).read_bytes() == (two / "eval.features" / rows).read_bytes()
