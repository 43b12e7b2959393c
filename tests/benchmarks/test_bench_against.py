"""benchmarks/against.py: the before / after table and the child's argument list."""

import importlib.util
import subprocess
import sys

from tests.locations import REPO

ROOT = REPO
# loaded by path: putting benchmarks/ on sys.path would shadow the `eval` package with
# benchmarks/eval.py in every process spawned later in the session
_spec = importlib.util.spec_from_file_location("bench_against", ROOT / "benchmarks" / "against.py")
_against = importlib.util.module_from_spec(_spec)
sys.modules["bench_against"] = _against  # dataclasses resolve their module by name
_spec.loader.exec_module(_against)
Row, compare_table, materialise, strip_options = (
    _against.Row,
    _against.compare_table,
    _against.materialise,
    _against.strip_options,
)


def test_strip_options_removes_options_and_their_values():
    argv = ["--stages", "coarse", "--against", "HEAD~1", "--rounds=3", "--json", "x.json", "--clock", "cpu"]
    assert strip_options(argv, {"--against": 1, "--rounds": 1, "--json": 1}) == ["--stages", "coarse", "--clock", "cpu"]


def test_compare_table_keeps_the_fastest_round_and_prints_the_ratio():
    prev = [[Row("coarse", "toy", "train step", 0.5, "s")], [Row("coarse", "toy", "train step", 0.4, "s")]]
    cur = [[Row("coarse", "toy", "train step", 0.25, "s"), Row("coarse", "toy", "parameters", 1.9, "M")]]
    lines = compare_table(prev, cur, "old").splitlines()
    assert lines[0].split() == ["stage", "config", "measure", "old", "current", "unit", "old", "/", "current"]
    step = next(line for line in lines if "train step" in line)
    assert step.split()[-3:] == ["0.25", "s", "1.60x"]  # 0.4 (fastest old round) / 0.25
    params = next(line for line in lines if "parameters" in line)
    assert params.split()[3] == "-" and params.split()[-1] == "-"  # only in the current tree; counts get no ratio


def test_materialise_extracts_the_tracked_files_of_a_ref(tmp_path):
    head = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    assert materialise(ROOT, "HEAD", tmp_path) == head
    shown = subprocess.run(
        ["git", "-C", str(ROOT), "show", "HEAD:pointuv/ops/voxel.py"], capture_output=True, check=True
    ).stdout
    assert (tmp_path / "pointuv" / "ops" / "voxel.py").read_bytes() == shown
