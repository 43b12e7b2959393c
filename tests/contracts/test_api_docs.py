"""docs/api.md against `eval.api.__all__`: every exported name documented in its table and nothing
else presented as part of the API; every exported function on one calling convention (the data
arguments, then the protocol, positional; everything after them keyword-only) with one default
for `bootstrap` (0)."""

from __future__ import annotations

import inspect
import re

import eval.api as api
from tests.locations import REPO

DOC = (REPO / "docs" / "api.md").read_text()
TABLE_HEAD = "## Every name `eval.api` exports"


def _prose(text: str) -> str:
    """`text` without its fenced code blocks (their backticks would pair with the prose's)."""
    return re.sub(r"```.*?```", "", text, flags=re.S)


def exports_table(text: str) -> list[str]:
    """The names in the first column of the table under TABLE_HEAD."""
    section = text.split(TABLE_HEAD, 1)[1].split("\n## ", 1)[0]
    return re.findall(r"^\| `([A-Za-z_]\w*)` \|", section, re.M)


def called_names(text: str) -> set[str]:
    """Bare names written as calls in code spans (`name(...)`); `module.name(...)` and
    `obj.method(...)` are qualified and not counted."""
    spans = re.findall(r"`([^`\n]+)`", _prose(text))
    return {m.group(1) for span in spans if (m := re.match(r"([A-Za-z_]\w*)\(", span))}


def imported_names(text: str) -> set[str]:
    return {n.strip() for line in re.findall(r"from eval\.api import ([^\n]+)", text) for n in line.split(",")}


def test_the_table_lists_exactly_the_exports():
    names = exports_table(DOC)
    assert len(names) == len(set(names))  # each once
    assert set(names) == set(api.__all__)


def test_nothing_else_is_presented_as_the_api():
    assert called_names(DOC) <= set(api.__all__), called_names(DOC) - set(api.__all__)
    assert imported_names(DOC) <= set(api.__all__)
    assert {"compute_fid_kid", "render_views", "compute_metrics"} <= called_names(DOC)  # the scan sees calls


def test_the_checks_see_a_stray_name():
    stray = DOC.replace("| `MIN_FID_IMAGES` |", "| `get_protocol` |") + "\nUse `get_protocol(resolution=256)`.\n"
    assert set(exports_table(stray)) != set(api.__all__)
    assert "get_protocol" in called_names(stray)


def _functions():
    return {n: getattr(api, n) for n in api.__all__ if inspect.isfunction(getattr(api, n))}


def test_one_calling_convention_and_one_bootstrap_default():
    functions = _functions()
    assert len(functions) == 11
    for name, fn in functions.items():
        params = list(inspect.signature(fn).parameters.values())
        positional = [p.name for p in params if p.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD]
        if "protocol" in positional:
            assert positional[-1] == "protocol", f"{name}: positional after the protocol: {positional}"
        else:
            assert not [
                p for p in params if p.default is not inspect.Parameter.empty and p.kind is p.POSITIONAL_OR_KEYWORD
            ], name
        boot = inspect.signature(fn).parameters.get("bootstrap")
        if boot is not None:
            assert boot.kind is inspect.Parameter.KEYWORD_ONLY and boot.default == 0, name
