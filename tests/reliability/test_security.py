"""Security: TLS with mutual authentication and per-role access control.

Zenoh runs for real on 127.0.0.1 (multicast scouting off, routers in-process, the hostile clients
in a separate process) with the role configs of deploy/zenoh/*.json5, of which only placeholders
(ports, certificate paths) and the fleet lists are filled in. Certificates are made with
``openssl`` by the commands of deploy/zenoh/README.md. Signed envelopes: test_signing.py.
"""


import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from machdr.shared import zconf, zsecurity
from machdr.shared.errors import MachdrError

from tests.pki import make_ca, make_cert
from tests.testkit import free_port


pytestmark = pytest.mark.slow

ROUTE_S = 0.4  # time for declarations and data to cross the router
FLEET = {"upstream": [], "machine": ["m1", "m2"], "monitor": ["ops"], "router": ["site1"]}


# --- certificates (the README's openssl recipe) --------------------------------------------------

@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("pki")
    make_ca(d, "fleet-ca")
    make_ca(d, "other-ca")
    for cn in ("router-cloud", "router-site1", "cloud", "agent-m1", "agent-m2", "monitor-ops"):
        make_cert(d, "fleet-ca", cn)
    make_cert(d, "other-ca", "agent-m1-forged")  # right name, wrong CA
    return d


# --- role configs ----------------------------------------------------------------------------------

def router_config(pki: Path, port: int, name: str = "cloud", **each) -> zenoh.Config:
    lists = {**FLEET, **each}
    return zsecurity.load_role("router", {
        "LISTEN_HOST": "127.0.0.1", "LISTEN_PORT": port, "CA_CERT": pki / "fleet-ca.pem",
        "ROUTER_CERT": pki / f"router-{name}.pem", "ROUTER_KEY": pki / f"router-{name}.key"}, lists)


def agent_config(pki: Path, port: int, machine: str, ca: str = "fleet-ca", cert: str | None = None):
    cert = cert or f"agent-{machine}"
    return zsecurity.load_role("agent", {
        "ROUTER_HOST": "localhost", "ROUTER_PORT": port, "CA_CERT": pki / f"{ca}.pem",
        "AGENT_CERT": pki / f"{cert}.pem", "AGENT_KEY": pki / f"{cert}.key"})


def monitor_config(pki: Path, port: int, name: str = "ops"):
    return zsecurity.load_role("monitor", {
        "ROUTER_HOST": "localhost", "ROUTER_PORT": port, "CA_CERT": pki / "fleet-ca.pem",
        "MONITOR_CERT": pki / f"monitor-{name}.pem", "MONITOR_KEY": pki / f"monitor-{name}.key"})


def drain(sub) -> list[tuple[str, bytes]]:
    out = []
    while (s := sub.try_recv()) is not None:
        out.append((str(s.key_expr), s.payload.to_bytes()))
    return out


class Sessions:
    """Opened sessions, closed in reverse order whatever happens."""

    def __init__(self):
        self.opened: list[zenoh.Session] = []

    def open(self, config: zenoh.Config) -> zenoh.Session:
        s = zenoh.open(config)
        self.opened.append(s)
        return s

    def close(self) -> None:
        for s in reversed(self.opened):
            try:
                s.close()
            except Exception:
                pass


@pytest.fixture
def sessions():
    ss = Sessions()
    try:
        yield ss
    finally:
        ss.close()


# --- 0. the role files ------------------------------------------------------------------------------

def test_role_files_resolve_and_refuse_mistakes(pki, tmp_path):
    cfg = router_config(pki, 7447)
    acl = json.loads(cfg.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    cns = {cn for s in acl["subjects"] for cn in s["cert_common_names"]}
    assert cns == {"cloud", "router-site1", "monitor-ops", "agent-m1", "agent-m2"}
    tls = json.loads(cfg.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and json.loads(cfg.get_json("transport/link/protocols")) == ["tls"]

    agent = agent_config(pki, 7447, "m1")
    assert json.loads(agent.get_json("listen/endpoints")) == []  # nobody can dial into an agent
    assert json.loads(agent.get_json("connect/endpoints")) == ["tls/localhost:7447"]

    with pytest.raises(zsecurity.SecurityConfigError, match=r"no value for placeholder.*\$\{AGENT_KEY\}"):
        zsecurity.load_role("agent", {"ROUTER_HOST": "h", "ROUTER_PORT": 1, "CA_CERT": "x", "AGENT_CERT": "y"})
    with pytest.raises(zsecurity.SecurityConfigError, match="unknown placeholder.*ROUTER_PROT"):
        zsecurity.render_role(zsecurity.role_path("monitor"), {
            "ROUTER_HOST": "h", "ROUTER_PORT": 1, "ROUTER_PROT": 1, "CA_CERT": "x",
            "MONITOR_CERT": "y", "MONITOR_KEY": "z"})
    with pytest.raises(zsecurity.SecurityConfigError, match="no list given for '// @each machine'"):
        zsecurity.render_role(zsecurity.role_path("router"), {}, {"upstream": []})
    with pytest.raises(MachdrError, match="cannot be used in a Zenoh key"):
        router_config(pki, 7447, machine=["m1/**"])
    with pytest.raises(zsecurity.SecurityConfigError, match="no such file"):
        agent_config(pki, 7447, "m9")
    bad = tmp_path / "typo.json5"
    bad.write_text('{ mode: "client", tranport: {} }')
    with pytest.raises(zsecurity.SecurityConfigError, match="unknown field `tranport`"):
        zsecurity.load_role(bad, {})
    wide = tmp_path / "wide.json5"
    wide.write_text('{ mode: "router", access_control: { enabled: true, default_permission: "deny",'
                    ' rules: [], subjects: [{ id: "anyone" }], policies: [] } }')
    with pytest.raises(zsecurity.SecurityConfigError, match="would match every link"):
        zsecurity.load_role(wide, {})
    wide.write_text(wide.read_text().replace('id: "anyone"', 'id: "anyone", cert_common_names: []'))
    with pytest.raises(zsecurity.SecurityConfigError, match="Given collection was empty"):
        zsecurity.load_role(wide, {})  # Zenoh itself refuses an empty list
    # add_access_control takes the same section as a dict; Zenoh refuses unknown message kinds.
    c = zsecurity.add_access_control(zconf.config("router"), acl)
    assert json.loads(c.get_json("access_control")) == acl
    typo = {**acl, "rules": [{**acl["rules"][0], "messages": ["publish"]}]}
    with pytest.raises(zsecurity.SecurityConfigError, match="access_control: .*publish"):
        zsecurity.add_access_control(zconf.config("router"), typo)
    # What may be logged or put in MCAP metadata about a session names files, not contents.
    s = json.dumps(zsecurity.summary(cfg))
    assert "connect_private_key" in s and str(pki) not in s and "BEGIN" not in s


# --- 1. TLS with mutual authentication ------------------------------------------------------------

def test_mtls_admits_fleet_certificates_and_refuses_others(pki, sessions):
    port = free_port()
    router = sessions.open(router_config(pki, port))
    agent = sessions.open(agent_config(pki, port, "m1"))
    monitor = sessions.open(monitor_config(pki, port))
    sub = monitor.declare_subscriber("machdr/**")
    time.sleep(ROUTE_S)
    agent.put("machdr/m1/status", b"idle")
    time.sleep(ROUTE_S)
    assert drain(sub) == [("machdr/m1/status", b"idle")]

    def client(tls: dict, mode: str = "client") -> zenoh.Config:
        c = zconf.config(mode, connect=[f"tls/localhost:{port}"], connect_timeout_ms=500)
        c.insert_json5("listen/endpoints", "[]")
        c.insert_json5("transport/link/tls", json.dumps(tls))
        return c

    ca = str(pki / "fleet-ca.pem")
    no_cert = {"root_ca_certificate": ca}
    forged = {"root_ca_certificate": ca, "enable_mtls": True,
              "connect_certificate": str(pki / "agent-m1-forged.pem"),
              "connect_private_key": str(pki / "agent-m1-forged.key")}
    # A client's certificate is sent only with enable_mtls on its own side as well.
    unsent = {**forged, "enable_mtls": False, "connect_certificate": str(pki / "agent-m1.pem"),
              "connect_private_key": str(pki / "agent-m1.key")}
    for name, tls in (("no certificate", no_cert), ("other CA", forged), ("cert not sent", unsent)):
        # A client session fails to open: the router ends the TLS handshake.
        t0 = time.monotonic()
        with pytest.raises(zenoh.ZError, match="Unable to connect to any of"):
            zenoh.open(client(tls))
        assert time.monotonic() - t0 < 2, name
        # A peer (how daemons connect) opens anyway, but has no router and its data goes nowhere.
        peer = sessions.open(client(tls, "peer"))
        peer.put("machdr/m1/status", f"from {name}".encode())
        time.sleep(0.2)
        assert list(peer.info.routers_zid()) == [], name
    time.sleep(ROUTE_S)
    assert drain(sub) == []
    sub.undeclare()
    assert router.info.zid()  # the router stayed up throughout


# --- 2. access control per role --------------------------------------------------------------------

HOSTILE = r"""
import json, sys, time, zenoh
from machdr.shared import zsecurity
a = json.loads(sys.argv[1])
base = {"ROUTER_HOST": "localhost", "ROUTER_PORT": a["port"], "CA_CERT": a["pki"] + "/fleet-ca.pem"}
mon = zenoh.open(zsecurity.load_role("monitor", {**base, "MONITOR_CERT": a["pki"] + "/monitor-ops.pem",
                                                 "MONITOR_KEY": a["pki"] + "/monitor-ops.key"}))
m2 = zenoh.open(zsecurity.load_role("agent", {**base, "AGENT_CERT": a["pki"] + "/agent-m2.pem",
                                              "AGENT_KEY": a["pki"] + "/agent-m2.key"}))
try:
    tok = m2.liveliness().declare_token("machdr/alive/m1")         # impersonates m1's presence
    qbl = mon.declare_queryable("machdr/svc/m1/gains")               # monitors may not serve
    time.sleep(0.4)
    mon.put("machdr/m1/recommendation/XY", b"monitor-rec")
    m2.put("machdr/m1/recommendation/XY", b"m2-rec")
    m2.put("machdr/m1/status", b"m2-as-m1")
    m2.put("machdr/m1/ack/capture/c1", b"m2-ack")
    mon.put("machdr/m2/status", b"monitor-as-m2")
    mon.delete("machdr/m1/status")
    m2.put("machdr/m2/status", b"m2-own")                            # allowed: proves the link works
    mon.get("machdr/svc/m2/gains", timeout=0.3)                      # allowed for a monitor
    time.sleep(0.6)
    print("done", flush=True)
finally:
    m2.close(); mon.close()
"""


def test_acl_only_the_cloud_recommends_and_agents_publish_only_their_own_keys(pki, sessions):
    port = free_port()
    cloud = sessions.open(router_config(pki, port))     # machdr-cloud hosts the router in-process
    seen_by_cloud = cloud.declare_subscriber("machdr/**")
    svc = cloud.declare_queryable("machdr/svc/*/gains")
    m1 = sessions.open(agent_config(pki, port, "m1"))
    recs = m1.declare_subscriber("machdr/m1/recommendation/**")
    acks = m1.declare_subscriber("machdr/m1/ack/capture/*")
    monitor = sessions.open(monitor_config(pki, port))
    seen_by_monitor = monitor.declare_subscriber("machdr/**")
    alive = monitor.liveliness().declare_subscriber("machdr/alive/**", history=True)
    m1_token = m1.liveliness().declare_token("machdr/alive/m1")
    # A cloud in its own process connects with the "cloud" certificate (add_tls on a plain config).
    remote_cloud = sessions.open(zsecurity.add_tls(
        zconf.config("client", connect=[f"tls/localhost:{port}"], connect_timeout_ms=3000),
        pki / "fleet-ca.pem", pki / "cloud.pem", pki / "cloud.key"))
    time.sleep(ROUTE_S)

    proc = subprocess.run([sys.executable, "-c", HOSTILE, json.dumps({"port": port, "pki": str(pki)})],
                          capture_output=True, text=True, timeout=20)
    assert proc.stdout.strip() == "done", proc.stderr[-2000:]
    queries = []
    while (q := svc.try_recv()) is not None:
        queries.append(str(q.key_expr))
        q.drop()
    m1.put("machdr/m1/recommendation/XY", b"m1-self-rec")  # an agent may not recommend, even to itself
    m1.put("machdr/m1/status", b"m1-status")
    cloud.put("machdr/m1/recommendation/XY", b"cloud-rec")
    remote_cloud.put("machdr/m1/recommendation/XY", b"remote-cloud-rec")
    remote_cloud.put("machdr/m1/ack/capture/c1", b"cloud-ack")
    time.sleep(ROUTE_S)

    # Only the cloud's recommendations and acks reach the agent; the agent's own put arrives only
    # in its own session (Zenoh delivers locally before routing; the router never forwards it).
    assert sorted(drain(recs)) == [("machdr/m1/recommendation/XY", b"cloud-rec"),
                                   ("machdr/m1/recommendation/XY", b"m1-self-rec"),
                                   ("machdr/m1/recommendation/XY", b"remote-cloud-rec")]
    assert drain(acks) == [("machdr/m1/ack/capture/c1", b"cloud-ack")]
    by_cloud = drain(seen_by_cloud)
    assert ("machdr/m2/status", b"m2-own") in by_cloud and ("machdr/m1/status", b"m1-status") in by_cloud
    allowed = {b"m2-own", b"m1-status", b"cloud-rec", b"remote-cloud-rec", b"cloud-ack"}
    assert {p for _, p in by_cloud} == allowed
    assert {p for _, p in drain(seen_by_monitor)} == allowed
    assert queries == ["machdr/svc/m2/gains"]  # the monitor's query arrived
    # Liveliness: m1's token is seen, m2's impersonation was never forwarded.
    tokens = [(str(s.key_expr), s.kind) for s in iter(alive.try_recv, None)]
    assert tokens == [("machdr/alive/m1", zenoh.SampleKind.PUT)]
    # A query from the cloud does not reach the monitor's queryable.
    assert [r for r in cloud.get("machdr/svc/m1/gains", timeout=0.3) if r.ok] == []
    m1_token.undeclare()
    for s in (seen_by_cloud, svc, recs, acks, seen_by_monitor, alive):
        s.undeclare()


def test_acl_keeps_monitoring_history_working(pki, sessions):
    """The monitoring stream's advanced pub/sub (cache, late joiner history) passes the ACL."""
    import zenoh.ext as zx
    port = free_port()
    sessions.open(router_config(pki, port))
    m1 = sessions.open(agent_config(pki, port, "m1"))
    pub = zx.declare_advanced_publisher(
        m1, "machdr/m1/monitor/Y", cache=zx.CacheConfig(max_samples=100),
        sample_miss_detection=zx.MissDetectionConfig(heartbeat=0.5, sporadic_heartbeat=None),
        publisher_detection=True)
    time.sleep(0.2)
    for i in range(10):
        pub.put(f"{i}".encode())
    monitor = sessions.open(monitor_config(pki, port))
    got: list[bytes] = []
    sub = zx.declare_advanced_subscriber(
        monitor, "machdr/m1/monitor/*", lambda s: got.append(s.payload.to_bytes()),
        history=zx.HistoryConfig(detect_late_publishers=True, max_samples=100),
        recovery=zx.RecoveryConfig(heartbeat=True, periodic_queries=None), subscriber_detection=False)
    try:
        deadline = time.monotonic() + 2
        while len(got) < 10 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert got == [f"{i}".encode() for i in range(10)]
    finally:
        sub.undeclare()
        pub.undeclare()


def test_fleet_of_two_routers_enforces_the_acl_at_the_edge(pki, sessions):
    """A site router (agents connect there) linked upstream to the cloud's router."""
    cloud_port, site_port = free_port(), free_port()
    # Each router names the other's certificate CN (router-<name>): on the site router the link
    # upstream is identified by the cloud router's certificate.
    routers = ["cloud", "site1"]
    cloud = sessions.open(router_config(pki, cloud_port, router=routers))
    seen = cloud.declare_subscriber("machdr/**")
    sessions.open(router_config(pki, site_port, name="site1", upstream=[f"localhost:{cloud_port}"],
                                router=routers))
    m1 = sessions.open(agent_config(pki, site_port, "m1"))
    m2 = sessions.open(agent_config(pki, site_port, "m2"))
    recs = m1.declare_subscriber("machdr/m1/recommendation/**")
    time.sleep(0.8)  # two hops of declarations
    m1.put("machdr/m1/status", b"m1-via-site")
    m2.put("machdr/m1/status", b"m2-as-m1-via-site")
    m2.put("machdr/m1/recommendation/XY", b"m2-rec-via-site")
    cloud.put("machdr/m1/recommendation/XY", b"cloud-rec-via-site")
    time.sleep(ROUTE_S)
    # (the cloud's own put is delivered to its own subscriber locally, as in any session)
    assert sorted(p for _, p in drain(seen)) == [b"cloud-rec-via-site", b"m1-via-site"]
    assert drain(recs) == [("machdr/m1/recommendation/XY", b"cloud-rec-via-site")]
    seen.undeclare()
    recs.undeclare()
