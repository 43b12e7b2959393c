"""The layers of pyproject.toml hold at run time too, not only in the import statements that
`lint-imports` reads: no project module is loaded by a name in a string (`importlib.import_module`,
`__import__`) outside the command line (`harness/cli/`), and the imports that actually run when
every module is imported and the full `pointuv` parser is built obey the layer and forbidden
contracts."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import tomllib

import pytest

from tests.locations import REPO

PACKAGES = ("pointuv", "eval", "harness", "baselines")
CLI_WING = REPO / "harness" / "cli"
DYNAMIC = {"import_module", "__import__"}


def dynamic_imports(source: str) -> list[tuple[int, str]]:
    """(line, what) of every call that imports a module by a computed or string name:
    `importlib.import_module(...)`, `import_module(...)`, `__import__(...)`."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
        if name in DYNAMIC:
            arg = node.args[0] if node.args else None
            target = arg.value if isinstance(arg, ast.Constant) and isinstance(arg.value, str) else "<computed>"
            found.append((node.lineno, f"{name}({target!r})"))
    return found


def _is_project(target: str) -> bool:
    """A string-named import that may load a project module (a computed name may)."""
    name = target.split("(", 1)[1].rstrip(")").strip("'\"")
    return name == "<computed>" or name.split(".")[0] in PACKAGES


def test_the_scan_sees_dynamic_imports():
    src = (
        "import importlib\nfrom importlib import import_module\n"
        "def f(m):\n    importlib.import_module('harness.bench')\n    import_module(m)\n    __import__('eval.api')\n"
        "    importlib.import_module('json')\n"
    )
    found = dynamic_imports(src)
    assert [line for line, _ in found] == [4, 5, 6, 7]
    assert [_is_project(w) for _, w in found] == [True, True, True, False]


def test_no_project_module_is_loaded_by_name_outside_the_command_line():
    offenders = []
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            if CLI_WING in path.parents:
                continue
            for line, what in dynamic_imports(path.read_text()):
                if _is_project(what):
                    offenders.append(f"{path.relative_to(REPO)}:{line}: {what}")
    assert offenders == []


# --------------------------------------------------------------------------- the imports that run

# Run in a fresh interpreter: record every import that executes (importer module -> imported
# module, through `import`, `from ... import` and `importlib.import_module`) while every module
# of the four packages is imported and the full parser is built; print the edges as JSON.
_RECORDER = r"""
import builtins, importlib, importlib.util, json, pkgutil, sys

ROOTS = ("pointuv", "eval", "harness", "baselines")
edges = set()
_import, _import_module = builtins.__import__, importlib.import_module


def ours(name):
    return name.split(".")[0] in ROOTS


def record(importer, name, fromlist=()):
    if not (importer and ours(importer) and ours(name)):
        return
    edges.add((importer, name))
    for item in fromlist or ():
        if f"{name}.{item}" in sys.modules:
            edges.add((importer, f"{name}.{item}"))


def recording_import(name, globals=None, locals=None, fromlist=(), level=0):
    module = _import(name, globals, locals, fromlist, level)
    importer = (globals or {}).get("__name__")
    if level:
        package = (globals or {}).get("__package__") or importer.rpartition(".")[0]
        name = importlib.util.resolve_name("." * level + name, package)
    record(importer, name, fromlist)
    return module


def recording_import_module(name, package=None):
    module = _import_module(name, package)
    absolute = importlib.util.resolve_name(name, package) if name.startswith(".") else name
    record(sys._getframe(1).f_globals.get("__name__"), absolute)
    return module


builtins.__import__, importlib.import_module = recording_import, recording_import_module
for root in ROOTS:
    pkg = _import_module(root)
    for info in pkgutil.walk_packages(pkg.__path__, root + "."):
        if not info.name.endswith(".__main__"):  # importing it runs the program
            _import_module(info.name)
from harness.cli.main import build_parser

build_parser()
print(json.dumps(sorted(edges)))
"""


def _python(code: str) -> str:
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYOPENGL_PLATFORM": os.environ.get("PYOPENGL_PLATFORM", "egl")}
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc.stdout.strip().splitlines()[-1]


def _contracts() -> list[dict]:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]


def _within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def layer_violations(edges: list[tuple[str, str]], contracts: list[dict]) -> list[str]:
    """Every executed import that a `layers` or `forbidden` contract forbids: a module importing
    one of a layer above its own (or an independent sibling of its layer, `a | b`), or a source
    module importing a forbidden one."""
    out = []
    for c in contracts:
        if c["type"] == "layers":
            for container in c.get("containers", [""]):
                layers = [
                    [(f"{container}.{m.strip()}" if container else m.strip()) for m in layer.split("|")]
                    for layer in c["layers"]
                ]

                def place(module, layers=layers):
                    for i, siblings in enumerate(layers):
                        for j, prefix in enumerate(siblings):
                            if _within(module, prefix):
                                return i, j
                    return None

                for a, b in edges:
                    pa, pb = place(a), place(b)
                    if pa is None or pb is None:
                        continue
                    if pb[0] < pa[0] or (pb[0] == pa[0] and pb[1] != pa[1]):
                        out.append(f"{c['name']}: {a} imports {b}")
        elif c["type"] == "forbidden":
            for a, b in edges:
                if any(_within(a, s) for s in c["source_modules"]) and any(
                    _within(b, f) for f in c["forbidden_modules"]
                ):
                    out.append(f"{c['name']}: {a} imports {b}")
    return out


def test_the_layer_check_sees_an_upward_import():
    contracts = _contracts()
    assert layer_violations([("pointuv.cli", "harness.bench")], contracts) == [
        "harness above eval and baselines, above pointuv: pointuv.cli imports harness.bench"
    ]
    assert layer_violations([("eval.api", "baselines.pvd_tex")], contracts)  # siblings are independent
    assert layer_violations([("pointuv.data.shape", "pointuv.methods.base")], contracts)
    assert layer_violations([("eval.renders", "pointuv.train.loop")], contracts)  # the forbidden contract
    assert layer_violations([("harness.bench", "eval.api"), ("pointuv.methods.runs", "pointuv.train")], contracts) == []


@pytest.mark.slow
def test_the_imports_that_run_obey_the_layers():
    """Every module imported and the full parser built: the run-time import graph against the contracts."""
    edges = [tuple(e) for e in json.loads(_python(_RECORDER))]
    assert len(edges) > 300  # the recorder saw the project's imports
    assert ("harness.cli.main", "harness.cli.bench") in edges  # the commands are plain imports of main
    assert layer_violations(edges, _contracts()) == []


@pytest.mark.slow
def test_the_ground_package_alone_loads_nothing_above_it():
    """Every module of pointuv imported (nothing else asked for): no module of eval, baselines or harness is loaded."""
    code = (
        "import importlib, json, pkgutil, sys, pointuv\n"
        "for i in pkgutil.walk_packages(pointuv.__path__, 'pointuv.'): importlib.import_module(i.name)\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in ('eval', 'baselines', 'harness'))))\n"
    )
    assert json.loads(_python(code)) == []
