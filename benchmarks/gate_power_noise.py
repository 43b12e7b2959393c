"""False-alarm rate of the regression gate under a generator with texture noise: a trained Point-UV.

`benchmarks/gate_power.py` uses the oracle row as its generator, whose textures do not depend on
its seed, so no texture-space row there ever sees sampling noise. Here the generator is a
Point-UV trained by `pointuv bench` (the baseline run `--run`), and the candidates are what a
user's CI meets when nothing is broken:

    reseeded              the same checkpoint sampled with another seed (`seed`: the textures'
                          noise; the protocol's cameras depend on the mesh and view only)
    retrained             a checkpoint retrained with another `train.seed` (`--retrain RUN`: a
                          bench run of the same config and data), sampled with the baseline's
                          seed (what `pointuv regress` does) or, with --retrain-reseeded, another

Every (checkpoint, sampling seed) set is sampled, rendered, and measured once through the
bench's own stages (`harness.bench.Bench` in work/<run name>-s<seed>/: Inception features, the
per-mesh diagnostics, the PNG renders the SWD reads), so a trial is a choice of two sets and the
gate (`harness.regress.compare` on every row's family-wise p, the rows of `pointuv regress`:
FID / KID per category and "all", every diagnostic the baseline defines, precision / recall /
density / coverage and the SWD). Trial t of "reseeded" gates seed 2t + 1 against seed 2t (with
--pairs: every pair i < j of the N seeds, N (N - 1) / 2 trials that share sets, so not
independent); trial t of "retrained" gates retrain r (t mod the number of retrains) at seed t
(t + 1 with --retrain-reseeded) against the baseline checkpoint at seed t. Each trial is
measured on all test meshes and on the first `--subset` ids of each category (the bench's
`max_test_shapes` rule).

Reported per case and size: trials flagged, the rows that flagged, and per row the spread of
the candidate - baseline difference over the trials (mean, sd, max), from which a margin can
be judged.

    pointuv bench --config configs/toy.yaml --set toyset.shapes_per_category=40 \
        --set 'bench.methods=[pointuv]' --set 'bench.sweep_method=""' --set 'bench.lpips_methods=[]' --out runs/noise0
    pointuv bench ... --set train.seed=1 --data runs/noise0/data --out runs/noise1
    python benchmarks/gate_power_noise.py --run runs/noise0 --retrain runs/noise1 --seeds 20
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from eval.diagnostics import DIAGNOSTICS, SET_METRICS  # noqa: E402
from eval.schema import FidKid, MethodResult, SetMetric  # noqa: E402
from harness.bench import Bench, BenchOptions, set_metrics  # noqa: E402
from harness.dataset_view import BenchData, CategoryDataset, dataset_checksum  # noqa: E402
from harness.plan import SampleSet, effective_knobs  # noqa: E402
from harness.regress import (  # noqa: E402
    GATED_DIAGNOSTICS,
    Tolerance,
    compare,
    diagnostic_tests,
    resolve_checkpoints,
    set_metric_tests,
    sign_flip_tests,
)
from harness.swd_sets import set_descriptors, swd_gate_test  # noqa: E402
from pointuv.config import Config, from_dict, merge, parse_override  # noqa: E402

METHOD = "pointuv"


class Sets:
    """(checkpoint run, sampling seed) -> its measured set, each made once under work/."""

    def __init__(self, base_run: Path, work: Path, overrides: list[str], progress: bool):
        import yaml

        raw = yaml.safe_load((base_run / "config.yaml").read_text())  # the run's resolved config
        for ov in overrides:
            raw = merge(raw, parse_override(ov))
        self.raw, self.work, self.progress = raw, work, progress
        self.data = base_run / "data"
        if not (self.data / "manifest.json").is_file():
            raise SystemExit(f"{base_run}: no prepared data/ (a `pointuv bench` run folder is expected)")
        b = self.bench(base_run, int(raw.get("seed", 0)))
        self.test_ids = b.test_ids()
        self.ids = [i for v in self.test_ids.values() for i in v]
        self.checksum = dataset_checksum(b.dataset, self.ids)
        self.knobs = tuple(sorted(effective_knobs(b.method(METHOD), {}).items()))
        self._sets: dict = {}
        self.real = None
        self.real_desc = None
        self.seconds: list[float] = []

    def bench(self, run: Path, seed: int) -> Bench:
        cfg = from_dict(Config, merge(self.raw, {"seed": seed}), where=f"{run} (config, seed {seed})")
        opts = BenchOptions(out=self.work / f"{run.name}-s{seed}", data=self.data, progress=self.progress, quiet=True)
        category = None if cfg.category in ("", "all") else cfg.category
        return Bench(cfg, opts, BenchData(CategoryDataset(self.data, category), "toy"))

    def get(self, run: Path, seed: int):
        """(FeatureSet of the generated rows, MethodResult with the diagnostics, SWD descriptors)."""
        key = (str(run), seed)
        if key in self._sets:
            return self._sets[key]
        t0 = time.perf_counter()
        b = self.bench(run, seed)
        m = b.method(METHOD)
        paths = resolve_checkpoints(m, [str(run)])
        s = SampleSet(METHOD, METHOD, self.knobs, 1)
        b.sample_sets([s], self.ids, checkpoints=paths)
        checksum = self.checksum
        up = b.runner.read(f"sample:{s.name}")["input_hash"]
        fake, _ = b.features(s.name, self.ids, 1, up)
        per_mesh, _ = b.diagnostics(s.name, self.ids, 1, up)
        res = MethodResult("", {}, {}, {})
        res.diagnostics, res.style = b.diagnostic_records(per_mesh, self.ids)
        b.render_set(s.name, self.ids, 1, b.sample_upstream(s.name, self.ids))
        views, bg = b.protocol.views, b.protocol.background
        if self.real is None:
            from harness.dataset_view import content_key
            from pointuv.io import content_hash

            self.real, _ = b.features("real", self.ids, 1, checksum)
            b.render_set("real", self.ids, 1, content_hash([checksum, content_key(b.dataset, self.ids)]))
            self.real_desc = set_descriptors(b.out, "real", self.ids, views, None, bg)
        desc = set_descriptors(b.out, s.name, self.ids, views, 1, bg)
        self._sets[key] = (fake, res, desc)
        self.seconds.append(time.perf_counter() - t0)
        print(f"set {run.name} seed {seed}: {self.seconds[-1]:.0f} s", file=sys.stderr, flush=True)
        return self._sets[key]


def gate(sets: Sets, base, cand, test_ids: dict[str, list[str]], tol: Tolerance, metrics):
    """The gate's rows (`harness.regress.compare`) of candidate set `cand` against `base` on the
    meshes of `test_ids`, and per row name its candidate - baseline difference."""
    ids = [i for v in test_ids.values() for i in v]
    (b_fake, b_diag, b_desc), (c_fake, c_diag, c_desc) = base, cand
    real = sets.real.subset(ids)
    b_fake, c_fake = b_fake.subset(ids), c_fake.subset(ids)
    patterns = tol.patterns(ids)
    fk = sign_flip_tests(real, c_fake, b_fake, test_ids, tol, patterns=patterns)
    n = {**{c: len(v) for c, v in test_ids.items()}, "all": len(ids)}
    cats = sorted({c for c, _ in fk})
    b_res, c_res = copy.copy(b_diag), copy.copy(c_diag)
    b_res.diagnostics = {k: _subset(d, ids) for k, d in b_diag.diagnostics.items()}
    c_res.diagnostics = {k: _subset(d, ids) for k, d in c_diag.diagnostics.items()}
    b_res.categories = {c: FidKid(_est(0.0), _est(0.0), n[c], 0, 0) for c in cats}
    c_res.categories = {
        c: FidKid(_est(fk[(c, "fid")].test.value), _est(fk[(c, "kid")].test.value), n[c], 0, 0) for c in cats
    }
    b_res.set_metrics, c_res.set_metrics = set_metrics(real, b_fake, ids), set_metrics(real, c_fake, ids)
    d_swd, t_swd = swd_gate_test(
        {i: sets.real_desc[i] for i in ids},
        {i: c_desc[i] for i in ids},
        {i: b_desc[i] for i in ids},
        tol.margin("swd"),
        patterns,
    )
    b_res.set_metrics["swd"] = SetMetric(0.0, "lower", len(ids), 0, 0)
    c_res.set_metrics["swd"] = SetMetric(d_swd, "lower", len(ids), 0, 0)
    diag = {
        **diagnostic_tests(b_res, c_res, tol, [m for m in metrics if m in DIAGNOSTICS], patterns),
        **set_metric_tests(real, c_fake, b_fake, ids, tol, patterns),
        "swd": (None, t_swd),
    }
    rows = compare(b_res, c_res, tol, metrics, tests=fk, diagnostics=diag)
    delta = {f"{c} {m}": fk[(c, m)].test.value for c in cats for m in ("fid", "kid")}
    for m in metrics:
        if m in b_res.diagnostics and m in c_res.diagnostics:
            delta[m] = c_res.diagnostics[m].value - b_res.diagnostics[m].value
        elif m in SET_METRICS and m in b_res.set_metrics and m in c_res.set_metrics:
            delta[m] = c_res.set_metrics[m].value - b_res.set_metrics[m].value
    return rows, delta


def _est(v: float):
    from eval.schema import Estimate

    return Estimate(v)


def _subset(d, ids):
    """A diagnostic record restricted to the meshes `ids` (value: the mean over those that define it)."""
    from eval.diagnostics import mean_defined

    per = {i: d.per_shape.get(i) for i in ids}
    value, defined = mean_defined(per)
    gt = {i: d.gt_per_shape.get(i) for i in ids} if d.gt_per_shape else None
    gt_value = mean_defined({i: v for i, v in gt.items() if per[i] is not None})[0] if gt else None
    return dataclasses.replace(d, value=value, per_shape=per, n_meshes=defined, gt_value=gt_value, gt_per_shape=gt)


def summary(log: Path) -> None:
    """The table of a `--log` file (also of a run stopped part-way): per case and size, trials
    flagged, the rows that flagged, each row's smallest family-wise p and the spread of its
    candidate - baseline difference."""
    recs = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    groups: dict = {}
    for r in recs:
        groups.setdefault((r["case"], r["size"]), []).append(r)
    for (case, size), rs in groups.items():
        rows: dict = {}
        for r in rs:
            for name in r["worse"]:
                rows[name] = rows.get(name, 0) + 1
        print(
            f"{case:<10} {size:<10} flagged {sum(bool(r['worse']) for r in rs)} / {len(rs)}"
            + (f"  rows: {', '.join(f'{k} {v}' for k, v in sorted(rows.items()))}" if rows else "")
        )
        for k in rs[0]["delta"]:
            v = np.asarray([r["delta"][k] for r in rs if k in r["delta"]], float)
            ps = [r["p"][n] for r in rs for n in r["p"] if n == k or n.endswith(" " + k)]
            print(
                f"    {k:<16} candidate - baseline mean {v.mean():+.5f} sd {v.std(ddof=1) if len(v) > 1 else 0:.5f} "
                f"min {v.min():+.5f} max {v.max():+.5f}" + (f"; smallest family-wise p {min(ps):.3f}" if ps else "")
            )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--run", type=Path, help="bench run of the baseline checkpoint")
    ap.add_argument("--retrain", type=Path, nargs="*", default=[], help="bench runs of retrained checkpoints")
    ap.add_argument("--seeds", type=int, default=20, help="sampling seeds 0..N-1 of the baseline checkpoint")
    ap.add_argument("--retrain-trials", type=int, default=0, help="retrained trials (default: one per retrain)")
    ap.add_argument(
        "--pairs",
        action="store_true",
        help="reseeded trials on every pair of the seeds (N (N - 1) / 2, not independent) instead of N / 2 "
        "independent ones",
    )
    ap.add_argument("--retrain-only", action="store_true", help="only the retrained trials")
    ap.add_argument("--retrain-reseeded", action="store_true", help="sample a retrain with seed 2t + 1, not 2t")
    ap.add_argument("--subset", type=int, default=4, help="test meshes per category of the smaller size")
    ap.add_argument("--work", type=Path, default=Path("runs/gate_power_noise"))
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="config override of every set")
    ap.add_argument("--log", type=Path, default=None, help="append each trial's rows as a JSON line here")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--summary", type=Path, default=None, help="only print the table of this --log file")
    args = ap.parse_args()
    if args.summary is not None:
        return summary(args.summary)
    if args.run is None:
        ap.error("--run is required")

    sets = Sets(args.run, args.work, args.overrides, not args.quiet)
    cfg = from_dict(Config, sets.raw)
    tol = Tolerance.from_config(cfg.bench, cfg.bench.tolerance_sigma, seed=cfg.eval.bootstrap_seed)
    first = sets.get(args.run, 0)[1]  # the rows this data defines: those of the baseline checkpoint's first set
    defined = [m for m in GATED_DIAGNOSTICS if m in first.diagnostics or m in SET_METRICS]
    metrics = ("fid", "kid", *defined)
    sizes = {
        f"{len(sets.ids)} meshes": sets.test_ids,
        f"{args.subset * len(sets.test_ids)} meshes": {c: sorted(v)[: args.subset] for c, v in sets.test_ids.items()},
    }
    trials = []  # (case, t, baseline key, candidate key)
    if args.pairs:  # every pair i < j of the seeds, in the order their sets are made
        pairs = [(i, j) for j in range(args.seeds) for i in range(j)]
    else:  # independent trials: seed 2t + 1 against seed 2t
        pairs = [(2 * t, 2 * t + 1) for t in range(args.seeds // 2)]
    if not args.retrain_only:
        trials += [("reseeded", t, (args.run, i), (args.run, j)) for t, (i, j) in enumerate(pairs)]
    n_re = args.retrain_trials or len(args.retrain)
    for t in range(n_re if args.retrain else 0):
        r = args.retrain[t % len(args.retrain)]
        trials.append(("retrained", t, (args.run, t), (r, t + (1 if args.retrain_reseeded else 0))))
    flagged = {(c, s): [] for c in ("reseeded", "retrained") for s in sizes}
    rows_flagged = {(c, s): {} for c in ("reseeded", "retrained") for s in sizes}
    deltas = {(c, s): {} for c in ("reseeded", "retrained") for s in sizes}
    t0 = time.perf_counter()
    for case, t, bk, ck in trials:
        base, cand = sets.get(*bk), sets.get(*ck)
        for size, tids in sizes.items():
            rows, delta = gate(sets, base, cand, tids, tol, metrics)
            bad = [f"{r.category} {r.metric}" for r in rows if r.worse]
            flagged[(case, size)].append(bool(bad))
            for name in bad:
                rows_flagged[(case, size)][name] = rows_flagged[(case, size)].get(name, 0) + 1
            for k, v in delta.items():
                deltas[(case, size)].setdefault(k, []).append(v)
            low = min((r.p_value for r in rows if r.p_value is not None), default=None)
            if args.log is not None:
                with args.log.open("a") as f:
                    rec = {"case": case, "trial": t, "size": size, "worse": bad, "delta": delta}
                    rec["p"] = {f"{r.category} {r.metric}": r.p_value for r in rows if r.p_value is not None}
                    f.write(json.dumps(rec) + "\n")
            print(
                f"{case} trial {t} ({size}): {'WORSE ' + ', '.join(bad) if bad else 'ok'}"
                + (f" (smallest family-wise p {low:.3f})" if low is not None else ""),
                file=sys.stderr,
                flush=True,
            )
    total = time.perf_counter() - t0
    print(
        f"gate under texture noise: baseline {args.run} (Point-UV, {len(sets.ids)} test meshes), "
        f"{args.seeds} sampling seeds, retrains {', '.join(map(str, args.retrain)) or 'none'}; rows "
        + ", ".join(metrics)
        + f"; margins FID {tol.abs_fid:g}, KID {tol.abs_kid:g}, "
        + ", ".join(f"{m} {tol.margin(m):g}" for m in defined)
    )
    for (case, size), f in flagged.items():
        if not f:
            continue
        rf = rows_flagged[(case, size)]
        print(
            f"{case:<10} {size:<10} flagged {sum(f)} / {len(f)}"
            + (f"  rows: {', '.join(f'{k} {v}' for k, v in sorted(rf.items()))}" if rf else "")
        )
        for k, v in deltas[(case, size)].items():
            v = np.asarray(v, float)
            print(
                f"    {k:<16} candidate - baseline mean {v.mean():+.5f} sd {v.std(ddof=1) if len(v) > 1 else 0:.5f} "
                f"max {v.max():+.5f} min {v.min():+.5f}"
            )
    print(f"time: {len(sets.seconds)} sets made, {sum(sets.seconds):.0f} s; all trials {total:.0f} s")


if __name__ == "__main__":
    main()
