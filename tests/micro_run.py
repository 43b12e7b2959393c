"""The micro benchmark run shared by test_bench.py and test_regress.py.

One `pointuv bench --config configs/micro.yaml` per test session, in a subprocess (1 torch
thread, as every test), into the session's base temp folder; whichever test module asks first
runs it, the others (in any worker process) find it finished.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from filelock import FileLock

REPO = Path(__file__).resolve().parent.parent
MICRO = REPO / "configs" / "micro.yaml"


def bench_command(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "harness.cli", "bench", "--config", str(MICRO), "--out", str(out), "--quiet", *extra]


def bench_env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYOPENGL_PLATFORM=env.get("PYOPENGL_PLATFORM", "egl"))
    return env


def run_bench(out: Path, *extra: str, timeout: float = 1800) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        bench_command(out, *extra), cwd=REPO, env=bench_env(), capture_output=True, text=True, timeout=timeout
    )
    if proc.returncode != 0:
        raise AssertionError(
            f"pointuv bench failed (rc {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
        )
    return proc


def micro_run_dir(tmp_path_factory) -> Path:
    """The finished micro run folder (report in <run>/report): one per test session, also when
    pytest-xdist's workers run the tests (each has a base temp folder of its own, in the
    session's: the run goes there, made by the first worker that asks, under a file lock)."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent
    out = base / "micro_run"
    with FileLock(str(base / "micro_run.lock")):
        if not (out / "report" / "index.html").is_file():
            run_bench(out, "--report", str(out / "report"))
    return out
