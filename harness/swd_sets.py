"""SWD of a run's render sets: patch descriptors from its renders/ PNGs (`eval.swd`).

A bench run keeps the protocol renders of every set as 8-bit PNGs (what the gallery shows):

    renders/<set>/<mesh id>/view<v>.png        the real set (GT textures)
    renders/<set>/<mesh id>/s<k>_view<v>.png   sample k of a generated set

The sliced Wasserstein distance (docs/diagnostics.md#swd) is measured on those files, so the
number is the one of the pictures a reader looks at and needs no stored descriptors: a set's
descriptors are a function of its render files alone (the render stage's checksum vouches for
them). Every generated set is compared with one real set through one `eval.swd.SlicedProjector`
(the real set's standardisation and directions), so the values of all rows share a scale. The
paired test against Point-UV (`eval.swd.sign_flip_swd`) swaps whole meshes' patches.

    descs = set_descriptors(run, "pointuv", ids, views=4, samples=1)
    rows = swd_records(real_descs, {"pointuv": descs, ...}, n_perm=1000, seed=0)
    delta, test = swd_gate_test(real_descs, candidate_descs, baseline_descs, margin, patterns)
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from tqdm.auto import tqdm

from eval.bootstrap import MarginTest, SharedPatterns
from eval.paper import VS_METHOD
from eval.renders import fake_texture, real_texture, render_views
from eval.resize import quantize
from eval.schema import SET_METRIC_BETTER, SetMetric
from eval.swd import (
    TEST_PROJECTIONS,
    Descriptors,
    SlicedProjector,
    SWDInputError,
    png_descriptors,
    sign_flip_swd,
    sign_flip_swd_projected,
)
from harness.runner import safe_name
from pointuv.io import content_hash, save_png, sha1_file

SWD_VERSION = 2  # of the SWD rows: a change re-measures the metrics stage (2: the paired test's exact projections)


def render_paths(run: str | Path, set_name: str, sid: str, views: int, k: int | None = None) -> list[Path]:
    """The PNG renders of mesh `sid` in a run's set: the real set's (k None) or sample k's, by view."""
    base = Path(run) / "renders" / safe_name(set_name) / sid
    if k is None:
        return [base / f"view{v}.png" for v in range(views)]
    return [base / f"s{k}_view{v}.png" for v in range(views)]


def has_renders(run: str | Path, set_name: str, ids: Sequence[str], views: int, samples: int | None) -> bool:
    """Whether every render file `set_descriptors` would read exists."""
    ks = [None] if samples is None else range(samples)
    return all(p.is_file() for sid in ids for k in ks for p in render_paths(run, set_name, sid, views, k))


def renders_digest(run: str | Path, set_name: str, ids: Sequence[str], views: int, samples: int | None) -> str:
    """sha1 over the sha1s of the render files `set_descriptors` reads (in order): what a stored
    SWD row was measured on, so a gate can tell whether a run's renders still are those.

    Raises:
        FileNotFoundError: a render is missing (names it).
    """
    ks = [None] if samples is None else list(range(samples))
    return content_hash([sha1_file(p) for sid in ids for k in ks for p in render_paths(run, set_name, sid, views, k)])


def set_descriptors(
    run: str | Path,
    set_name: str,
    ids: Sequence[str],
    views: int,
    samples: int | None,
    background: float = 1.0,
    progress: bool = False,
    skipped: dict[str, str] | None = None,
) -> dict[str, list[np.ndarray]]:
    """mesh id -> per level (n, 147) float32 descriptors (`eval.swd.png_descriptors`) of a run's
    render set: the real set (`samples` None) or the first `samples` samples of each mesh, whose
    views are concatenated (sample k's view v has view index k * views + v: its patch positions
    are its own). A mesh whose renders the SWD cannot use (a view that sees no surface) is left
    out, with the reason in `skipped` (mesh id -> message) when given, else raised.

    Raises:
        pointuv.io.ImageReadError: a render is missing or unreadable (names the file).
        eval.swd.SWDInputError: unusable renders and no `skipped` to report them in.
    """
    ks = [None] if samples is None else list(range(samples))
    out = {}
    for sid in tqdm(list(ids), desc=f"swd {set_name}", unit="mesh", disable=not progress, leave=False):
        paths = [p for k in ks for p in render_paths(run, set_name, sid, views, k)]
        try:
            out[sid] = png_descriptors(paths, sid, background=background)
        except SWDInputError as e:
            if skipped is None:
                raise
            skipped[sid] = f"{set_name}: {e}"
    return out


def swd_records(
    real: Descriptors,
    sets: Mapping[str, Descriptors],
    *,
    n_perm: int,
    seed: int,
    vs: str = VS_METHOD,
    digests: Mapping[str, str] | None = None,
) -> dict[str, SetMetric]:
    """name -> `eval.schema.SetMetric` "swd" of each generated set against `real`: the exact SWD
    (mean over levels, `per_level` finest first), patches per level of each side, and, when
    `vs` is among `sets`, the binned-SWD difference to it with the two-sided p of the sign-flip
    test over meshes (`eval.swd.sign_flip_swd`, `n_perm` patterns from `seed`; on the meshes
    both sets hold); `digests`: each set's `renders_digest`, kept in the record. The test's
    projector, the real set's and `vs`'s projections are computed once for all rows (exact
    projections: the same bytes as `sign_flip_swd` on each pair alone).

    Raises:
        eval.swd.SWDInputError: the real set or a generated set holds no mesh.
    """
    proj = SlicedProjector(real)
    real_sorted = proj.pooled(real)
    test = SlicedProjector(real, TEST_PROJECTIONS, exact=True)  # sign_flip_swd's projector
    against = test.project(sets[vs]) if sets.get(vs) else {}
    out = {}
    for name in sorted(sets):
        res = proj.distance(real_sorted, proj.pooled(sets[name]))
        delta = p = None
        common = sorted(set(sets[name]) & set(against))
        if name != vs and len(common) >= 2:
            mine = test.project({i: sets[name][i] for i in common})
            t = sign_flip_swd_projected(test, mine, {i: against[i] for i in common}, n_perm=n_perm, seed=seed)
            delta, p = t.value, t.p_two_sided()
        out[name] = SetMetric(
            res.mean,
            SET_METRIC_BETTER["swd"],
            len(sets[name]),
            res.n_real,
            res.n_fake,
            per_level=list(res.per_level),
            delta_vs_pointuv=delta,
            p_vs_pointuv=p,
            renders_sha1=(digests or {}).get(name),
        )
    return out


def swd_gate_test(
    real: Descriptors, candidate: Descriptors, baseline: Descriptors, margin: float, patterns: SharedPatterns
) -> tuple[float, MarginTest]:
    """(binned-SWD candidate - baseline, its one-sided test of "the candidate is worse beyond
    `margin`") by the sign-flip test over the meshes both sets hold (`eval.swd.sign_flip_swd`,
    A = candidate), on the columns of those meshes of `patterns`."""
    ids = sorted(set(candidate) & set(baseline))
    t = sign_flip_swd(real, {i: candidate[i] for i in ids}, {i: baseline[i] for i in ids}, patterns=patterns)
    return t.value, MarginTest(t, margin, patterns)


def write_set_renders(
    run: str | Path,
    set_name: str,
    shapes,
    protocol,
    textures=None,
    cache_dir: str | Path | None = None,
    progress: bool = False,
) -> None:
    """Write a set's protocol renders as the bench's PNGs under `run`/renders/ (`render_paths`),
    for the SWD of a `pointuv evaluate` file: the real set (GT textures) when `textures` is None,
    else every (shape id, k) -> (3, R, R) texture as sample k (its own cameras, as the bench
    renders sample k). The same pixels as the bench's render stage: `eval.renders.render_views`,
    then the PNG quantisation."""

    jobs = (
        [(s, None) for s in shapes]
        if textures is None
        else [(s, k) for s in shapes for sid, k in sorted(textures) if sid == s.shape_id]
    )
    for shape, k in tqdm(jobs, desc=f"renders {set_name}", disable=not progress, leave=False):
        real = k is None
        t = real_texture(shape, protocol) if real else fake_texture(shape, textures[(shape.shape_id, k)], protocol)
        imgs = render_views(
            shape, t[None], protocol, role="real" if real else "fake", samples=[0 if real else k], cache_dir=cache_dir
        )
        for p, img in zip(render_paths(run, set_name, shape.shape_id, protocol.views, k), quantize(imgs[0])):
            save_png(p, img.permute(1, 2, 0).numpy())


def evaluation_swd(
    run: str | Path,
    ids: Sequence[str],
    sets: Mapping[str, int],
    views: int,
    background: float = 1.0,
    skipped: dict[str, str] | None = None,
) -> dict[str, SetMetric]:
    """name -> the "swd" `eval.schema.SetMetric` of each set (name -> samples per mesh) against
    the real set, from the renders `write_set_renders` wrote under `run` (as the bench's metrics
    stage measures it: one real yardstick for every set, the renders' sha1 kept). A mesh whose
    renders the SWD cannot use is left out of every set, with the reason in `skipped` when given."""
    skipped = {} if skipped is None else skipped
    real = set_descriptors(run, "real", ids, views, None, background, skipped=skipped)
    kept = [i for i in ids if i in real]
    descs = {name: set_descriptors(run, name, kept, views, n, background, skipped=skipped) for name, n in sets.items()}
    digests = {name: renders_digest(run, name, ids, views, n) for name, n in sets.items()}
    return swd_records(real, descs, n_perm=1, seed=0, digests=digests)
