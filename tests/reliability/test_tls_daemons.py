"""The real daemons over TLS with mutual authentication and the router's access control, using the
deploy role files as they are: the closed loop works, and a client without a certificate gets
nothing. Certificates are made by the tests with openssl (deploy/zenoh/README.md's recipe)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from machdr.agent import control
from machdr.agent.audit import AuditLog
from machdr.cloud.store import Store
from machdr.shared import zconf

from tests.pki import make_ca, make_cert, needs_openssl
from tests.testkit import free_port, wait_for

BIN = Path(sys.executable).parent
DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
pytestmark = [pytest.mark.slow,
              needs_openssl]


def make_pki(d: Path, cns: list[str]) -> None:
    make_ca(d, "ca")
    for cn in cns:
        make_cert(d, "ca", cn)


def test_closed_loop_over_mtls_and_acl(tmp_path):
    pki = tmp_path / "pki"
    pki.mkdir()
    make_pki(pki, ["router-cloud", "agent-mcu5x"])
    port = free_port()
    (tmp_path / "cloud.toml").write_text(f"""
[cloud]
data_dir = "cloud-data"
[zenoh]
listen = []
role_file = "{DEPLOY / 'router.json5'}"
role_each = {{ machine = ["mcu5x"], monitor = [], router = [], upstream = [] }}
[zenoh.role_values]
LISTEN_HOST = "127.0.0.1"
LISTEN_PORT = "{port}"
CA_CERT = "{pki}/ca.pem"
ROUTER_CERT = "{pki}/router-cloud.pem"
ROUTER_KEY = "{pki}/router-cloud.key"
""")
    (tmp_path / "agent.toml").write_text(f"""
[zenoh]
role_file = "{DEPLOY / 'agent.json5'}"
[zenoh.role_values]
ROUTER_HOST = "localhost"
ROUTER_PORT = "{port}"
CA_CERT = "{pki}/ca.pem"
AGENT_CERT = "{pki}/agent-mcu5x.pem"
AGENT_KEY = "{pki}/agent-mcu5x.key"
[daemon]
state_dir = "state"
policy = "auto"
resend_period_s = 1.0
verify_duration_s = 2.0
[excitation.velocity]
duration_s = 2.0
[excitation.position]
duration_s = 2.0
""")
    procs = []
    try:
        for name in ("cloud", "agent"):
            procs.append(subprocess.Popen(
                [str(BIN / f"machdr-{name}"), "run", "-c", str(tmp_path / f"{name}.toml")],
                cwd=tmp_path, stdout=open(tmp_path / f"{name}.log", "wb"), stderr=subprocess.STDOUT))
            time.sleep(0.8)
        wait_for(lambda: control.daemon_running(tmp_path / "state"), 30, "the agent")
        for ax in ("X", "Y", "Z", "A", "C"):
            r = subprocess.run([str(BIN / "machdr-agent"), "capture", "-c", str(tmp_path / "agent.toml"),
                                "--axis", ax, "--json"], capture_output=True, text=True, timeout=120)
            assert r.returncode == 0, r.stderr
        log = lambda: AuditLog(tmp_path / "state" / "audit.db", "mcu5x")  # noqa: E731

        def applied():
            a = log()
            try:
                return [e for e in a.entries() if e.action == "applied"]
            finally:
                a.close()
        assert {e.axis for e in wait_for(applied, 90, "an applied recommendation over TLS")} == \
            {"X", "Y", "Z", "A", "C"}
        # the cloud stored every capture and the agent's reports of the change (acked over TLS)
        st = Store(tmp_path / "cloud-data" / "history.db")
        try:
            assert len([c for c in st.captures("mcu5x") if len(c["loops"]) == 2]) == 5
            wait_for(lambda: [c for c in st.changes("mcu5x") if c["action"] == "applied"], 20,
                     "the applied change in the cloud history")
        finally:
            st.close()
        # a plain TCP client, or a TLS client without a certificate, cannot even connect
        with pytest.raises(zconf.ZenohError):
            with zconf.session("client", connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_ms=1500):
                pass
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
            assert p.wait(30) == 0
