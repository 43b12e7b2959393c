"""The self-contained HTML report opens in headless Chromium: every image decodes, every table
renders, and nothing is fetched from outside the page."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from harness import report as rp
from tests.harness.test_report import make_run

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="chromium not installed (Debian: apt-get install -y chromium; .ci/run installs it)"
)

# Runs after load (images included); writes what it found into the DOM for --dump-dom.
CHECK = """<script>
window.addEventListener('load', () => {
  document.querySelectorAll('details').forEach(d => { d.open = true; });
  const imgs = [...document.images].map(i => ({alt: i.alt, ok: i.complete && i.naturalWidth > 0,
                                              w: i.naturalWidth, h: i.naturalHeight}));
  const tables = [...document.querySelectorAll('table')].map(t => ({rows: t.rows.length,
      cols: t.rows.length ? t.rows[0].cells.length : 0, height: t.getBoundingClientRect().height}));
  const out = document.createElement('pre');
  out.id = 'render-check';
  out.textContent = JSON.stringify({imgs, tables});
  document.body.appendChild(out);
});
</script>"""


def render_check(page: Path, tmp: Path) -> dict:
    probe = tmp / "probe.html"
    probe.write_text(page.read_text().replace("</body>", CHECK + "\n</body>", 1))
    cmd = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp / 'chromium-profile'}",
        "--virtual-time-budget=20000",
        "--dump-dom",
        probe.as_uri(),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    found = re.search(r'<pre id="render-check">(.*?)</pre>', proc.stdout, re.S)
    assert found, f"chromium did not run the check (rc {proc.returncode}): {proc.stderr[-2000:]}"
    return json.loads(
        found.group(1).replace("&quot;", '"').replace("&amp;", "&").replace("&lt;", "<").replace("&gt;", ">")
    )


def test_html_report_renders_in_chromium(tmp_path):
    run = make_run(tmp_path)
    rep = rp.build_report(run, tmp_path / "out")
    page = rep.out_dir / "index.html"
    text = page.read_text()
    # self-contained: every image is embedded, nothing references a file or the network
    assert not re.search(r'(src|href)="(?!data:|#)', text)
    result = render_check(page, tmp_path)
    assert len(result["imgs"]) == len(rep.figures) == 8
    bad = [i for i in result["imgs"] if not i["ok"]]
    assert not bad, f"images that did not decode: {bad}"
    # decoded sizes are those of the PNGs written beside the page
    from PIL import Image

    sizes = sorted((Image.open(p).size) for p in rep.figures.values())
    assert sorted((i["w"], i["h"]) for i in result["imgs"]) == sizes
    # the report's tables (5, each a compact table and most a details table) + the time-per-stage
    # table, each with a header and body rows
    assert len(result["tables"]) == text.count("<table") > len(rep.tables) + 1
    for t in result["tables"]:
        assert t["rows"] >= 2 and t["cols"] >= 2 and t["height"] > 0, t


def test_html_check_catches_a_broken_image(tmp_path):
    """The probe is not vacuous: a corrupt embedded PNG is reported as not decoded."""
    run = make_run(tmp_path)
    rep = rp.build_report(run, tmp_path / "out")
    page = rep.out_dir / "index.html"
    text = page.read_text()
    start = text.index("data:image/png;base64,") + len("data:image/png;base64,")
    page.write_text(text[:start] + "AAAA" + text[start + 40 :])
    result = render_check(page, tmp_path)
    assert [i["ok"] for i in result["imgs"]].count(False) == 1
