"""The layout's rules, checked: every project error is a `PointUVError`."""
import importlib
import inspect
import pkgutil
from pathlib import Path

import pytest

from pointuv.errors import PointUVError

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("pointuv", "eval", "harness", "baselines")


def _modules():
    for pkg in PACKAGES:
        yield importlib.import_module(pkg)
        for info in pkgutil.walk_packages(importlib.import_module(pkg).__path__, pkg + "."):
            yield importlib.import_module(info.name)


def test_every_project_error_is_a_pointuv_error():
    """So the CLI prints any of them as one line (exit 2) and a caller can catch them all."""
    errors = {f"{m.__name__}.{n}": c for m in _modules() for n, c in vars(m).items()
              if inspect.isclass(c) and issubclass(c, BaseException) and c.__module__ == m.__name__}
    assert len(errors) > 20                                   # the walk found the project's errors
    assert [n for n, c in errors.items() if not issubclass(c, PointUVError)] == []
