"""The shipped deploy/ configuration, attacked: real daemons (cloud hosting the router, agent) run
the deploy/*.toml files with only their paths and ports changed (tests/pki.py), over TLS with
mutual authentication and the router's access control, with signed recommendations.

Hostile clients: no certificate, plain TCP, another machine's agent (``agent-m2``, a fleet member),
a monitor, and a trusted-identity client that floods the agent with oversized payloads.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest
import zenoh

from machdr.cloud.store import Store
from machdr.shared import topics, zconf, zsecurity

from tests.pki import deploy_copy, make_fleet, needs_openssl
from tests.testkit import BIN, audit_entries, cli, free_port, wait_for

pytestmark = [pytest.mark.slow, needs_openssl]
AXES = ("X", "Y", "Z", "A", "C")   # mcu5x's one sync group: tuned once all five have models
FLEET = {'machine = ["mcu5x"]': 'machine = ["mcu5x", "m2"]'}   # the fleet list, as a user edits it


class Fleet:
    """The cloud and agent daemons of one deployment, and what the tests need to reach them."""

    def __init__(self, d: Path):
        self.d = d
        self.port = free_port()
        self.files = deploy_copy(d, self.port, ("agent", "cloud", "monitor"), **FLEET)
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str) -> None:
        log = open(self.d / f"{name}.log", "ab")
        self.procs[name] = subprocess.Popen([str(BIN / f"machdr-{name}"), "run", "-c", str(self.files[name])],
                                            cwd=self.d, stdout=log, stderr=subprocess.STDOUT)

    def stop(self, name: str) -> None:
        p = self.procs.pop(name)
        p.send_signal(signal.SIGTERM)
        assert p.wait(60) == 0, (self.d / f"{name}.log").read_text()[-2000:]

    def rss_kb(self, name: str) -> int:
        for line in Path(f"/proc/{self.procs[name].pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise AssertionError("no VmRSS")

    @property
    def state(self) -> Path:
        return self.d / "agent-state" / "state"

    def audit(self) -> list:
        return audit_entries(self.state)

    def pending(self) -> list:
        return json.loads(cli("machdr-agent", "pending", "-c", str(self.files["agent"]), "--json").stdout)

    def capture_all(self) -> None:
        for ax in AXES:   # through the running agent (the CLI asks its control socket)
            r = cli("machdr-agent", "capture", "-c", str(self.files["agent"]), "--axis", ax,
                    "--duration-s", "2", "--json", timeout=180)
            assert not json.loads(r.stdout)["aborted"], r.stdout   # published now, or spooled

    def session(self, cn: str, role: str = "agent") -> zenoh.Session:
        """A Zenoh session presenting the fleet certificate ``cn``."""
        tls = self.d / "tls"
        values = {"ROUTER_HOST": "localhost", "ROUTER_PORT": self.port, "CA_CERT": tls / "fleet-ca.pem",
                  f"{role.upper()}_CERT": tls / f"{cn}.pem", f"{role.upper()}_KEY": tls / f"{cn}.key"}
        s = zenoh.open(zsecurity.load_role(role, values))
        wait_for(lambda: list(s.info.routers_zid()), 10, f"{cn}'s link to the router")
        return s

    def store(self) -> Store:
        return Store(self.d / "cloud-data" / "history.db")


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    d = tmp_path_factory.mktemp("deploy")
    make_fleet(d, ["router-cloud", "agent-mcu5x", "agent-m2", "monitor-ops", "cloud"])
    f = Fleet(d)
    try:
        f.start("cloud")
        wait_for(lambda: "machdr-cloud: running" in (d / "cloud.log").read_text(), 30, "the cloud")
        f.start("agent")
        wait_for(lambda: (f.state / "agent.sock").exists(), 30, "the agent's control socket")
        f.capture_all()
        wait_for(f.pending, 120, "the cloud's signed recommendation, pending (manual policy)")
        yield f
    finally:
        for name in list(f.procs):
            f.stop(name)


REC_KEY = topics.recommendation("mcu5x", "XYZAC")


def test_the_shipped_deployment_runs_tls_signed_and_manual(fleet):
    rec = fleet.pending()[0]
    received = [e for e in fleet.audit() if e.action == "received" and e.rec_id == rec["rec_id"]]
    assert received, "the signed recommendation was verified and received"
    log = (fleet.d / "cloud.log").read_text() + (fleet.d / "agent.log").read_text()
    assert "INSECURE" not in log and "unsigned" not in log
    # plain TCP, and TLS without a fleet certificate: no session at all
    with pytest.raises(zconf.ZenohError):
        with zconf.session("client", connect=[f"tcp/127.0.0.1:{fleet.port}"], connect_timeout_ms=1500):
            pass
    anon = zconf.config("client", connect=[f"tls/localhost:{fleet.port}"], connect_timeout_ms=1500)
    anon.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(fleet.d / "tls/fleet-ca.pem")}))
    with pytest.raises(zconf.ZenohError):
        with zconf.opened(anon, "anonymous TLS session"):
            pass


def test_another_participants_recommendation_never_reaches_the_agent(fleet):
    rec = fleet.pending()[0]
    ids, before = [p["rec_id"] for p in fleet.pending()], len(fleet.audit())
    forged = json.dumps({**json.loads(json.dumps(rec)), "rec_id": "forged", "seq": 10**6}).encode()
    with fleet.session("agent-m2") as m2, fleet.session("monitor-ops", "monitor") as mon:
        seen = mon.declare_subscriber("machdr/m2/status")
        for s in (m2, mon):
            s.put(REC_KEY, forged)
            s.put(REC_KEY, b"\x00garbage")
        def proof():   # m2's allowed put arrives, so its link works and the refusals are the ACL's
            m2.put("machdr/m2/status", b"proof the link works")
            return seen.try_recv()
        wait_for(proof, 5, "m2's own status at the monitor", every_s=0.3)
        time.sleep(1.0)
    assert len(fleet.audit()) == before, [e.reason for e in fleet.audit()[before:]]
    assert [p["rec_id"] for p in fleet.pending()] == ids


def test_another_machines_capture_is_not_stored(fleet, tmp_path):
    st = fleet.store()
    try:
        before = len(st.captures("mcu5x"))
    finally:
        st.close()
    # agent m2 (a fleet member) runs a one-shot capture claiming to be mcu5x
    evil = deploy_copy(tmp_path, fleet.port, ("agent",), creds=fleet.d, **{"agent-mcu5x.": "agent-m2."})
    r = cli("machdr-agent", "capture", "-c", str(evil["agent"]), "--axis", "X", "--duration-s", "1",
            "--json", timeout=120, check=False)
    out = json.loads(r.stdout)
    assert out["published"] is False and "pending" in out["upload"], out
    st = fleet.store()
    try:
        assert len(st.captures("mcu5x")) == before
    finally:
        st.close()


def _payload_refusals(fleet) -> list:
    """The agent's refusals of a recommendation's payload (the fixture's own recommendations may
    still be arriving when a test starts: they are not counted)."""
    return [e for e in fleet.audit() if e.action == "refused" and "recommendation payload of" in e.reason]


def test_oversized_payloads_are_dropped_before_parsing(fleet):
    before, rss0 = len(_payload_refusals(fleet)), fleet.rss_kb("agent")
    with fleet.session("cloud", "monitor") as c:   # even the cloud's identity cannot flood the agent
        for size in (50 << 20, 10 << 20):          # dropped by the router's cap, then by the agent's
            c.put(REC_KEY, b"\x00" * size, congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(2.0)
        assert fleet.rss_kb("agent") - rss0 < 8 << 10, "the agent's memory grew"
        assert len(_payload_refusals(fleet)) == before   # dropped in the transport: nothing was read
        c.put(REC_KEY, b"{" * (300 << 10))   # under the transport cap, over the kind's
        wait_for(lambda: len(_payload_refusals(fleet)) > before, 10, "the agent's refusal")
    (e,) = _payload_refusals(fleet)[before:]
    assert e.action == "refused" and "recommendation payload of 307200 bytes" in e.reason
    assert "exceeds its cap of 262144 bytes" in e.reason and fleet.pending()


def test_monitor_history_and_dashboard_work_over_tls_with_role_files(fleet):
    mon = str(fleet.files["monitor"])
    snap = json.loads(cli("machdr-cloud", "monitor", "--config", mon, "--json", "--duration-s", "3").stdout)
    assert snap["machines"]["mcu5x"]["alive"] is True
    events = json.loads(cli("machdr-cloud", "history", "mcu5x", "--config", mon, "--json").stdout)
    assert {e["kind"] for e in events} >= {"capture", "recommendation"}
    port = free_port()
    dash = deploy_copy(fleet.d / "dash", fleet.port, ("dashboard",), creds=fleet.d,
                       **{"port = 8787": f"port = {port}",
                          "/var/lib/machdr-cloud": str(fleet.d / "cloud-data")})
    p = subprocess.Popen([str(BIN / "machdr-cloud"), "dashboard", "-c", str(dash["dashboard"])],
                         stdout=open(fleet.d / "dashboard.log", "ab"), stderr=subprocess.STDOUT)
    try:
        def machines():
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/machines", timeout=2) as r:
                rows = json.loads(r.read())
            return [m for m in rows if m["machine_id"] == "mcu5x" and m["alive_source"] == "live"]
        (row,) = wait_for(machines, 30, "the dashboard's live view of mcu5x", tolerate=(OSError,))
        assert row["alive"] is True
    finally:
        p.send_signal(signal.SIGTERM)
        assert p.wait(30) == 0


def test_one_shot_capture_publishes_over_tls(fleet, tmp_path):
    one = deploy_copy(tmp_path, fleet.port, ("agent",), creds=fleet.d)   # no daemon owns its state
    r = cli("machdr-agent", "capture", "-c", str(one["agent"]), "--axis", "Y", "--duration-s", "1",
            "--json", timeout=120)
    out = json.loads(r.stdout)
    assert out["published"] is True and "acknowledged" in out["upload"], out


def test_after_the_cloud_loses_its_history_the_next_recommendation_is_accepted(fleet):
    old = {p["rec_id"] for p in fleet.pending()}
    fleet.stop("cloud")
    shutil.rmtree(fleet.d / "cloud-data")
    fleet.start("cloud")
    fleet.capture_all()
    new = wait_for(lambda: [p for p in fleet.pending() if p["rec_id"] not in old], 120,
                   "a recommendation of the new history")
    assert new[0]["seq"] == 1
    assert not [e for e in fleet.audit() if e.action == "refused" and "stale" in (e.reason or "")]
