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

The meshes are the same in every trial: the only randomness is the camera draw, so this
measures coverage of E[FID] at these meshes. An interval over meshes also carries the
mesh-to-mesh variation a new set of meshes would bring, which a camera redraw does not: it is
expected to cover at least the nominal level here. (Coverage under new draws of meshes needs a
pool of meshes well above N; not measured here.)

For each trial, each interval method and each resampling unit (whole meshes, as the suite's
tables use; or (mesh, view slot) pairs) the --level interval is computed from that trial's
rows alone, and the table gives the share of trials whose interval holds theta (coverage, with
its binomial standard error), the mean width, and how often the interval excludes its own
estimate:

    half-sample   `eval.bootstrap.bootstrap_fid_kid`'s default: half of the units without
                  replacement, spread scaled by sqrt(m / (G - m)), centred on the estimate
    percentile    the percentile bootstrap with replacement (the previous interval)
    basic         the basic (pivot) bootstrap: 2 x estimate - percentiles of the same replicates
    jackknife-t   estimate +- t_{G-1} x the delete-one-unit jackknife standard error

A trial's replicates are computed from its Gram and kernel matrices (`TrialMetrics`); the
half-sample and percentile intervals of trial 0 are checked against `bootstrap_fid_kid`.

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
from eval.bootstrap import bootstrap_fid_kid, half_sample, half_sample_scale, mesh_counts  # noqa: E402
from eval.calibration import oracle_protocol  # noqa: E402
from eval.metrics import kid_kernels, kid_weighted  # noqa: E402
from eval.protocol import get_protocol  # noqa: E402
from pointuv.config import load_config  # noqa: E402
from pointuv.seeds import derive_seed, string_key  # noqa: E402

COVERAGE = 105  # seed domain of the trials' view choice
METHODS = ("half-sample", "percentile", "basic", "jackknife-t")
UNITS = ("meshes", "views")  # what a replicate keeps or drops: whole meshes, or (mesh, view slot) pairs


def prepared_toyset(work: Path, shapes_per_category: int, resolution: int):
    """The prepared toy set under work/ (generated and prepared on first use; the layout of
    benchmarks/gate_power.py, so the two share a work folder)."""
    from pointuv.data.prepare import prepare
    from pointuv.data.shape import PreparedDataset
    from pointuv.data.toyset import generate_toyset

    cfg = load_config(
        None,
        [
            "category=all",
            f"toyset.shapes_per_category={shapes_per_category}",
            "toyset.texture_resolution=64",
            f"data.resolution={resolution}",
            "data.gutter=1",
            "data.num_points=64",
            "data.style_clusters=2",
            "data.workers=1",
            "data.test_fraction=0.5",
        ],
    )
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


def view_units(groups: np.ndarray, views: int) -> np.ndarray:
    """Row -> "mesh id#view slot": the real and the oracle row of one slot of one mesh form a unit."""
    return np.char.add(
        np.char.add(groups.astype(str), "#"), np.tile(np.arange(views), len(groups) // views).astype(str)
    )


def trial_rows(pool: dict[str, np.ndarray], ids, views: int, trial: int):
    """(real, fake, groups) of one trial: per mesh 2 x views distinct pool views, seeded by (trial, id)."""
    real, fake, groups = [], [], []
    for sid in ids:
        pick = np.random.default_rng(derive_seed(COVERAGE, trial, string_key(sid))).permutation(len(pool[sid]))
        real.append(pool[sid][pick[:views]])
        fake.append(pool[sid][pick[views : 2 * views]])
        groups += [sid] * views
    return np.concatenate(real), np.concatenate(fake), np.asarray(groups)


class TrialMetrics:
    """FID and KID of one trial's rows under any per-mesh weights, from Gram and kernel matrices
    computed once (the same values as `eval.metrics.fid_weighted` / `kid_weighted`, checked on
    the first trial), so a replicate costs an SVD of an (n x n) matrix, not a pass over D."""

    def __init__(self, real: np.ndarray, fake: np.ndarray, groups: np.ndarray, shared: "TrialMetrics | None" = None):
        self.ids, self.inv = np.unique(groups, return_inverse=True)
        self.n = len(real)
        if shared is None:
            x = np.concatenate([real, fake])
            self.gram = x @ x.T
            self.k11, self.k22, self.k12 = kid_kernels(real, fake)
        else:
            self.gram, self.k11, self.k22, self.k12 = shared.gram, shared.k11, shared.k22, shared.k12

    def __call__(self, w_mesh: np.ndarray) -> tuple[float, float]:
        w = np.asarray(w_mesh, np.float64)[self.inv]
        n, g = self.n, self.gram
        nr = nf = w.sum()
        pr, pf = w / nr, w / nf
        u = np.concatenate([pr, -pf])
        mean_term = u @ g @ u
        g_rr, g_ff, g_fr = g[:n, :n], g[n:, n:], g[n:, :n]
        tr_r = (w @ np.diag(g_rr) - nr * pr @ g_rr @ pr) / (nr - 1)
        tr_f = (w @ np.diag(g_ff) - nf * pf @ g_ff @ pf) / (nf - 1)
        c_r, c_f = np.eye(n) - np.outer(np.ones(n), pr), np.eye(n) - np.outer(np.ones(n), pf)
        d_r, d_f = np.sqrt(w / (nr - 1)), np.sqrt(w / (nf - 1))
        cross = (d_f[:, None] * (c_f @ g_fr @ c_r.T)) * d_r[None, :]
        fid = float(mean_term + tr_r + tr_f - 2.0 * np.linalg.svd(cross, compute_uv=False).sum())
        return fid, kid_weighted(self.k11, w, self.k22, w, self.k12)


def intervals(tm: TrialMetrics, n_boot: int, seed: int, level: float) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(estimate (2,), method -> (2, 2) [[FID low, high], [KID low, high]]) of one trial; the
    half-sample and percentile draws are `eval.bootstrap.bootstrap_fid_kid`'s (same seed)."""
    m = len(tm.ids)
    est = np.array(tm(np.ones(m)))
    q = [100.0 * (1.0 - level) / 2.0, 100.0 * (1.0 + level) / 2.0]
    rng = np.random.default_rng(seed)
    boot = np.array([tm(mesh_counts(rng, m)) for _ in range(n_boot)])
    rng = np.random.default_rng(seed)
    half = np.array([tm(half_sample(rng, m)) for _ in range(n_boot)])
    z = est + half_sample_scale(m) * (half - half.mean(axis=0))
    jack = np.array([tm(1 - np.eye(m, dtype=np.int64)[i]) for i in range(m)])
    se = np.sqrt((m - 1) / m * ((jack - jack.mean(axis=0)) ** 2).sum(axis=0))
    tq = student_t.ppf(0.5 + level / 2.0, m - 1)
    pct = np.percentile(boot, q, axis=0).T
    return est, {
        "half-sample": np.percentile(z, q, axis=0).T,
        "percentile": pct,
        "basic": np.stack([2 * est - pct[:, 1], 2 * est - pct[:, 0]], axis=1),
        "jackknife-t": np.stack([est - tq * se, est + tq * se], axis=1),
    }


def check_against_library(real, fake, groups, n_boot: int, seed: int, level: float) -> None:
    """The benchmark's fast path gives the library's intervals (float64, different order of
    operations: relative 1e-8)."""
    _, ivs = intervals(TrialMetrics(real, fake, groups), n_boot, seed, level)
    for method in ("half-sample", "percentile"):
        fi, ki = bootstrap_fid_kid(real, groups, fake, groups, n_boot, seed, level, method=method)
        got = np.array([[fi.low, fi.high], [ki.low, ki.high]])
        if not np.allclose(got, ivs[method], rtol=1e-8, atol=1e-12):
            raise SystemExit(f"fast path disagrees with eval.bootstrap ({method}): {ivs[method]} vs {got}")


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--work", type=Path, default=Path("runs/interval_coverage"), help="toy set and feature cache")
    ap.add_argument("--shapes-per-category", type=int, default=8, help="toy shapes per category (all are used)")
    ap.add_argument("--resolution", type=int, default=64, help="atlas side R (the toy config's)")
    ap.add_argument("--render", type=int, default=128, help="protocol render side (pixels)")
    ap.add_argument("--views", type=int, default=4, help="views per mesh in each of the real and the oracle set")
    ap.add_argument("--draws", type=int, default=8, help="camera draws of --views views per mesh in the pool")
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
    print(
        f"interval coverage on the oracle row: toy set of {len(shapes)} meshes, pool of {n_pool} camera views per mesh "
        f"({args.draws} draws x {args.views} views, protocol {protocol.label}); per trial {args.views} real + "
        f"{args.views} oracle views per mesh; {args.bootstrap} replicates per interval; "
        f"nominal level {args.level:.0%}; "
        f"features {time.perf_counter() - t0:.0f} s"
    )
    for m in args.meshes:
        if m > len(shapes):
            raise SystemExit(f"--meshes {m}: the toy set has {len(shapes)} meshes")
        ids = [s.shape_id for s in shapes][:: len(shapes) // m][:m]
        t1 = time.perf_counter()
        rows0 = trial_rows(pool, ids, args.views, 0)
        check_against_library(*rows0, args.bootstrap, 0, args.level)
        check_against_library(rows0[0], rows0[1], view_units(rows0[2], args.views), args.bootstrap, 0, args.level)
        ones = np.ones(len(ids))
        truth = np.array(
            [TrialMetrics(*trial_rows(pool, ids, args.views, args.trials + t))(ones) for t in range(args.truth_trials)]
        )
        theta, theta_se = truth.mean(axis=0), truth.std(axis=0, ddof=1) / np.sqrt(len(truth))
        keys = [(unit, meth, j) for unit in UNITS for meth in METHODS for j in range(2)]
        hits, widths, excl = ({k: [] for k in keys} for _ in range(3))
        est_all = []
        for t in range(args.trials):
            real, fake, groups = trial_rows(pool, ids, args.views, t)
            by_mesh = TrialMetrics(real, fake, groups)
            for unit, tm in (
                ("meshes", by_mesh),
                ("views", TrialMetrics(real, fake, view_units(groups, args.views), by_mesh)),
            ):
                est, ivs = intervals(tm, args.bootstrap, t, args.level)
                for meth, iv in ivs.items():
                    for j, (lo, hi) in enumerate(iv):
                        hits[(unit, meth, j)].append(lo <= theta[j] <= hi)
                        widths[(unit, meth, j)].append(hi - lo)
                        excl[(unit, meth, j)].append(not lo <= est[j] <= hi)
            est_all.append(est)
        est_all = np.array(est_all)
        print(
            f"\n{m} meshes x {args.views} views ({m * args.views} images per set), {args.trials} trials, "
            f"{time.perf_counter() - t1:.0f} s",
            flush=True,
        )
        print(
            f"  theta = E[estimate]: FID {theta[0]:.3f} (+- {theta_se[0]:.3f} MC), KID x 10^2 {100 * theta[1]:.4f} "
            f"(+- {100 * theta_se[1]:.4f}); sd of the estimate over trials: FID {est_all[:, 0].std(ddof=1):.3f}, "
            f"KID x 10^2 {100 * est_all[:, 1].std(ddof=1):.4f}",
            flush=True,
        )
        print(
            f"  {'unit':<7} {'method':<13} {'FID coverage %':>16} {'mean width':>11} {'excl. est.':>10}   "
            f"{'KID coverage %':>16} {'width x1e2':>11} {'excl. est.':>10}",
            flush=True,
        )
        for unit in UNITS:
            for meth in METHODS:
                cells = []
                for j, scale in ((0, 1.0), (1, 100.0)):
                    c = np.mean(hits[(unit, meth, j)])
                    se = np.sqrt(c * (1 - c) / args.trials)
                    cells.append(
                        f"{100 * c:>9.1f} +- {100 * se:>3.1f} {scale * np.mean(widths[(unit, meth, j)]):>11.3f} "
                        f"{np.mean(excl[(unit, meth, j)]):>10.2f}"
                    )
                print(f"  {unit:<7} {meth:<13} {cells[0]}   {cells[1]}", flush=True)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
