"""Run the `numeric` tests under every CPU code path and thread count, and check the margins.

`make test-numeric` runs this. Each setting is one pytest run of `-m numeric` with
`ATEN_CPU_CAPABILITY` (every level this CPU supports: `default`, `avx2`, `avx512`) and
`OMP_NUM_THREADS` (1, 2) set, logging every comparison made through `tests/tolerances.py`.
Prints one row per comparison: the largest error seen under each setting, the tolerance and the
margin (tolerance over the largest error of all settings), and exits non-zero when a run fails or
a margin falls below 10 (`--min-margin`). Bit-identity claims among the numeric tests (same
computation, other batch size) are checked by those runs too: they fail the run.

    python tests/numeric_margins.py [--threads 1 2] [--min-margin 10] [pytest args...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def cpu_capabilities() -> list[str]:
    """ATen CPU capability levels this machine can run: 'default' always, then avx2 / avx512
    when /proc/cpuinfo lists the instructions ATen's dispatch asks for."""
    levels = ["default"]
    try:
        flags = set(Path("/proc/cpuinfo").read_text().split())
    except OSError:
        return levels
    if {"avx2", "fma"} <= flags:
        levels.append("avx2")
    if {"avx512f", "avx512bw", "avx512vl", "avx512dq"} <= flags:
        levels.append("avx512")
    return levels


def run_setting(capability: str, threads: int, log: Path, extra: list[str]) -> int:
    env = {
        **os.environ,
        "ATEN_CPU_CAPABILITY": capability,
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
        "POINTUV_NUMERIC_LOG": str(log),
    }
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "numeric", "tests", *extra]
    print(f"== ATEN_CPU_CAPABILITY={capability} OMP_NUM_THREADS={threads}", flush=True)
    return subprocess.call(cmd, cwd=ROOT, env=env)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--capabilities", nargs="+", default=None, help="default: every level this CPU supports")
    ap.add_argument("--min-margin", type=float, default=10.0)
    args, extra = ap.parse_known_args(argv)
    settings = [(c, t) for c in (args.capabilities or cpu_capabilities()) for t in args.threads]
    rows: dict[tuple[str, str], dict] = {}
    failed = []
    with tempfile.TemporaryDirectory() as tmp:
        for cap, threads in settings:
            log = Path(tmp) / f"{cap}-{threads}.jsonl"
            if run_setting(cap, threads, log, extra) != 0:
                failed.append(f"{cap}/{threads}")
            for line in log.read_text().splitlines() if log.exists() else []:
                d = json.loads(line)
                r = rows.setdefault((d["test"], d["what"]), {"tol": d["tol"], "err": {}})
                key = f"{cap}/{threads}"
                r["err"][key] = max(r["err"].get(key, 0.0), d["err"])
                r["tol"] = min(r["tol"], d["tol"])
    names = [f"{c}/{t}" for c, t in settings]
    print("\n| test | comparison | " + " | ".join(f"max err {n}" for n in names) + " | tolerance | margin |")
    print("| --- | --- | " + " | ".join("---" for _ in names) + " | --- | --- |")
    low = []
    for (test, what), r in sorted(rows.items()):
        worst = max(r["err"].values())
        margin = r["tol"] / worst if worst > 0 else float("inf")
        if margin < args.min_margin:
            low.append(f"{test} {what}: margin {margin:.1f}")
        cells = " | ".join(f"{r['err'][n]:.2g}" if n in r["err"] else "-" for n in names)
        print(
            f"| {test.removeprefix('tests/')} | {what} | {cells} | {r['tol']:.2g} | "
            f"{'exact' if worst == 0 else f'{margin:.0f}x'} |"
        )
    for msg in low:
        print(f"margin below {args.min_margin:g}: {msg}", file=sys.stderr)
    if failed:
        print(f"pytest failed under: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed or low else 0


if __name__ == "__main__":
    sys.exit(main())
