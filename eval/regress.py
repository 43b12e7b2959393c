"""Regression gate: is a new checkpoint worse than a baseline `metrics.json`?

`pointuv regress --baseline reports/toy/metrics.json --method NAME --checkpoint CKPT` evaluates
the checkpoint under the baseline's protocol, test shapes, seeds and sampling knobs, prints the
two side by side and exits

    0  no metric is worse than the baseline by more than its tolerance,
    1  at least one is,
    2  it could not be evaluated (other protocol or schema version, the method missing from
       the baseline, a missing checkpoint or dataset, ...), with the reason.

Tolerance (per metric, category): `tolerance_sigma` bootstrap half-widths of the baseline's
interval plus an absolute slack (`bench.tolerance_abs_fid`, `_kid`, `_lpips`). FID and KID are
worse when higher, LPIPS diversity when lower. The gate compares point estimates; the
interval only sets how much noise a difference may be.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import pandas as pd

from eval.schema import Estimate, MethodResult, MetricsFile
from pointuv.errors import PointUVError

# +1: higher is worse; -1: lower is worse
DIRECTION = {"fid": +1, "kid": +1, "lpips": -1}
KID_SCALE = 100.0


class RegressError(PointUVError, ValueError):
    """The candidate cannot be compared with the baseline (exit code 2)."""


@dataclass(frozen=True)
class Tolerance:
    """Allowed excess of a candidate metric over the baseline, in the worse direction."""

    sigma: float = 1.0               # bootstrap half-widths of the baseline's interval
    abs_fid: float = 0.0
    abs_kid: float = 0.0             # unscaled KID
    abs_lpips: float = 0.0

    def allowed(self, metric: str, baseline: Estimate) -> float:
        return self.sigma * baseline.half_width + getattr(self, f"abs_{metric}")

    @classmethod
    def from_config(cls, bench_cfg, sigma: float | None = None) -> "Tolerance":
        return cls(
            sigma=bench_cfg.tolerance_sigma if sigma is None else sigma,
            abs_fid=bench_cfg.tolerance_abs_fid,
            abs_kid=getattr(bench_cfg, "tolerance_abs_kid", 0.0),
            abs_lpips=getattr(bench_cfg, "tolerance_abs_lpips", 0.0),
        )


@dataclass(frozen=True)
class GateRow:
    category: str                    # category name, "all", or "-" for LPIPS
    metric: str                      # "fid" | "kid" | "lpips"
    baseline: Estimate
    candidate: Estimate | None       # None: the candidate did not produce it
    allowed: float                   # tolerance in the metric's units

    @property
    def excess(self) -> float:
        """How much worse than the baseline (in the metric's units; <= 0 = not worse)."""
        if self.candidate is None or not math.isfinite(self.candidate.value):
            return math.inf
        return DIRECTION[self.metric] * (self.candidate.value - self.baseline.value)

    @property
    def worse(self) -> bool:
        return self.excess > self.allowed


def compare(baseline: MethodResult, candidate: MethodResult, tol: Tolerance,
            metrics: Iterable[str] = ("fid", "kid", "lpips")) -> list[GateRow]:
    """One gate row per (category, metric) that the baseline has.

    A metric the baseline has but the candidate lacks counts as worse (excess = inf).
    """
    metrics = list(metrics)
    unknown = sorted(set(metrics) - set(DIRECTION))
    if unknown:
        raise RegressError(f"unknown metric(s) {', '.join(unknown)}; choose from {', '.join(DIRECTION)}")
    rows: list[GateRow] = []
    for cat, fk in baseline.categories.items():
        cand = candidate.categories.get(cat)
        for metric in ("fid", "kid"):
            if metric in metrics:
                b = getattr(fk, metric)
                rows.append(GateRow(cat, metric, b, getattr(cand, metric) if cand else None, tol.allowed(metric, b)))
    if "lpips" in metrics and baseline.lpips is not None:
        b = baseline.lpips.mean
        c = candidate.lpips.mean if candidate.lpips is not None else None
        rows.append(GateRow("-", "lpips", b, c, tol.allowed("lpips", b)))
    return rows


def gate_table(rows: list[GateRow]) -> pd.DataFrame:
    """Side-by-side table (KID x 10^2 as in the paper)."""
    from eval.report import fmt

    out = []
    for r in rows:
        scale, label, digits = (KID_SCALE, "KID x1e2", 3) if r.metric == "kid" else (1.0, r.metric.upper(), 3)
        excess = r.excess
        out.append({
            "category": r.category, "metric": label,
            "baseline": fmt(r.baseline, scale, digits),
            "candidate": fmt(r.candidate, scale, digits) if r.candidate is not None else "missing",
            "worse by": "inf" if math.isinf(excess) else f"{excess * scale:+.{digits}f}",
            "allowed": f"{r.allowed * scale:.{digits}f}",
            "verdict": "WORSE" if r.worse else "ok",
        })
    return pd.DataFrame(out)


def check_comparable(baseline: MetricsFile, protocol_name: str, protocol_checksum: str, where: str) -> None:
    """Refuse a baseline measured under another protocol.

    Raises:
        RegressError: naming both protocols.
    """
    b = baseline.protocol
    if (b.name, b.checksum) != (protocol_name, protocol_checksum):
        raise RegressError(
            f"{where}: measured under protocol {b.name} (checksum {b.checksum}), but this evaluation uses "
            f"{protocol_name} (checksum {protocol_checksum}); numbers from different protocols are not comparable"
        )


def method_entry(baseline: MetricsFile, method: str, where: str) -> MethodResult:
    if method not in baseline.methods:
        raise RegressError(f"{where}: the baseline has no entry for method {method!r} "
                           f"(it has: {', '.join(baseline.methods) or 'none'})")
    return baseline.methods[method]


# --------------------------------------------------------------------------- evaluation


@dataclass
class Verdict:
    """The gate's outcome for one method."""

    method: str
    baseline: str                    # where the baseline came from
    protocol: str
    rows: list[GateRow]
    candidate: MethodResult
    tolerance: Tolerance

    @property
    def failed(self) -> bool:
        return any(r.worse for r in self.rows)

    def render(self) -> str:
        worse = [r for r in self.rows if r.worse]
        head = [f"regress {self.method} against {self.baseline}",
                f"protocol {self.protocol}; tolerance {self.tolerance.sigma:g} x bootstrap half-width + "
                f"(FID {self.tolerance.abs_fid:g}, KID {self.tolerance.abs_kid:g}, LPIPS {self.tolerance.abs_lpips:g})"]
        table = gate_table(self.rows).to_string(index=False)
        tail = (f"WORSE: {len(worse)} of {len(self.rows)} metrics beyond tolerance "
                f"({', '.join(f'{r.category} {r.metric}' for r in worse)})" if worse
                else f"ok: no metric worse than the baseline beyond tolerance ({len(self.rows)} checked)")
        return "\n".join(head + [table, tail])


def resolve_checkpoints(method, values: list[str]) -> dict[str, Path]:
    """--checkpoint values -> {stage: checkpoint file}: a run folder, one file, or STAGE=PATH each."""
    from pointuv.methods.commands import parse_checkpoints
    from pointuv.train.checkpoint import CHECKPOINT_FILE, find_checkpoint

    stages = method.stages()
    spec = parse_checkpoints(values)
    if isinstance(spec, dict):
        extra = sorted(set(spec) - set(stages))
        missing = [st for st in stages if st not in spec]
        if extra or missing:
            raise RegressError(f"method {method.variant!r} has stages {', '.join(stages)}; "
                               + (f"unknown: {', '.join(extra)}; " if extra else "")
                               + (f"no checkpoint given for: {', '.join(missing)}" if missing else ""))
        paths = {st: Path(p) for st, p in spec.items()}
    else:
        root = Path(spec)
        if root.is_file() or (root / CHECKPOINT_FILE).is_file():
            if len(stages) != 1:
                raise RegressError(f"{root}: one checkpoint given, but method {method.variant!r} has stages "
                                   f"{', '.join(stages)}; pass the run folder or STAGE=PATH for each stage")
            paths = {stages[0]: root}
        elif root.is_dir():
            train = root / "train" if (root / "train").is_dir() else root
            paths = {st: find_checkpoint(train, method, st) for st in stages}
        else:
            raise FileNotFoundError(f"{root}: checkpoint not found")
    out = {}
    for st, p in paths.items():
        p = p / CHECKPOINT_FILE if p.is_dir() else p
        if not p.is_file():
            raise FileNotFoundError(f"{p}: checkpoint for stage {st!r} not found")
        out[st] = p.resolve()          # absolute: the bench resolves relative paths against --work
    return out


def evaluate_checkpoint(baseline: MetricsFile, method: str, checkpoints: list[str], cfg, work: Path,
                        data: Path | None = None, metrics: Iterable[str] = ("fid", "kid", "lpips"),
                        progress: bool = True, where: str = "baseline") -> MethodResult:
    """Sample, render and measure `method` with the given checkpoints exactly as the baseline was
    measured: same protocol, test shapes, seeds, sampling knobs and bootstrap.

    Raises:
        RegressError: other protocol, dataset or test shapes than the baseline; the method
            missing from the baseline.
    """
    from eval.bench import Bench, BenchOptions
    from eval.dataset_view import BenchData, CategoryDataset, dataset_checksum
    from eval.plan import SampleSet
    from eval.protocol import protocol_from_config

    entry = method_entry(baseline, method, where)
    protocol = protocol_from_config(cfg.eval)
    check_comparable(baseline, protocol.label, protocol.checksum, where)
    if cfg.seed != baseline.seeds.run or cfg.eval.bootstrap_seed != baseline.seeds.bootstrap:
        raise RegressError(f"{where}: measured with seed {baseline.seeds.run} / bootstrap seed {baseline.seeds.bootstrap}, "
                           f"the config gives {cfg.seed} / {cfg.eval.bootstrap_seed}")
    opts = BenchOptions(out=work, data=data, progress=progress, quiet=not progress)
    category = None if cfg.category in ("", "all") else cfg.category
    root = Path(data) if data is not None else Path(baseline.dataset.root)
    if (root / "manifest.json").is_file():
        bench = Bench(cfg, opts, BenchData(CategoryDataset(root, category), baseline.dataset.kind))
    elif data is None and baseline.dataset.kind == "toy":
        bench = Bench.prepare(cfg, opts)          # the toy set is deterministic: rebuild it under --work
    else:
        raise RegressError(f"{where}: the baseline's dataset {root} is not a prepared dataset here; pass --data")
    ids = [i for v in baseline.dataset.test_ids.values() for i in v]
    missing = [i for i in ids if i not in bench.dataset]
    if missing:
        raise RegressError(f"{bench.dataset.root}: lacks {len(missing)} of the baseline's test shapes "
                           f"(e.g. {missing[0]}); pass the baseline's dataset with --data")
    checksum = dataset_checksum(bench.dataset, ids)
    if checksum != baseline.dataset.checksum:
        raise RegressError(f"{bench.dataset.root}: the test shapes were prepared from other sources or settings "
                           f"(checksum {checksum}, baseline {baseline.dataset.checksum}); numbers would not be comparable")
    m = bench.method(method)
    paths = resolve_checkpoints(m, checkpoints)
    want_lpips = "lpips" in metrics and entry.lpips is not None
    samples = max(cfg.bench.samples_per_shape, entry.lpips.samples if want_lpips else 0)
    s = SampleSet(method, method, tuple(sorted(entry.knobs.items())), samples)
    bench.sample_sets([s], ids, checkpoints=paths)
    real, _ = bench.features("real", ids, 1, checksum)
    fake, _ = bench.features(s.name, ids, samples, bench.runner.read(f"sample:{s.name}")["input_hash"])
    test_ids = {c: list(v) for c, v in baseline.dataset.test_ids.items()}
    return bench.method_result(s, test_ids, real, fake, checkpoints=paths, lpips=want_lpips)


# --------------------------------------------------------------------------- CLI


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "regress", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        help="regression gate: evaluate a checkpoint under a baseline's protocol (exit 1 = worse, 2 = error)",
        description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline", type=Path, required=True, help="baseline metrics.json (or its folder)")
    p.add_argument("--method", required=True, help="registry name of the method the checkpoint belongs to")
    p.add_argument("--checkpoint", nargs="+", required=True, metavar="CKPT",
                   help="a run folder (stages found by key), a checkpoint file (single-stage methods), "
                        "or STAGE=PATH for each stage")
    p.add_argument("--config", type=Path, default=None,
                   help="config the checkpoint was trained with; None = the baseline's resolved config")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. bench.tolerance_sigma=2")
    p.add_argument("--data", type=Path, default=None,
                   help="prepared dataset; None = the baseline's (a toy set is rebuilt under --work if absent)")
    p.add_argument("--work", type=Path, default=Path("runs/regress"), help="scratch folder (samples, renders, caches)")
    p.add_argument("--metrics", default="fid,kid,lpips", help="comma-separated metrics to gate on")
    p.add_argument("--sigma", type=float, default=None, help="override bench.tolerance_sigma")
    p.add_argument("--out", type=Path, default=None, help="also write the candidate's metrics here (JSON)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Exit 0 (not worse), 1 (worse), 2 (could not compare: the reason is printed)."""
    import traceback

    try:
        verdict = regress(args)
    except (RegressError, FileNotFoundError, ValueError, KeyError) as e:
        print(f"pointuv regress: error: {e}", file=sys.stderr)
        return 2
    except Exception:                 # an unexpected failure must not read as "worse" (exit 1)
        traceback.print_exc()
        print("pointuv regress: error: evaluation failed (traceback above)", file=sys.stderr)
        return 2
    print(verdict.render())
    return 1 if verdict.failed else 0


def regress(args: argparse.Namespace) -> Verdict:
    from eval.schema import load_metrics
    from pointuv.config import Config, from_dict, load_config, merge, parse_override

    where = str(args.baseline)
    baseline = load_metrics(args.baseline)
    method_entry(baseline, args.method, where)
    if args.config is not None:
        cfg = load_config(args.config, args.overrides)
    else:
        raw = dict(baseline.config)
        for ov in args.overrides:
            raw = merge(raw, parse_override(ov))
        cfg = from_dict(Config, raw, where=f"{where} (config)")
    metrics = [m.strip() for m in args.metrics.split(",") if m.strip()]
    unknown = sorted(set(metrics) - set(DIRECTION))
    if unknown:
        raise RegressError(f"--metrics: unknown {', '.join(unknown)}; choose from {', '.join(DIRECTION)}")
    candidate = evaluate_checkpoint(baseline, args.method, args.checkpoint, cfg, Path(args.work), args.data, metrics,
                                    progress=not args.quiet, where=where)
    tol = Tolerance.from_config(cfg.bench, args.sigma)
    rows = compare(baseline.methods[args.method], candidate, tol, metrics)
    if args.out is not None:
        from pointuv.io import atomic_write_json
        import dataclasses

        atomic_write_json(args.out, {"method": args.method, "baseline": where, "candidate": dataclasses.asdict(candidate),
                                     "worse": [f"{r.category} {r.metric}" for r in rows if r.worse]})
    return Verdict(args.method, where, f"{baseline.protocol.name} (checksum {baseline.protocol.checksum})", rows, candidate, tol)
