"""The closed loop with real processes: an in-process router, `machdr-cloud run` and
`machdr-agent run` on the simulated mcu5x, all on 127.0.0.1.

capture every axis → stored recommendation → auto-policy agent applies it → the simulator's gains
change → the change is in the agent's log and the cloud's history → the monitor sees it. Then the
cloud is killed and restarted (nothing lost, nothing twice), and an unsafe recommendation is
refused with its reason and changes nothing. The processes are started once for the module; each
test gets them running (``running``) and leaves nothing behind that another test depends on, so
the tests pass in any order.
"""

from __future__ import annotations

import datetime as dt
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from machdr.agent import control
from machdr.shared import machine, topics, zconf
from machdr.shared.gains import Gains
from machdr.shared.recommendation import AxisModel, AxisRecommendation, LoopPrediction, Recommendation

from tests.testkit import agent_doc, audit_entries, cli, cloud_doc, free_port, spawn, toml_text, wait_for

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
MCU = machine.load("mcu5x")
AXES = list(MCU.axes)


class System:
    def __init__(self, root: Path, endpoint: str):
        self.root, self.endpoint = root, endpoint
        self.agent_toml, self.cloud_toml = root / "agent.toml", root / "cloud.toml"
        self.state = root / "state"
        self.agent_toml.write_text(toml_text(agent_doc(endpoint, verify_duration_s=2.0)))
        self.cloud_toml.write_text(toml_text(cloud_doc(endpoint)))
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str) -> None:
        args = {"cloud": ["machdr-cloud", "run", "-c", str(self.cloud_toml)],
                "agent": ["machdr-agent", "run", "-c", str(self.agent_toml)]}[name]
        self.procs[name] = spawn(self.root, name, *args)

    def stop(self, name: str, sig=signal.SIGTERM) -> int:
        p = self.procs.pop(name)
        p.send_signal(sig)
        return p.wait(timeout=30)

    def log(self, name: str) -> str:
        return (self.root / f"{name}.log").read_text(errors="replace")

    def audit(self) -> list:
        return audit_entries(self.state)

    def history(self) -> list:
        r = cli("machdr-cloud", "history", "mcu5x", "--connect", self.endpoint, "--json", check=False)
        return json.loads(r.stdout) if r.returncode == 0 else []

    def gains(self) -> dict:
        return control.request(self.state, "status")["gains"]


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zconf.router([endpoint]):
        s = System(root, endpoint)
        s.start("cloud")
        s.start("agent")
        try:
            wait_for(lambda: control.daemon_running(s.state), 30, "the agent's control socket")
            yield s
        finally:
            for name in list(s.procs):
                try:
                    s.stop(name)
                except Exception:
                    s.procs.get(name) and s.procs[name].kill()


@pytest.fixture
def running(system):
    """The module's system with both daemons up: started again if an earlier test stopped one."""
    for name in ("cloud", "agent"):
        if name not in system.procs:
            system.start(name)
    wait_for(lambda: control.daemon_running(system.state), 30, "the agent's control socket")
    return system


def test_capture_every_axis_leads_to_an_applied_recommendation(running):
    system = running
    before = system.gains()
    for ax in AXES:
        out = json.loads(cli("machdr-agent", "capture", "-c", str(system.agent_toml), "--axis", ax,
                             "--json").stdout)
        assert not out["aborted"] and out["files"]
    applied = wait_for(lambda: [e for e in system.audit() if e.action == "applied"], 60,
                       "the agent to apply a recommendation")
    rec_id = applied[0].rec_id
    assert {e.axis for e in applied} == set(AXES)
    # verified (the position loop is captured with the feedforward off: wait for its end), by a
    # tracking run too, as the default design is the full one with feedforward on every axis
    verified = wait_for(lambda: [e for e in system.audit() if e.action == "verified"], 60,
                        "the agent to verify the change")
    assert "following" in verified[0].reason
    # The simulator's settings are now the recommendation's, and differ from before.
    after = system.gains()
    for e in applied:
        assert Gains(**after[e.axis]).same(Gains(**e.after))
    assert any(not Gains(**after[a]).same(Gains(**before[a])) for a in AXES)
    assert all(Gains(**after[a]).vel_ff > 0 for a in AXES)
    # The cloud stored the recommendation and the agent's report of the change.
    hist = wait_for(lambda: [e for e in system.history() if e["kind"] == "applied"], 30,
                    "the applied change in the cloud's history")
    assert {e["detail"]["rec_id"] for e in hist} == {rec_id}
    assert any(e["kind"] == "recommendation" and e["id"] == rec_id for e in system.history())
    # The agent's log command shows it too.
    log = json.loads(cli("machdr-agent", "log", "-c", str(system.agent_toml), "--json").stdout)
    assert sum(1 for e in log if e["action"] == "applied" and e["rec_id"] == rec_id) == len(AXES)
    # And a remote monitor sees the machine alive with the new gains and the applied change.
    snap = json.loads(cli("machdr-cloud", "monitor", "--connect", system.endpoint, "--json",
                          "--duration-s", "2").stdout)
    m = snap["machines"]["mcu5x"]
    assert m["alive"] and m["last_applied"] == rec_id
    assert Gains(**m["gains"]["X"]).same(Gains(**after["X"]))
    assert set(m["axes"]) == set(AXES)   # monitoring blocks of every axis arrived


def test_history_of_an_unknown_or_malformed_machine_is_a_one_line_error(running):
    r = cli("machdr-cloud", "history", "nosuch", "--connect", running.endpoint, check=False)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and r.stdout == "" and len(lines) == 1, r
    assert "no machine 'nosuch' in the history (hint: " in lines[0] and "monitor" in lines[0]
    r = cli("machdr-cloud", "history", "BAD ID!", "--connect", running.endpoint, check=False)
    assert r.returncode == 1 and "machine id 'BAD ID!' cannot be used in a Zenoh key" in r.stderr


def test_cloud_killed_mid_run_loses_nothing(running):
    system = running
    system.stop("cloud", signal.SIGKILL)
    out = json.loads(cli("machdr-agent", "capture", "-c", str(system.agent_toml), "--axis", "Y",
                         "--loop", "velocity", "--json").stdout)
    assert not out["published"]
    cid = out["capture_id"]
    system.start("cloud")
    def arrived():
        return [e for e in system.history() if e["kind"] == "capture" and e["id"] == cid]
    hits = wait_for(arrived, 40, "the spooled capture to reach the restarted cloud")
    time.sleep(2.5)   # more re-send periods: still exactly once
    assert len(arrived()) == 1 == len(hits)


def _unsafe(system) -> Recommendation:
    cur = system.gains()
    axes = [AxisRecommendation(axis="X", before=Gains(**cur["X"]),
                               after=Gains(kpp=cur["X"]["kpp"] * 10, kvp=cur["X"]["kvp"],
                                           kvi=cur["X"]["kvi"]),
                               model=AxisModel.from_axis("X", MCU.axes["X"]),
                               predicted={"velocity": LoopPrediction(), "position": LoopPrediction()})]
    return Recommendation(rec_id="forged0001", machine_id="mcu5x", seq=10_000,
                          created_utc=dt.datetime.now(dt.timezone.utc).isoformat(), axes=axes)


def test_unsafe_recommendation_is_refused_logged_and_changes_nothing(running):
    system = running
    before = system.gains()
    # The agent remembers the highest seq it has handled, refused or not, and takes later ones
    # only; the forged seq 10000 would make the cloud's next recommendations (seq 1, 2, ...)
    # duplicates for every test after this one. Put back what it remembered before.
    seen = system.state / "last_seq.json"
    kept = seen.read_bytes() if seen.exists() else None
    try:
        with zconf.session("client", connect=[system.endpoint], connect_timeout_ms=5000) as s:
            s.put(topics.recommendation("mcu5x", "XYZAC"), _unsafe(system).to_bytes())
            refused = wait_for(lambda: [e for e in system.audit() if e.action == "refused"
                                        and e.rec_id == "forged0001"], 20, "the refusal")
    finally:
        if kept is None:
            seen.unlink(missing_ok=True)
        else:
            seen.write_bytes(kept)
    assert "outside the allowed" in refused[0].reason or "more than" in refused[0].reason
    assert system.gains() == before


def test_sigterm_stops_both_daemons_cleanly(running):
    system = running
    assert system.stop("agent") == 0
    assert not control.daemon_running(system.state)
    assert system.stop("cloud") == 0
    assert "stopped" in system.log("agent") and "stopped" in system.log("cloud")
