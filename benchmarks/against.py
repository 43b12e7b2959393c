"""Before / after benchmarking: an older implementation materialised from git and measured by
the same benchmark script in a subprocess, then both printed side by side with their ratio.

The benchmark script must accept `--json PATH` (write its rows) and read the implementation
to import from the environment variable POINTUV_BENCH_TREE (see benchmarks/model.py).
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import tarfile
import tempfile
from dataclasses import dataclass
from pathlib import Path


@dataclass
class Row:
    """One measurement (the benchmark scripts' row)."""

    stage: str
    config: str
    measure: str
    value: float
    unit: str
    note: str = ""


def materialise(repo: Path, ref: str, dest: Path) -> str:
    """Extract the tracked files of git `ref` of `repo` into `dest`; returns the commit."""
    commit = subprocess.run(
        ["git", "-C", str(repo), "rev-parse", "--verify", f"{ref}^{{commit}}"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    archive = subprocess.run(["git", "-C", str(repo), "archive", commit], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(dest, filter="data")
    return commit


def measure_tree(script: Path, tree: Path, argv: list[str]) -> list[Row]:
    """Run benchmark `script` on `tree`'s implementation in a fresh process; its rows (`--json`)."""
    with tempfile.TemporaryDirectory(prefix="pointuv-bench-rows-") as tmp:
        out = Path(tmp) / "rows.json"
        env = {**os.environ, "POINTUV_BENCH_TREE": str(tree), "PYTHONPATH": str(tree)}
        subprocess.run(
            [sys.executable, str(script), *argv, "--json", str(out)], check=True, env=env, stdout=subprocess.DEVNULL
        )  # its table is merged into ours; progress stays on stderr
        return [Row(**r) for r in json.loads(out.read_text())]


def compare_table(previous: list[list[Row]], current: list[list[Row]], ref: str) -> str:
    """Side-by-side table: per measure the fastest (smallest) value over rounds of each tree and
    previous / current (> 1: the current tree is faster or smaller)."""

    def best(rounds: list[list[Row]]) -> dict[tuple[str, str, str], Row]:
        out: dict[tuple[str, str, str], Row] = {}
        for rows in rounds:
            for r in rows:
                key = (r.stage, r.config, r.measure)
                if key not in out or r.value < out[key].value:
                    out[key] = r
        return out

    prev, cur = best(previous), best(current)
    head = ("stage", "config", "measure", ref, "current", "unit", f"{ref} / current")
    body = []
    for key, c in cur.items():
        p = prev.get(key)
        if p is None:
            body.append((*key, "-", f"{c.value:.4g}", c.unit, "-"))
            continue
        ratio = "-" if c.unit in ("x", "M") or c.value == 0 else f"{p.value / c.value:.2f}x"
        body.append((*key, f"{p.value:.4g}", f"{c.value:.4g}", c.unit, ratio))
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(len(head))]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    return "\n".join([line(head), line(["-" * w for w in widths]), *map(line, body)])


def strip_options(argv: list[str], options: dict[str, int]) -> list[str]:
    """argv without the given options (and their `n` values, or their `--opt=value` form)."""
    out, skip = [], 0
    for a in argv:
        if skip:
            skip -= 1
            continue
        name = a.split("=", 1)[0]
        if name in options:
            skip = 0 if "=" in a else options[name]
            continue
        out.append(a)
    return out
