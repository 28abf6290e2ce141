"""The dashboard off loopback: the config refuses a network host without TLS and the token (and
``login = false`` there); a real ``machdr-cloud dashboard`` over HTTPS (a certificate made by
openssl, tests/pki.py) with ``login = true``, attacked as a client of the network would: every
read 401 without credentials, a wrong token refused, login → session cookie → reads and the event
stream work, logout ends it, the bearer works alone, plain HTTP to the TLS port gets nothing; and
in Chromium the login form, then the fleet."""

from __future__ import annotations

import http.client
import json
import signal
import socket
import ssl
import subprocess

import pytest

from machdr.cloud import config as cconf
from machdr.shared.errors import ConfigError
from tests.cloud.dashboard.dashcdp import CHROMIUM, Browser
from tests.cloud.dashboard.dashsys import BIN, Response, free_port, wait_for
from tests.pki import make_ca, make_cert, needs_openssl

TOKEN = "https-test-token-0123456789abcdef"
TLS = {"tls_cert": "tls/dashboard.pem", "tls_key": "tls/dashboard.key"}


# --- the config's refusals (no server) -------------------------------------------------------------

@pytest.mark.parametrize("http, says", [
    ({"host": "0.0.0.0", "token": TOKEN}, "set tls_cert and tls_key"),
    ({"host": "192.168.1.20", **TLS}, "set token"),
    ({"host": "dash.example.com", "token": TOKEN, **TLS, "login": False}, "login = false"),
    ({"host": "::", "token": TOKEN}, "set tls_cert and tls_key"),
    ({"tls_cert": "a.pem"}, "tls_cert and tls_key go together"),
    ({"login": True}, "login = true needs token"),
])
def test_a_network_host_without_tls_token_or_login_is_refused(http, says):
    with pytest.raises(ConfigError) as exc:
        cconf.parse({"http": http})
    line = exc.value.oneline()
    assert says in line and "\n" not in line and "hint:" in line, line


@pytest.mark.parametrize("host", ["127.0.0.1", "127.3.0.9", "::1", "localhost"])
def test_loopback_stays_open_as_shipped(host):
    h = cconf.parse({"http": {"host": host}}).http
    assert not h.login_required and not h.tls and h.token is None
    assert cconf.parse({"http": {"host": host, "login": False}}).http.login is False


def test_off_loopback_login_is_on_and_tls_paths_are_relative_to_the_file(tmp_path):
    f = tmp_path / "cloud.toml"
    f.write_text(f'[http]\nhost = "0.0.0.0"\ntoken = "{TOKEN}"\ntls_cert = "{TLS["tls_cert"]}"\n'
                 f'tls_key = "{TLS["tls_key"]}"\n')
    cfg = cconf.load(f)
    assert cfg.http.login_required and cfg.http.tls
    assert cfg.path(cfg.http.tls_cert) == tmp_path / "tls" / "dashboard.pem"


def test_a_missing_or_broken_certificate_stops_the_start_naming_the_file(tmp_path):
    from machdr.cloud.dashboard.component import DashboardComponent
    cfg = cconf.parse({"http": {"enabled": True, **TLS}}, base_dir=str(tmp_path))
    with pytest.raises(ConfigError, match="tls_cert .*dashboard.pem.* not found"):
        DashboardComponent(cfg, None)._tls()
    (tmp_path / "tls").mkdir()
    for name in ("dashboard.pem", "dashboard.key"):
        (tmp_path / "tls" / name).write_text("-----BEGIN CERTIFICATE-----\nnot one\n")
    with pytest.raises(ConfigError, match="do not load") as exc:
        DashboardComponent(cfg, None)._tls()
    assert "\n" not in exc.value.oneline()


# --- a real dashboard over HTTPS with login = true ----------------------------------------------

@pytest.fixture(scope="module")
def https(tmp_path_factory):
    """``machdr-cloud dashboard`` on 127.0.0.1 over TLS, login = true, one machine in its history;
    yields (port, ssl context trusting the test CA)."""
    from machdr.cloud.store import Store
    root = tmp_path_factory.mktemp("https")
    tls = root / "tls"
    tls.mkdir()
    make_ca(tls, "dash-ca")
    make_cert(tls, "dash-ca", "dashboard")
    (root / "data").mkdir()
    store = Store(root / "data" / "history.db")
    store.seen("mcu5x", name="test machine")
    store.close()
    port = free_port()
    (root / "cloud.toml").write_text(
        f'[cloud]\ndata_dir = "data"\n[http]\nhost = "127.0.0.1"\nport = {port}\ntoken = "{TOKEN}"\n'
        f'login = true\ntls_cert = "{TLS["tls_cert"]}"\ntls_key = "{TLS["tls_key"]}"\n')
    log = open(root / "dash.log", "wb")
    p = subprocess.Popen([str(BIN / "machdr-cloud"), "dashboard", "-c", str(root / "cloud.toml")],
                         stdout=log, stderr=subprocess.STDOUT, cwd=root)
    ctx = ssl.create_default_context(cafile=str(tls / "dash-ca.pem"))
    try:
        wait_for(lambda: _req(port, ctx, "GET", "/api/session").status == 200, 30,
                 "the dashboard over HTTPS")
        yield port, ctx, root
    finally:
        p.send_signal(signal.SIGTERM)
        assert p.wait(30) == 0, (root / "dash.log").read_text()[-2000:]


def _req(port: int, ctx, method: str, path: str, body: dict | None = None,
         headers: dict | None = None) -> Response:
    c = http.client.HTTPSConnection("127.0.0.1", port, timeout=15, context=ctx)
    try:
        hd = dict(headers or {})
        data = None
        if body is not None:
            data, hd["Content-Type"] = json.dumps(body).encode(), "application/json"
        c.request(method, path, body=data, headers=hd)
        r = c.getresponse()
        return Response(r.status, {k.lower(): v for k, v in r.getheaders()}, r.read())
    finally:
        c.close()


def _cookie(r: Response) -> str:
    """The session cookie's ``name=value`` from a login answer (its attributes checked)."""
    sc = r.headers["set-cookie"]
    attrs = {a.strip().split("=")[0].lower() for a in sc.split(";")}
    assert {"httponly", "secure", "samesite", "path", "max-age"} <= attrs, sc
    assert "samesite=strict" in sc.lower(), sc
    return sc.split(";")[0]


def _first_event(port: int, ctx, headers: dict) -> tuple[int, bytes]:
    """Open the event stream, read until its ``hello`` event (or the refusal), close."""
    c = http.client.HTTPSConnection("127.0.0.1", port, timeout=15, context=ctx)
    try:
        c.request("GET", "/api/events", headers=headers)
        r = c.getresponse()
        if r.status != 200:
            return r.status, r.read()
        buf = b""
        while b"\n\n" not in buf:
            buf += r.read1(4096)
        return r.status, buf
    finally:
        c.close()


@pytest.mark.slow
@needs_openssl
def test_over_tls_every_read_needs_the_token_or_a_session(https):
    port, ctx, _ = https
    reads = ("/api/machines", "/api/machines/mcu5x", "/api/machines/mcu5x/history",
             "/api/machines/mcu5x/captures/abc.mcap", "/api/health")
    for path in reads:
        r = _req(port, ctx, "GET", path)
        assert r.status == 401 and r.headers["www-authenticate"] == "Bearer", (path, r.status)
    assert _first_event(port, ctx, {})[0] == 401
    assert _req(port, ctx, "GET", "/").status == 200                     # pages hold no data
    assert _req(port, ctx, "GET", "/static/common.js").status == 200
    assert _req(port, ctx, "GET", "/api/session").json() == {"login": True, "session": False,
                                                             "tls": True}
    # a wrong token: refused, no cookie; nor does a forged session id count
    bad = _req(port, ctx, "POST", "/api/login", {"token": "guess-" + TOKEN[6:]})
    assert bad.status == 403 and "set-cookie" not in bad.headers
    forged = {"Cookie": "machdr_session=" + "A" * 43}
    assert _req(port, ctx, "GET", "/api/machines", headers=forged).status == 401
    # login: the cookie opens reads and the event stream
    ok = _req(port, ctx, "POST", "/api/login", {"token": TOKEN})
    assert ok.status == 200, ok.body
    jar = {"Cookie": _cookie(ok)}
    (m,) = _req(port, ctx, "GET", "/api/machines", headers=jar).json()
    assert m["machine_id"] == "mcu5x"
    assert _req(port, ctx, "GET", "/api/session", headers=jar).json()["session"] is True
    status, first = _first_event(port, ctx, jar)
    assert status == 200 and b"event: hello" in first, first
    # an action with the session from another origin is refused (CSRF), from the page's own it
    # gets as far as the agent (none here: 503)
    act = {"axis": "X", "duration_s": 1}
    other = _req(port, ctx, "POST", "/api/machines/mcu5x/capture", act,
                 {**jar, "Origin": "https://evil.example"})
    assert other.status == 403 and "Origin" in other.json()["detail"]
    own = _req(port, ctx, "POST", "/api/machines/mcu5x/capture", act,
               {**jar, "Origin": f"https://127.0.0.1:{port}"})
    assert own.status == 503, own.body
    # logout ends the session on the server, not only in this browser
    out = _req(port, ctx, "POST", "/api/logout", headers=jar)
    assert out.status == 200 and "max-age=0" in out.headers["set-cookie"].lower()
    assert _req(port, ctx, "GET", "/api/machines", headers=jar).status == 401
    assert _first_event(port, ctx, jar)[0] == 401
    # the bearer token alone (scripts): reads without any cookie; a wrong one is 401
    bearer = {"Authorization": "Bearer " + TOKEN}
    assert _req(port, ctx, "GET", "/api/machines", headers=bearer).status == 200
    assert _first_event(port, ctx, bearer)[0] == 200
    assert _req(port, ctx, "GET", "/api/machines",
                headers={"Authorization": "Bearer x" + TOKEN}).status == 401


@pytest.mark.slow
@needs_openssl
def test_plain_http_to_the_tls_port_gets_no_data(https):
    port, _, _ = https
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        c.request("GET", "/api/machines", headers={"Authorization": "Bearer " + TOKEN})
        r = c.getresponse()
        body = r.read()
        assert r.status >= 400 and b"mcu5x" not in body   # uvicorn answers 400 or closes
    except (http.client.HTTPException, ConnectionError, socket.timeout):
        pass
    finally:
        c.close()
    # a TLS client that does not trust the certificate gets no connection at all
    with pytest.raises(ssl.SSLCertVerificationError):
        _req(port, ssl.create_default_context(), "GET", "/api/session")


@pytest.mark.slow
@needs_openssl
@pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is not installed")
def test_browser_shows_the_login_form_then_the_fleet(https, tmp_path, shots):
    port, _, root = https
    b = Browser(tmp_path / "profile", tmp_path / "chromium.log",
                flags=("--ignore-certificate-errors",))
    try:
        page = b.page(390, 844)
        page.goto(f"https://127.0.0.1:{port}/")
        page.wait("!!document.getElementById('login-token')", 15, "the login form")
        form = page.js("""(() => { const f = document.getElementById('login'),
                                  i = document.getElementById('login-token');
            return {label: document.querySelector('label[for=login-token]').textContent,
                    named: f.getAttribute('aria-labelledby'), type: i.type,
                    fits: f.getBoundingClientRect().right <= document.documentElement.clientWidth,
                    scroll: document.documentElement.scrollWidth,
                    width: document.documentElement.clientWidth}; })()""")
        assert form["label"].strip() == "Token" and form["type"] == "password", form
        assert form["named"] == "login-title" and form["fits"] and form["scroll"] <= form["width"], form
        page.screenshot(shots / "login_390.png")
        page.js("document.getElementById('login-token').value = 'wrong-token-000000'; "
                "document.getElementById('login-go').click()")
        page.wait("document.getElementById('login-status').textContent.includes('wrong')", 10,
                  "the wrong token said")
        page.js(f"document.getElementById('login-token').value = {json.dumps(TOKEN)}; "
                "document.getElementById('login-go').click()")
        page.wait("window.__machdr.ready && !!document.querySelector('#fleet tr[data-machine=mcu5x]')",
                  20, "the fleet after login")
        assert page.js("!document.getElementById('login')")
        page.wait("!!document.getElementById('logout')", 10, "the log-out button")
        page.js("document.getElementById('logout').click()")
        page.wait("!!document.getElementById('login-token')", 15, "the login form after logout")
    finally:
        b.close()
