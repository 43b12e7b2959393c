"""The regression gate's decision as JUnit XML (`pointuv regress --junit FILE`), and how the
gate's output files are recognised as its own (`is_junit_file`, `is_regress_out_file`).

CI systems (GitHub Actions test reporters, GitLab's `artifacts:reports:junit`, Jenkins) show a
JUnit file per test case. The gate writes one test suite, `pointuv regress <method>`, with one
test case per gate row (`<category> <metric>`, e.g. `chair fid`): a row judged worse is a
`<failure>` whose message gives the baseline, the candidate, the paired difference, its bound or
p-value and the margin; a row that passes carries the same numbers as `<system-out>`. A gate that
could not run (exit code 2) is one test case with an `<error>` naming the reason, so a broken
setup never reads as a pass. The file is written atomically, and only over a file the gate
wrote before (`is_junit_file`: its suite's name says so) or, with `--overwrite`, a user's file.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

from eval.diagnostics import DIAGNOSTICS, SET_METRICS
from eval.paper import KID_SCALE
from pointuv.io import atomic_write_text
from pointuv.outdir import head_holds, json_has_fields

SUITE_PREFIX = "pointuv regress "

# the gated quantities better when higher (every other: lower; the toy detail energy is read as |ln ratio|)
HIGHER = {"lpips", *(k for k, b in {**DIAGNOSTICS, **SET_METRICS}.items() if b == "higher")}


def _row_text(r) -> str:
    scale, unit = (KID_SCALE, " (KID x 10^2)") if r.metric == "kid" else (1.0, "")
    cand = "missing" if r.candidate is None else f"{r.candidate.value * scale:.4f}"
    parts = [f"baseline {r.baseline.value * scale:.4f}", f"candidate {cand}"]
    if r.delta is not None:
        d = r.delta.scaled(scale)
        parts.append(f"candidate - baseline {d.value:+.4f} [{d.interval.low:+.4f}, {d.interval.high:+.4f}]")
    elif r.p_value is not None and r.candidate is not None:  # a set-level row's permutation test
        parts.append(f"candidate - baseline {(r.candidate.value - r.baseline.value) * scale:+.4f} (permutation)")
    else:
        parts.append("unpaired")
    if r.p_value is not None:
        parts.append(f"sign-flip p {r.p_raw:.4f}, family-wise {r.p_value:.4f} (worse when < {1 - r.level:.2g})")
    else:
        b = r.bound
        parts.append(f"worse by at least {'inf' if math.isinf(b) else f'{b * scale:+.4f}'}")
    parts.append(f"better {'higher' if r.metric in HIGHER else 'lower'}; allowed {r.allowed * scale:.4f}{unit}")
    return "; ".join(parts)


def junit_xml(verdict) -> str:
    """The JUnit XML text of a `harness.regress.Verdict`."""
    rows = verdict.rows
    suite = ET.Element(
        "testsuite",
        name=f"{SUITE_PREFIX}{verdict.method}",
        tests=str(len(rows)),
        failures=str(sum(r.worse for r in rows)),
        errors="0",
        skipped="0",
    )
    props = ET.SubElement(suite, "properties")
    ET.SubElement(props, "property", name="baseline", value=verdict.baseline)
    ET.SubElement(props, "property", name="protocol", value=verdict.protocol)
    for r in rows:
        case = ET.SubElement(
            suite, "testcase", classname=f"pointuv.regress.{verdict.method}", name=f"{r.category} {r.metric}"
        )
        text = _row_text(r)
        if r.worse:
            ET.SubElement(
                case,
                "failure",
                message=f"{r.metric.upper()} worse than the baseline beyond tolerance",
                type="regression",
            ).text = text
        else:
            ET.SubElement(case, "system-out").text = text
    return _serialise(suite)


def junit_error_xml(method: str, reason: str) -> str:
    """One erroring test case: the gate could not compare (exit code 2)."""
    suite = ET.Element("testsuite", name=f"{SUITE_PREFIX}{method}", tests="1", failures="0", errors="1", skipped="0")
    case = ET.SubElement(suite, "testcase", classname=f"pointuv.regress.{method}", name="evaluation")
    ET.SubElement(
        case, "error", message="the gate could not compare the candidate with the baseline", type="error"
    ).text = reason
    return _serialise(suite)


def _serialise(suite: ET.Element) -> str:
    root = ET.Element("testsuites")
    root.append(suite)
    ET.indent(root)
    return '<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def is_junit_file(path: str | Path) -> bool:
    """True if `path` holds a JUnit report this module wrote (its first suite is the gate's)."""
    return head_holds(path, "<?xml", 8) and head_holds(path, f'<testsuites>\n  <testsuite name="{SUITE_PREFIX}', 400)


# what `pointuv regress --out FILE` writes (`harness.regress.gate`): a JSON object with these keys
REGRESS_OUT_FIELDS = ("method", "baseline", "candidate", "deltas", "worse")


def is_regress_out_file(path: str | Path) -> bool:
    """True if `path` is a `regress --out` file the gate wrote (a JSON object of its fields)."""
    return json_has_fields(path, REGRESS_OUT_FIELDS)


def write_junit(path: str | Path, verdict) -> Path:
    return atomic_write_text(path, junit_xml(verdict))


def write_junit_error(path: str | Path, method: str, reason: str) -> Path:
    return atomic_write_text(path, junit_error_xml(method, reason))
