"""The report's figures (matplotlib, Agg): t_c sweep (one panel per metric, the reference rows
as bands), every method's FID / KID / LPIPS with intervals, LPIPS with / without style guidance,
gallery, texture varieties, style clusters,
style-guidance samples, training curves.

Each function takes the parsed `MetricsFile` (plus the run folder for image artifacts) and
returns a `Figure` or None when the run holds nothing to draw (the caller reports why). The
numbers plotted come from the metrics file only; images come from the artifact paths it lists,
training curves from the run's training logs (`train/<stage_key>/log.jsonl`, `pointuv.train.loop`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from PIL import Image  # noqa: E402

from eval.paper import KID_SCALE, figure_order  # noqa: E402
from eval.schema import MetricsFile  # noqa: E402
from harness.registry import STYLE_GUIDANCE, ablation_pairs, label_of  # noqa: E402
from pointuv.errors import PointUVError  # noqa: E402
from pointuv.io import (
    atomic_path,
    load_rgb,  # noqa: E402
)
from pointuv.train.loop import LOG_FILE, read_log

THUMB = 160  # pixels per image cell in image grids


class MissingArtifact(PointUVError, FileNotFoundError):
    """An image a figure needs is not in the run folder."""


def method_label(name: str) -> str:
    """A method's row label from the registry (the name itself for an unregistered method)."""
    return label_of(name)


def style_pair(m: MetricsFile) -> tuple[str, str] | None:
    """(method, its variant without style guidance), the first registered pair both measured in
    `m`'s methods or style samples; None when the run has no such pair."""
    present = set(m.methods) | set(m.artifacts.style_samples)
    return next(((a, b) for a, b in ablation_pairs(STYLE_GUIDANCE) if a in present and b in present), None)


def _footer(fig: Figure, m: MetricsFile, extra: str = "") -> None:
    text = " | ".join(
        m.header_lines()[:1] + [line for line in m.header_lines() if "uncalibrated" in line or "comparable" in line]
    )
    if extra:
        text = f"{extra} | {text}"
    fig.text(0.01, 0.005, text, fontsize=6, color="0.35", ha="left", va="bottom", wrap=True)


def _references(m: MetricsFile, category: str) -> list[tuple[str, object]]:
    """(name, FidKid) of the measured reference rows on `category`, lowest FID first."""
    refs = [
        (k, r.categories[category]) for k, r in m.methods.items() if r.role == "reference" and category in r.categories
    ]
    return sorted(refs, key=lambda x: x[1].fid.value)


def _band(ax, est, scale: float, colour: str, label: str) -> None:
    """A reference row across a panel: its bootstrap interval as a band (a line without one)."""
    v = est.value * scale
    if est.ci_low is not None and est.ci_high is not None:
        ax.axhspan(est.ci_low * scale, est.ci_high * scale, color=colour, alpha=0.15, lw=0)
    ax.axhline(v, color=colour, ls="-.", lw=1)
    ax.text(
        1.0,
        v,
        f" {label} ({v:.2f})",
        transform=ax.get_yaxis_transform(),
        fontsize=7,
        va="bottom",
        ha="right",
        color=colour,
    )


METRIC_PANELS = (("fid", "FID", 1.0), ("kid", "KID x 10^2", KID_SCALE))


def tc_sweep_figure(m: MetricsFile) -> Figure | None:
    """Paper Fig. 7: FID and KID x 10^2 against t_c, one panel per metric, each with its
    bootstrap band and the reference rows in that metric's own units."""
    sw = m.t_c_sweep
    if sw is None or not sw.points:
        return None
    pts = sorted(sw.points, key=lambda p: p.t_c)
    t = np.array([p.t_c for p in pts])
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.8), dpi=120)
    refs = _references(m, sw.category)
    t_default = m.config.get("fine", {}).get("t_c")
    for ax, (metric, name, scale), colour in zip(axes, METRIC_PANELS, ("tab:blue", "tab:red")):
        est = [getattr(p, metric) for p in pts]
        ax.plot(t, [e.value * scale for e in est], "o-", color=colour, label=name)
        if all(e.ci_low is not None for e in est):
            ax.fill_between(
                t, [e.ci_low * scale for e in est], [e.ci_high * scale for e in est], color=colour, alpha=0.15
            )
        for i, (ref, fk) in enumerate(refs):
            # reference rows give the sweep its scale: where a perfect generator and a trivial one sit
            _band(ax, getattr(fk, metric), scale, f"C{(i + 2) % 10}", ref)
        if t_default is not None:
            ax.axvline(float(t_default), color="0.5", ls=":", lw=1)
        ax.set_xlabel("t_c (fraction of reverse steps conditioned on the coarse map)", fontsize=8)
        ax.set_ylabel(name)
        ax.set_title(name, fontsize=9)
    fig.suptitle(
        f"{method_label(sw.method)}: condition truncation ({sw.category}, N = {pts[0].n_meshes} meshes, "
        f"{pts[0].n_fake} images; bands: 95 % bootstrap intervals)",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    _footer(fig, m)
    return fig


def main_category(m: MetricsFile) -> str | None:
    """The category the figures show: "all" when measured over several, else the one."""
    seen = {c for r in m.methods.values() for c in r.categories}
    if "all" in seen:
        return "all"
    return next((c for c in m.dataset.categories if c in seen), next(iter(sorted(seen)), None))


def methods_figure(m: MetricsFile) -> Figure | None:
    """FID, KID x 10^2 and (where measured) LPIPS diversity of every method with its 95 %
    bootstrap interval, one panel per metric, on the main category; the reference rows
    (`eval.calibration`) are horizontal bands (their interval) across each panel, never points."""
    cat = main_category(m)
    if cat is None:
        return None
    names = figure_order([k for k, r in m.methods.items() if r.role != "reference" and cat in r.categories])
    if not names:
        return None
    panels = list(METRIC_PANELS) + (
        [("lpips", "LPIPS diversity", 1.0)] if any(m.methods[k].lpips for k in names) else []
    )
    refs = _references(m, cat)
    fig, axes = plt.subplots(1, len(panels), figsize=(3.4 * len(panels), 3.9), dpi=120, squeeze=False)
    x = np.arange(len(names))
    for ax, (metric, name, scale) in zip(axes[0], panels):
        for i, k in enumerate(names):
            r = m.methods[k]
            if metric == "lpips" and r.lpips is None:
                continue
            est = r.lpips.mean if metric == "lpips" else getattr(r.categories[cat], metric)
            if est.ci_low is not None and est.ci_high is not None:
                # the interval as drawn, not as +- around the point: at small N a resampled
                # interval can sit above the point estimate (the tables' notes say so)
                ax.vlines([i], [est.ci_low * scale], [est.ci_high * scale], color="tab:blue", lw=2)
            ax.plot([i], [est.value * scale], "o", color="tab:blue")
        for j, (ref, fk) in enumerate(refs):
            r = m.methods[ref]
            if metric == "lpips":
                if r.lpips is not None:
                    _band(ax, r.lpips.mean, 1.0, f"C{(j + 2) % 10}", ref)
            else:
                _band(ax, getattr(fk, metric), scale, f"C{(j + 2) % 10}", ref)
        better = "higher is better" if metric == "lpips" else "lower is better"
        ax.set_title(f"{name} ({better})", fontsize=9)
        ax.set_xticks(x, [method_label(k) for k in names], rotation=45, ha="right", fontsize=7)
        ax.set_xlim(-0.6, len(names) - 0.4)
    fig.suptitle(
        f"Methods on {cat}: points with 95 % bootstrap intervals over meshes; bands: reference rows", fontsize=9
    )
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    _footer(fig, m)
    return fig


def lpips_style_figure(
    m: MetricsFile, with_style: str | None = None, without_style: str | None = None
) -> Figure | None:
    """Paper Fig. 8: per-shape LPIPS diversity with vs without style guidance (default: the
    registry's style-guidance ablation pair, `style_pair`)."""
    if with_style is None or without_style is None:
        with_style, without_style = style_pair(m) or (None, None)
    a, b = m.methods.get(with_style), m.methods.get(without_style)
    if a is None or b is None or a.lpips is None or b.lpips is None:
        return None
    ids = sorted(set(a.lpips.per_shape) & set(b.lpips.per_shape))
    if not ids:
        return None
    ya = np.array([a.lpips.per_shape[i] for i in ids])
    yb = np.array([b.lpips.per_shape[i] for i in ids])
    order = np.argsort(-ya, kind="stable")
    x = np.arange(len(ids))
    fig, ax = plt.subplots(figsize=(6.0, 3.6), dpi=120)
    ax.bar(x - 0.2, ya[order], width=0.4, color="tab:orange", label=f"with style guidance (mean {ya.mean():.3f})")
    ax.bar(x + 0.2, yb[order], width=0.4, color="tab:gray", label=f"without style guidance (mean {yb.mean():.3f})")
    ax.set_xlabel("test shape (sorted by LPIPS with style guidance)")
    ax.set_ylabel("LPIPS diversity")
    wins = int((ya > yb).sum())
    ax.set_title(
        f"LPIPS per shape: higher with style guidance on {wins}/{len(ids)} shapes "
        f"({a.lpips.samples} samples, {a.lpips.views} views)",
        fontsize=9,
    )
    if len(ids) <= 24:
        ax.set_xticks(x, [ids[i].split("/")[-1] for i in order], rotation=60, fontsize=6)
    ax.legend(fontsize=8)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    _footer(fig, m)
    return fig


def _load_thumb(run_dir: Path, rel: str, size: int = THUMB) -> np.ndarray:
    p = Path(rel) if Path(rel).is_absolute() else run_dir / rel
    if not p.is_file():
        raise MissingArtifact(f"{p}: image missing; rerun the `pointuv bench` stage that writes it")
    rgb, _ = load_rgb(p)  # pointuv.io.read_image: every mode, bad files named
    im = Image.fromarray(rgb)
    im.thumbnail((size, size), Image.Resampling.LANCZOS)
    return np.asarray(im)


def image_grid(
    run_dir: Path,
    rows: Sequence[tuple[str, Sequence[str | None]]],
    columns: Sequence[str],
    title: str,
    m: MetricsFile,
    size: int = THUMB,
) -> Figure:
    """A labelled grid of images: rows = (label, [relative path or None per column])."""
    nr, nc = len(rows), len(columns)
    cell = size / 100.0
    fig, axes = plt.subplots(
        nr, nc, figsize=(max(nc * cell * 1.05, 4.0), nr * cell * 1.1 + 0.8), dpi=100, squeeze=False
    )
    for r, (label, paths) in enumerate(rows):
        for c, rel in enumerate(paths):
            ax = axes[r][c]
            ax.set_xticks([])
            ax.set_yticks([])
            for s in ax.spines.values():
                s.set_visible(False)
            if rel is not None:
                ax.imshow(_load_thumb(run_dir, rel, size))
            else:
                ax.text(0.5, 0.5, "n/a", ha="center", va="center", fontsize=8, color="0.5", transform=ax.transAxes)
            if r == 0:
                ax.set_title(columns[c], fontsize=8)
            if c == 0:
                ax.set_ylabel(label, fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0, 0.6 / fig.get_figheight(), 1, 1 - 0.3 / fig.get_figheight()))
    _footer(fig, m)
    return fig


def gallery_figure(m: MetricsFile, run_dir: Path, max_shapes: int = 6, view: int = 0) -> Figure | None:
    """Rows = test shapes, columns = GT + every method (sample 0, one protocol view)."""
    methods = figure_order(list(m.artifacts.gallery))
    if not m.artifacts.real or not methods:
        return None
    shapes = sorted(m.artifacts.real)[:max_shapes]
    rows = []
    for sid in shapes:
        cells = [_pick(m.artifacts.real.get(sid), view)]
        cells += [_pick(m.artifacts.gallery[k].get(sid), view) for k in methods]
        rows.append((sid.split("/")[-1], cells))
    return image_grid(
        run_dir,
        rows,
        ["ground truth"] + [method_label(k) for k in methods],
        f"Gallery: protocol view {view}, sample 0",
        m,
    )


def varieties_figure(m: MetricsFile, run_dir: Path) -> Figure | None:
    """Paper Fig. 6: (a) original texture, (b) coarse map, (c) smooth map, in the atlas."""
    if not m.artifacts.varieties:
        return None
    rows = [
        (v["shape_id"].split("/")[-1], [v.get("original"), v.get("coarse"), v.get("smooth")])
        for v in m.artifacts.varieties
    ]
    return image_grid(
        run_dir, rows, ["(a) original texture", "(b) coarse map", "(c) smooth map"], "Varieties of texture images", m
    )


def style_clusters_figure(m: MetricsFile, run_dir: Path, per_cluster: int = 5) -> Figure | None:
    """Paper Fig. 5: training shapes of each style cluster (GT renders)."""
    sc = m.artifacts.style_clusters
    if not sc:
        return None
    labels = sorted(sc, key=lambda s: int(s) if s.lstrip("-").isdigit() else s)
    width = min(per_cluster, max(len(sc[k]) for k in labels))
    sizes = m.artifacts.style_cluster_sizes
    rows = [
        (
            f"style {k}" + (f" ({sizes[k]} shapes)" if k in sizes else ""),
            [sc[k][i] if i < len(sc[k]) else None for i in range(width)],
        )
        for k in labels
    ]
    return image_grid(
        run_dir,
        rows,
        [f"#{i + 1}" for i in range(width)],
        "Samples across style clusters (ground-truth textures)",
        m,
        size=120,
    )


def style_samples_figure(m: MetricsFile, run_dir: Path, max_shapes: int = 2) -> Figure | None:
    """Efficacy of style guidance: several samples per shape without (top) and with it."""
    ss = m.artifacts.style_samples
    pair = [k for k in reversed(style_pair(m) or ()) if k in ss]  # without style guidance first
    order = pair + [k for k in ss if k not in pair]
    if not order:
        return None
    shapes = sorted(set.intersection(*(set(ss[k]) for k in order)))[:max_shapes]
    if not shapes:
        return None
    width = max(len(ss[k][s]) for k in order for s in shapes)
    rows = []
    for k in order:
        for s in shapes:
            paths = ss[k][s]
            rows.append(
                (f"{method_label(k)}\n{s.split('/')[-1]}", [paths[i] if i < len(paths) else None for i in range(width)])
            )
    return image_grid(run_dir, rows, [f"sample {i}" for i in range(width)], "Efficacy of style guidance", m, size=120)


def _pick(paths: Sequence[str] | None, view: int) -> str | None:
    if not paths:
        return None
    return paths[min(view, len(paths) - 1)]


def save_figure(fig: Figure, path: Path) -> Path:
    """PNG, written atomically; closes the figure."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


def training_curves_figure(m: MetricsFile, run_dir: Path) -> Figure | None:
    """Training loss against step, one panel per stage name (coarse, fine, ...), one line per
    trained stage key, labelled with the methods that use it; read from the run's training logs.

    Raises:
        MissingArtifact: a stage the metrics file records has no training log in `run_dir`.
    """
    users: dict[tuple[str, str], list[str]] = {}
    for name, res in m.methods.items():
        for stage, rec in res.stages.items():
            users.setdefault((stage, rec.key), []).append(method_label(name))
    if not users:
        return None
    stages = sorted({st for st, _ in users})
    fig, axes = plt.subplots(1, len(stages), figsize=(4.2 * len(stages), 3.4), dpi=120, squeeze=False)
    for ax, stage in zip(axes[0], stages):
        for (st, key), labels in sorted(users.items()):
            if st != stage:
                continue
            log = Path(run_dir) / "train" / key / LOG_FILE
            if not log.is_file():
                raise MissingArtifact(f"{log}: no training log (the run folder's train/ is needed)")
            entries = [e for e in read_log(log.parent) if "loss" in e]
            ax.plot(
                [e["step"] for e in entries],
                [e["loss"] for e in entries],
                lw=1,
                label=f"{key}: {', '.join(labels)}"[:70],
            )
        ax.set_title(f"{stage} stage", fontsize=9)
        ax.set_xlabel("step")
        ax.set_ylabel("loss (window mean)")
        ax.legend(fontsize=6)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    _footer(fig, m)
    return fig
