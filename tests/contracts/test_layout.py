"""The layout's rules, checked: the import contracts of pyproject.toml (`lint-imports`: the layers,
no cycles, the metric library apart from training code), the ruff configuration (line length,
import order, unused names), and every project error a `PointUVError`."""

import importlib
import inspect
import os
import pkgutil
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from pointuv.errors import PointUVError
from tests.locations import REPO

PACKAGES = ("pointuv", "eval", "harness", "baselines")


def _modules():
    for pkg in PACKAGES:
        yield importlib.import_module(pkg)
        for info in pkgutil.walk_packages(importlib.import_module(pkg).__path__, pkg + "."):
            if info.name.rsplit(".", 1)[-1] != "__main__":  # importing it runs the program
                yield importlib.import_module(info.name)


def test_every_project_error_is_a_pointuv_error():
    """So the CLI prints any of them as one line (exit 2) and a caller can catch them all."""
    errors = {
        f"{m.__name__}.{n}": c
        for m in _modules()
        for n, c in vars(m).items()
        if inspect.isclass(c)
        and issubclass(c, BaseException)
        and c.__module__ == m.__name__
        and not issubclass(c, Warning)  # a warning (`pointuv.config.DeprecatedKeyWarning`) is no error
    }
    assert len(errors) > 20  # the walk found the project's errors
    assert [n for n, c in errors.items() if not issubclass(c, PointUVError)] == []


def _tool(name: str) -> str:
    """The console script `name` of the running interpreter's environment, else on PATH; skip without."""
    beside = Path(sys.executable).with_name(name)
    found = str(beside) if beside.is_file() else shutil.which(name)
    if found is None:
        pytest.skip(f"{name} is not installed (pip install -c constraints.txt -e '.[test]')")
    return found


def _run(*argv: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}  # this checkout's packages, not an installed copy's
    return subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


def test_import_contracts_hold():
    """[tool.importlinter] of pyproject.toml: harness above eval | baselines above pointuv, pointuv's
    own layers, eval never reaching training or method code, no cycle among siblings at any depth
    (imports inside functions included)."""
    proc = _run(_tool("lint-imports"), "--no-cache")
    assert proc.returncode == 0 and "0 broken" in proc.stdout, proc.stdout[-6000:] + proc.stderr[-2000:]


def test_ruff_passes():
    """[tool.ruff] of pyproject.toml: lines <= 120 columns, sorted imports, no unused or undefined names."""
    proc = _run(_tool("ruff"), "check", "--no-cache", "--output-format", "concise", ".")
    assert proc.returncode == 0, proc.stdout[-6000:] + proc.stderr[-2000:]
