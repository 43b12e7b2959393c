"""Every `pointuv SUBCOMMAND ... --flag` written in README.md and docs/ (code blocks and inline
code) names a subcommand and flags that exist, so a documented flag cannot go stale (as a
`--lpips-trunk` that no subcommand had once did)."""

from __future__ import annotations

import re

from harness.cli.main import build_parser
from tests.locations import REPO

ROOT = REPO
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md")), *sorted((ROOT / "docs" / "ci").glob("*.yml"))]


def documented_commands() -> list[tuple[str, str, list[str]]]:
    """(file, subcommand, flags) of every `pointuv SUB ...` in the docs' code."""
    out = []
    for path in DOCS:
        text = path.read_text().replace("\\\n", " ")
        spans = re.findall(r"```.*?\n(.*?)```", text, re.S) + re.findall(r"`([^`\n]+)`", text)
        if path.suffix == ".yml":
            spans = text.splitlines()
        for span in spans:
            for line in span.splitlines():
                for m in re.finditer(r"(?:^|[\s/(])pointuv(?:\.cli)? ([a-z][a-z-]+)((?: [^|#;]*)?)", line):
                    out.append((path.name, m.group(1), re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", m.group(2))))
    return out


def test_documented_flags_exist():
    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction").choices
    found = documented_commands()
    assert len(found) > 30 and {"evaluate", "regress", "cache", "prepare"} <= {c for _, c, _ in found}
    bad = []
    for where, cmd, flags in found:
        if cmd not in sub:
            bad.append(f"{where}: pointuv {cmd}: no such subcommand")
            continue
        known = sub[cmd]._option_string_actions
        bad += [f"{where}: pointuv {cmd} {f}: no such flag" for f in flags if f not in known]
    assert not bad, "\n".join(bad)


# flags of torchrun, which the docs quote too
TORCHRUN = {"--nproc_per_node", "--nnodes", "--rdzv_backend", "--rdzv_endpoint"}


def benchmark_flags() -> set[str]:
    """Flags the scripts under benchmarks/ define."""
    return {
        f
        for p in (ROOT / "benchmarks").glob("*.py")
        for f in re.findall(r"add_argument\(\s*\"(--[a-z][a-z0-9-]*)\"", p.read_text())
    }


def test_flags_quoted_alone_belong_to_some_subcommand():
    """An inline `--flag value` without its command (as "unless `--lpips-trunk random` is
    given") must still be a flag of some subcommand or of a benchmark script it names."""
    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction").choices
    known = set().union(*(p._option_string_actions for p in sub.values())) | TORCHRUN | benchmark_flags()
    bad = []
    for path in DOCS:
        if path.suffix != ".md":
            continue
        for span in re.findall(r"`(--[a-z][a-z0-9_-]*)[^`\n]*`", path.read_text()):
            if span not in known:
                bad.append(f"{path.name}: `{span}` is no subcommand's flag")
    assert not bad, "\n".join(bad)
