"""Coverage of the FID / KID intervals over meshes, measured on the oracle row of a toy set.

The oracle row (`eval.calibration`: each mesh's GT texture against the real set's GT renders,
from independent camera draws) is a generator whose expected FID at a given N is knowable: it
is the mean of FID over camera draws. A toy set is generated and prepared (small atlas); every
mesh is rendered with its GT texture from `--draws` x `--views` cameras (the oracle protocol's
streams "fake:k", each view an independent seeded draw of azimuth and elevation) and the
Inception features of every view are computed once (cached under --work). That gives a pool of
P = draws x views camera views per mesh. Trial t draws, per mesh and seeded by (t, mesh id),
2 x `--views` distinct views of the pool: the first half is the real set's renders, the second
the oracle's. So the trials are independent draws of the evaluation with cameras drawn from
the pool, and the estimand is exact: theta = E[FID] over such draws at this N (estimated by
the mean of `--truth-trials` further draws; its Monte Carlo error is printed).

For each trial and each interval method the 95 % (--level) interval is computed from that
trial's rows alone, and the table gives the share of trials whose interval holds theta
(coverage, with its binomial standard error), the mean width, and how often the interval
excludes its own estimate:

    half-sample   the library's interval (`eval.bootstrap.bootstrap_fid_kid`, default): half of
                  the meshes without replacement, spread scaled by sqrt(m / (M - m)), centred
                  on the full-set estimate
    percentile    the percentile bootstrap over meshes with replacement (the previous interval)
    basic         the basic (pivot) bootstrap: 2 x estimate - percentiles of the same replicates
    jackknife-t   estimate +- t_{M-1} x the delete-one-mesh jackknife standard error

    .venv/bin/python benchmarks/interval_coverage.py                  # 16 and 8 meshes, 400 trials
    .venv/bin/python benchmarks/interval_coverage.py --meshes 16 --trials 1000
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import t as student_t

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from eval.api import fake_features  # noqa: E402
from eval.bootstrap import bootstrap_fid_kid, mesh_counts  # noqa: E402
from eval.calibration import oracle_protocol  # noqa: E402
from eval.metrics import fid_weighted, kid_kernels, kid_weighted  # noqa: E402
from eval.protocol import get_protocol  # noqa: E402
from pointuv.config import load_config  # noqa: E402
from pointuv.train.seeds import derive_seed, string_key  # noqa: E402

COVERAGE = 105       # seed domain of the trials' view choice
METHODS = ("half-sample", "percentile", "basic", "jackknife-t")


def prepared_toyset(work: Path, shapes_per_category: int, resolution: int):
    """The prepared toy set under work/ (generated and prepared on first use; the layout of
    benchmarks/gate_power.py, so the two share a work folder)."""
    from pointuv.data.prepare import prepare
    from pointuv.data.shape import PreparedDataset
    from pointuv.data.toyset import generate_toyset

    cfg = load_config(None, [
        "category=all", f"toyset.shapes_per_category={shapes_per_category}", "toyset.texture_resolution=64",
        f"data.resolution={resolution}", "data.gutter=1", "data.num_points=64", "data.style_clusters=2",
        "data.workers=1", "data.test_fraction=0.5",
    ])
    root = work / f"toy-{shapes_per_category}-r{resolution}-t0.5"
    if not (root / "prepared" / "manifest.json").is_file():
        generate_toyset(cfg.toyset, root / "src", progress=False)
        summary = prepare(cfg, "meshes", root / "src", root / "prepared", category="all", progress=False)
        if summary.failed:
            raise SystemExit(f"toy set preparation failed: {summary.failed}")
    return PreparedDataset(root / "prepared")


def view_pool(shapes, draws: int, protocol, cache: Path) -> dict[str, np.ndarray]:
    """mesh id -> (draws x views, 2048) float64 features of its GT seen from the oracle's cameras."""
    textures = {(sh.shape_id, k): sh.texture_tensor() for sh in shapes for k in range(draws)}
    fs = fake_features(shapes, textures, oracle_protocol(protocol), cache_dir=cache, progress=False)
    groups = fs.groups.astype(str)
    return {sh.shape_id: fs.features[groups == sh.shape_id].astype(np.float64) for sh in shapes}


def trial_rows(pool: dict[str, np.ndarray], ids, views: int, trial: int):
    """(real, fake, groups) of one trial: per mesh 2 x views distinct pool views, seeded by (trial, id)."""
    real, fake, groups = [], [], []
    for sid in ids:
        pick = np.random.default_rng(derive_seed(COVERAGE, trial, string_key(sid))).permutation(len(pool[sid]))
        real.append(pool[sid][pick[:views]])
        fake.append(pool[sid][pick[views:2 * views]])
        groups += [sid] * views
    return np.concatenate(real), np.concatenate(fake), np.asarray(groups)


def estimates(real, fake) -> tuple[float, float]:
    ones = np.ones(len(real))
    k11, k22, k12 = kid_kernels(real, fake)
    return fid_weighted(real, ones, fake, ones), kid_weighted(k11, ones, k22, ones, k12)


def intervals(real, fake, groups, n_boot: int, seed: int, level: float) -> dict[str, list[tuple[float, float]]]:
    """method -> [(low, high) of FID, (low, high) of KID]."""
    out = {}
    for method in ("half-sample", "percentile"):
        fi, ki = bootstrap_fid_kid(real, groups, fake, groups, n_boot, seed, level, method=method)
        out[method] = [(fi.low, fi.high), (ki.low, ki.high)]
    ids, inv = np.unique(groups, return_inverse=True)
    m = len(ids)
    k11, k22, k12 = kid_kernels(real, fake)

    def stat(w):
        wr = w[inv]
        return fid_weighted(real, wr, fake, wr), kid_weighted(k11, wr, k22, wr, k12)

    est = np.array(stat(np.ones(m)))
    rng = np.random.default_rng(seed)
    reps = np.array([stat(mesh_counts(rng, m)) for _ in range(n_boot)])
    q = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(reps, [q, 100.0 - q], axis=0)
    out["basic"] = [(2 * est[j] - hi[j], 2 * est[j] - lo[j]) for j in range(2)]
    jack = np.array([stat(1 - np.eye(m, dtype=np.int64)[i]) for i in range(m)])
    se = np.sqrt((m - 1) / m * ((jack - jack.mean(axis=0)) ** 2).sum(axis=0))
    tq = student_t.ppf(0.5 + level / 2.0, m - 1)
    out["jackknife-t"] = [(est[j] - tq * se[j], est[j] + tq * se[j]) for j in range(2)]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("runs/interval_coverage"), help="toy set and feature cache")
    ap.add_argument("--shapes-per-category", type=int, default=8, help="toy shapes per category (all are used)")
    ap.add_argument("--resolution", type=int, default=64, help="atlas side R (the toy config's)")
    ap.add_argument("--render", type=int, default=128, help="protocol render side (pixels)")
    ap.add_argument("--views", type=int, default=4, help="views per mesh in each of the real and the oracle set")
    ap.add_argument("--draws", type=int, default=4, help="camera draws of --views views per mesh in the pool")
    ap.add_argument("--meshes", type=int, nargs="+", default=[16, 8], help="meshes per evaluation (every k-th mesh)")
    ap.add_argument("--trials", type=int, default=400)
    ap.add_argument("--truth-trials", type=int, default=4000)
    ap.add_argument("--bootstrap", type=int, default=100, help="replicates per interval (the toy config's)")
    ap.add_argument("--level", type=float, default=0.95)
    args = ap.parse_args()

    t0 = time.perf_counter()
    ds = prepared_toyset(args.work, args.shapes_per_category, args.resolution)
    shapes = sorted(ds.shapes("train") + ds.shapes("test"), key=lambda s: s.shape_id)
    protocol = get_protocol(resolution=args.render, views=args.views)
    pool = view_pool(shapes, args.draws, protocol, args.work / "cache")
    n_pool = len(next(iter(pool.values())))
    if 2 * args.views > n_pool:
        raise SystemExit(f"a trial needs {2 * args.views} views per mesh, the pool has {n_pool}: raise --draws")
    print(f"interval coverage on the oracle row: toy set of {len(shapes)} meshes, pool of {n_pool} camera views per mesh "
          f"({args.draws} draws x {args.views} views, protocol {protocol.label}); per trial {args.views} real + "
          f"{args.views} oracle views per mesh; {args.bootstrap} replicates per interval; nominal level {args.level:.0%}; "
          f"features {time.perf_counter() - t0:.0f} s")
    for m in args.meshes:
        if m > len(shapes):
            raise SystemExit(f"--meshes {m}: the toy set has {len(shapes)} meshes")
        ids = [s.shape_id for s in shapes][:: len(shapes) // m][:m]
        t1 = time.perf_counter()
        truth = np.array([estimates(*trial_rows(pool, ids, args.views, args.trials + t)[:2])
                          for t in range(args.truth_trials)])
        theta, theta_se = truth.mean(axis=0), truth.std(axis=0, ddof=1) / np.sqrt(len(truth))
        hits = {(meth, j): [] for meth in METHODS for j in range(2)}
        widths = {(meth, j): [] for meth in METHODS for j in range(2)}
        excl = {(meth, j): [] for meth in METHODS for j in range(2)}
        est_all = []
        for t in range(args.trials):
            real, fake, groups = trial_rows(pool, ids, args.views, t)
            est = estimates(real, fake)
            est_all.append(est)
            for meth, ivs in intervals(real, fake, groups, args.bootstrap, t, args.level).items():
                for j, (lo, hi) in enumerate(ivs):
                    hits[(meth, j)].append(lo <= theta[j] <= hi)
                    widths[(meth, j)].append(hi - lo)
                    excl[(meth, j)].append(not lo <= est[j] <= hi)
        est_all = np.array(est_all)
        print(f"\n{m} meshes x {args.views} views ({m * args.views} images per set), {args.trials} trials, "
              f"{time.perf_counter() - t1:.0f} s")
        print(f"  theta = E[estimate]: FID {theta[0]:.3f} (+- {theta_se[0]:.3f} MC), KID x 10^2 {100 * theta[1]:.4f} "
              f"(+- {100 * theta_se[1]:.4f}); sd of the estimate over trials: FID {est_all[:, 0].std(ddof=1):.3f}, "
              f"KID x 10^2 {100 * est_all[:, 1].std(ddof=1):.4f}")
        print(f"  {'method':<13} {'FID coverage':>16} {'mean width':>11} {'excl. est.':>10}   "
              f"{'KID coverage':>16} {'width x1e2':>11} {'excl. est.':>10}")
        for meth in METHODS:
            cells = []
            for j, scale in ((0, 1.0), (1, 100.0)):
                c = np.mean(hits[(meth, j)])
                se = np.sqrt(c * (1 - c) / args.trials)
                cells.append(f"{100 * c:>9.1f} +- {100 * se:>3.1f} {scale * np.mean(widths[(meth, j)]):>11.3f} "
                             f"{np.mean(excl[(meth, j)]):>10.2f}")
            print(f"  {meth:<13} {cells[0]}   {cells[1]}")
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
