"""Manual policy with a real agent process: a recommendation waits as pending, is approved (over
Zenoh as the dashboard does, or by the CLI), applied with read-back, and rolled back by the CLI."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from machdr.agent import control
from machdr.shared import topics, zconf
from machdr.shared.recommendation import Recommendation

from tests.testkit import audit_entries, free_port, kpp_recommendation, wait_for

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent


def rec(seq: int, factor: float) -> Recommendation:
    return kpp_recommendation(f"r{seq:04d}", seq, factor)



@pytest.fixture
def keys(tmp_path):
    from machdr.shared import signing
    cloud, other = signing.generate_key(), signing.generate_key()
    signing.save_public_key(cloud, tmp_path / "cloud.pub")
    return {"cloud": (cloud, signing.key_id(cloud.public_key())),
            "other": (other, signing.key_id(other.public_key()))}


def _toml(tmp_path, ep: str, signed: bool) -> Path:
    toml = tmp_path / "agent.toml"
    sec = ('[security]\npublic_keys = ["cloud.pub"]\nrequire_signature = true\n'
           if signed else "")
    toml.write_text(f'[zenoh]\nconnect = ["{ep}"]\n[daemon]\nstate_dir = "state"\npolicy = "manual"\n'
                    f'status_period_s = 0.5\nverify = false\n{sec}')
    return toml


@contextlib.contextmanager
def _agent_process(tmp_path, toml):
    p = subprocess.Popen([str(BIN / "machdr-agent"), "run", "-c", str(toml)], cwd=tmp_path,
                         stdout=open(tmp_path / "agent.log", "ab"), stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: control.daemon_running(tmp_path / "state"), 30, "the agent")
        time.sleep(0.5)   # let the agent's subscriber match
        yield p
    finally:
        p.terminate()
        assert p.wait(30) == 0


@pytest.fixture(params=[False], ids=["unsigned"])
def agent(request, tmp_path, keys):
    ep = f"tcp/127.0.0.1:{free_port()}"
    toml = _toml(tmp_path, ep, request.param)
    with zconf.router([ep]), _agent_process(tmp_path, toml):
        with zconf.session("client", connect=[ep], connect_timeout_ms=5000) as s:
            yield {"session": s, "state": tmp_path / "state", "toml": toml}


def audit(state):
    return audit_entries(state)


def ask(session, what, **req):
    for r in session.get(topics.agent_request("mcu5x", what), payload=json.dumps(req).encode(),
                         timeout=30):
        assert r.ok is not None, r.err.payload.to_string()
        return json.loads(r.ok.payload.to_bytes())
    pytest.fail("the agent did not answer")


def test_pending_then_remote_approval_then_cli_rollback(agent):
    s, state = agent["session"], agent["state"]
    s.put(topics.recommendation("mcu5x", "XY"), rec(1, 1.2).to_bytes())
    wait_for(lambda: any(e.action == "pending" for e in audit(state)), 20, "pending")
    assert control.request(state, "status")["gains"]["X"]["kpp"] == pytest.approx(48.0)  # unchanged
    pend = json.loads(subprocess.run([str(BIN / "machdr-agent"), "pending", "-c", str(agent["toml"]),
                                      "--json"], capture_output=True, text=True, check=True).stdout)
    assert [r["rec_id"] for r in pend] == ["r0001"]
    out = ask(s, "apply", rec_id="r0001", who="dashboard:alice")
    assert out["ok"] and out["status"] == "applied"
    assert control.request(state, "status")["gains"]["X"]["kpp"] == pytest.approx(48.0 * 1.2)
    applied = [e for e in audit(state) if e.action == "applied"]
    assert {e.axis for e in applied} == {"X", "Z"} and "dashboard:alice" in applied[0].reason
    # an unknown id is refused with a reason, nothing changes
    bad = ask(s, "apply", rec_id="nope")
    assert not bad["ok"] and "no pending recommendation" in bad["error"]
    # the CLI rolls the whole recommendation back
    r = subprocess.run([str(BIN / "machdr-agent"), "rollback", "-c", str(agent["toml"]), "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    g = control.request(state, "status")["gains"]
    assert g["X"]["kpp"] == pytest.approx(48.0) and g["Z"]["kpp"] == pytest.approx(55.0)
    assert [e.axis for e in audit(state) if e.action == "rolled_back"] == ["X", "Z"]


def test_replayed_recommendation_is_ignored(agent):
    s, state = agent["session"], agent["state"]
    s.put(topics.recommendation("mcu5x", "XY"), rec(5, 1.1).to_bytes())
    wait_for(lambda: any(e.action == "pending" for e in audit(state)), 20, "pending")
    n = len(audit(state))
    s.put(topics.recommendation("mcu5x", "XY"), rec(5, 1.1).to_bytes())    # same seq again
    s.put(topics.recommendation("mcu5x", "XY"), rec(3, 1.1).to_bytes())    # an older one
    time.sleep(1.5)
    assert len(audit(state)) == n


@pytest.mark.parametrize("agent", [True], ids=["signed"], indirect=True)
def test_signatures_are_checked_before_anything_else(agent, keys):
    from machdr.shared import signing
    s, state = agent["session"], agent["state"]
    key = topics.recommendation("mcu5x", "XY")
    s.put(key, rec(1, 1.1).to_bytes())                                          # unsigned
    s.put(key, signing.sign(rec(2, 1.1).to_bytes(), *keys["other"], ttl_s=60))  # forged
    good = signing.sign(rec(3, 1.1).to_bytes(), *keys["cloud"], ttl_s=60)
    s.put(key, good)
    wait_for(lambda: any(e.action == "pending" for e in audit(state)), 20, "the signed one pending")
    n = len(audit(state))
    s.put(key, good)          # the same bytes again (the cloud's cache after a restart): silent
    env = json.loads(good)    # the same envelope re-encoded: a replay of its nonce, refused
    s.put(key, json.dumps(env, indent=1).encode())
    wait_for(lambda: len(audit(state)) > n, 10, "the re-encoded replay refused")
    time.sleep(0.5)
    refused = [e.reason for e in audit(state) if e.action == "refused"]
    assert any("unsigned" in r for r in refused)
    assert any("unknown_key" in r for r in refused)
    assert sum("replayed_nonce" in r or "stale_seq" in r for r in refused) == 1
    assert len(audit(state)) == n + 1
    assert [e.rec_id for e in audit(state) if e.action == "pending"] == ["r0003"]


def test_restart_says_nothing_of_the_recommendation_it_handled(tmp_path, keys):
    """The cloud's advanced publisher re-sends its cached recommendation to an agent that
    (re)connects: the restarted agent recognises the bytes it handled and writes no refusal."""
    from machdr.shared import signing
    ep = f"tcp/127.0.0.1:{free_port()}"
    toml, state = _toml(tmp_path, ep, True), tmp_path / "state"
    key = topics.recommendation("mcu5x", "XY")
    good = signing.sign(rec(4, 1.1).to_bytes(), *keys["cloud"], ttl_s=60)
    with zconf.router([ep]), zconf.session("client", connect=[ep], connect_timeout_ms=5000) as s:
        with _agent_process(tmp_path, toml):
            s.put(key, good)
            wait_for(lambda: any(e.action == "pending" for e in audit(state)), 20, "pending")
        n = len(audit(state))
        with _agent_process(tmp_path, toml):
            s.put(key, good)
            time.sleep(1.5)
    assert len(audit(state)) == n, [e.reason for e in audit(state)[n:]]
