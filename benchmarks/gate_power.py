"""Power and false-alarm rate of the paired regression gate (`harness.regress`), on cached features.

A toy set is generated and prepared (small atlas). Its test meshes are "generated" by a
generator that needs no training and has real sampling randomness in its cameras: the oracle
reference row (`eval.calibration`: the GT texture, rendered from an independent camera draw;
sample k draws the cameras of stream "fake:k"). A generator seed picks, per mesh, one of K
camera draws (seeded by (seed, shape id)). Every (mesh, draw, damage) is rendered and its
Inception features computed once (cached under --work), and every (mesh, damage) texture's
diagnostics (`eval.diagnostics`) once, so a trial is only a choice of rows and the paired
tests. Trial t compares, against the baseline (seed 2t):

    identical checkpoint      the baseline's own rows (Delta = 0 exactly)
    reseeded identical        seed 2t + 1                             -> false-alarm rate
    <damage> (same seeds)     the baseline's cameras, damaged textures -> power
    <damage> (reseeded)       the same at seed 2t + 1                 -> power with sampling noise

with the damages (`DAMAGES`, the toy set's failure modes, docs/toyset.md):

    blend 10 % / 30 %         textures blended towards the training set's mean texel colour
    blur 1 / 2 texels         Gaussian blur of the atlas image (sigma in texels)
    chart shifts              every chart's texels shifted by its own colour offset, N(0, 0.05^2)
                              per channel, seeded by (shape id, chart): seams
    style collapse            the main surface recoloured to the commonest training family
                              (its median moved onto that family's palette colour, the pattern kept)

A checkpoint fails when any row of the gate shows, at the one-sided level, a worsening beyond
its margin. The gate (sign-flip rule, the default of `pointuv regress`) has FID and KID rows per
category and "all" (`eval.bootstrap.sign_flip_fid_kid`: swap A / B per mesh, exact under
exchangeability: p(Delta - margin) < 1 - level) and one row per diagnostic (seam jump, part
colour, detail energy, style match, `harness.regress.diagnostic_tests`; precision, recall,
density, coverage, `harness.regress.set_metric_tests`; the SWD of the renders' patches,
`harness.swd_sets.swd_gate_test` on the 8-bit renders of the same camera draws). Every row is
decided on its family-wise p (`harness.regress.compare`: min-P over all of them on one set of
swap patterns, `eval.bootstrap.family_p_values`), exactly as `pointuv regress` decides.
The bootstrap rule (`--rule bootstrap`: the paired bootstrap's lower bound of the FID / KID
Delta > margin) is measured beside it on FID / KID.

The oracle generator's textures do not depend on its seed (only its cameras do), so the
texture-space diagnostics of a reseeded identical checkpoint equal the baseline's exactly and
cannot raise false alarms here; their false-alarm rate under a generator with texture noise is
the sign-flip test's level (exact under exchangeability), not measured by this benchmark.

Margins and resamples (bootstrap replicates = permutation patterns) are the `bench` config
defaults unless given.

    .venv/bin/python benchmarks/gate_power.py                          # 8 test meshes, 20 trials
    .venv/bin/python benchmarks/gate_power.py --shapes-per-category 16 --trials 20
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.ndimage import gaussian_filter

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from eval.api import FeatureSet, fake_features, real_features  # noqa: E402
from eval.calibration import blend_towards, mean_texel_colour, oracle_protocol  # noqa: E402
from eval.diagnostics import DIAGNOSTICS, diagnostic_records, mesh_diagnostics, mesh_geometry  # noqa: E402
from eval.protocol import get_protocol  # noqa: E402
from eval.renders import fake_texture, real_texture, render_views  # noqa: E402
from eval.resize import quantize  # noqa: E402
from eval.schema import Estimate, FidKid, MethodResult, SetMetric  # noqa: E402
from eval.swd import patch_descriptors  # noqa: E402
from eval.toy_diagnostics import main_surface_mask  # noqa: E402
from harness.bench import set_metrics  # noqa: E402
from harness.paired import paired_deltas  # noqa: E402
from harness.regress import (  # noqa: E402
    GATED_DIAGNOSTICS,
    GateRow,
    Tolerance,
    compare,
    diagnostic_tests,
    set_metric_tests,
    sign_flip_tests,
)
from harness.swd_sets import swd_gate_test  # noqa: E402
from pointuv.config import GateConfig, GateMargins, load_config  # noqa: E402
from pointuv.data.toy_parts import load_toy_parts  # noqa: E402
from pointuv.data.toyset import PALETTE  # noqa: E402
from pointuv.seeds import derive_seed, string_key  # noqa: E402

GENERATOR = 103  # seed domain of the benchmark's camera-draw choice
CHART_SHIFT = 104  # seed domain of the chart-shift damage
CHART_SHIFT_SIGMA = 0.05

DAMAGES = ("blend 10 %", "blend 30 %", "blur 1 texel", "blur 2 texels", "chart shifts", "style collapse")
CASES = ("identical checkpoint", "reseeded identical") + tuple(
    f"{d} ({how})" for d in DAMAGES for how in ("same seeds", "reseeded")
)
GATE_METRICS = ("fid", "kid", *GATED_DIAGNOSTICS)


def prepared_toyset(work: Path, shapes_per_category: int, resolution: int, test_fraction: float):
    """The prepared toy set under work/ (generated and prepared on first use)."""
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
            f"data.test_fraction={test_fraction}",
        ],
    )
    root = work / f"toy-{shapes_per_category}-r{resolution}-t{test_fraction:g}"
    if not (root / "prepared" / "manifest.json").is_file():
        generate_toyset(cfg.toyset, root / "src", progress=False)
        summary = prepare(cfg, "meshes", root / "src", root / "prepared", category="all", progress=False)
        if summary.failed:
            raise SystemExit(f"toy set preparation failed: {summary.failed}")
    return PreparedDataset(root / "prepared"), cfg


def damaged(sh, geometry, damage: str, colour: np.ndarray, family: str) -> torch.Tensor:
    """(3, R, R) float32 GT texture of `sh` with one of `DAMAGES` applied (in [0, 1])."""
    tex = sh.texture_tensor()
    if damage == "none":
        return tex
    if damage.startswith("blend"):
        return blend_towards(tex, colour, int(damage.split()[1]) / 100)
    img = sh.texture.astype(np.float64)
    if damage.startswith("blur"):
        img = gaussian_filter(img, (float(damage.split()[1]), float(damage.split()[1]), 0))
    elif damage == "chart shifts":
        lay = geometry.layout
        rng = np.random.default_rng(derive_seed(CHART_SHIFT, string_key(sh.shape_id)))
        offset = rng.normal(0.0, CHART_SHIFT_SIGMA, (int(lay.chart.max()) + 1, 3))
        img[lay.texel[:, 0], lay.texel[:, 1]] += offset[lay.chart]
    elif damage == "style collapse":
        t = geometry.layout.texel[main_surface_mask(geometry.layout)]
        surface = img[t[:, 0], t[:, 1]]
        img[t[:, 0], t[:, 1]] = surface - np.median(surface, 0) + np.asarray(PALETTE[family][0])
    else:
        raise ValueError(f"unknown damage {damage!r}")
    return torch.from_numpy(np.ascontiguousarray(np.clip(img, 0, 1).transpose(2, 0, 1))).float()


def pool_features(test, textures: dict, draws: int, protocol, cache: Path) -> FeatureSet:
    """Features of every (test mesh, camera draw k) oracle render of its (damaged) texture
    (row sample index = k)."""
    return fake_features(
        test,
        {(sh.shape_id, k): textures[sh.shape_id] for sh in test for k in range(draws)},
        oracle_protocol(protocol),
        cache_dir=cache,
        progress=False,
    )


def descriptors(sh, texture: torch.Tensor, protocol, role: str, k: int, cache: Path) -> list[np.ndarray]:
    """SWD patch descriptors (`eval.swd.patch_descriptors`) of one mesh's 8-bit protocol renders
    (as the bench's PNGs hold them) of `texture` from camera draw k."""
    tex = real_texture(sh, protocol) if role == "real" else fake_texture(sh, texture, protocol)
    imgs = render_views(sh, tex[None], protocol, role=role, samples=[k], cache_dir=cache)[0]
    x = quantize(imgs).numpy().astype(np.float64) / 255.0
    return patch_descriptors(x, sh.shape_id, background=protocol.background)


def pick_descriptors(pool: dict, seed: int, draws: int, ids) -> dict:
    """The generator's descriptors at `seed`: the camera draw `pick` chooses for each mesh."""
    out = {}
    for sid in ids:
        k = int(np.random.default_rng(derive_seed(GENERATOR, seed, string_key(sid))).integers(draws))
        out[sid] = pool[(sid, k)]
    return out


def diagnostics_of(test, textures: dict, geometry: dict) -> MethodResult:
    """A `MethodResult` holding only the per-mesh diagnostics of one texture per mesh, with the
    GT's own values where the gate reads them (`eval.diagnostics.diagnostic_records`)."""
    per = {}
    for sh in test:
        d = mesh_diagnostics(sh, [textures[sh.shape_id]], geometry[sh.shape_id])
        per[sh.shape_id] = {"values": d.values, "families": d.families, "gt": d.gt}
    return MethodResult("", {}, {}, {}, diagnostics=diagnostic_records(per, list(per), 1))


def measured_sets(test, textures: dict, geometry: dict, draws: int, protocol, cache: Path):
    """Everything a trial picks from, measured once per case: per case (damage name -> shape id ->
    (3, R, R) texture) the pooled Inception features of its `draws` camera draws, its per-mesh
    diagnostics, and the SWD patch descriptors of every (shape id, draw); plus the real set's
    descriptors. Returns (pools, diagnostics, real descriptors, descriptor pools)."""
    pools = {d: pool_features(test, textures[d], draws, protocol, cache) for d in textures}
    diags = {d: diagnostics_of(test, textures[d], geometry) for d in textures}
    oracle = oracle_protocol(protocol)
    real_desc = {sh.shape_id: descriptors(sh, None, protocol, "real", 0, cache) for sh in test}
    desc_pools = {
        d: {
            (sh.shape_id, k): descriptors(sh, textures[d][sh.shape_id], oracle, "fake", k, cache)
            for sh in test
            for k in range(draws)
        }
        for d in textures
    }
    return pools, diags, real_desc, desc_pools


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
    deltas = paired_deltas(real, cand, base, test_ids, None, None, tol.resamples, tol.seed, tol.level)
    rows = []
    for (cat, metric), d in deltas.items():
        if d is None:
            raise SystemExit(f"category {cat!r} has fewer than 2 test meshes: use more --shapes-per-category")
        rows.append(GateRow(cat, metric, Estimate(0.0), Estimate(d.value), tol.margin(metric), d, tol.level))
    return rows


def fid_kid_categories(tests: dict, test_ids: dict) -> tuple[dict, dict]:
    """(baseline, candidate) `MethodResult.categories` of the FID / KID rows `tests` has,
    relative to the baseline (baseline 0, candidate Delta), as `gate` does for the bootstrap rule."""
    n = {**{c: len(v) for c, v in test_ids.items()}, "all": sum(len(v) for v in test_ids.values())}
    cats = sorted({c for c, _ in tests})
    zero = {c: FidKid(Estimate(0.0), Estimate(0.0), n[c], 0, 0) for c in cats}
    delta = {
        c: FidKid(Estimate(tests[(c, "fid")].test.value), Estimate(tests[(c, "kid")].test.value), n[c], 0, 0)
        for c in cats
    }
    return zero, delta


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--work", type=Path, default=Path("runs/gate_power"), help="toy set and feature cache")
    ap.add_argument("--shapes-per-category", type=int, default=8)
    ap.add_argument("--test-fraction", type=float, default=0.5)
    ap.add_argument("--resolution", type=int, default=64, help="atlas side R (the toy config's)")
    ap.add_argument("--render", type=int, default=128, help="protocol render side (pixels)")
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--draws", type=int, default=4, help="camera draws per mesh the generator chooses from")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument(
        "--first-trial",
        type=int,
        default=0,
        help="index of the first trial (trial t uses seeds 2t and 2t + 1): a run of trials 0-8 and one of "
        "9-19 together are trials 0-19",
    )
    ap.add_argument(
        "--cases",
        default="",
        help="measure only the cases whose name contains one of these comma-separated words "
        "(e.g. 'reseeded' for the reseeded ones; default: all)",
    )
    ap.add_argument("--bootstrap", type=int, default=GateConfig.resamples)
    ap.add_argument("--margin-fid", type=float, default=GateMargins.fid)
    ap.add_argument("--margin-kid", type=float, default=GateMargins.kid)
    ap.add_argument("--margin-swd", type=float, default=GateMargins.swd)
    ap.add_argument("--level", type=float, default=GateConfig.level)
    ap.add_argument(
        "--no-bootstrap-rule",
        action="store_true",
        help="measure the gate (sign-flip rule) only, not the paired-bootstrap rule beside it",
    )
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
    geometry = {sh.shape_id: mesh_geometry(sh) for sh in test}
    if any(g.layout is None for g in geometry.values()):
        raise SystemExit(
            f"{ds.root}: test shapes without toy.json (prepared before the toy parts were kept): use a new --work"
        )
    styles = [load_toy_parts(sh.root).style for sh in train]
    family = max(sorted(set(styles)), key=styles.count)  # the commonest training family
    real = real_features(test, protocol, cache_dir=cache, progress=False)
    textures = {
        d: {sh.shape_id: damaged(sh, geometry[sh.shape_id], d, colour, family) for sh in test}
        for d in ("none", *DAMAGES)
    }
    pools, diags, real_desc, desc_pools = measured_sets(test, textures, geometry, args.draws, protocol, cache)
    t_features = time.perf_counter() - t0
    tol = Tolerance(level=args.level, resamples=args.bootstrap).with_margins(
        fid=args.margin_fid, kid=args.margin_kid, swd=args.margin_swd
    )

    ids = [sh.shape_id for sh in test]
    wanted = [w.strip() for w in args.cases.split(",") if w.strip()]
    cases = [c for c in CASES if not wanted or any(w in c for w in wanted)]
    flagged = {c: [] for c in CASES}
    flip_flagged = {c: [] for c in CASES}
    flip_by_metric = {(c, m): [] for c in CASES for m in GATE_METRICS}
    own_flagged = {c: [] for c in CASES}  # any row's own p below 1 - level (no family-wise adjustment)
    by_metric = {(c, m): [] for c in CASES for m in ("fid", "kid")}
    delta_fid = {c: [] for c in CASES}
    delta_swd = {c: [] for c in CASES}
    t1 = time.perf_counter()
    for t in range(args.first_trial, args.first_trial + args.trials):
        base = pick(pools["none"], 2 * t, args.draws, ids)
        base_desc = pick_descriptors(desc_pools["none"], 2 * t, args.draws, ids)
        cands = {
            "identical checkpoint": (base, "none", 2 * t),
            "reseeded identical": (pick(pools["none"], 2 * t + 1, args.draws, ids), "none", 2 * t + 1),
        }
        for d in DAMAGES:
            cands[f"{d} (same seeds)"] = (pick(pools[d], 2 * t, args.draws, ids), d, 2 * t)
            cands[f"{d} (reseeded)"] = (pick(pools[d], 2 * t + 1, args.draws, ids), d, 2 * t + 1)
        for case, (cand, d, seed) in cands.items():
            if case not in cases:
                continue
            if not args.no_bootstrap_rule:
                rows = gate(real, base, cand, test_ids, tol)
                flagged[case].append(any(r.worse for r in rows))
                for m in ("fid", "kid"):
                    by_metric[(case, m)].append(any(r.worse for r in rows if r.metric == m))
                delta_fid[case].append(next(r.delta.value for r in rows if r.category == "all" and r.metric == "fid"))
            patterns = tol.patterns(ids)  # the gate's one set of swap patterns for every row
            fk_tests = sign_flip_tests(real, cand, base, test_ids, tol, patterns=patterns)
            b_res, c_res = copy.copy(diags["none"]), copy.copy(diags[d])
            b_res.categories, c_res.categories = fid_kid_categories(fk_tests, test_ids)
            b_res.set_metrics, c_res.set_metrics = set_metrics(real, base, ids), set_metrics(real, cand, ids)
            # the SWD row carries values relative to the baseline (baseline 0, candidate Delta), as `gate`
            cand_desc = pick_descriptors(desc_pools[d], seed, args.draws, ids)
            d_swd, t_swd = swd_gate_test(real_desc, cand_desc, base_desc, tol.margin("swd"), patterns)
            b_res.set_metrics["swd"] = SetMetric(0.0, "lower", len(ids), 0, 0)
            c_res.set_metrics["swd"] = SetMetric(d_swd, "lower", len(ids), 0, 0)
            delta_swd[case].append(d_swd)
            tests = {
                **diagnostic_tests(b_res, c_res, tol, patterns=patterns),
                **set_metric_tests(real, cand, base, ids, tol, patterns),
                "swd": (None, t_swd),
            }
            gate_rows = compare(b_res, c_res, tol, GATE_METRICS, tests=fk_tests, diagnostics=tests)
            flips = {(r.category, r.metric): r.worse for r in gate_rows}
            flip_flagged[case].append(any(flips.values()))
            own_flagged[case].append(any(r.p_raw is not None and r.p_raw < 1.0 - tol.level for r in gate_rows))
            for m in GATE_METRICS:
                flip_by_metric[(case, m)].append(any(w for (_, mm), w in flips.items() if mm == m))
        print(
            f"trial {t}: flagged "
            + ", ".join(
                f"{c} [{' '.join(m for m in GATE_METRICS if flip_by_metric[(c, m)][-1])}]"
                for c in cases
                if flip_flagged[c][-1]
            ),
            file=sys.stderr,
            flush=True,
        )
    t_trials = time.perf_counter() - t1

    print(
        f"paired regression gate on the toy set: {len(test)} test meshes "
        f"({', '.join(f'{c}: {len(v)}' for c, v in test_ids.items())}), "
        f"oracle generator choosing 1 of {args.draws} camera draws per mesh, "
        f"protocol {protocol.label} ({args.views} views, {args.render} px)"
    )
    print(
        f"margins FID {tol.margin('fid'):g}, KID {tol.margin('kid'):g} (unscaled), "
        + ", ".join(f"{m} {tol.margin(m):g}" for m in GATED_DIAGNOSTICS)
        + f"; one-sided {tol.level:.0%}; {tol.resamples} paired resamples / "
        f"swap patterns; {args.trials} trials; style collapse to {family!r}"
    )
    if not args.no_bootstrap_rule:
        print("rule bootstrap (FID / KID rows only):")
        print(f"{'case':<34} {'flagged WORSE':>14} {'by FID':>8} {'by KID':>8} {'mean dFID (all)':>16}")
        for case in cases:
            n = len(flagged[case])
            print(
                f"{case:<34} {sum(flagged[case]):>6} / {n:<5} {np.mean(by_metric[(case, 'fid')]):>8.2f} "
                f"{np.mean(by_metric[(case, 'kid')]):>8.2f} {np.mean(delta_fid[case]):>+16.2f}"
            )
    print(
        "rule sign-flip (the gate: FID / KID per category and 'all', and the diagnostics; family-wise p; "
        "'own p' = flagged if any row's own p were below the level, without the adjustment):"
    )
    print(f"{'case':<34} {'flagged WORSE':>14} {'own p':>9} " + " ".join(f"{m[:11]:>11}" for m in GATE_METRICS))
    for case in cases:
        n = len(flip_flagged[case])
        print(
            f"{case:<34} {sum(flip_flagged[case]):>6} / {n:<5} {sum(own_flagged[case]):>4} / {n:<3}"
            + " ".join(f"{sum(flip_by_metric[(case, m)]):>11}" for m in GATE_METRICS)
        )
    print(
        f"sign-flip: false-alarm rate (reseeded identical): {np.mean(flip_flagged['reseeded identical']):.2f}"
        + ("" if args.no_bootstrap_rule else f"; bootstrap: {np.mean(flagged['reseeded identical']):.2f}")
    )
    print(
        "diagnostic means (baseline -> damaged): "
        + "; ".join(
            f"{d}: "
            + ", ".join(
                f"{m} {diags['none'].diagnostics[m].value:.4f}->{diags[d].diagnostics[m].value:.4f}"
                for m in DIAGNOSTICS
                if m in diags[d].diagnostics
            )
            for d in DAMAGES
        )
    )
    print("mean binned-SWD candidate - baseline: " + "; ".join(f"{c} {np.mean(delta_swd[c]):+.5f}" for c in cases))
    print(f"time: features {t_features:.1f} s (cached on rerun), {args.trials} trials {t_trials:.1f} s")


if __name__ == "__main__":
    main()
