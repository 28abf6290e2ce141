"""Signed captures: where a machine has capture keys, the cloud stores only its manifests signed by
one of them; unsigned, forged, tampered, expired, replayed and other machines' manifests are refused
with an ack, logged once and recorded in the history, and consume nothing. The real cloud daemon
(SQLite history) on an in-process router, the agent's Uploader and CLI as the senders."""

from __future__ import annotations

import base64
import json
import logging
import time
from pathlib import Path

import pytest

from machdr.agent import config as agent_config
from machdr.agent import publish
from machdr.agent.spool import Spool, SpoolEntry, manifest_for
from machdr.shared import signing
from machdr.shared.capturefile import CaptureWriter

from tests.agent.caphelp import block_slices, meta, recording
from tests.testkit import cli, cloud_doc, running, toml_text, wait_for

pytestmark = pytest.mark.slow
FAST = agent_config.UploadSection(match_timeout_s=2.0, ack_timeout_s=3.0, attempts=1)


def capture_file(path: Path, machine_id: str, capture_id: str) -> Path:
    m = meta(capture_id, loops=("velocity",)).model_copy(update={"machine_id": machine_id})
    path.parent.mkdir(parents=True, exist_ok=True)
    w = CaptureWriter(path, m)
    for b in block_slices(recording("velocity", 3000, seed=len(capture_id)), 1000):
        w.add_block(b)
    w.end_loop("velocity", False, "")
    return w.finish(False, "")


class Raw(publish.Uploader):
    """An uploader that puts the manifest bytes it is given (a hostile or replaying sender)."""

    def __init__(self, session, machine_id: str, manifest_bytes):
        super().__init__(session, machine_id, FAST)
        self.raw = manifest_bytes

    def _manifest_bytes(self, man) -> bytes:
        return self.raw(man)


@pytest.fixture
def pki(tmp_path) -> dict[str, signing.Signer]:
    """A capture key pair per machine (m1, m2) and one no cloud knows; the signers."""
    out = {}
    for name in ("m1", "m2", "stranger"):
        k = signing.generate_key()
        signing.save_private_key(k, tmp_path / f"agent-{name}.key")
        signing.save_public_key(k, tmp_path / f"agent-{name}.pub")
        out[name] = signing.Signer(k, signing.key_id(k.public_key()), "capture", 600)
    return out


@pytest.fixture
def cloud(zenoh_router, tmp_path, pki, request):
    """The cloud daemon: m1 and m2 have capture keys; ``require`` (param) for the others."""
    from machdr.cloud import config as cloud_config
    from machdr.cloud import service
    doc = cloud_doc(zenoh_router)
    doc["tuning"] = {"auto_tune": False}
    doc["ingest"] = {"require_signed_captures": getattr(request, "param", False)}
    doc["machines"] = {m: {"file": "mcu5x", "capture_keys": [f"agent-{m}.pub"]} for m in ("m1", "m2")}
    (tmp_path / "cloud.toml").write_text(toml_text(doc))
    daemon, parts = service.build(cloud_config.load(tmp_path / "cloud.toml"))
    with running(daemon):
        wait_for(lambda: parts["ingest"].ingest is not None, 20, "the cloud's ingest")
        parts["data"] = tmp_path / "cloud-data"
        yield parts


def history(data: Path, machine_id: str) -> list[dict]:
    r = cli("machdr-cloud", "history", machine_id, "--data-dir", str(data), "--json")
    return json.loads(r.stdout)


def test_signed_capture_stored_and_every_hostile_manifest_refused_and_recorded(
        cloud, pki, zenoh_client, tmp_path, caplog):
    ingest, store = cloud["ingest"].ingest, cloud["store"]
    spool = Spool(tmp_path / "spool")
    src = capture_file(tmp_path / "out" / "m1-Y-sig-000001.mcap", "m1", "m1-Y-sig-000001")
    man = spool.add(src).manifest
    entry = SpoolEntry(man, src)   # what every sender below sends (the spool's copy goes when acked)
    s = zenoh_client()
    m1, m2, stranger = pki["m1"], pki["m2"], pki["stranger"]

    def tampered(m):   # the genuine envelope with another file's hash in its manifest
        env = json.loads(m1.sign(m.to_bytes()))
        inner = json.loads(base64.b64decode(env["payload_b64"]))
        inner["sha256"] = "f" * 64
        return json.dumps({**env, "payload_b64": base64.b64encode(
            json.dumps(inner).encode()).decode()}).encode()

    def other_key_as_m1(m):   # stranger's key under m1's key id
        return signing.sign(m.to_bytes(), stranger.private_key, m1.key_id, 600, kind="capture")

    hostile = {
        "unsigned": lambda m: m.to_bytes(),
        "m2's key, says m1": lambda m: m2.sign(m.to_bytes()),
        "m2's own, on m1's key": lambda m: m2.sign(m.model_copy(update={"machine_id": "m2"}).to_bytes()),
        "unknown key": lambda m: stranger.sign(m.to_bytes()),
        "forged under m1's id": other_key_as_m1,
        "tampered": tampered,
        "expired": lambda m: m1.sign(m.to_bytes(), clock=lambda: time.time() - 7200),
        "a recommendation": lambda m: signing.sign(m.to_bytes().replace(b'"machine_id"', b'"seq":1,'
                                                   b'"machine_id"', 1), m1.private_key, m1.key_id, 60),
        "not JSON": lambda m: b"\x00garbage",
    }
    expect = {"unsigned": "unsigned", "m2's key, says m1": "wrong_machine",
              "m2's own, on m1's key": "wrong_machine", "unknown key": "unknown_key",
              "forged under m1's id": "bad_signature", "tampered": "bad_signature",
              "expired": "expired", "a recommendation": "wrong_kind", "not JSON": "malformed"}
    caplog.set_level(logging.INFO)
    # Every hostile manifest names the genuine capture's id and hash, before the genuine upload.
    for name, make in hostile.items():
        res = Raw(s, "m1", make).send(entry)
        if name in ("not JSON", "tampered"):   # refused and recorded; the ack goes to the hash
            assert res.ack is None, name       # the manifest named (none / another file's)
            continue
        assert res.ack is not None and res.ack.status == "refused", (name, res)
        assert res.ack.reason.startswith(expect[name] + ":"), (name, res.ack.reason)
        assert not res.delivered
    wait_for(lambda: ingest.wait_idle() and ingest.stats.refused == len(hostile), 10, "refusals")
    assert store.captures("m1") == [] and ingest.stats.stored == 0
    # ... each logged once at WARNING, with its reason
    warned = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING
              and r.name.startswith("machdr.cloud")]
    assert len(warned) == len(hostile), warned
    assert all("refused" in w for w in warned)
    # The genuine upload after all that: stored (the refusals consumed nothing), and the agent's
    # spool is empty. Its exact bytes again are a replay; signed afresh, a duplicate.
    genuine = m1.sign(man.to_bytes())
    res = Raw(s, "m1", lambda m: genuine).send(entry)
    assert res.ack.status == "stored", res
    assert spool.acknowledge(res.ack) and spool.pending() == []
    again = Raw(s, "m1", lambda m: genuine).send(entry)
    assert again.ack.status == "refused" and again.ack.reason.startswith("replayed_nonce:")
    fresh = spool.add(src)
    assert [r.ack.status for r in publish.flush(spool, s, "m1", FAST, signer=m1)] == ["duplicate"]
    assert fresh.capture_id == man.capture_id
    ingest.wait_idle()
    assert [c["capture_id"] for c in store.captures("m1")] == [man.capture_id]
    # Recorded in the history, as `machdr-cloud history m1` shows it
    rows = store.refusals("m1")
    assert sorted(r["reason"] for r in rows) == sorted([*expect.values(), "replayed_nonce"])
    assert {r["key_id"] for r in rows} == {"", m1.key_id, m2.key_id, stranger.key_id}
    assert all(r["key_expr"] == f"machdr/m1/capture/Y/{man.capture_id}/manifest" for r in rows)
    ev = [e for e in history(cloud["data"], "m1") if e["kind"] == "capture_refused"]
    assert len(ev) == len(rows) and all(e["id"] == man.capture_id and e["axis"] == "Y" for e in ev)
    text = cli("machdr-cloud", "history", "m1", "--data-dir", str(cloud["data"])).stdout
    line = next(ln for ln in text.splitlines() if "wrong_machine: key" in ln)
    assert "capture_refused" in line and f"signed by {m2.key_id}" in line, text
    assert "unsigned: machine m1 must sign its captures (signed by no key" in text


def test_unsigned_capture_of_a_machine_without_keys_is_stored_unless_required(cloud, zenoh_client,
                                                                              tmp_path):
    """Nothing requires signing for m3 (no capture keys, require_signed_captures off)."""
    spool = Spool(tmp_path / "spool")
    spool.add(capture_file(tmp_path / "out" / "m3-Y-u-000001.mcap", "m3", "m3-Y-u-000001"))
    res = publish.flush(spool, zenoh_client(), "m3", FAST)
    assert [r.ack.status for r in res] == ["stored"] and spool.pending() == []


@pytest.mark.parametrize("cloud", [True], indirect=True, ids=["required"])
def test_required_signatures_refuse_unsigned_captures_of_every_machine(cloud, pki, zenoh_client, zenoh_router,
                                                                       tmp_path, monkeypatch, capsys):
    """require_signed_captures: m3 (no keys) is refused; the agent CLI with [security]
    capture_key gets m1's captures stored; without it they stay in the spool, refused."""
    from machdr.agent.cli import main
    store = cloud["store"]
    s = zenoh_client()
    sp3 = Spool(tmp_path / "spool3")
    sp3.add(capture_file(tmp_path / "out" / "m3-Y-u-000002.mcap", "m3", "m3-Y-u-000002"))
    res = publish.flush(sp3, s, "m3", FAST)
    assert res[0].ack.status == "refused" and res[0].ack.reason.startswith("unsigned: machine m3")
    assert len(sp3.pending()) == 1                   # kept: sent again once the cloud knows a key
    wait_for(lambda: [r["reason"] for r in store.refusals("m3")] == ["unsigned"], 10, "recorded")

    spool = tmp_path / "spool"
    Spool(spool).add(capture_file(tmp_path / "out" / "m1-Y-c-000001.mcap", "m1", "m1-Y-c-000001"))
    Spool(spool).add(capture_file(tmp_path / "out" / "m1-Y-c-000002.mcap", "m1", "m1-Y-c-000002"))
    ep = zenoh_router

    def upload(signed: bool) -> dict:
        doc = {"agent": {"machine_id": "m1", "spool_dir": str(spool)},
               "upload": {"match_timeout_s": 2.0, "ack_timeout_s": 3.0, "attempts": 1}}
        if signed:
            doc["security"] = {"capture_key": "agent-m1.key"}
        (tmp_path / "agent.toml").write_text(toml_text(doc))
        monkeypatch.chdir(tmp_path / "out")
        try:
            main(["upload", "--config", str(tmp_path / "agent.toml"), "--connect", ep, "--json"])
        except SystemExit as e:
            assert not e.code
        return json.loads(capsys.readouterr().out)

    out = upload(signed=False)
    # the first is refused, the second not even sent (it would be refused just the same)
    assert [r["status"] for r in out["results"]] == ["refused", "pending"], out
    assert "not sent: the cloud refused" in out["results"][1]["note"]
    assert len(out["pending"]) == 2
    out = upload(signed=True)
    assert [r["status"] for r in out["results"]] == ["stored", "stored"] and out["pending"] == []
    assert {c["capture_id"] for c in store.captures("m1")} == {"m1-Y-c-000001", "m1-Y-c-000002"}


def test_the_agent_daemon_signs_its_captures(zenoh_router, tmp_path, pki):
    """[security] capture_key in the agent daemon: its capture (simulated mcu5x) is stored by a
    cloud that requires mcu5x's key; the daemon's uploader signs at each send."""
    from machdr.agent import daemon as agent_daemon
    from machdr.cloud import config as cloud_config
    from machdr.cloud import service
    from tests.testkit import agent_doc
    doc = cloud_doc(zenoh_router)
    doc["tuning"] = {"auto_tune": False}
    doc["ingest"] = {"require_signed_captures": True}
    doc["machines"] = {"mcu5x": {"file": "mcu5x", "capture_keys": ["agent-m1.pub"]}}
    (tmp_path / "cloud.toml").write_text(toml_text(doc))
    adoc = agent_doc(zenoh_router, duration_s=1.0, verify=False)
    adoc["security"] = {"capture_key": "agent-m1.key"}
    (tmp_path / "agent.toml").write_text(toml_text(adoc))
    cloud_d, parts = service.build(cloud_config.load(tmp_path / "cloud.toml"))
    agent_d, agent = agent_daemon.build(agent_config.load(tmp_path / "agent.toml"))
    assert agent.capture_signer.key_id == pki["m1"].key_id
    control = next(c for c in agent_d.components if type(c).__name__ == "ControlServer")
    with running(cloud_d), running(agent_d) as alt:
        wait_for(lambda: parts["ingest"].ingest is not None and agent.z.connected, 30, "both up")
        out = alt.run(control.handlers["capture"]({"axis": "Y", "loop": "velocity"}))
        assert not out["aborted"]
        wait_for(lambda: parts["store"].captures("mcu5x") and not agent.spool.pending(), 30,
                 "the signed capture stored")
        assert parts["store"].refusals("mcu5x") == []


def test_a_capture_key_on_two_machines_or_an_unreadable_one_stops_the_cloud(tmp_path, pki):
    from machdr.cloud import config as cloud_config
    from machdr.cloud import service
    from machdr.shared.errors import MachdrError
    doc = cloud_doc("tcp/127.0.0.1:1")
    doc["machines"] = {m: {"file": "mcu5x", "capture_keys": ["agent-m1.pub"]} for m in ("m1", "m2")}
    (tmp_path / "cloud.toml").write_text(toml_text(doc))
    with pytest.raises(MachdrError, match="configured for machines m1 and m2"):
        service.build(cloud_config.load(tmp_path / "cloud.toml"))
    doc["machines"] = {"m1": {"file": "mcu5x", "capture_keys": ["agent-m1.key"]}}   # the private one
    (tmp_path / "cloud.toml").write_text(toml_text(doc))
    with pytest.raises(signing.KeyFileError, match="not a PEM public key"):
        service.build(cloud_config.load(tmp_path / "cloud.toml"))
    assert not (tmp_path / "cloud-data").exists()   # refused before anything was opened


def test_spool_keeps_a_refused_capture(tmp_path):
    from machdr.shared.messages import CaptureAck
    spool = Spool(tmp_path / "spool")
    e: SpoolEntry = spool.add(capture_file(tmp_path / "out" / "m1-Y-k-000001.mcap", "m1", "m1-Y-k-000001"))
    ack = CaptureAck(capture_id=e.capture_id, sha256=e.manifest.sha256, machine_id="m1",
                     status="refused", reason="unsigned: machine m1 must sign its captures")
    assert spool.acknowledge(ack) and [x.capture_id for x in spool.pending()] == [e.capture_id]
    assert not (tmp_path / "spool" / "rejected").exists() and spool.acked() == []
    assert manifest_for(e.path) == e.manifest
