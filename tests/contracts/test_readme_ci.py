"""The README's "Regression gate in CI" lines: the workflow files under docs/ci/ run exactly
them, keep the report and the JUnit file; the bench line is the suite's micro run command
(tests/micro_run.py) at the CI config, and the gate line runs as written at micro size: on the
shared micro run against the committed micro baseline (the CI config's run takes minutes)."""

from __future__ import annotations

import re
import shlex
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

from harness.cli.main import build_parser, main
from tests.locations import REPO
from tests.micro_run import MICRO, bench_command, micro_run_dir

ROOT = REPO
SECTION = "## Regression gate in CI"


def readme_lines() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = re.search(re.escape(SECTION) + r".*?```\n(.*?)```", text, re.S)
    assert block, f"README lacks the section {SECTION!r} with a command block"
    return [line for line in block.group(1).splitlines() if line.strip()]


def _pointuv(cmd: str) -> str | None:
    cmd = cmd.strip()
    return cmd.removeprefix(".venv/bin/") if cmd.removeprefix(".venv/bin/").startswith("pointuv ") else None


def test_workflow_files_run_the_readme_lines_and_keep_report_and_junit():
    lines = readme_lines()
    assert [shlex.split(x)[1] for x in lines] == ["bench", "regress"] and "--junit" in lines[1]
    gh = yaml.safe_load((ROOT / "docs" / "ci" / "github-actions.yml").read_text())
    steps = gh["jobs"]["gate"]["steps"]
    assert [c for s in steps if (c := _pointuv(s.get("run", "")))] == lines
    upload = next(s for s in steps if s.get("uses", "").startswith("actions/upload-artifact"))
    junit = next(s for s in steps if "junit" in s.get("uses", ""))
    assert upload["with"]["path"] == "runs/ci/report" and junit["with"]["report_paths"] == "runs/ci/junit.xml"
    assert upload["if"] == junit["if"] == "always()"  # kept when the gate fails the job
    gl = yaml.safe_load((ROOT / "docs" / "ci" / "gitlab-ci.yml").read_text())["texture-gate"]
    assert [c for s in gl["script"] if (c := _pointuv(s))] == lines
    assert gl["artifacts"]["when"] == "always" and gl["artifacts"]["paths"] == ["runs/ci/report"]
    assert gl["artifacts"]["reports"]["junit"] == "runs/ci/junit.xml"


@pytest.mark.slow
def test_gate_line_runs_as_written_on_the_micro_run(tmp_path_factory, capsys):
    bench, gate = (shlex.split(x) for x in readme_lines())
    run = micro_run_dir(tmp_path_factory)
    # the bench line is the shared micro run's command at the CI config (its --out and --report aside)
    expect = [
        a if a != str(MICRO) else "configs/ci.yaml"
        for a in bench_command(Path("runs/ci"), "--report", "runs/ci/report")[3:]
    ]
    parse = lambda argv: {k: v for k, v in vars(build_parser().parse_args(argv)).items() if k != "func"}  # noqa: E731
    assert parse(bench[1:]) == parse(expect)
    work = tmp_path_factory.mktemp("ci")
    args = [
        a.replace("runs/ci-regress", str(work / "regress"))
        .replace("runs/ci/junit.xml", str(work / "junit.xml"))
        .replace("runs/ci", str(run))
        .replace("reports/ci", str(ROOT / "reports" / "micro"))
        for a in gate[1:]
    ]
    rc = main(args)
    out = capsys.readouterr().out
    suite = ET.parse(work / "junit.xml").getroot().find("testsuite")
    names = [c.get("name") for c in suite.findall("testcase")]
    assert rc == (1 if int(suite.get("failures")) else 0), out
    assert {"all fid", "all kid", "- lpips"} <= set(names) and f"JUnit report: {work / 'junit.xml'}" in out


def test_the_ci_config_lets_every_fid_kid_row_reach_the_family_wise_level():
    """configs/ci.yaml's test set: a row whose own p is at its floor (1 / 2^M) has a family-wise p
    of at most (rows in its family) x floor x (families) (min-P is never above Bonferroni), so at
    8 test meshes per category every FID / KID row, per category and "all", can fail the gate;
    at the micro config's 1 mesh per category none of the per-category rows can."""
    from harness.regress import FAMILIES, sign_flip_floor
    from pointuv.config import load_config

    cfg = load_config(ROOT / "configs" / "ci.yaml")
    per_cat = round(cfg.data.test_fraction * cfg.toyset.shapes_per_category)  # pointuv.data.sources.seeded_split
    cats = cfg.toyset.categories
    rows = 2 * (len(cats) + 1)  # FID and KID per category and "all"
    alpha = 1 - cfg.gate.level
    for n in (per_cat, per_cat * len(cats)):
        assert rows * sign_flip_floor(n, cfg.gate.resamples) * len(FAMILIES) < alpha, n
    assert per_cat == 8 and cfg.bench.methods == ["pointuv"]
    micro = load_config(ROOT / "configs" / "micro.yaml")
    assert sign_flip_floor(round(micro.data.test_fraction * micro.toyset.shapes_per_category), 1000) * 2 > alpha
