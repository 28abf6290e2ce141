"""Remote monitoring: a Zenoh client that only subscribes and queries, so it never disturbs agents.

``Fleet`` keeps the latest view of every machine seen (alive, per-axis following error and current,
gains, last capture / recommendation / applied change); ``render`` turns it into a rich table.
"""

from __future__ import annotations

import json
import threading
import time
from collections import defaultdict

import numpy as np
import zenoh
import zenoh.ext as zx

from machdr.shared import topics
from machdr.shared.daemon import undeclare
from machdr.shared.messages import MessageError
from machdr.shared.recommendation import AgentStatus, AuditReport, MonitorBlock, Recommendation
from machdr.shared.zconf import PayloadCaps, payload_bytes


class Fleet:
    """Latest state of every machine, fed by Zenoh callbacks (thread-safe snapshot)."""

    def __init__(self, machine: str = "*", caps: PayloadCaps | None = None):
        self.machine = machine
        self.caps = caps if caps is not None else PayloadCaps()
        self._lock = threading.Lock()
        self.alive: dict[str, bool] = {}
        self.status: dict[str, dict] = {}
        self.axes: dict[str, dict[str, dict]] = defaultdict(dict)
        self.recs: dict[str, dict] = {}
        self.changes: dict[str, list] = defaultdict(list)
        self.gaps: dict[str, int] = defaultdict(int)
        self._subs: list = []

    def start(self, s: zenoh.Session) -> "Fleet":
        m = self.machine
        self._subs = [
            s.liveliness().declare_subscriber(topics.alive(m), self._on_alive, history=True),
            s.declare_subscriber(topics.status(m), self._on_status),
            s.declare_subscriber(topics.audits(m), self._on_audit),
            s.declare_subscriber(topics.recommendations(m), self._on_rec),
        ]
        sub = zx.declare_advanced_subscriber(
            s, topics.monitor(m, "*"), self._on_monitor,
            history=zx.HistoryConfig(detect_late_publishers=True, max_samples=1),
            recovery=zx.RecoveryConfig(heartbeat=True, periodic_queries=None),
            subscriber_detection=False)
        miss = sub.sample_miss_listener(self._on_miss)
        self._subs += [sub, miss]
        return self

    def close(self) -> None:
        undeclare(*self._subs)
        self._subs = []

    def _on_alive(self, smp) -> None:
        with self._lock:
            self.alive[str(smp.key_expr).rsplit("/", 1)[-1]] = smp.kind == zenoh.SampleKind.PUT

    def _on_status(self, smp) -> None:
        try:
            st = AgentStatus.from_bytes(payload_bytes(smp, "status", self.caps))
        except MessageError:
            return
        with self._lock:
            self.status[st.machine_id] = st.model_dump(mode="json")

    def _on_audit(self, smp) -> None:
        try:
            r = AuditReport.from_bytes(payload_bytes(smp, "audit", self.caps))
        except MessageError:
            return
        with self._lock:
            self.changes[r.machine_id].append(r.model_dump(mode="json"))
            del self.changes[r.machine_id][:-50]

    def _on_rec(self, smp) -> None:
        try:
            data = payload_bytes(smp, "recommendation", self.caps)
        except MessageError:
            return
        try:   # a signed envelope: show its payload (a monitor displays; the agent verifies)
            doc = json.loads(data)
            if isinstance(doc, dict) and "payload_b64" in doc:
                import base64
                data = base64.b64decode(doc["payload_b64"], validate=True)
        except (ValueError, TypeError):
            return
        try:
            r = Recommendation.from_bytes(data)
        except MessageError:
            return
        with self._lock:
            self.recs[r.machine_id] = {"rec_id": r.rec_id, "created_utc": r.created_utc,
                                       "axes": {a.axis: a.after.model_dump() for a in r.axes}}

    def _on_monitor(self, smp) -> None:
        try:
            b = MonitorBlock.from_bytes(payload_bytes(smp, "monitor", self.caps))
        except MessageError:
            return
        fe, cur = np.asarray(b.following_error), np.asarray(b.current_a)
        with self._lock:
            self.axes[b.machine_id][b.axis] = {
                "fe_rms": float(np.sqrt(np.mean(fe**2))) if fe.size else None,
                "fe_max": float(np.max(np.abs(fe))) if fe.size else None,
                "current_rms": float(np.sqrt(np.mean(cur**2))) if cur.size else None,
                "gains": b.gains.model_dump(), "state": b.state, "activity": b.activity,
                "seq": b.seq, "at": b.t0_s}

    def _on_miss(self, miss) -> None:
        with self._lock:
            self.gaps[str(miss.source)] += int(miss.nb)

    def snapshot(self) -> dict:
        """JSON-ready view of every machine seen."""
        with self._lock:
            ids = sorted(set(self.alive) | set(self.status) | set(self.axes))
            out = {}
            for mid in ids:
                st = self.status.get(mid, {})
                applied = [c for c in self.changes.get(mid, []) if c["action"] == "applied"]
                out[mid] = {"alive": self.alive.get(mid, False), "policy": st.get("policy"),
                            "gains": st.get("gains", {}), "axes": dict(self.axes.get(mid, {})),
                            "last_capture": st.get("last_capture"),
                            "last_recommendation": st.get("last_recommendation")
                            or self.recs.get(mid, {}).get("rec_id"),
                            "last_applied": st.get("last_applied"),
                            "applied_changes": len(applied), "pending": st.get("pending", []),
                            "recent_changes": list(self.changes.get(mid, []))[-5:]}
            return {"machines": out, "monitoring_gaps": sum(self.gaps.values())}


def render(snap: dict):
    """A rich Table of the snapshot."""
    from rich.table import Table
    t = Table(title=f"Machine Dr. fleet — {time.strftime('%H:%M:%S')}")
    for col in ("machine", "alive", "axis", "state", "FE rms µm", "FE max µm", "I rms A",
                "Kpp", "Kvp", "Kvi", "last capture", "last rec", "applied"):
        t.add_column(col, overflow="fold")   # a narrow terminal wraps, never hides
    for mid, m in snap["machines"].items():
        axes = m["axes"] or {a: {} for a in m["gains"]}
        for i, (ax, v) in enumerate(sorted(axes.items())):
            g = v.get("gains") or m["gains"].get(ax, {})
            um = lambda x: "-" if x is None else f"{x * 1e6:.2f}"  # noqa: E731
            t.add_row(mid if i == 0 else "", ("yes" if m["alive"] else "NO") if i == 0 else "", ax,
                      v.get("activity") or v.get("state", "-"), um(v.get("fe_rms")), um(v.get("fe_max")),
                      "-" if v.get("current_rms") is None else f"{v['current_rms']:.2f}",
                      *(f"{g.get(k, 0):.4g}" if g else "-" for k in ("kpp", "kvp", "kvi")),
                      (m["last_capture"] or "-")[-22:] if i == 0 else "",
                      (m["last_recommendation"] or "-")[:10] if i == 0 else "",
                      (m["last_applied"] or "-")[:10] if i == 0 else "")
    return t


def query(s: zenoh.Session, machine: str, what: str, timeout_s: float = 5.0,
          caps: PayloadCaps | None = None):
    """Ask the cloud's queryable; raises LookupError if no cloud answers."""
    for r in s.get(topics.service(machine, what), timeout=timeout_s):
        if r.ok is not None:
            return json.loads(payload_bytes(r.ok, "reply", caps or PayloadCaps()))
        raise LookupError(r.err.payload.to_string())
    raise LookupError("no cloud answered")
