"""The dashboard's test system with real processes on 127.0.0.1: an in-process Zenoh router, the
cloud daemon serving its dashboard, and `machdr-agent run` on the simulated mcu5x with the manual
policy (so a recommendation waits as pending until someone approves it) and its verification
after apply on (a 2 s position sweep per axis, compared with the prediction).

The cloud is `machdr-cloud run` with `[http] enabled = true`.
"""

from __future__ import annotations

import http.client
import json
import signal
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

from machdr.agent import control

from tests import testkit
from tests.testkit import free_port

BIN = Path(sys.executable).parent
HERE = Path(__file__).parent
TOKEN = "dashboard-test-token-0123456789"
MAX_BODY = 4096
AXES = ("X", "Y", "Z", "A", "C")


def wait_for(pred, timeout_s: float, what: str, every_s: float = 0.2):
    """:func:`testkit.wait_for`, with a dashboard that does not answer yet counting as "not yet"."""
    return testkit.wait_for(pred, timeout_s, what, every_s,
                            tolerate=(OSError, ValueError, http.client.HTTPException))


class Response:
    def __init__(self, status: int, headers: dict, body: bytes):
        self.status, self.headers, self.body = status, headers, body

    def json(self):
        return json.loads(self.body)

    def __repr__(self):
        return f"<{self.status} {self.body[:300]!r}>"


class System:
    def __init__(self, root: Path, endpoint: str):
        self.root, self.endpoint = root, endpoint
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.state = root / "state"
        self.data = root / "cloud-data"
        self.cloud_toml, self.agent_toml = root / "cloud.toml", root / "agent.toml"
        doc = testkit.cloud_doc(endpoint)
        doc["http"] = {"enabled": True, "host": "127.0.0.1", "port": self.port, "token": TOKEN,
                       "max_request_bytes": MAX_BODY}
        self.cloud_toml.write_text(testkit.toml_text(doc))
        self.agent_toml.write_text(testkit.toml_text(testkit.agent_doc(
            endpoint, policy="manual", monitor_block_s=0.05, verify=True, verify_duration_s=2.0)))
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str) -> None:
        args = {"cloud": ["machdr-cloud", "run", "-c", str(self.cloud_toml)],
                "agent": ["machdr-agent", "run", "-c", str(self.agent_toml)]}[name]
        self.procs[name] = testkit.spawn(self.root, name, *args)

    def stop(self, name: str) -> int:
        p = self.procs.pop(name)
        p.send_signal(signal.SIGTERM)
        return p.wait(timeout=30)

    def log(self, name: str) -> str:
        return (self.root / f"{name}.log").read_text(errors="replace")

    # --- HTTP -----------------------------------------------------------------------------------
    def request(self, method: str, path: str, body=None, headers: dict | None = None,
                token: str | None = None, timeout_s: float = 120.0, chunked: bool = False) -> Response:
        h = dict(headers or {})
        if token is not None:
            h["Authorization"] = f"Bearer {token}"
        if isinstance(body, (dict, list)):
            body = json.dumps(body).encode()
            h.setdefault("Content-Type", "application/json")
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=timeout_s)
        try:
            if chunked:
                data = body
                h["Transfer-Encoding"] = "chunked"
                conn.request(method, path, body=(data[i:i + 1024] for i in range(0, len(data), 1024)),
                             headers=h, encode_chunked=True)
            else:
                conn.request(method, path, body=body, headers=h)
            r = conn.getresponse()
            return Response(r.status, {k.lower(): v for k, v in r.getheaders()}, r.read())
        finally:
            conn.close()

    def get(self, path: str, **kw) -> Response:
        return self.request("GET", path, **kw)

    def post(self, path: str, body=None, **kw) -> Response:
        return self.request("POST", path, body, **kw)

    def api(self, path: str):
        r = self.get(path)
        assert r.status == 200, (path, r)
        return r.json()

    # --- the agent's side -------------------------------------------------------------------------
    def audit(self) -> list:
        return testkit.audit_entries(self.state)

    def gains(self) -> dict:
        return control.request(self.state, "status")["gains"]

    def pending(self) -> list[str]:
        return control.request(self.state, "status").get("pending") or []

    def capture(self, axis: str, who: str) -> None:
        """Capture one axis through the dashboard's API (the agent publishes it to the cloud)."""
        def post():
            r = self.post("/api/machines/mcu5x/capture", {"axis": axis, "who": who}, token=TOKEN)
            # No reply at all: just after start the agent's liveliness token can reach the cloud
            # before its request queryables do. Nothing was done, so asking again is safe.
            if r.status == 504 and "no running agent" in r.json()["detail"]:
                return None
            return r
        r = wait_for(post, 20, f"the agent to take a capture of {axis}")
        assert r.status == 200, r
        assert r.json()["agent"]["published"], r.json()

    def ensure_pending(self) -> str:
        """The id of a recommendation pending on the agent and approvable on the dashboard (the
        newest, computed from the gains the axes have): the one waiting, or, when a test has
        approved it (an older one left pending is stale then), a new one, so that no test
        depends on running before the one that approves. One axis captured again gives one new
        model, and the cloud tunes the sync group (every axis) once more: one new recommendation."""
        if self.approvable() is None:
            self.capture("X", "fixture")
        return self.wait_pending()

    def approvable(self) -> str | None:
        if not self.pending():
            return None
        recs = self.api("/api/machines/mcu5x/tuning")["recommendations"]
        return next((r["rec_id"] for r in recs if r["approvable"]), None)

    def supersede(self) -> tuple[str, str]:
        """(older, newer): a recommendation pending, then a newer one for the same group (one
        axis captured again), both pending on the agent: the older is superseded."""
        old = self.ensure_pending()
        seen = set(self.pending())
        self.capture("X", "fixture")
        new = wait_for(lambda: sorted(set(self.pending()) - seen), 90,
                       "a newer pending recommendation on the agent")[-1]
        wait_for(lambda: self.approvable() == new, 30, f"the dashboard to offer {new} for approval")
        return old, new

    def wait_pending(self) -> str:
        """Wait until a recommendation is pending on the agent, the dashboard shows what the
        agent has pending, and one of them is approvable (the newest); its id."""
        want = wait_for(lambda: self.pending(), 90, "a pending recommendation on the agent")
        wait_for(lambda: sorted(self.api("/api/machines/mcu5x")["pending"]) == sorted(want), 30,
                 f"the dashboard to show {want} pending")
        return wait_for(self.approvable, 30, "an approvable recommendation on the dashboard")


@contextmanager
def serve_history(root: Path, data_dir: Path, token: str):
    """`machdr-cloud dashboard` serving the history in ``data_dir`` (no Zenoh, no live agent);
    yields a :class:`System` to ask it; SIGTERM at the end must exit it with 0."""
    toml = root / "dash.toml"
    port = free_port()
    toml.write_text(f'[cloud]\ndata_dir = "{data_dir}"\n[http]\nport = {port}\ntoken = "{token}"\n')
    log = open(root / "dash.log", "wb")
    p = subprocess.Popen([str(BIN / "machdr-cloud"), "dashboard", "-c", str(toml)],
                         stdout=log, stderr=subprocess.STDOUT)
    s = System.__new__(System)
    s.port, s.base = port, f"http://127.0.0.1:{port}"
    try:
        wait_for(lambda: s.get("/api/health").status == 200, 30, "the dashboard")
        yield s
    finally:
        p.send_signal(signal.SIGTERM)
        assert p.wait(30) == 0, (root / "dash.log").read_text()[-2000:]
        log.close()


def bring_up(root: Path, endpoint: str) -> System:
    """Start both daemons, capture every axis through the dashboard's API, and wait until the
    resulting recommendation is pending on the agent."""
    s = System(root, endpoint)
    s.start("cloud")
    s.start("agent")
    wait_for(lambda: s.get("/api/health").status == 200, 30, "the dashboard to answer")
    wait_for(lambda: control.daemon_running(s.state), 30, "the agent's control socket")
    wait_for(lambda: any(m["machine_id"] == "mcu5x" and m["alive"] and m["alive_source"] == "live"
                         for m in s.api("/api/machines")), 30, "mcu5x alive on the fleet page")
    for axis in AXES:   # the group is tuned once, when its last axis has a model
        s.capture(axis, "setup")
    s.wait_pending()
    return s
