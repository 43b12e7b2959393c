"""False-alarm rate of the regression gate under a generator with texture noise: a trained Point-UV.

`benchmarks/gate_power.py` uses the oracle row as its generator, whose textures do not depend on
its seed, so no texture-space row there ever sees sampling noise. Here the generator is a
Point-UV trained by `pointuv bench` (the baseline run `--run`), and the candidates are what a
user's CI meets when nothing is broken:

    reseeded              the same checkpoint sampled with another seed (`seed`: the textures'
                          noise; the protocol's cameras depend on the mesh and view only)
    retrained             a checkpoint retrained with another `train.seed` on the baseline's data
                          (`--retrain RUN ...`, one or more: `pointuv bench` runs or `pointuv
                          train --out` folders), sampled with the baseline's seed (what `pointuv
                          regress` does) or, with --retrain-reseeded, another

A retrain's stage folders are found by their recipe, not by the baseline's stage key (which
hashes `train.seed`): for each stage, the one folder whose `stage_config.json` is the
baseline's but for `train.seed`, trained the recipe's steps on the baseline's training shapes;
anything else is refused.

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

Reported per case and size: trials flagged, the rows that flagged, and per row the spread over
the trials of its worsening, the quantity the gate compares with the margin (candidate -
baseline of what the gate reads, + = worse: the seam jump floored at the GT's, |ln| of the
detail energy): mean, sd, max and mean + 2 sd, beside the margin. `--margin METRIC=VALUE`
gates with another margin than the config's, to validate a margin chosen from that spread on
other trials. Measured tables: docs/regression-gate.md ("Under a trained generator's texture
noise").

    pointuv bench --config configs/ci.yaml --set 'bench.methods=[pointuv]' --set 'bench.sweep_method=""' \
        --set 'bench.lpips_methods=[]' --out runs/ci0
    pointuv train --config configs/ci.yaml --set train.seed=K --data runs/ci0/data --method pointuv --out runs/ci-tK
    python benchmarks/gate_power_noise.py --run runs/ci0 --retrain runs/ci-t1 runs/ci-t2 ... --retrain-only
    python benchmarks/gate_power_noise.py --run runs/ci0 --seeds 8 --pairs --margin seam_jump=0.06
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
from pointuv.config import ConfigError, config_from_mapping, merge, merge_overrides, moved_keys  # noqa: E402

METHOD = "pointuv"


class Sets:
    """(checkpoint run, sampling seed) -> its measured set, each made once under work/."""

    def __init__(self, base_run: Path, work: Path, overrides: list[str], progress: bool):
        import yaml

        raw = yaml.safe_load((base_run / "config.yaml").read_text())  # the run's resolved config
        raw = merge_overrides(moved_keys(raw, str(base_run), warn=False), overrides)
        self.raw, self.work, self.progress = raw, work, progress
        self.base, self.steps = base_run, int(raw["train"]["steps"])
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
        cfg = config_from_mapping(merge(self.raw, {"seed": seed}), where=f"{run} (config, seed {seed})")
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
        paths = resolve_checkpoints(m, [str(self.base)])
        if run != self.base:
            paths = retrain_checkpoints(run, m, self.steps, paths)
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


def _without_seed(stage_config: dict) -> dict:
    """A stage config (as `stage_config.json` stores it) with its `train.seed` left out."""
    out = json.loads(json.dumps(stage_config))
    out.get("train", {}).pop("seed", None)
    return out


def retrain_checkpoints(run: Path, method, steps: int, base: dict[str, Path]) -> dict[str, Path]:
    """{stage: checkpoint file} of a retrained run: a `pointuv bench` run folder or a
    `pointuv train --out` folder holding, for each of `method`'s stages, exactly one stage folder
    trained `steps` optimiser steps whose recipe (`stage_config.json`) is `method`'s but for
    `train.seed` (the stage key hashes the seed, so the baseline's key does not find it), on
    the training shapes of the baseline's checkpoint `base[stage]`."""
    from pointuv.train.checkpoint import CHECKPOINT_FILE, STAGE_CONFIG_FILE, load_checkpoint

    root = run / "train" if (run / "train").is_dir() else run
    if not root.is_dir():
        raise SystemExit(f"{run}: retrain folder not found")
    out = {}
    for st in method.stages():
        want = _without_seed(method.stage_config(st))
        found = []
        for d in sorted(root.iterdir()):
            if not ((d / CHECKPOINT_FILE).is_file() and (d / STAGE_CONFIG_FILE).is_file()):
                continue
            info = json.loads((d / STAGE_CONFIG_FILE).read_text())
            if info.get("variant") == method.variant and info.get("stage") == st:
                if _without_seed(info.get("stage_config", {})) == want:
                    found.append(d / CHECKPOINT_FILE)
        if len(found) != 1:
            raise SystemExit(
                f"{root}: {len(found)} stage folders of {method.variant!r} stage {st!r} with the baseline's "
                "recipe but for train.seed (exactly one expected; a retrain is the baseline's config and data "
                "with another --set train.seed=K)"
            )
        state = load_checkpoint(found[0])
        if int(state.get("step", -1)) != steps:
            raise SystemExit(
                f"{found[0]}: trained {state.get('step')} steps, the baseline's recipe {steps} (not finished?)"
            )
        if state.get("dataset", {}).get("ids_sha1") != load_checkpoint(base[st]).get("dataset", {}).get("ids_sha1"):
            raise SystemExit(f"{found[0]}: trained on other shapes than {base[st]} (retrain with --data BASE/data)")
        out[st] = found[0].resolve()
    return out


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


def table(recs: list[dict]) -> None:
    """Per case and size: trials flagged and the rows that flagged; per row the spread over the
    trials of its worsening (what the gate compares with the margin: candidate - baseline of the
    quantity the gate reads, + = worse; mean, sd, max), mean + 2 sd of it, the margin, how often
    it flagged and its smallest family-wise p."""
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
        print(f"    {'row':<22} {'mean':>10} {'sd':>9} {'max':>10} {'mean+2sd':>10} {'margin':>9} flagged  min p")
        for k in rs[0]["worsening"]:
            v = np.asarray([r["worsening"][k] for r in rs if k in r["worsening"]], float)
            ps = [r["p"][k] for r in rs if k in r["p"]]
            sd = v.std(ddof=1) if len(v) > 1 else 0.0
            print(
                f"    {k:<22} {v.mean():+10.5f} {sd:9.5f} {v.max():+10.5f} {v.mean() + 2 * sd:+10.5f} "
                f"{rs[0]['margin'][k]:9.5f} {rows.get(k, 0):>3} / {len(v):<3}" + (f" {min(ps):.3f}" if ps else "")
            )


def summary(log: Path) -> None:
    """The table of a `--log` file (also of a run stopped part-way)."""
    table([json.loads(line) for line in log.read_text().splitlines() if line.strip()])


def margin_overrides(values: list[str], ap) -> list[str]:
    """`--margin METRIC=VALUE` as the config override `gate.margins.METRIC=VALUE`, so a margin is
    checked (known metric, a finite number >= 0) as any `--set` of the gate is."""
    out = []
    for v in values:
        name, sep, value = v.partition("=")
        if not sep:
            ap.error(f"--margin {v!r}: expected METRIC=VALUE")
        out.append(f"gate.margins.{name.strip()}={value}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--run", type=Path, help="bench run of the baseline checkpoint")
    ap.add_argument(
        "--retrain",
        type=Path,
        nargs="*",
        default=[],
        help="retrained checkpoints, one or more: `pointuv bench` runs or `pointuv train --out` folders of the "
        "baseline's config and data with another train.seed",
    )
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
    ap.add_argument(
        "--margin",
        action="append",
        default=[],
        metavar="METRIC=VALUE",
        help="gate with this margin for a row instead of the config's, repeatable (fid, kid unscaled, a "
        "diagnostic, prdc for precision / recall / density / coverage, swd), e.g. --margin seam_jump=0.03",
    )
    ap.add_argument("--log", type=Path, default=None, help="append each trial's rows as a JSON line here")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--summary", type=Path, default=None, help="only print the table of this --log file")
    args = ap.parse_args()
    if args.summary is not None:
        return summary(args.summary)
    if args.run is None:
        ap.error("--run is required")

    names = [r.name for r in (args.run, *args.retrain)]
    if len(set(names)) != len(names):
        ap.error(f"--run and --retrain folders need distinct names (their sets are work/NAME-sSEED): {names}")
    sets = Sets(args.run, args.work, args.overrides, not args.quiet)
    try:
        cfg = config_from_mapping(sets.raw, margin_overrides(args.margin, ap), where=f"{args.run} (config)")
    except ConfigError as e:
        ap.error(str(e))
    tol = Tolerance.from_config(cfg.gate, seed=cfg.eval.bootstrap_seed)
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
    recs = []
    t0 = time.perf_counter()
    for case, t, bk, ck in trials:
        base, cand = sets.get(*bk), sets.get(*ck)
        for size, tids in sizes.items():
            rows, delta = gate(sets, base, cand, tids, tol, metrics)
            bad = [f"{r.category} {r.metric}" for r in rows if r.worse]
            rec = {"case": case, "trial": t, "size": size, "worse": bad, "delta": delta}
            rec["p"] = {f"{r.category} {r.metric}": r.p_value for r in rows if r.p_value is not None}
            # what the gate compares with the margin: the worsening of the quantity it reads
            # (seam jump floored at the GT's, |ln| of the detail energy), + = worse
            rec["worsening"] = {f"{r.category} {r.metric}": r.excess for r in rows}
            rec["margin"] = {f"{r.category} {r.metric}": r.allowed for r in rows}
            recs.append(rec)
            if args.log is not None:
                with args.log.open("a") as f:
                    f.write(json.dumps(rec) + "\n")
            low = min(rec["p"].values(), default=None)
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
        + f"; margins FID {tol.margin('fid'):g}, KID {tol.margin('kid'):g}, "
        + ", ".join(f"{m} {tol.margin(m):g}" for m in defined)
    )
    table(recs)
    print(f"time: {len(sets.seconds)} sets made, {sum(sets.seconds):.0f} s; all trials {total:.0f} s")


if __name__ == "__main__":
    main()
