"""The daemons on the rig: an in-process router, `machdr-cloud run` and `machdr-agent run` with the
LinuxCNC driver on the same cores as the HAL session. A capture of X through the agent daemon
leads to a recommendation the agent applies (auto policy), verifies after the apply and reports;
HAL then runs the recommended gains (read with halcmd). No sample is missed on the way."""

from __future__ import annotations

import json

import pytest

from machdr.agent import control
from machdr.shared import machine, zconf
from machdr.shared.gains import Gains

from tests.cloud.tunekit import machine_file
from tests.testkit import agent_doc, audit_entries, cli, cloud_doc, free_port, spawn, toml_text, wait_for

from .rigkit import getp, needs_linuxcnc, rig

pytestmark = [pytest.mark.slow, needs_linuxcnc]


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    root = tmp_path_factory.mktemp("lcnc-system")
    path = machine_file(root)                 # mcu5x without sync groups: X is tuned alone
    # what LinuxCNC's pid cascade cannot run is held at zero in the machine file (docs/linuxcnc.md),
    # so the cloud's full design (its default) is one the agent can apply
    text = path.read_text()
    for a in ("X", "Y", "Z", "A", "C"):
        text += (f"\n[axes.{a}.bounds]\nacc_ff = [0.0, 0.0]\nvis_ff = [0.0, 0.0]\n"
                 "coulomb_ff = [0.0, 0.0]\nff_time_s = [0.0, 0.0]\n")
    path.write_text(text)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    agent = agent_doc(endpoint, duration_s=4.0, verify_duration_s=3.0)
    agent["agent"].update(machine=str(path), driver="linuxcnc")
    cloud = cloud_doc(endpoint)
    cloud["machines"] = {"mcu5x": {"file": str(path)}}
    (root / "agent.toml").write_text(toml_text(agent))
    (root / "cloud.toml").write_text(toml_text(cloud))
    procs = {}
    with rig(str(path), root / "rig"), zconf.router([endpoint]):
        procs["cloud"] = spawn(root, "cloud", "machdr-cloud", "run", "-c", str(root / "cloud.toml"))
        procs["agent"] = spawn(root, "agent", "machdr-agent", "run", "-c", str(root / "agent.toml"))
        try:
            wait_for(lambda: control.daemon_running(root / "state"), 60, "the agent's control socket")
            yield root, machine.load(str(path))
        finally:
            for p in procs.values():
                p.terminate()
                try:
                    p.wait(timeout=30)
                except Exception:
                    p.kill()


def test_capture_through_the_daemon_is_applied_verified_and_in_hal(system):
    root, m = system
    overruns = getp("sampler.0.overruns")
    out = json.loads(cli("machdr-agent", "capture", "-c", str(root / "agent.toml"), "--axis", "X",
                         "--json", timeout=300).stdout)
    assert not out["aborted"], out["reason"]
    applied = wait_for(lambda: [e for e in audit_entries(root / "state") if e.action == "applied"],
                       180, "the agent to apply a recommendation")
    (entry,) = applied
    assert entry.axis == "X"
    after = entry.after
    r = m.axes["X"].r_m_rad
    assert getp("pid-x-vel.Pgain") == pytest.approx(after["kvp"], rel=5e-7)
    assert getp("pid-x-vel.Igain") == pytest.approx(after["kvi"], rel=5e-7)
    assert getp("pid-x-pos.Pgain") == pytest.approx(after["kpp"] / r, rel=5e-7)
    done = wait_for(lambda: [e for e in audit_entries(root / "state")
                             if e.action in ("verified", "rolled_back")], 120,
                    "the after-apply verification")
    assert [e.action for e in done] == ["verified"], [e.reason for e in done]
    print("daemon verification:", done[0].reason)
    status = control.request(root / "state", "status")
    assert Gains(**status["gains"]["X"]).same(Gains(**after))
    # the default full design, as LinuxCNC can run it: vel_ff as FF1, a notch as a biquad
    assert after.get("vel_ff", 0) > 0 and not any(after.get(n) for n in ("acc_ff", "vis_ff", "coulomb_ff"))
    assert getp("pid-x-pos.FF1") == pytest.approx(after["vel_ff"] / r, rel=5e-7)
    assert getp("bq-x-0.enable") == float(bool(after.get("filters")))
    # the capture and the after-apply verification ran with the daemons on the same cores
    assert getp("sampler.0.overruns") == overruns
