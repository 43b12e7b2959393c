"""Reports: the paper's tables and figures, rebuilt from a run's `metrics.json` alone, as files
and one page.

`build_report(run_dir, out_dir)` writes, for Tables 1-3, the t_c sweep and sampling speed,
Markdown / CSV / LaTeX files (pandas); the figures as PNG (`harness.report_figures`); a
`report.md` and one self-contained `index.html` (images embedded as base64) with all of them;
and a copy of `metrics.json` (the regression gate's baseline). Every table states the
protocol name + checksum and N; on ShapeNet with a paper category the paper's published
numbers (`configs/paper/published.yaml`) sit beside the measured ones, otherwise every
output says the numbers are not comparable. Nothing is recomputed here except the paired
"vs Point-UV" differences of Tables 1 and 2 (`harness.paired.deltas_vs`, from the per-mesh feature
rows the run keeps; the report copies those files beside its copy of `metrics.json`, so a
report folder can be compared and gated like the run).

Reference rows (`eval.calibration`: oracle, retrieval, mean colour, noise; role "reference" in
`metrics.json`) close Tables 1-3, each with a footnote saying what it means, and are drawn as
horizontal lines in the t_c figure; they are never ranked with the methods. A method with a
higher FID than the mean-colour row is flagged.

The tables themselves are built in `harness.report_tables` (Tables 1, 2 and the sampling time;
every table in page order), `harness.report_diagnostics` (1b), `harness.report_lpips` (3) and
`harness.report_sweep` (t_c), from the rows and cell formats of `harness.report_rows`. Which
table a method sits in and its row label come from the method registry (its role and label,
`harness.registry`); the paper's row orders, categories and KID scale from `eval.paper`. A
method this code has never heard of still lands in the right table.

This module writes: each table's files (`write_table`), the page walked once
(`report_sections`: tables, figures, notes, skipped items, times), which the Markdown
(`report.md`) and HTML (`index.html`) writers each render, and the copies of `metrics.json`
and its feature files.

CLI: `pointuv report RUN_DIR [--out DIR]`.
"""

from __future__ import annotations

import base64
import html
import io
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from eval.paper import load_published
from eval.schema import METRICS_FILE, MetricsFile, load_metrics
from harness import report_figures as rf
from harness import report_layout as lay
from harness.paired import CompareError, deltas_vs
from harness.report_diagnostics import set_metric_flips
from harness.report_rows import VS_METHOD, Table, fmt, paper_comparable
from harness.report_tables import all_tables, paired_tests, ranked_tables
from pointuv.io import atomic_path, atomic_write_text
from pointuv.outdir import claim_output_dir, head_holds

__all__ = [
    "FIGURES",
    "Report",
    "Section",
    "build_report",
    "copy_feature_files",
    "report_sections",
    "to_markdown",
    "write_table",
    # the tables' cell format and comparability rule, for the commands that print numbers too
    "fmt",
    "paper_comparable",
]

# --------------------------------------------------------------------------- writers


def to_markdown(df: pd.DataFrame) -> str:
    """GitHub-flavoured Markdown table (pandas' own needs `tabulate`)."""
    cols = [str(c) for c in df.columns]
    esc = lambda s: str(s).replace("|", "\\|")  # noqa: E731
    lines = ["| " + " | ".join(map(esc, cols)) + " |", "| " + " | ".join("---" for _ in cols) + " |"]
    lines += ["| " + " | ".join(esc(v) for v in row) + " |" for row in df.astype(str).itertuples(index=False)]
    return "\n".join(lines)


def _header(m: MetricsFile, t: Table) -> list[str]:
    return m.header_lines() + t.notes


def write_table(t: Table, m: MetricsFile, out_dir: Path) -> list[Path]:
    """`<name>.md`, `<name>.csv` (numeric, long form, '#' comment header), `<name>.tex`."""
    head = _header(m, t)
    compact, details = lay.split_columns(t.wide)
    md = (
        f"### {t.title}\n\n"
        + to_markdown(compact)
        + "\n\n"
        + (f"Details:\n\n{to_markdown(details)}\n\n" if details is not None else "")
        + "".join(f"_{h}_  \n" for h in head)
    )
    csv = "".join(f"# {h}\n" for h in head) + t.long.to_csv(index=False)
    caption = f"{t.title}. " + " ".join(head)
    tex = "".join(f"% {h}\n" for h in head) + compact.to_latex(
        index=False, caption=caption, label=f"tab:{t.name}", escape=True
    )
    return [
        atomic_write_text(out_dir / f"{t.name}.md", md),
        atomic_write_text(out_dir / f"{t.name}.csv", csv),
        atomic_write_text(out_dir / f"{t.name}.tex", tex),
    ]


FIGURES = {
    "methods": ("FID / KID / LPIPS per method, with intervals", lambda m, d: rf.methods_figure(m)),
    "tc_sweep": ("Condition truncation (Fig. 7)", lambda m, d: rf.tc_sweep_figure(m)),
    "lpips_style": ("LPIPS with vs without style guidance (Fig. 8)", lambda m, d: rf.lpips_style_figure(m)),
    "gallery": ("Gallery", rf.gallery_figure),
    "varieties": ("Varieties of texture images (Fig. 6)", rf.varieties_figure),
    "style_clusters": ("Samples across style clusters (Fig. 5)", rf.style_clusters_figure),
    "style_samples": ("Efficacy of style guidance", rf.style_samples_figure),
    "training_curves": ("Training curves (loss per stage vs step)", rf.training_curves_figure),
}


@dataclass
class Report:
    out_dir: Path
    tables: list[Table]
    figures: dict[str, Path]  # name -> PNG
    missing: dict[str, str]  # figure name -> why it is absent
    files: list[Path]


def _is_legacy_report(d: Path) -> bool:
    """A report an earlier version wrote before the ownership marker: its own title inside
    report.md or index.html (`write_markdown`, `write_html`), not merely files of those names."""
    return head_holds(d / "report.md", "# pointuv report: ") or head_holds(d / "index.html", "<title>pointuv report: ")


def build_report(run_dir: str | Path, out_dir: str | Path | None = None, published: str | Path | None = None) -> Report:
    """Write every table and figure of a run (see module docstring). Returns what was written.

    Args:
        run_dir: a run folder holding `metrics.json` (artifact paths are relative to it), or
            the metrics file itself.
        out_dir: where to write; default `<run_dir>/report`.
    """
    src = Path(run_dir)
    m = load_metrics(src)
    metrics_path = src / METRICS_FILE if src.is_dir() else src
    run = metrics_path.parent
    out = claim_output_dir(Path(out_dir) if out_dir else run / "report", "report", legacy=_is_legacy_report)
    pub = load_published(published)
    files: list[Path] = []
    try:
        deltas = deltas_vs(metrics_path, m, VS_METHOD)
        flips, sweep_flips = paired_tests(metrics_path, m) if deltas is not None else ({}, {})
    except CompareError as e:
        raise CompareError(f"report of {metrics_path}: {e}") from None
    tables = ranked_tables(
        metrics_path,
        m,
        all_tables(
            m, pub, deltas, flips, sweep_flips, set_metric_flips(metrics_path, m) if deltas is not None else None
        ),
        deltas is not None,
    )
    for t in tables:
        files += write_table(t, m, out)
    figures: dict[str, Path] = {}
    missing: dict[str, str] = {}
    for name, (_, make) in FIGURES.items():
        try:
            fig = make(m, run)
        except rf.MissingArtifact as e:
            missing[name] = str(e)
            continue
        if fig is None:
            missing[name] = "the run measured nothing this figure shows"
            continue
        figures[name] = rf.save_figure(fig, out / "figures" / f"{name}.png")
        files.append(figures[name])
    sections = report_sections(m, tables, figures, missing)
    files.append(atomic_write_text(out / "report.md", _report_md(m, sections, out)))
    files.append(atomic_write_text(out / "index.html", _report_html(m, sections)))
    if metrics_path.resolve() != (out / METRICS_FILE).resolve():
        with atomic_path(out / METRICS_FILE) as tmp:
            shutil.copyfile(metrics_path, tmp)
        files.append(out / METRICS_FILE)
        files += copy_feature_files(m, run, out)
    return Report(out, tables, figures, missing, files)


def copy_feature_files(m: MetricsFile, run: Path, out: Path) -> list[Path]:
    """Copy the feature files `m` records (real set and every row) from `run` to the same relative
    paths under `out`, so the report's copy of metrics.json keeps its paired rows (`pointuv
    compare`, `pointuv regress`). A recorded file missing from the run is skipped (the copy then
    keeps no rows for it, as `harness.paired.kept_rows` reports)."""
    records = [m.real_features] + [r.features for r in m.methods.values()]
    written = []
    for rec in dict.fromkeys(r.file for r in records if r is not None):
        src, dst = run / rec, out / rec
        if not src.is_file() or src.resolve() == dst.resolve():
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(dst) as tmp:
            shutil.copyfile(src, tmp)
        written.append(dst)
    return written


@dataclass
class Section:
    """One section of the report page, as both writers show it.

    kind "table": `frame` is the table's wide frame (`stem` its files); "heading": a title
    only; "figure": `image` is the PNG or None (`missing` says why); "list": `items` are its
    bullet lines; "timings": `frame` is the seconds per stage.
    """

    kind: str
    title: str
    anchor: str = ""
    notes: list[str] = field(default_factory=list)
    frame: pd.DataFrame | None = None
    stem: str = ""
    image: Path | None = None
    missing: str = ""
    items: list[str] = field(default_factory=list)


def report_sections(
    m: MetricsFile, tables: list[Table], figures: dict[str, Path], missing: dict[str, str]
) -> list[Section]:
    """The report's sections in page order: tables, figures, notes, skipped items, time per stage."""
    out = [Section("table", t.title, t.name, list(t.notes), t.wide, t.name) for t in tables]
    out.append(Section("heading", "Figures"))
    out += [
        Section("figure", title, f"fig-{name}", image=figures.get(name), missing=missing.get(name, ""))
        for name, (title, _) in FIGURES.items()
    ]
    if m.notes:
        out.append(Section("list", "Notes", items=list(m.notes)))
    if m.skipped:
        out.append(Section("list", "Skipped items", items=[f"{s.stage}: {s.item}: {s.reason}" for s in m.skipped]))
    if m.timings:
        out.append(
            Section(
                "timings",
                "Time per stage",
                frame=pd.DataFrame([{"stage": k, "seconds": f"{v:.1f}"} for k, v in m.timings.items()]),
            )
        )
    return out


def _report_md(m: MetricsFile, sections: list[Section], out: Path) -> str:
    parts = [f"# pointuv report: {m.run_name}\n", *(f"- {h}" for h in m.header_lines()), ""]
    for sec in sections:
        if sec.kind == "heading":
            parts.append(f"## {sec.title}\n")
        elif sec.kind == "table":
            compact, details = lay.split_columns(sec.frame)
            parts += [f"## {sec.title}\n", to_markdown(compact), ""]
            parts += ["Details:", "", to_markdown(details), ""] if details is not None else []
            parts += [
                *(f"_{n}_  " for n in sec.notes),
                "",
                f"Files: `{sec.stem}.md`, `{sec.stem}.csv`, `{sec.stem}.tex`\n",
            ]
        elif sec.kind == "figure":
            body = (
                f"![{sec.title}]({sec.image.relative_to(out).as_posix()})"
                if sec.image is not None
                else f"_not drawn: {sec.missing}_"
            )
            parts.append(f"### {sec.title}\n\n{body}\n")
        elif sec.kind == "list":
            parts.append(f"## {sec.title}\n\n" + "\n".join(f"- {x}" for x in sec.items) + "\n")
    timings = next((sec for sec in sections if sec.kind == "timings"), None)
    if timings is not None:
        total = pd.DataFrame([{"stage": "total", "seconds": f"{sum(m.timings.values()):.1f}"}])
        frame = pd.concat([timings.frame, total], ignore_index=True)
        parts.append(f"### {timings.title}\n\n" + to_markdown(frame) + "\n")
    else:
        parts.append("")
    return "\n".join(parts) + "\n"


_CSS = """
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1200px;color:#222}
table.metrics{border-collapse:collapse;margin:0.5em 0 1.5em;font-size:13px}
table.metrics th,table.metrics td{border:1px solid #ccc;padding:3px 7px;text-align:left}
table.metrics th{background:#f3f3f3}
.note{color:#555;font-size:12px;margin:0}
.warn{background:#fff3cd;border:1px solid #e0c36a;padding:6px 10px;margin:0.5em 0}
img.figure{max-width:100%;border:1px solid #ddd;margin:0.5em 0 1.5em}
nav.toc{border:1px solid #ddd;padding:4px 12px;margin:1em 0;font-size:13px}
details{margin:0 0 1em}
"""


def _png_data_uri(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode()


def _report_html(m: MetricsFile, sections: list[Section]) -> str:
    e = html.escape
    warn = m.caveats()
    body = io.StringIO()
    body.write(f"<h1>pointuv report: {e(m.run_name)}</h1>\n")
    body.write("".join(f'<div class="warn">{e(w)}</div>\n' for w in warn))
    body.write("<ul>" + "".join(f"<li>{e(h)}</li>" for h in m.header_lines() if h not in warn) + "</ul>\n")
    body.write(
        lay.html_toc(
            [
                (sec.anchor, sec.title)
                for sec in sections
                if sec.kind == "table" or (sec.kind == "figure" and sec.image is not None)
            ]
        )
    )
    for sec in sections:
        if sec.kind == "heading":
            body.write(f"<h2>{e(sec.title)}</h2>\n")
        elif sec.kind == "table":
            body.write(f'<h2 id="{sec.anchor}">{e(sec.title)}</h2>\n')
            body.write(
                lay.html_table(
                    sec.frame,
                    sec.notes,
                    lambda df: df.to_html(index=False, classes="metrics", border=0, escape=True) + "\n",
                )
            )
        elif sec.kind == "figure":
            body.write(f'<h3 id="{sec.anchor}">{e(sec.title)}</h3>\n')
            if sec.image is not None:
                body.write(f'<img class="figure" alt="{e(sec.title)}" src="{_png_data_uri(sec.image)}">\n')
            else:
                body.write(f'<p class="note">not drawn: {e(sec.missing)}</p>\n')
        elif sec.kind == "list":
            body.write(f"<h2>{e(sec.title)}</h2><ul>" + "".join(f"<li>{e(x)}</li>" for x in sec.items) + "</ul>\n")
        elif sec.kind == "timings":
            body.write(f"<h2>{sec.title}</h2>\n" + sec.frame.to_html(index=False, classes="metrics", border=0) + "\n")
    return (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>pointuv report: {e(m.run_name)}</title><style>{_CSS}</style></head>\n"
        f"<body>\n{body.getvalue()}</body></html>\n"
    )
