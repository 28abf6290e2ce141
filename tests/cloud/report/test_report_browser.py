"""The report as a person sees it: opened from disk in headless Chromium, offline, every image
loaded (complete, with its natural size) and the page rendered to a screenshot."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image as mpimg

CHROMIUM = Path("/usr/bin/chromium")
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not CHROMIUM.exists(),
                                 reason="/usr/bin/chromium is not installed "
                                        "(apt-get install -y chromium)")]

# Writes what the browser made of every <img> into the DOM once the page has loaded.
PROBE = """<script>window.addEventListener('load', function () {
  var r = Array.prototype.map.call(document.images, function (i) {
    return {complete: i.complete, w: i.naturalWidth, h: i.naturalHeight, shown: i.width}; });
  var p = document.createElement('pre'); p.id = 'img-check';
  p.textContent = JSON.stringify(r); document.body.appendChild(p); });</script>"""


def chromium(tmp: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
         "--no-first-run", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", f"--user-data-dir={tmp / 'chromium-profile'}", *args],
        capture_output=True, text=True, timeout=60)


def test_every_image_loads_in_chromium(report, tmp_path):
    page = report.read_text(encoding="utf-8")
    # the page's policy forbids scripts: allow the probe (only in this copy)
    probe = page.replace("default-src 'none';", "default-src 'none'; script-src 'unsafe-inline';")
    probe = probe.replace("</body>", PROBE + "</body>")
    copy = report.parent / "probe.html"          # beside the PNGs, like the original
    copy.write_text(probe, encoding="utf-8")
    r = chromium(tmp_path, "--virtual-time-budget=10000", "--dump-dom", copy.as_uri())
    assert r.returncode == 0, r.stderr[-2000:]
    found = re.search(r'<pre id="img-check">(.*?)</pre>', r.stdout, re.S)
    assert found, "the probe did not run: " + r.stdout[:500]
    imgs = json.loads(found.group(1))
    assert len(imgs) == len(re.findall(r"<img\b", page)) == 13
    for i, im in enumerate(imgs):
        assert im["complete"] and im["w"] > 600 and im["h"] > 300 and im["shown"] > 300, (i, im)


def test_page_renders_to_a_screenshot(report, tmp_path):
    shot = tmp_path / "report.png"
    r = chromium(tmp_path, "--window-size=1280,2400", f"--screenshot={shot}", report.as_uri())
    assert r.returncode == 0 and shot.is_file(), r.stderr[-2000:]
    px = mpimg.imread(shot)
    assert px.shape[:2] == (2400, 1280)
    # text, tables and plots: far from a blank page (a white page has std 0)
    assert float(np.std(px[..., :3])) > 0.1
    # the first Bode plot sits below the summary: the lower half holds plot colours
    lower = px[1200:, :, :3]
    blue = (lower[..., 2] > 0.5) & (lower[..., 0] < 0.3)
    assert blue.sum() > 500, "no measured (blue) curve visible"
