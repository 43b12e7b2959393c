"""benchmarks/against.py: the before / after table and the child's argument list."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from against import Row, compare_table, materialise, strip_options  # noqa: E402


def test_strip_options_removes_options_and_their_values():
    argv = ["--stages", "coarse", "--against", "HEAD~1", "--rounds=3", "--json", "x.json", "--clock", "cpu"]
    assert strip_options(argv, {"--against": 1, "--rounds": 1, "--json": 1}) == ["--stages", "coarse", "--clock", "cpu"]


def test_compare_table_keeps_the_fastest_round_and_prints_the_ratio():
    prev = [[Row("coarse", "toy", "train step", 0.5, "s")], [Row("coarse", "toy", "train step", 0.4, "s")]]
    cur = [[Row("coarse", "toy", "train step", 0.25, "s"), Row("coarse", "toy", "parameters", 1.9, "M")]]
    lines = compare_table(prev, cur, "old").splitlines()
    assert lines[0].split() == ["stage", "config", "measure", "old", "current", "unit", "old", "/", "current"]
    step = next(line for line in lines if "train step" in line)
    assert step.split()[-3:] == ["0.25", "s", "1.60x"]          # 0.4 (fastest old round) / 0.25
    params = next(line for line in lines if "parameters" in line)
    assert params.split()[3] == "-" and params.split()[-1] == "-"  # only in the current tree; counts get no ratio


def test_materialise_extracts_the_tracked_files_of_a_ref(tmp_path):
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    assert materialise(ROOT, "HEAD", tmp_path) == head
    shown = subprocess.run(["git", "-C", str(ROOT), "show", "HEAD:pointuv/ops/voxel.py"], capture_output=True, check=True).stdout
    assert (tmp_path / "pointuv" / "ops" / "voxel.py").read_bytes() == shown
