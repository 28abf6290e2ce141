"""`machdr-cloud demo`: from nothing to a tuned (simulated) MCU-5X, with real processes.

The cloud daemon hosts the Zenoh router; the agent daemon runs the simulated TNC640 under the
``auto`` policy. Every axis is captured (both loops), identified and tuned with synchronisation;
the agent checks and applies the recommendation, re-captures to verify it, and once the cloud
has acknowledged every capture and audit entry the demo stops both daemons, prints the
before/after tables (paper Tables 2, 5 and 8) and writes the HTML report. Everything it made
is in one output folder; every process it started is stopped.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from machdr.shared import gains as gainset
from machdr.shared import machine as machines
from machdr.shared.errors import MachdrError

BIN = Path(sys.executable).parent


class DemoError(MachdrError, RuntimeError):
    hint = "see agent.log and cloud.log in the output folder"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _configs(out: Path, endpoint: str, duration_s: float) -> tuple[Path, Path]:
    agent = out / "agent.toml"
    agent.write_text(f"""# written by machdr-cloud demo
[agent]
machine = "mcu5x"
out_dir = "captures"
spool_dir = "spool"
[zenoh]
connect = ["{endpoint}"]
[daemon]
state_dir = "agent-state"
policy = "auto"
status_period_s = 0.5
resend_period_s = 1.0
verify_duration_s = {max(duration_s, 2.0)}
[excitation.velocity]
duration_s = {duration_s}
[excitation.position]
duration_s = {duration_s}
""")
    cloud = out / "cloud.toml"
    cloud.write_text(f"""# written by machdr-cloud demo
[cloud]
data_dir = "cloud-data"
[zenoh]
listen = ["{endpoint}"]
""")
    return agent, cloud


def _wait(pred, timeout_s: float, what: str):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.2)
    raise DemoError(f"timed out after {timeout_s:g} s waiting for {what}")


SETTLE_S = 60.0   # the agent re-sends every resend_period_s (1 s here); a capture takes < 1 s


def _drain(out: Path, state: Path, machine_id: str, timeout_s: float) -> None:
    """Wait until the cloud has acknowledged everything the agent sent: its spool is empty (the
    verification captures are spooled just before the "verified" entry) and so is the audit
    outbox. Stopping the cloud earlier lost the verification captures still on their way."""
    from machdr.agent.audit import AuditLog

    def left() -> tuple[list[str], int]:
        spooled = sorted(p.stem for p in (out / "spool" / "pending").glob("*.mcap"))
        log = AuditLog(state / "audit.db", machine_id)
        try:
            return spooled, len(log.unpublished())
        finally:
            log.close()
    end = time.monotonic() + timeout_s
    while True:
        spooled, audits = left()
        if not spooled and not audits:
            return
        if time.monotonic() > end:
            raise DemoError(f"timed out after {timeout_s:g} s waiting for the cloud to acknowledge "
                            f"{len(spooled)} spooled capture(s) ({', '.join(spooled) or '-'}) and "
                            f"{audits} audit entr{'y' if audits == 1 else 'ies'}; the report would "
                            "lack them", hint="see agent.log and cloud.log in the output folder; "
                            "the captures stay in spool/pending")
        time.sleep(0.2)


class Procs:
    """The processes the demo started; all stopped (SIGTERM, then SIGKILL) on exit."""

    def __init__(self, out: Path):
        self.out, self.procs = out, {}

    def start(self, name: str, *args: str) -> None:
        log = open(self.out / f"{name}.log", "ab")
        self.procs[name] = subprocess.Popen([str(BIN / args[0]), *args[1:]], cwd=self.out,
                                            stdout=log, stderr=subprocess.STDOUT)

    def alive(self, name: str) -> bool:
        return self.procs[name].poll() is None

    def stop_all(self) -> dict[str, int]:
        codes = {}
        for name in reversed(list(self.procs)):
            p = self.procs[name]
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                codes[name] = p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = p.wait()
        return codes


def run(out: Path, duration_s: float = 10.0, say=print) -> dict:
    """The whole demo; returns the summary document (also written as summary.json)."""
    from machdr.agent import control
    from machdr.agent.audit import AuditLog

    t0 = time.monotonic()
    out.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    agent_toml, cloud_toml = _configs(out, endpoint, duration_s)
    m = machines.load("mcu5x")
    procs = Procs(out)
    state = out / "agent-state"
    try:
        procs.start("cloud", "machdr-cloud", "run", "-c", str(cloud_toml))
        time.sleep(0.5)
        procs.start("agent", "machdr-agent", "run", "-c", str(agent_toml))
        _wait(lambda: control.daemon_running(state) or not procs.alive("agent"), 60, "the agent")
        if not procs.alive("agent") or not procs.alive("cloud"):
            raise DemoError("a daemon exited at start")
        say(f"[{time.monotonic() - t0:5.1f} s] cloud (router on {endpoint}) and agent running")
        before = control.request(state, "status")["gains"]
        for ax in m.axes:
            r = control.request(state, "capture", axis=ax, loop="both")
            say(f"[{time.monotonic() - t0:5.1f} s] captured {ax}: {r['capture_id']} ({r['upload']})")

        def audit(action):
            log = AuditLog(state / "audit.db", m.id)
            try:
                return [e for e in log.entries() if e.action == action]
            finally:
                log.close()
        applied = _wait(lambda: audit("applied"), 120, "the recommendation to be applied")
        say(f"[{time.monotonic() - t0:5.1f} s] recommendation {applied[0].rec_id} applied (auto policy)")
        ver = _wait(lambda: audit("verified") or audit("rolled_back"), 120, "the verification")
        say(f"[{time.monotonic() - t0:5.1f} s] verification: {ver[0].reason}")
        after = control.request(state, "status")["gains"]
        _drain(out, state, m.id, SETTLE_S)
        say(f"[{time.monotonic() - t0:5.1f} s] every capture and audit entry acknowledged by the cloud")
    finally:
        codes = procs.stop_all()
    summary = _summary(out, m, before, after, applied[0].rec_id, ver[0])
    summary["exit_codes"] = codes
    summary["report"] = str(_report(out, m))
    summary["elapsed_s"] = round(time.monotonic() - t0, 1)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    return summary


def _summary(out: Path, m, before: dict, after: dict, rec_id: str, verification) -> dict:
    """Identified models, gains and metrics before/after, and the virtual circular test."""
    from machdr.shared.gains import Gains
    from machdr.simulator.cli import virtual_circle

    from .store import Store
    st = Store(out / "cloud-data" / "history.db")
    try:
        models = {a: r["model"] for a, r in st.latest_models(m.id).items()}
        rec = next(r for r in st.recommendations(m.id) if r["rec_id"] == rec_id)
    finally:
        st.close()
    doc = rec["design"]
    axes = {}
    for a in doc["axes"]:
        md = models.get(a["axis"], {})
        axes[a["axis"]] = {"identified": md.get("params"), "stderr": md.get("stderr"),
                           "groups": md.get("groups"), "resonance_hz": md.get("resonance_hz"),
                           "warnings": md.get("warnings", []),
                           "before": before[a["axis"]], "after": after[a["axis"]],
                           "predicted_before": a["predicted_before"], "predicted": a["predicted"],
                           "binding": a["binding"], "infeasible": a["infeasible"]}
    g_after = {k: Gains(**v) for k, v in after.items()}
    circles = []
    for plane in ("XY", "XZ", "YZ"):
        b = virtual_circle(m, plane, None, seed=1)
        c = virtual_circle(m, plane, g_after, seed=1)
        circles.append({"plane": plane, "before": b, "after": c})
    return {"machine": m.id, "rec_id": rec_id, "groups": doc["groups"], "axes": axes,
            "circle": circles, "verification": verification.reason, "output": str(out)}


def _report(out: Path, m) -> Path:
    from .report import write_report
    from .store import Store
    st = Store(out / "cloud-data" / "history.db")
    try:
        return write_report(st, out / "cloud-data", m.id, out / "report", machine=m)
    finally:
        st.close()


def _f(v, p=3) -> str:
    return "-" if v is None else f"{v:.{p}g}"


def tables(s: dict) -> str:
    """The before/after tables as text (paper Tables 2, 5 and 8)."""
    lines = [f"Machine {s['machine']}: recommendation {s['rec_id']}, "
             f"common position bandwidth {s['groups'][0]['bw_hz']:.2f} Hz "
             f"(set by {s['groups'][0].get('limited_by', '?')})", "",
             "Identified parameters (cf. Table 2)",
             f"{'axis':4} {'Jm kg·m²':>10} {'Bm N·m·s/rad':>13} {'Mt kg':>8} {'Ct N·s/m':>10} "
             f"{'K N/m':>10} {'K/Mt 1/s²':>10} {'f_res Hz':>8}"]
    for a, v in s["axes"].items():
        p, g = v["identified"] or {}, v["groups"] or {}
        lines.append(f"{a:4} {_f(p.get('jm'), 4):>10} {_f(p.get('bm'), 4):>13} {_f(p.get('mt'), 4):>8} "
                     f"{_f(p.get('ct'), 4):>10} {_f(p.get('k'), 4):>10} {_f(g.get('k_mt'), 4):>10} "
                     f"{_f(v['resonance_hz'], 4):>8}")
    lines += ["", "Gains and loop metrics, before -> after (cf. Table 5)",
              f"{'axis':4} {'Kpp 1/s':>16} {'Kvp A·s/rad':>16} {'Kvi A/rad':>18} {'BWpos Hz':>13} "
              f"{'BWvel Hz':>13} {'GMp dB':>11} {'PMp deg':>11}"]
    for a, v in s["axes"].items():
        b, n, pb, pa = v["before"], v["after"], v["predicted_before"], v["predicted"]
        arrow = lambda x, y, q=4: f"{_f(x, q)}->{_f(y, q)}"  # noqa: E731
        lines.append(f"{a:4} {arrow(b['kpp'], n['kpp']):>16} {arrow(b['kvp'], n['kvp']):>16} "
                     f"{arrow(b['kvi'], n['kvi']):>18} "
                     f"{arrow(pb['position']['bw_hz'], pa['position']['bw_hz'], 3):>13} "
                     f"{arrow(pb['velocity']['bw_hz'], pa['velocity']['bw_hz'], 3):>13} "
                     f"{arrow(pb['position']['gm_db'], pa['position']['gm_db'], 3):>11} "
                     f"{arrow(pb['position']['pm_deg'], pa['position']['pm_deg'], 3):>11}")
        extra = gainset.text(n).partition(" ")[2]
        if extra:   # the feedforward and the filters designed with the gains
            lines.append(f"     settings: {extra}")
        for x in v["infeasible"]:
            lines.append(f"     ! {x.get('constraint') if isinstance(x, dict) else x}: "
                         f"{(x.get('reason') if isinstance(x, dict) else '')[:110]}")
    lines += ["", "Virtual circular test, R = 1 mm at 8 Hz, simulator with realism (cf. Table 8)",
              f"{'plane':5} {'contour RMSE mm':>18} {'contour max mm':>18} {'tracking RMSE mm':>28}"]
    for c in s["circle"]:
        b, a = c["before"], c["after"]
        tb = "/".join(f"{v:.3f}" for v in b["tracking_rmse_mm"].values())
        ta = "/".join(f"{v:.3f}" for v in a["tracking_rmse_mm"].values())
        lines.append(f"{c['plane']:5} {b['contour_rmse_mm']:8.4f}->{a['contour_rmse_mm']:<8.4f} "
                     f"{b['contour_max_mm']:8.4f}->{a['contour_max_mm']:<8.4f} {tb:>13}->{ta}")
    lines += ["", f"Verification after apply: {s['verification']}",
              f"Report: {s['report']}", f"Everything is in {s['output']}"]
    return "\n".join(lines)
