"""The agent daemon's smaller components: crash recovery, the audit outbox, presence (liveliness
and status), the upload spool and scheduled captures."""

from __future__ import annotations

import asyncio
import logging
import time

from machdr.shared import topics
from machdr.shared.daemon import Daemon, undeclare
from machdr.shared.errors import MachdrError
from machdr.shared.gains import Gains
from machdr.shared.messages import MessageError
from machdr.shared.recommendation import AgentStatus
from machdr.shared.zconf import payload_bytes

from . import apply as ap
from .control import ControlServer
from .state import JSON, Agent

log = logging.getLogger("machdr.agent")


class Recovery:
    """At start, finish what a crash interrupted: a half-done apply is rolled back to the old
    gains on every axis it touched (never a mix), and partial capture files are set aside."""

    name = "recovery"

    def __init__(self, agent: Agent):
        self.a = agent

    async def start(self, daemon: Daemon) -> None:
        for rec_id, before in self.interrupted().items():
            why = f"recovered an interrupted apply of {rec_id}: previous gains restored on every axis"
            ids = await self.a.drv.exclusive("recovery", list(before), ap.restore,
                                             self.a.drv.driver, self.a.audit, before,
                                             rec_id=rec_id, reason=why)
            log.warning("recovered interrupted apply %s (%d entries)", rec_id, len(ids))
        self.partial_captures()

    def interrupted(self) -> dict[str, dict[str, Gains]]:
        """rec_id → {axis: gains before} for applies with 'applying' but no outcome entry."""
        started: dict[str, dict[str, Gains]] = {}
        for e in self.a.audit.entries():
            key = e.rec_id or ""
            if e.action == "applying" and e.before:
                started.setdefault(key, {})[e.axis] = Gains(**e.before)
            elif e.action in ("applied", "rolled_back", "refused") and key in started:
                started[key].pop(e.axis, None)
                if not started[key]:
                    started.pop(key)
        return started

    def partial_captures(self) -> None:
        from machdr.shared import capturefile
        for part in sorted(self.a.out_dir.glob("*.part")):
            try:
                n = sum(len(r) for r in capturefile.read(part, recover=True).recordings.values())
                note = f"{n} samples recoverable"
            except MachdrError as exc:
                note = f"not recoverable: {exc.oneline()}"
            dest = self.a.out_dir / "partial"
            dest.mkdir(exist_ok=True)
            part.replace(dest / part.name)
            self.a.record("aborted", reason=f"partial capture {part.name} left by a crash, moved "
                          f"to {dest}: {note} (machdr-agent inspect --recover)")

    async def close(self) -> None:
        pass


class AuditComponent:
    """Re-sends unacknowledged audit entries; an ack from the cloud clears the outbox."""

    name = "audit"

    def __init__(self, agent: Agent):
        self.a = agent
        self._sub = None

    async def start(self, daemon: Daemon) -> None:
        a = self.a

        def declare() -> None:
            self._sub = a.z.session.declare_subscriber(
                topics.audit_ack(a.machine_id, "*"), lambda smp: daemon.post(self._ack, smp))
        a.z.on_ready(declare)
        daemon.every(a.cfg.daemon.resend_period_s, self._resend, "audit-resend")

    def _ack(self, smp) -> None:
        """Only the cloud's ack (payload ``ok`` on the entry's own key) clears the outbox."""
        cid = str(smp.key_expr).rsplit("/", 1)[-1]
        try:
            data = payload_bytes(smp, "ack", self.a.z.caps)
        except MessageError as exc:
            log.warning("ignoring a malformed audit ack on %s: %s", smp.key_expr, exc)
            return
        if data != b"ok" or self.a.audit.get(cid) is None:
            log.warning("ignoring a malformed audit ack on %s", smp.key_expr)
            return
        self.a.audit.mark_published(cid)

    def _resend(self) -> None:
        if self.a.z.connected:
            for e in self.a.audit.unpublished():
                self.a.publish_audit(e)

    async def close(self) -> None:
        undeclare(self._sub)
        self.a.audit.close()


class Presence:
    """Liveliness token and periodic status."""

    name = "presence"

    def __init__(self, agent: Agent):
        self.a = agent
        self._tok = None
        self._pub = None

    async def start(self, daemon: Daemon) -> None:
        def declare() -> None:
            s = self.a.z.session
            self._tok = s.liveliness().declare_token(topics.alive(self.a.machine_id))
            self._pub = s.declare_publisher(topics.status(self.a.machine_id), encoding=JSON)
        self.a.z.on_ready(declare)
        daemon.every(self.a.cfg.daemon.status_period_s, self.publish, "status")

    def status(self) -> AgentStatus:
        a = self.a
        return AgentStatus(machine_id=a.machine_id, machine_name=a.machine.machine.name,
                           driver=a.drv_name, policy=a.policy.mode, at=time.time(),
                           gains=a.drv.last_gains(), pending=[r.rec_id for r in a.pending()],
                           spooled=len(a.spool.pending()), last_capture=a.last["capture"],
                           last_recommendation=a.last["recommendation"],
                           last_applied=a.last["applied"])

    def publish(self) -> None:
        if self._pub is not None:
            self._pub.put(self.status().to_bytes())

    async def close(self) -> None:
        undeclare(self._pub, self._tok)


class Uploads:
    """Re-sends spooled captures until the cloud acknowledges them."""

    name = "spool"

    def __init__(self, agent: Agent):
        self.a = agent
        self._lock = asyncio.Lock()

    async def start(self, daemon: Daemon) -> None:
        self.daemon = daemon
        daemon.every(self.a.cfg.daemon.resend_period_s, self.flush, "spool-resend")

    async def flush(self) -> list:
        from .publish import flush
        if not self.a.z.connected or not self.a.spool.pending() or self._lock.locked():
            return []
        async with self._lock:
            res = await self.daemon.offload(flush, self.a.spool, self.a.z.session, self.a.machine_id,
                                            self.a.cfg.upload, None, self.a.z.caps,
                                            self.a.capture_signer)
        for r in res:
            if r.ack is not None:
                log.info("capture %s: %s by the cloud", r.capture_id, r.ack.status)
        return res

    async def close(self) -> None:
        pass


class Schedule:
    """Scheduled captures of every axis (both loops), one axis after the other."""

    name = "schedule"

    def __init__(self, agent: Agent, control: ControlServer):
        self.a, self.control = agent, control

    async def start(self, daemon: Daemon) -> None:
        async def tick():
            for ax in self.a.machine.axes:
                await self.control.handlers["capture"]({"axis": ax, "loop": "both"})
        daemon.every(self.a.cfg.daemon.capture_every_s, tick, "scheduled-capture")

    async def close(self) -> None:
        pass
