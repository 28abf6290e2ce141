"""`machdr-agent run`: the long-running agent beside the machine, as components on one loop.

zenoh link · driver (one owner, one thread: ``owner.py``) · audit (append-only, re-sent until acked) · presence
(liveliness + status) · monitoring (``monitoring.py``) · spool (captures re-sent until acked) · recommendations
(verify → check → policy → apply, in ``recommendations.py``) · control socket and remote
queryables (``handlers.py``) for the CLI and the dashboard.
"""

from __future__ import annotations

import asyncio
import logging
import time

import zenoh

from machdr.shared import machine as machines
from machdr.shared import gains as gainset
from machdr.shared import topics
from machdr.shared.daemon import Daemon, ZenohComponent, undeclare
from machdr.shared.errors import ConfigError, MachdrError
from machdr.shared.gains import Gains
from machdr.shared.machine import Machine
from machdr.shared.messages import MessageError
from machdr.shared.recommendation import AgentStatus, AuditReport, Recommendation

from . import apply as ap
from .audit import AuditLog
from .config import AgentConfig
from .control import ControlServer, socket_path
from .drivers import open_driver
from .handlers import Control, RemoteRequests
from .monitoring import Monitor
from .owner import DriverOwner
from .policy import Policy
from .recommendations import Recommendations
from .spool import Spool

log = logging.getLogger("machdr.agent")

JSON = zenoh.Encoding.APPLICATION_JSON


def _log_entry(e) -> None:
    """One journal line per audit entry, so the daemon's log tells what it did to the machine."""
    gains = f" {gainset.text(e.before)} -> {gainset.text(e.after)}" if e.after else ""
    log.info("audit %s%s%s%s%s", e.action, f" {e.axis}" if e.axis else "",
             f" rec {e.rec_id[:12]}" if e.rec_id else "", gains,
             f": {e.reason}" if e.reason else "")


class Agent:
    """State shared by the components of one agent process."""

    def __init__(self, cfg: AgentConfig, machine: Machine, drv_name: str):
        self.cfg, self.machine = cfg, machine
        self.machine_id = cfg.agent.machine_id or machine.id
        d = cfg.daemon
        self.state_dir = cfg.path(d.state_dir)
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.policy = Policy(mode=d.policy, max_step_ratio=d.max_step_ratio)
        self.z = ZenohComponent(connect=cfg.zenoh.connect, lease_ms=d.lease_ms,
                                config=cfg.zenoh.role_config(cfg.path), hosts_router=False)
        self.drv_name = drv_name
        self.drv = DriverOwner(machine.axes, lambda: open_driver(drv_name, machine, cfg,
                                                                 seed=cfg.sim.seed),
                               refresh_s=1.0 / d.monitor_rate_hz)
        self.audit = AuditLog(self.state_dir / "audit.db", self.machine_id)
        self.spool = Spool(cfg.path(cfg.agent.spool_dir), cfg.upload.chunk_size_bytes)
        self.out_dir = cfg.path(cfg.agent.out_dir)
        self.pending_dir = self.state_dir / "pending"
        self.pending_dir.mkdir(exist_ok=True)
        self.last = {"capture": None, "recommendation": None, "applied": None}
        self.daemon: Daemon | None = None

    # --- helpers used by several components -----------------------------------------------
    def record(self, action: str, **kw):
        """Write an audit entry (durably, first) and publish it; the outbox re-sends later."""
        e = self.audit.append(action, **kw)
        _log_entry(e)
        self.publish_audit(e)
        return e

    def announce(self, change_ids) -> None:
        """Log and publish entries another module wrote to the audit log (apply, rollback)."""
        for cid in change_ids:
            e = self.audit.get(cid)
            if e:
                _log_entry(e)
                self.publish_audit(e)

    def publish_audit(self, e) -> None:
        s = self.z.session
        if s is None:
            return
        rep = AuditReport(change_id=e.change_id, machine_id=self.machine_id, at=e.at, axis=e.axis,
                          action=e.action, rec_id=e.rec_id, before=e.before, after=e.after,
                          reason=e.reason)
        try:
            s.put(topics.audit(self.machine_id, e.change_id), rep.to_bytes(), encoding=JSON)
        except Exception as exc:  # offline: the outbox keeps it
            log.debug("audit publish deferred: %s", exc)

    def pending(self) -> list[Recommendation]:
        out = []
        for p in sorted(self.pending_dir.glob("*.json")):
            try:
                out.append(Recommendation.from_bytes(p.read_bytes(), str(p)))
            except MessageError as exc:
                log.warning("%s", exc.oneline())
        return out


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
        if smp.payload.to_bytes() != b"ok" or self.a.audit.get(cid) is None:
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
                                            self.a.cfg.upload)
        for r in res:
            if r.ack is not None:
                log.info("capture %s: %s by the cloud", r.capture_id, r.ack.status)
        return res

    async def close(self) -> None:
        pass


def build(cfg: AgentConfig, machine_spec: str | None = None, driver: str | None = None):
    """The daemon and its agent state (returned for tests)."""
    m = machines.load(machine_spec or cfg.machine_spec())
    if not cfg.zenoh.connect and not cfg.zenoh.role_file:
        raise ConfigError("the agent daemon needs a Zenoh endpoint",
                          hint="set [zenoh] connect in agent.toml or pass --connect")
    agent = Agent(cfg, m, driver or cfg.agent.driver)
    presence = Presence(agent)
    uploads = Uploads(agent)
    recs = Recommendations(agent, presence)
    handlers = Control(agent, recs, uploads, presence).handlers()
    control = ControlServer(socket_path(agent.state_dir), handlers)
    comps = [agent.z, agent.drv, Recovery(agent), AuditComponent(agent), presence, Monitor(agent),
             uploads, recs, control, RemoteRequests(agent, handlers)]
    if cfg.daemon.capture_every_s > 0:
        comps.append(Schedule(agent, control))
    return Daemon("machdr-agent", comps), agent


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
