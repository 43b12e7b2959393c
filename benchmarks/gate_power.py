"""Power and false-alarm rate of the paired regression gate (`harness.regress`), on cached features.

A toy set is generated and prepared (small atlas). Its test meshes are "generated" by a
generator that needs no training and has real sampling randomness: the oracle reference row
(`eval.calibration`: the GT texture, rendered from an independent camera draw; sample k draws
the cameras of stream "fake:k"). A generator seed picks, per mesh, one of K camera draws
(seeded by (seed, shape id)). Every (mesh, draw, blend level) is rendered and its Inception
features computed once (cached under --work), so a trial is only a choice of rows and a paired
bootstrap. Trial t compares, against the baseline (seed 2t):

    identical checkpoint      the baseline's own rows (Delta = 0 exactly)
    reseeded identical        seed 2t + 1                             -> false-alarm rate
    worse p % (same seeds)    the baseline's renders, textures blended p % towards the
                              training set's mean texel colour        -> power
    worse p % (reseeded)      the same at seed 2t + 1                 -> power with sampling noise

(p = 10, 30) under two decision rules, each with one row per category and "all", for FID and
KID; a checkpoint fails when any row shows, at the one-sided level, a worsening beyond its margin:

    sign-flip   the gate's default: a sign-flip permutation test over meshes
                (`eval.bootstrap.sign_flip_fid_kid`: swap A / B per mesh, exact under
                exchangeability): p(Delta - margin) < 1 - level
    bootstrap   `--rule bootstrap`: the paired bootstrap's one-sided lower bound of Delta > margin

Margins and resamples (bootstrap replicates = permutation patterns) are the `bench` config
defaults unless given.

    .venv/bin/python benchmarks/gate_power.py                          # 8 test meshes, 20 trials
    .venv/bin/python benchmarks/gate_power.py --shapes-per-category 16 --trials 50
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from eval.api import FeatureSet, fake_features, real_features  # noqa: E402
from eval.bootstrap import sign_flip_fid_kid  # noqa: E402
from harness.compare import subset  # noqa: E402
from eval.calibration import blend_towards, mean_texel_colour, oracle_protocol  # noqa: E402
from harness.compare import paired_deltas  # noqa: E402
from eval.protocol import get_protocol  # noqa: E402
from harness.regress import GateRow, Tolerance  # noqa: E402
from eval.schema import Estimate  # noqa: E402
from pointuv.config import BenchConfig, load_config  # noqa: E402
from pointuv.seeds import derive_seed, string_key  # noqa: E402

GENERATOR = 103          # seed domain of the benchmark's camera-draw choice

CASES = ("identical checkpoint", "reseeded identical", "worse 10 % (same seeds)", "worse 10 % (reseeded)",
         "worse 30 % (same seeds)", "worse 30 % (reseeded)")


def prepared_toyset(work: Path, shapes_per_category: int, resolution: int, test_fraction: float):
    """The prepared toy set under work/ (generated and prepared on first use)."""
    from pointuv.data.prepare import prepare
    from pointuv.data.shape import PreparedDataset
    from pointuv.data.toyset import generate_toyset

    cfg = load_config(None, [
        "category=all", f"toyset.shapes_per_category={shapes_per_category}", "toyset.texture_resolution=64",
        f"data.resolution={resolution}", "data.gutter=1", "data.num_points=64", "data.style_clusters=2",
        "data.workers=1", f"data.test_fraction={test_fraction}",
    ])
    root = work / f"toy-{shapes_per_category}-r{resolution}-t{test_fraction:g}"
    if not (root / "prepared" / "manifest.json").is_file():
        generate_toyset(cfg.toyset, root / "src", progress=False)
        summary = prepare(cfg, "meshes", root / "src", root / "prepared", category="all", progress=False)
        if summary.failed:
            raise SystemExit(f"toy set preparation failed: {summary.failed}")
    return PreparedDataset(root / "prepared"), cfg


def pool_features(test, colour: np.ndarray, fraction: float, draws: int, protocol, cache: Path) -> FeatureSet:
    """Features of every (test mesh, camera draw k) oracle render of the GT blended by `fraction`
    (row sample index = k)."""
    textures = {(sh.shape_id, k): blend_towards(sh.texture_tensor(), colour, fraction)
                for sh in test for k in range(draws)}
    return fake_features(test, textures, oracle_protocol(protocol), cache_dir=cache, progress=False)


def pick(pool: FeatureSet, seed: int, draws: int, ids) -> FeatureSet:
    """The generator's rows at `seed`: camera draw k ~ U{0..draws-1} per mesh, seeded by (seed, id)."""
    keep = np.zeros(pool.n_images, bool)
    groups = pool.groups.astype(str)
    for sid in ids:
        k = int(np.random.default_rng(derive_seed(GENERATOR, seed, string_key(sid))).integers(draws))
        keep |= (groups == sid) & (pool.samples == k)
    return FeatureSet(pool.features[keep], pool.groups[keep], pool.views[keep], pool.samples[keep])


def gate(real: FeatureSet, base: FeatureSet, cand: FeatureSet, test_ids, tol: Tolerance) -> list[GateRow]:
    """The gate's paired FID / KID rows, candidate against baseline (per category and 'all').

    The rows carry the values relative to the baseline (baseline 0, candidate Delta): a paired
    row decides on Delta's bound alone."""
    deltas = paired_deltas(real, cand, base, test_ids, None, None, tol.n_boot, tol.seed, tol.level)
    rows = []
    for (cat, metric), d in deltas.items():
        if d is None:
            raise SystemExit(f"category {cat!r} has fewer than 2 test meshes: use more --shapes-per-category")
        rows.append(GateRow(cat, metric, Estimate(0.0), Estimate(d.value), tol.margin(metric), d, tol.level))
    return rows


def gate_sign_flip(real: FeatureSet, base: FeatureSet, cand: FeatureSet, test_ids, tol: Tolerance) -> dict[tuple[str, str], bool]:
    """(category, metric) -> worse under the sign-flip rule: p-value of "candidate - baseline
    exceeds the margin" below 1 - level."""
    cats = dict(test_ids)
    if len(cats) > 1:
        cats["all"] = [i for v in test_ids.values() for i in v]
    out = {}
    for cat, ids in cats.items():
        r, a, b = subset(real, ids), subset(cand, ids), subset(base, ids)
        tests = sign_flip_fid_kid(r.features, r.groups, a.features, a.groups, b.features, b.groups, tol.n_boot, tol.seed)
        for metric, test in zip(("fid", "kid"), tests):
            out[(cat, metric)] = test.p_worse(tol.margin(metric)) < 1.0 - tol.level
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("runs/gate_power"), help="toy set and feature cache")
    ap.add_argument("--shapes-per-category", type=int, default=8)
    ap.add_argument("--test-fraction", type=float, default=0.5)
    ap.add_argument("--resolution", type=int, default=64, help="atlas side R (the toy config's)")
    ap.add_argument("--render", type=int, default=128, help="protocol render side (pixels)")
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--draws", type=int, default=4, help="camera draws per mesh the generator chooses from")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--bootstrap", type=int, default=BenchConfig.gate_bootstrap)
    ap.add_argument("--margin-fid", type=float, default=BenchConfig.tolerance_abs_fid)
    ap.add_argument("--margin-kid", type=float, default=BenchConfig.tolerance_abs_kid)
    ap.add_argument("--level", type=float, default=BenchConfig.gate_level)
    args = ap.parse_args()

    t0 = time.perf_counter()
    ds, _ = prepared_toyset(args.work, args.shapes_per_category, args.resolution, args.test_fraction)
    train, test = ds.shapes("train"), ds.shapes("test")
    test_ids: dict[str, list[str]] = {}
    for sh in test:
        test_ids.setdefault(sh.shape_id.split("/")[0], []).append(sh.shape_id)
    protocol = get_protocol(resolution=args.render, views=args.views)
    cache = args.work / "cache"
    colour = mean_texel_colour(train)
    real = real_features(test, protocol, cache_dir=cache, progress=False)
    pools = {f: pool_features(test, colour, f, args.draws, protocol, cache) for f in (0.0, 0.1, 0.3)}
    t_features = time.perf_counter() - t0
    tol = Tolerance(abs_fid=args.margin_fid, abs_kid=args.margin_kid, level=args.level, n_boot=args.bootstrap)

    ids = [sh.shape_id for sh in test]
    flagged = {c: [] for c in CASES}
    flip_flagged = {c: [] for c in CASES}
    flip_by_metric = {(c, m): [] for c in CASES for m in ("fid", "kid")}
    by_metric = {(c, m): [] for c in CASES for m in ("fid", "kid")}
    delta_fid = {c: [] for c in CASES}
    t1 = time.perf_counter()
    for t in range(args.trials):
        base = pick(pools[0.0], 2 * t, args.draws, ids)
        cands = {"identical checkpoint": base, "reseeded identical": pick(pools[0.0], 2 * t + 1, args.draws, ids)}
        for p, f in ((10, 0.1), (30, 0.3)):
            cands[f"worse {p} % (same seeds)"] = pick(pools[f], 2 * t, args.draws, ids)
            cands[f"worse {p} % (reseeded)"] = pick(pools[f], 2 * t + 1, args.draws, ids)
        for case, cand in cands.items():
            rows = gate(real, base, cand, test_ids, tol)
            flagged[case].append(any(r.worse for r in rows))
            for m in ("fid", "kid"):
                by_metric[(case, m)].append(any(r.worse for r in rows if r.metric == m))
            delta_fid[case].append(next(r.delta.value for r in rows if r.category == "all" and r.metric == "fid"))
            flips = gate_sign_flip(real, base, cand, test_ids, tol)
            flip_flagged[case].append(any(flips.values()))
            for m in ("fid", "kid"):
                flip_by_metric[(case, m)].append(any(w for (_, mm), w in flips.items() if mm == m))
    t_trials = time.perf_counter() - t1

    print(f"paired regression gate on the toy set: {len(test)} test meshes ({', '.join(f'{c}: {len(v)}' for c, v in test_ids.items())}), "
          f"oracle generator choosing 1 of {args.draws} camera draws per mesh, protocol {protocol.label} ({args.views} views, {args.render} px)")
    print(f"margins FID {tol.abs_fid:g}, KID {tol.abs_kid:g} (unscaled); one-sided {tol.level:.0%} bound; "
          f"{tol.n_boot} paired resamples; {args.trials} trials; rows per trial: FID and KID per category and 'all'")
    for rule, fl, bm in (("bootstrap", flagged, by_metric), ("sign-flip", flip_flagged, flip_by_metric)):
        print(f"rule {rule}:")
        print(f"{'case':<26} {'flagged WORSE':>14} {'by FID':>8} {'by KID':>8} {'mean dFID (all)':>16}")
        for case in CASES:
            n = len(fl[case])
            print(f"{case:<26} {sum(fl[case]):>6} / {n:<5} {np.mean(bm[(case, 'fid')]):>8.2f} "
                  f"{np.mean(bm[(case, 'kid')]):>8.2f} {np.mean(delta_fid[case]):>+16.2f}")
        print(f"{rule}: false-alarm rate (reseeded identical): {np.mean(fl['reseeded identical']):.2f}; power: "
              + ", ".join(f"{c} {np.mean(fl[c]):.2f}" for c in CASES if c.startswith("worse")))
    print(f"time: features {t_features:.1f} s (cached on rerun), {args.trials} trials {t_trials:.1f} s")


if __name__ == "__main__":
    main()
