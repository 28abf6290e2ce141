"""Each capture is decoded once per side and its file hashed once per side (docs/capture.md,
"Decoded once per side").

Both daemons run in this process (``testkit.running``) on a test router: the agent captures X
through its control handler, the cloud ingests and identifies it, tunes, the auto-policy agent
applies and verifies (a second, position-only capture), and that one is ingested too. Spies
count every full decode of a capture file and every sha256 whose result is a capture file's
sha256, attributed to the side whose code (``machdr.agent`` / ``machdr.cloud``) asked for it.
"""

from __future__ import annotations

import hashlib
import re
import sys
import threading
from collections import Counter
from pathlib import Path

import pytest

from machdr.shared import capturefile
from tests.testkit import agent_doc, cloud_doc, running, toml_text, wait_for

pytestmark = pytest.mark.slow   # both daemons in one process, a capture of every loop

MACHINES = Path(__file__).resolve().parents[1] / "shared" / "machines"
REAL_SHA256 = hashlib.sha256


def _side() -> str:
    """Whose code is running: the innermost machdr.agent / machdr.cloud frame on the stack."""
    f = sys._getframe(2)
    while f is not None:
        name = f.f_globals.get("__name__", "")
        if name.startswith("machdr.agent"):
            return "agent"
        if name.startswith("machdr.cloud"):
            return "cloud"
        f = f.f_back
    return "other"


class Tally:
    """Decodes per (side, capture id) and sha256 results per (side, hex digest)."""

    def __init__(self):
        self.decodes: Counter = Counter()
        self.digests: Counter = Counter()
        self._lock = threading.Lock()

    def install(self, monkeypatch) -> "Tally":
        tally = self
        core = capturefile._decode

        def decode(*a, **kw):
            who = _side()
            cap = core(*a, **kw)
            with tally._lock:
                tally.decodes[who, cap.meta.capture_id] += 1
            return cap

        class Hasher:
            def __init__(self, *a, **kw):
                self._h, self._who, self._seen = REAL_SHA256(*a, **kw), _side(), False

            def update(self, data):
                self._h.update(data)

            def digest(self):
                return self._h.digest()

            def hexdigest(self):
                d = self._h.hexdigest()
                if not self._seen:     # one computation, however often its result is asked
                    self._seen = True
                    with tally._lock:
                        tally.digests[self._who, d] += 1
                return d

            def copy(self):
                raise NotImplementedError

        monkeypatch.setattr(capturefile, "_decode", decode)
        monkeypatch.setattr(hashlib, "sha256", Hasher)
        return self

    def counts(self, side: str, capture_id: str, sha256: str) -> tuple[int, int]:
        with self._lock:
            return self.decodes[side, capture_id], self.digests[side, sha256]


@pytest.fixture
def tally(monkeypatch):
    return Tally().install(monkeypatch)


def _configs(root: Path, endpoint: str):
    from machdr.agent import config as agent_config
    from machdr.cloud import config as cloud_config
    solo = root / "mcu5x-solo.toml"   # every axis its own sync group: one axis is enough to tune
    solo.write_text(re.sub(r"(?m)^sync_groups = .*$", "sync_groups = []",
                           (MACHINES / "mcu5x.toml").read_text()))
    doc = agent_doc(endpoint, duration_s=1.5, verify=True, verify_duration_s=1.5,
                    resend_period_s=0.3)
    # several chunks per file, so a chunk's sha256 is never the file's; one attempt per send
    doc["upload"].update(chunk_size_bytes=64 << 10, ack_timeout_s=30.0, attempts=1)
    (root / "agent.toml").write_text(toml_text(doc))
    doc = cloud_doc(endpoint, summary_s=0.5)
    doc["machines"] = {"mcu5x": {"file": str(solo)}}
    (root / "cloud.toml").write_text(toml_text(doc))
    return agent_config.load(root / "agent.toml"), cloud_config.load(root / "cloud.toml")


def test_each_capture_is_decoded_and_hashed_once_per_side(zenoh_router, tmp_path, tally):
    from machdr.agent import daemon as agent_daemon
    from machdr.cloud import service
    acfg, ccfg = _configs(tmp_path, zenoh_router)
    cloud, parts = service.build(ccfg)
    agent_d, agent = agent_daemon.build(acfg)
    control = agent_d.components[[type(c).__name__ for c in agent_d.components].index("ControlServer")]
    store = parts["store"]
    with running(cloud), running(agent_d) as alt:
        wait_for(lambda: parts["ingest"].ingest is not None and agent.z.connected, 30,
                 "both daemons on the router")
        out = alt.run(control.handlers["capture"]({"axis": "X", "loop": "both"}))
        assert not out["aborted"]
        wait_for(lambda: [e for e in agent.audit.entries() if e.action in ("verified", "rolled_back")],
                 120, "the recommendation applied and verified")
        wait_for(lambda: len(store.captures("mcu5x")) == 2 and not agent.spool.pending(), 60,
                 "the verification capture ingested")
        assert "X" in store.latest_models("mcu5x")
        rows = store.captures("mcu5x")
    assert [r["loops"] for r in rows] == [["velocity", "position"], ["position"]]
    found = {r["capture_id"]: {side: tally.counts(side, r["capture_id"], r["sha256"])
                               for side in ("agent", "cloud")} for r in rows}
    print("\n(decodes, whole-file sha256) per capture and side:", found)
    for cid, sides in found.items():
        assert sides == {"agent": (0, 1), "cloud": (1, 1)}, (cid, sides)


def test_a_command_line_capture_too(zenoh_router, zenoh_client, tmp_path, tally, monkeypatch,
                                    capsys):
    """`machdr-agent capture` without a daemon: the same workflow, the same counts."""
    import json

    from machdr.agent.cli import main
    from machdr.cloud.ingest import DirStore, Ingest
    monkeypatch.chdir(tmp_path)                 # no agent daemon's control socket here
    (tmp_path / "agent.toml").write_text("[upload]\nchunk_size_bytes = 65536\n")
    store = DirStore(tmp_path / "data")
    with Ingest(zenoh_client(), store) as ingest:
        try:
            main(["capture", "--config", "agent.toml", "--axis", "Y", "--loop", "velocity",
                  "--duration-s", "1", "--json", "--connect", zenoh_router, "--spool", "spool"])
        except SystemExit as e:
            assert not e.code, capsys.readouterr()
        doc = json.loads(capsys.readouterr().out)
        assert doc["published"] and ingest.wait_idle()
    row = store.lookup(doc["capture_id"])
    assert row.size_bytes > 65536                # several chunks: none hashes to the file's sha256
    assert tally.counts("agent", row.capture_id, row.sha256) == (0, 1)
    assert tally.counts("cloud", row.capture_id, row.sha256) == (1, 1)


def _small_file(path: Path) -> Path:
    import numpy as np
    from machdr.shared.driver import Recording
    from machdr.shared.gains import Gains
    from machdr.shared.messages import SIGNALS, CaptureMeta, Excitation
    ex = Excitation(loop="velocity", f0_hz=1, f1_hz=200, duration_s=1, amplitude=1.0,
                    amplitude_unit="rad/s", fade_s=0.1, periods=1)
    meta = CaptureMeta(capture_id="m1-Y-tally-000001", machine_id="m1", axis="Y", axis_kind="linear",
                       loops=["velocity"], gains=Gains(kpp=30, kvp=10, kvi=1000), driver="test",
                       sample_rate_hz=1000.0, block_size=1000, excitation={"velocity": ex},
                       software_version="test", created_utc="2026-12-13T00:00:00Z")
    rng = np.random.default_rng(0)
    with capturefile.CaptureWriter(path, meta) as w:
        w.add_block(Recording(axis="Y", loop="velocity", sample_rate_hz=1000.0,
                              **{s: rng.standard_normal(1000) for s in SIGNALS}))
        w.end_loop("velocity", False)
        return w.finish(False)


def test_the_tally_sees_a_decode_and_a_hash_on_either_side(tmp_path, tally):
    """The counts above can fail: one more read by the agent or the cloud is counted."""
    from machdr.agent import spool
    from machdr.cloud import engine
    from machdr.shared import machine
    p = _small_file(tmp_path / "c.mcap")
    sha = capturefile.sha256_file(p)               # from the test: neither side
    man = spool.manifest_for(p)                    # the agent reads and hashes the file
    from machdr.shared.errors import MachdrError
    with pytest.raises(MachdrError):
        engine.identify_files(machine.load("mcu5x"), [p])   # the cloud reads it (m1 != mcu5x)
    assert tally.counts("agent", man.capture_id, sha) == (1, 1)
    assert tally.counts("cloud", man.capture_id, sha) == (1, 0)
    assert tally.counts("other", man.capture_id, sha) == (0, 2)   # the test's writer, sha256_file
