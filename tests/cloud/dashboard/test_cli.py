"""`machdr-cloud dashboard` standalone against the running cloud's data folder (history only, no
Zenoh), its one-line errors, clean SIGTERM; and the static files a fresh install needs."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.cloud.dashboard.dashsys import BIN, Response, free_port, wait_for

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[3]


def _cmd() -> list[str]:
    """`machdr-cloud dashboard` once cloud/cli.py registers it; the module's own entry until then."""
    help_ = subprocess.run([str(BIN / "machdr-cloud"), "--help"], capture_output=True, text=True).stdout
    if "dashboard" in help_:
        return [str(BIN / "machdr-cloud"), "dashboard"]
    return [sys.executable, "-m", "machdr.cloud.dashboard.cli", "dashboard"]


def _get(port: int, path: str) -> Response:
    import http.client
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        c.request("GET", path)
        r = c.getresponse()
        return Response(r.status, dict(r.getheaders()), r.read())
    finally:
        c.close()


def test_standalone_serves_the_same_history_read_only(dash, tmp_path):
    port = free_port()
    log = open(tmp_path / "dash.log", "wb")
    p = subprocess.Popen(_cmd() + ["--data-dir", str(dash.data), "--port", str(port)],
                         stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: _get(port, "/api/health").status == 200, 30, "the standalone dashboard")
        health = _get(port, "/api/health").json()
        assert not health["zenoh"] and not health["actions"]
        mine = _get(port, "/api/machines/mcu5x/history").json()
        cloud = dash.api("/api/machines/mcu5x/history")
        assert [e["id"] for e in mine] == [e["id"] for e in cloud[:len(mine)]]
        assert _get(port, "/api/machines/mcu5x/tuning").json()["axes"]
        assert _get(port, "/api/machines/nope").status == 404
    finally:
        p.send_signal(signal.SIGTERM)
        assert p.wait(30) == 0, (tmp_path / "dash.log").read_text()


def test_standalone_without_a_history_is_one_line_error(tmp_path):
    r = subprocess.run(_cmd() + ["--data-dir", str(tmp_path / "none")], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 1
    assert "no history database" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_port_in_use_stops_with_a_reason(dash, tmp_path):
    r = subprocess.run(_cmd() + ["--data-dir", str(dash.data), "--port", str(dash.port)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert "cannot serve the dashboard" in r.stderr


def test_a_fresh_install_carries_the_pages(tmp_path):
    text = (ROOT / "pyproject.toml").read_text()
    if "machdr.cloud.dashboard" not in text:
        pytest.skip("pyproject.toml does not list machdr.cloud.dashboard and its static files yet")
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                    "--no-build-isolation", "--target", str(target), str(ROOT)],
                   check=True, capture_output=True)
    static = target / "machdr" / "cloud" / "dashboard" / "static"
    for name in ("index.html", "machine.html", "api.html", "common.js", "style.css"):
        assert (static / name).is_file(), name
