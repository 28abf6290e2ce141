"""The fleet end to end with real processes: two connected routers, one ingest, two workers and
one monitor (`machdr-cloud run --role ...`) on a PostgreSQL history, and an agent.

The agent, ingest and monitor list both routers and join A (started while B is not up yet);
both workers join router B only. A capture on the agent is stored by ingest, tuned by a worker through the mesh,
applied by the agent and reported back; then router A is killed, the agent fails over to B and
a second axis goes the same way through B alone.
"""

from __future__ import annotations

import json
import signal
import socket

import pytest

from machdr.agent import control
from machdr.cloud.store import Store

from tests.cloud.fleet.fleetkit import Fleet
from tests.testkit import agent_doc, audit_entries, cli, free_port, spawn, toml_text, wait_for

pytestmark = pytest.mark.slow


def _listening(endpoint: str) -> bool:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    try:
        socket.create_connection((host, int(port)), timeout=0.5).close()
        return True
    except OSError:
        return False


def _applied(state, axis):
    return [e for e in audit_entries(state) if e.action == "applied" and e.axis == axis]


def test_two_routers_one_ingest_two_workers_one_monitor_on_postgresql(tmp_path, pg_url):
    a, b = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    fleet = Fleet(tmp_path, pg_url)
    agent_toml, state = tmp_path / "agent.toml", tmp_path / "state"
    doc = agent_doc(a, duration_s=2.0, verify_duration_s=1.0)
    doc["agent"]["machine"] = str(tmp_path / "mcu5x-ungrouped.toml")
    doc["zenoh"]["connect"] = [a, b]
    agent_toml.write_text(toml_text(doc))
    store = Store(pg_url)
    try:
        fleet.start("router-a", "router", listen=[a])
        wait_for(lambda: _listening(a), 30, "router A")
        fleet.start("ingest", "ingest", connect=[a, b])
        fleet.start("monitor", "monitor", connect=[a, b], monitor={"machines": ["mcu5x"]})
        fleet.procs["agent"] = spawn(tmp_path, "agent", "machdr-agent", "run", "-c", str(agent_toml))
        wait_for(lambda: all("session open" in fleet.log(n) for n in ("ingest", "monitor", "agent")),
                 30, "ingest, monitor and agent on router A")
        fleet.start("router-b", "router", listen=[b], connect=[a])
        wait_for(lambda: _listening(b), 30, "router B")
        for w in ("worker-1", "worker-2"):
            fleet.start(w, "worker", connect=[b])
        wait_for(lambda: control.daemon_running(state), 30, "the agent's control socket")
        wait_for(lambda: [m for m in store.machines() if m["alive"]], 30, "the monitor seeing the agent alive")

        # 1. through the mesh: the agent on router A, the workers on router B
        out = json.loads(cli("machdr-agent", "capture", "-c", str(agent_toml), "--axis", "X", "--json").stdout)
        assert out["published"] and not out["aborted"]
        wait_for(lambda: _applied(state, "X"), 90, "X's recommendation applied")
        recs = store.recommendations("mcu5x")
        assert [r["group"] for r in recs] == [["X"]] and recs[0]["seq"] == 1
        job = next(j for j in store.jobs() if out["capture_id"] in j["job_id"])
        assert job["state"] == "done" and job["claimed_by"].endswith(":worker")
        wait_for(lambda: [c for c in store.changes("mcu5x") if c["action"] == "applied"], 30,
                 "the agent's report stored by ingest")
        wait_for(lambda: store.monitoring("mcu5x"), 30, "monitoring summaries stored by the monitor")
        hist = json.loads(cli("machdr-cloud", "history", "mcu5x", "--connect", a, "--json").stdout)
        assert any(e["kind"] == "recommendation" for e in hist)   # the monitor's queryable

        # 2. router A gone: the agent fails over to B, and so do ingest and the monitor
        # (the clients reconnect to B within the link watcher's period, so no log line says so)
        fleet.stop("router-a", signal.SIGKILL)
        out = json.loads(cli("machdr-agent", "capture", "-c", str(agent_toml), "--axis", "Z", "--json",
                             timeout=120).stdout)
        assert not out["aborted"]
        wait_for(lambda: _applied(state, "Z"), 90, "Z's recommendation applied through router B")
        recs = store.recommendations("mcu5x")
        assert sorted(r["seq"] for r in recs) == [1, 2]
        assert sorted(tuple(r["group"]) for r in recs) == [("X",), ("Z",)]
    finally:
        p = fleet.procs.pop("agent", None)
        if p is not None:
            p.send_signal(signal.SIGTERM)
            p.wait(30)
        fleet.stop_all()
        store.close()
