"""Faults survived, with real processes on 127.0.0.1 (issue 7, "Faults survived").

Each test starts a router, ``machdr-cloud run`` and/or ``machdr-agent run`` as processes, breaks
something for real (SIGKILL, a router restart, a full or read-only file system) and checks what is
left afterwards: on disk, in the cloud's SQLite history, in the agent's audit log and in the
simulated control's parameter memory. Every wait is bounded; every process is stopped in
``finally``.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.testkit import agent_doc, audit_entries, cloud_doc, free_port, spawn, toml_text, wait_for

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
MACHINES = Path(__file__).resolve().parents[2] / "shared" / "machines"

# The router runs in a child process so it can be killed and started again on the same port.
ROUTER = """
import signal, sys
from machdr.shared import zconf
signal.signal(signal.SIGTERM, lambda *a: None)
with zconf.router([sys.argv[1]]):
    print("router up", flush=True)
    signal.pause()
"""


def count(text: str, pattern: str) -> int:
    return len(re.findall(pattern, text))


def link_changes(text: str) -> list[str]:
    """The Zenoh link changes a daemon logged after its first loss: "down" / "up" in order
    (the wording of the first connect and of a reconnect may differ)."""
    ev = ["down" if "lost the router" in m else "up"
          for m in re.findall(r"zenoh: (?:lost the router|(?:re)?connected to router)", text)]
    return ev[ev.index("down"):] if "down" in ev else []


class Rig:
    """A router (child process), a cloud and an agent in one folder, all on 127.0.0.1.

    ``agent_extra`` / ``cloud_extra`` are TOML appended to the configs (sections not already
    present). The cloud knows mcu5x with every axis as its own sync group (``mcu5x-solo.toml``),
    so one capture of one axis is enough to identify *and* tune it.
    """

    def __init__(self, root: Path, *, policy: str = "manual", agent_extra: str = "",
                 cloud_extra: str = "", data_dir: str = "cloud-data", out_dir: str = "captures",
                 spool_dir: str = "spool"):
        self.root = root
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.state = root / "state"
        self.data = root / data_dir
        self.out = root / out_dir
        self.spool = root / spool_dir
        self.agent_toml, self.cloud_toml = root / "agent.toml", root / "cloud.toml"
        solo = (MACHINES / "mcu5x.toml").read_text()
        (root / "mcu5x-solo.toml").write_text(
            re.sub(r"(?m)^sync_groups = .*$", "sync_groups = []", solo))
        doc = agent_doc(self.endpoint, duration_s=2.0, policy=policy, verify=False,
                        monitor_block_s=0.02, resend_period_s=0.5, lease_ms=1000)
        doc["agent"].update(out_dir=out_dir, spool_dir=spool_dir)
        doc["upload"].update(ack_timeout_s=2.0, match_timeout_s=1.0)
        self.agent_toml.write_text(toml_text(doc) + agent_extra + "\n")
        doc = cloud_doc(self.endpoint, summary_s=0.5, data_dir=data_dir)
        doc["zenoh"]["lease_ms"] = 1000
        doc["machines"] = {"mcu5x": {"file": "mcu5x-solo.toml"}}
        self.cloud_toml.write_text(toml_text(doc) + cloud_extra + "\n")
        self.procs: dict[str, subprocess.Popen] = {}

    # --- processes ------------------------------------------------------------------------
    def router_start(self, timeout_s: float = 15.0) -> None:
        log = open(self.root / "router.log", "ab")
        self.procs["router"] = subprocess.Popen([sys.executable, "-c", ROUTER, self.endpoint],
                                                stdout=log, stderr=subprocess.STDOUT)

        def listening() -> bool:
            if self.procs["router"].poll() is not None:
                pytest.fail(f"router exited: {(self.root / 'router.log').read_text()[-500:]}")
            with socket.socket() as s:
                return s.connect_ex(("127.0.0.1", self.port)) == 0
        wait_for(listening, timeout_s, "the router to listen", every_s=0.05)

    def start(self, name: str) -> None:
        args = {"cloud": ["machdr-cloud", "run", "-c", str(self.cloud_toml)],
                "agent": ["machdr-agent", "run", "-c", str(self.agent_toml)]}[name]
        self.procs[name] = spawn(self.root, name, *args)

    def kill(self, name: str, sig: int = signal.SIGKILL) -> int:
        p = self.procs.pop(name)
        p.send_signal(sig)
        return p.wait(timeout=30)

    def stop_all(self) -> None:
        """SIGTERM everything (agent first, router last); SIGKILL what does not stop in time."""
        for name in ("agent", "cloud", "router"):
            p = self.procs.pop(name, None)
            if p is None:
                continue
            p.terminate()
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)

    def wait(self, pred, timeout_s: float, what: str, every_s: float = 0.1):
        """:func:`wait_for`, failing at once (with its log) if a daemon exited meanwhile."""
        def check():
            for name, p in self.procs.items():
                if p.poll() is not None:
                    pytest.fail(f"{name} exited {p.returncode} while waiting for {what}: "
                                f"{self.log(name)[-1500:]}")
            return pred()
        return wait_for(check, timeout_s, what, every_s)

    def wait_agent(self, timeout_s: float = 30.0) -> None:
        from machdr.agent import control
        self.wait(lambda: control.daemon_running(self.state), timeout_s, "the agent's control socket")

    # --- what is left -----------------------------------------------------------------------
    def log(self, name: str) -> str:
        p = self.root / f"{name}.log"
        return p.read_text(errors="replace") if p.exists() else ""

    def audit(self) -> list:
        return audit_entries(self.state)

    def sql(self, query: str, *args) -> list[tuple]:
        """Read the cloud's history directly (a WAL reader never blocks the daemon)."""
        db = self.data / "history.db"
        if not db.exists():
            return []
        c = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)
        try:
            return c.execute(query, args).fetchall()
        except sqlite3.OperationalError:   # tables not created yet
            return []
        finally:
            c.close()

    def integrity(self) -> str:
        """PRAGMA integrity_check of the history, opened read-write as the daemon would
        (a WAL left by a SIGKILL is recovered on open)."""
        c = sqlite3.connect(self.data / "history.db", timeout=10)
        try:
            return c.execute("PRAGMA integrity_check").fetchone()[0]
        finally:
            c.close()

    def status(self) -> dict:
        from machdr.agent import control
        return control.request(self.state, "status", timeout_s=30)

    def capture(self, axis: str, loop: str = "both", background: bool = False,
                duration_s: float | None = None):
        args = [str(BIN / "machdr-agent"), "capture", "-c", str(self.agent_toml), "--axis", axis,
                "--loop", loop, "--json"]
        if duration_s:
            args += ["--duration-s", str(duration_s)]
        if background:
            return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                    text=True, cwd=self.root)
        r = subprocess.run(args, capture_output=True, text=True, timeout=60, cwd=self.root)
        if r.returncode != 0:
            pytest.fail(f"capture exited {r.returncode}: {r.stderr.strip()[-800:]}")
        return json.loads(r.stdout)


@pytest.fixture
def rig(tmp_path):
    made: list[Rig] = []

    def make(**kw) -> Rig:
        made.append(Rig(tmp_path, **kw))
        return made[-1]
    try:
        yield make
    finally:
        for r in made:
            r.stop_all()


def pending_files(rig: Rig) -> list[Path]:
    d = rig.spool / "pending"
    return sorted(d.iterdir()) if d.exists() else []


# --- 1. router restart ---------------------------------------------------------------------

def test_router_restart_during_monitoring_and_upload(rig):
    """The router dies twice: while only monitoring streams, and the moment a capture is spooled
    for upload. The agent (and the cloud) reconnect by themselves, logging each change once; the
    test's Fleet monitor (advanced subscriber) counts the monitoring gap; the capture arrives once."""
    from machdr.cloud.monitor import Fleet
    from machdr.shared import zconf

    r = rig()
    r.router_start()
    r.start("cloud")
    r.start("agent")
    r.wait_agent()
    # the cloud connected and hearing the agent, before the first outage
    r.wait(lambda: r.sql("select count(*) from machines") == [(1,)], 30, "the cloud to see the agent")
    with zconf.session("client", connect=[r.endpoint], connect_timeout_ms=5000) as s:
        fleet = Fleet("mcu5x").start(s)
        try:
            def seq() -> int | None:
                return fleet.snapshot()["machines"].get("mcu5x", {}).get("axes", {}).get("X", {}).get("seq")
            r.wait(seq, 20, "monitoring blocks at the test's monitor")
            assert fleet.snapshot()["monitoring_gaps"] == 0

            # Outage 1: monitoring only. 2.5 s of blocks at 50 blocks/s is more than the
            # publisher's cache (50 samples), so the subscriber cannot recover them all.
            r.kill("router")
            before = seq()
            time.sleep(2.5)
            r.router_start()
            r.wait(lambda: link_changes(r.log("agent")) == ["down", "up"], 20,
                     "the agent to log its reconnection")
            r.wait(lambda: (seq() or 0) > before + 10, 20, "monitoring to flow again")
            gaps = r.wait(lambda: fleet.snapshot()["monitoring_gaps"], 10,
                            "the sample-miss listener to report the gap")
            # at most the blocks published meanwhile (one seq = one block per axis, 5 axes)
            assert 0 < gaps <= (seq() - before) * 5
            print(f"outage 1: {gaps} of {(seq() - before) * 5} monitoring blocks reported missing")

            # Outage 2: the router dies as soon as the capture is spooled (the upload starts).
            p = r.capture("X", loop="velocity", background=True)
            try:
                r.wait(lambda: [f for f in pending_files(r) if f.suffix == ".json"], 30,
                         "the capture to be spooled", every_s=0.005)
                r.kill("router")
                out, err = p.communicate(timeout=30)
            finally:
                p.kill()
            assert p.returncode == 0, err
            cid = json.loads(out)["capture_id"]
            time.sleep(1.5)
            print("outage 2: capture stored before the restart:",
                  r.sql("select count(*) from captures where capture_id = ?", cid))
            r.router_start()
            r.wait(lambda: not pending_files(r), 30, "the spool to drain after the restart")
            time.sleep(1.5)   # three more re-send periods: still stored once
            assert r.sql("select count(*) from captures where capture_id = ?", cid) == [(1,)]
            assert count(r.log("cloud"), f"capture {cid}: stored") == 1
            assert r.sql("select count(*) from captures") == [(1,)]
        finally:
            fleet.close()
    # Once per state change: two outages, two losses and two reconnections, in both daemons.
    for name in ("agent", "cloud"):
        assert link_changes(r.log(name)) == ["down", "up", "down", "up"], name


# --- 2. cloud SIGKILL ----------------------------------------------------------------------

def test_cloud_sigkill_during_ingest_and_tuning(rig):
    """SIGKILL the cloud the moment a capture file appears in its data dir (inside the store
    step of ingest), then again while the identify+tune job of that capture is 'running' after
    its model is stored (inside tuning). After each restart the history passes an integrity
    check; the capture is there once; the job runs again and its recommendation reaches the
    agent."""
    r = rig()
    r.router_start()
    r.start("cloud")
    r.start("agent")
    r.wait_agent()
    cap_dir = r.data / "captures" / "mcu5x" / "X"

    # Kill 1: during ingest.
    p = r.capture("X", background=True)
    try:
        r.wait(lambda: cap_dir.exists() and list(cap_dir.iterdir()), 30,
               "the capture file in the cloud's data dir", every_s=0.002)
        r.kill("cloud")
        out, err = p.communicate(timeout=30)
    finally:
        p.kill()
    assert p.returncode == 0, err
    cid = json.loads(out)["capture_id"]
    print("kill 1: files", sorted(f.name for f in cap_dir.iterdir()),
          "rows", r.sql("select count(*) from captures"), "jobs", r.sql("select state from jobs"))
    assert r.integrity() == "ok"
    r.start("cloud")

    # Kill 2: during tuning (the model is stored, the job still running).
    t0 = time.monotonic()
    r.wait(lambda: r.sql("select count(*) from models") == [(1,)]
           and r.sql("select state from jobs") == [("running",)], 60,
           "the model stored and the job still running", every_s=0.01)
    r.kill("cloud")
    print(f"kill 2: {time.monotonic() - t0:.2f} s after the restart;",
          "jobs", r.sql("select state from jobs"), "recs", r.sql("select count(*) from recommendations"))
    assert r.integrity() == "ok"
    assert r.sql("select count(*) from recommendations") == [(0,)]
    r.start("cloud")
    r.wait(lambda: r.sql("select state from jobs") == [("done",)], 60, "the resumed job to finish")
    rec_id = r.wait(lambda: r.sql("select rec_id from recommendations"), 10, "a recommendation")[0][0]
    r.wait(lambda: [e for e in r.audit() if e.action == "pending" and e.rec_id == rec_id], 20,
           "the recommendation pending at the agent")
    r.wait(lambda: not pending_files(r), 20, "the agent's spool to drain")
    assert count(r.log("cloud"), "resuming identify\\+tune job") >= 1
    assert r.sql("select capture_id from captures") == [(cid,)]
    assert r.sql("select count(*) from models") == [(1,)]       # identify was not redone
    assert r.integrity() == "ok"
    assert not [f for f in cap_dir.iterdir() if f.suffix != ".mcap"]   # no .tmp left behind


# --- 3. agent SIGKILL ----------------------------------------------------------------------

def _recommendation(seq: int, factor: float, axes=("X", "Z")):
    """A recommendation that passes the agent's checks (Kpp × factor on X and Z)."""
    import datetime as dt

    from machdr.shared import machine
    from machdr.shared.gains import Gains
    from machdr.shared.recommendation import (AxisModel, AxisRecommendation, LoopPrediction,
                                              Recommendation)
    m = machine.load("mcu5x")
    recs = []
    for a in axes:
        g = m.axes[a].gains
        recs.append(AxisRecommendation(
            axis=a, before=g, after=Gains(kpp=g.kpp * factor, kvp=g.kvp, kvi=g.kvi),
            model=AxisModel.from_axis(a, m.axes[a]),
            predicted={"velocity": LoopPrediction(), "position": LoopPrediction()}))
    return Recommendation(rec_id=f"fault{seq:04d}", machine_id="mcu5x", seq=seq,
                          created_utc=dt.datetime.now(dt.timezone.utc).isoformat(), axes=recs)


def _memory(r: Rig) -> dict:
    """The simulated control's parameter memory: the gains "on the machine" (written at the
    first gain write; {} before)."""
    f = r.state / "sim-nc-memory.json"
    return json.loads(f.read_text())["gains"] if f.exists() else {}


def _same(a: dict, b: dict) -> bool:
    """Two {axis: {kpp, kvp, kvi}} sets equal to float round-off, on the same axes."""
    return a.keys() == b.keys() and all(a[x] == pytest.approx(b[x], rel=1e-9) for x in a)


def test_agent_sigkill_during_capture_and_apply(rig):
    """SIGKILL the agent while a capture file is being written, then while an apply is between
    its two axis writes (X new, Z old on the control). After each restart: the partial file is
    set aside and named in the audit log; the gains are the old set on every axis (the
    interrupted apply is rolled back), never a mix."""
    from machdr.shared import capturefile, topics, zconf
    from machdr.shared.errors import CaptureFileError

    r = rig(policy="auto", agent_extra="[sim]\nwrite_delay_s = 0.4\n")
    r.router_start()
    r.start("agent")
    r.wait_agent()
    old = r.status()["gains"]

    # Kill 1: during a capture, once a few blocks are on disk.
    p = r.capture("X", background=True)
    try:
        part = r.wait(lambda: [f for f in r.out.glob("*.part") if f.stat().st_size > 100_000], 30,
                      "a partly written capture", every_s=0.01)[0]
        r.kill("agent")
        p.communicate(timeout=30)
    finally:
        p.kill()
    assert p.returncode != 0            # the CLI saw its daemon die; nothing claims success
    r.start("agent")
    r.wait_agent()
    assert not list(r.out.glob("*.part"))
    kept = r.out / "partial" / part.name
    assert kept.exists()
    note = [e for e in r.audit() if e.action == "aborted" and part.name in e.reason]
    assert len(note) == 1 and "samples recoverable" in note[0].reason, [e.reason for e in r.audit()]
    with pytest.raises(CaptureFileError):
        capturefile.read(kept)          # the strict reader refuses it ...
    rec = capturefile.read(kept, recover=True)     # ... the complete prefix is readable
    assert sum(len(x) for x in rec.recordings.values()) > 0
    assert not pending_files(r)         # never spooled: a partial file does not reach the cloud
    assert _same(r.status()["gains"], old)

    # Kill 2: during an apply, after X is written and before Z is.
    rec = _recommendation(1, 1.2)
    new = {a.axis: a.after.model_dump() for a in rec.axes}
    with zconf.session("client", connect=[r.endpoint], connect_timeout_ms=5000) as s:
        pub = s.declare_publisher(topics.recommendation("mcu5x", "XZ"))
        r.wait(lambda: pub.matching_status.matching, 10, "the agent's recommendation subscriber")
        pub.put(rec.to_bytes())
        r.wait(lambda: _memory(r).get("X") == pytest.approx(new["X"]), 20,
               "X written on the control", every_s=0.01)
        r.kill("agent")
        pub.undeclare()
    mixed = _memory(r)
    assert mixed["X"] == pytest.approx(new["X"]) and mixed["Z"] == pytest.approx(old["Z"])
    r.start("agent")
    r.wait_agent()
    assert _same(_memory(r), old), _memory(r)
    assert _same(r.status()["gains"], old)
    entries = [e for e in r.audit() if e.rec_id == rec.rec_id]
    assert {e.axis for e in entries if e.action == "applying"} == {"X", "Z"}
    assert not [e for e in entries if e.action == "applied"]
    back = [e for e in entries if e.action == "rolled_back"]
    assert {e.axis for e in back} == {"X", "Z"}
    assert all("recovered an interrupted apply" in e.reason for e in back)
    assert count(r.log("agent"), f"recovered interrupted apply {rec.rec_id}") == 1


# --- 4. disk full, read-only ---------------------------------------------------------------

def _mount_tmpfs(path: Path, size: str = "16m", ro: bool = False) -> None:
    """A tiny file system of its own: root ignores permission bits, not ENOSPC or EROFS."""
    path.mkdir(parents=True, exist_ok=True)
    opts = f"size={size}" + (",ro" if ro else "")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()}): needs root/CAP_SYS_ADMIN")


def _remount(path: Path, mode: str) -> None:
    subprocess.run(["mount", "-o", f"remount,{mode}", str(path)], check=True, capture_output=True)


def _fill(path: Path, leave_bytes: int) -> Path:
    st = os.statvfs(path)
    f = path / "filler"
    with open(f, "wb") as fh:
        fh.write(b"\0" * max(0, st.f_bavail * st.f_frsize - leave_bytes))
    return f


def _litter(path: Path) -> list[str]:
    """Half-written files anywhere below ``path``."""
    return sorted(str(p) for p in path.rglob("*") if p.suffix in (".tmp", ".part"))


def test_disk_full_and_read_only(rig, tmp_path):
    """The cloud's data dir fills up, then the agent's capture dir fills up and goes read-only;
    a cloud started on a read-only data dir. Each time: one clear line, the daemons keep serving
    (queries, status, monitoring), no half-written file is left, and once space is back the
    spooled capture is stored exactly once."""
    cloud_fs, agent_fs = tmp_path / "cloud-data", tmp_path / "agent-data"
    _mount_tmpfs(cloud_fs)
    _mount_tmpfs(agent_fs)
    r = rig(data_dir="cloud-data", out_dir="agent-data/captures", spool_dir="agent-data/spool")
    try:
        r.router_start()
        r.start("cloud")
        r.start("agent")
        r.wait_agent()
        r.wait(lambda: r.sql("select count(*) from machines") == [(1,)], 20, "the cloud to see the agent")

        # A. The cloud's disk is full: the capture is refused in one line, nothing half-written
        # stays, the agent keeps it spooled, the cloud still answers queries.
        filler = _fill(cloud_fs, 200_000)
        out = r.capture("X", loop="velocity")
        cid = out["capture_id"]
        assert not out["published"] and out["upload"] == "upload pending (spooled)"
        r.wait(lambda: f"capture {cid} not stored" in r.log("cloud"), 20, "the cloud's error line")
        assert "No space left on device" in r.log("cloud")
        assert "Traceback" not in r.log("cloud")
        assert not _litter(cloud_fs)
        assert r.sql("select count(*) from captures") == [(0,)]
        assert [f.name for f in pending_files(r)] == [f"{cid}.json", f"{cid}.mcap"]
        hist = subprocess.run([str(BIN / "machdr-cloud"), "history", "mcu5x", "--connect",
                               r.endpoint, "--json"], capture_output=True, text=True, timeout=30)
        assert hist.returncode == 0, hist.stderr       # still serving
        time.sleep(1.0)                                # a few more failing re-sends and summaries
        # logged once per state change (failing / working again), not once per failed write
        text = r.log("cloud")
        assert count(text, "history write failed") <= count(text, "history writes work again") + 1
        filler.unlink()
        r.wait(lambda: not pending_files(r), 30, "the re-sent capture to be stored")
        assert r.sql("select capture_id from captures") == [(cid,)]
        assert r.integrity() == "ok" and not _litter(cloud_fs)

        # B. The agent's capture dir is full, then read-only: the capture fails with a clear
        # error, its partial file is removed (not left to hold the space), the agent serves on.
        filler = _fill(agent_fs, 150_000)
        for fault, text in (("full", "No space left on device"), ("read-only", "Read-only file system")):
            if fault == "read-only":
                filler.unlink()
                _remount(agent_fs, "ro")
            p = r.capture("X", loop="velocity", background=True)
            _, err = p.communicate(timeout=60)
            assert p.returncode == 1 and text in err and str(r.out) in err, err
            assert len(err.strip().splitlines()) == 1, err
            assert not _litter(agent_fs) and not pending_files(r)
            assert r.status()["machine_id"] == "mcu5x"      # the control socket still answers
            assert any(e.action == "aborted" and text in e.reason for e in r.audit())
        _remount(agent_fs, "rw")
        out = r.capture("X", loop="velocity")
        assert out["published"], out
        assert r.sql("select count(*) from captures") == [(2,)]

        # C. A cloud started on a read-only data dir refuses to start, in one line.
        ro = tmp_path / "ro-data"
        _mount_tmpfs(ro, size="1m", ro=True)
        try:
            (tmp_path / "ro.toml").write_text(r.cloud_toml.read_text().replace(
                'data_dir = "cloud-data"', 'data_dir = "ro-data"'))
            c = subprocess.run([str(BIN / "machdr-cloud"), "run", "-c", str(tmp_path / "ro.toml")],
                               capture_output=True, text=True, timeout=60, cwd=tmp_path)
            assert c.returncode == 1 and "cannot open history database" in c.stderr, c.stderr
            assert "Traceback" not in c.stderr and not list(ro.iterdir())
        finally:
            subprocess.run(["umount", str(ro)], capture_output=True)
    finally:
        r.stop_all()
        for fs in (cloud_fs, agent_fs):
            if subprocess.run(["umount", str(fs)], capture_output=True).returncode != 0:
                subprocess.run(["umount", "-l", str(fs)], capture_output=True)
