"""The state shared by the agent daemon's components: config, machine, driver owner, audit log,
spool, Zenoh link, and the helpers that record and publish what the agent did."""

from __future__ import annotations

import logging

import zenoh

from machdr.shared import gains as gainset
from machdr.shared import topics
from machdr.shared.daemon import Daemon, ZenohComponent
from machdr.shared.machine import Machine
from machdr.shared.messages import MessageError
from machdr.shared.recommendation import Action, AuditReport, Recommendation

from .audit import AuditLog
from .config import AgentConfig
from .drivers import open_driver
from .owner import DriverOwner
from .policy import Policy
from .publish import capture_signer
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
        self.policy = Policy(mode=d.policy, max_step_ratio=d.max_step_ratio,
                             max_ff_step=d.max_ff_step)
        self.capture_signer = capture_signer(cfg)   # [security] capture_key, or None
        self.z = ZenohComponent.of(cfg.zenoh, cfg.path, "machdr-agent", may_listen=False,
                                   lease_ms=d.lease_ms)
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
    def record(self, action: Action, **kw):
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
