"""`machdr-agent run`: the long-running agent beside the machine, as components on one loop.

zenoh link · driver (one owner, one thread) · audit (append-only, re-sent until acked) · presence
(liveliness + status) · monitoring · spool (captures re-sent until acked) · recommendations
(verify → check → policy → apply) · control socket for the CLI.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import zenoh
import zenoh.ext as zx

from machdr.shared import machine as machines
from machdr.shared import topics
from machdr.shared.daemon import Daemon, ZenohComponent
from machdr.shared.errors import ConfigError, MachdrError
from machdr.shared.machine import Gains, Machine
from machdr.shared.messages import MessageError
from machdr.shared.recommendation import AgentStatus, AuditReport, MonitorBlock, Recommendation

from . import apply as ap
from . import capture as cap
from .audit import AuditLog
from .config import AgentConfig
from .control import ControlServer, socket_path
from .drivers import open_driver
from .policy import Policy, check
from .spool import Spool
from .verify import verify_applied

log = logging.getLogger("machdr.agent")
JSON = zenoh.Encoding.APPLICATION_JSON


class DriverComponent:
    """The only owner of the driver: every call runs on one dedicated thread, in order."""

    name = "driver"

    def __init__(self, machine: Machine, cfg: AgentConfig, drv_name: str):
        self.machine, self.cfg, self.drv_name = machine, cfg, drv_name
        self.driver = None
        self.busy = False           # an excitation or an apply is running
        self._ex = ThreadPoolExecutor(max_workers=1, thread_name_prefix="driver")

    async def start(self, daemon: Daemon) -> None:
        self.driver = await self.call(open_driver, self.drv_name, self.machine, self.cfg,
                                      seed=self.cfg.sim.seed)

    async def call(self, fn, *args, **kw):
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._ex, lambda: fn(*args, **kw))

    def gains(self) -> dict[str, Gains]:
        return {a: self.driver.read_gains(a) for a in self.machine.axes}

    async def close(self) -> None:
        if self.driver is not None:
            await self.call(self.driver.close)
        self._ex.shutdown(wait=True)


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
        self.drv = DriverComponent(machine, cfg, drv_name)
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
        self.publish_audit(e)
        return e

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
            ids = await self.a.drv.call(ap.restore, self.a.drv.driver, self.a.audit, before,
                                        rec_id=rec_id, reason=f"recovered an interrupted apply of "
                                        f"{rec_id}: previous gains restored on every axis")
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
        if self._sub is not None:
            self._sub.undeclare()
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
                           driver=a.drv.drv_name, policy=a.policy.mode, at=time.time(),
                           gains=a.drv.gains(), pending=[r.rec_id for r in a.pending()],
                           spooled=len(a.spool.pending()), last_capture=a.last["capture"],
                           last_recommendation=a.last["recommendation"],
                           last_applied=a.last["applied"])

    def publish(self) -> None:
        if self._pub is not None:
            self._pub.put(self.status().to_bytes())

    async def close(self) -> None:
        for x in (self._pub, self._tok):
            if x is not None:
                x.undeclare()


class Monitor:
    """Samples every axis at ``monitor_rate_hz`` on its own thread; publishes blocks per axis."""

    name = "monitor"

    def __init__(self, agent: Agent):
        self.a = agent
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pubs: dict[str, object] = {}
        self.seq = 0

    async def start(self, daemon: Daemon) -> None:
        def declare() -> None:
            pubs = {}
            for ax in self.a.machine.axes:
                pubs[ax] = zx.declare_advanced_publisher(
                    self.a.z.session, topics.monitor(self.a.machine_id, ax), encoding=JSON,
                    cache=zx.CacheConfig(max_samples=50),
                    sample_miss_detection=zx.MissDetectionConfig(heartbeat=0.5, sporadic_heartbeat=None),
                    publisher_detection=True)
            self._pubs = pubs
        self.a.z.on_ready(declare)
        self._thread = threading.Thread(target=self._run, name="monitor", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        d = self.a.cfg.daemon
        n = max(1, int(round(d.monitor_rate_hz * d.monitor_block_s)))
        period = 1.0 / d.monitor_rate_hz
        axes = list(self.a.machine.axes)
        while not self._stop.is_set():
            t0 = time.time()
            buf = {ax: {"position": [], "following_error": [], "current_a": [], "speed_rad_s": []}
                   for ax in axes}
            gains, state = {}, {}
            for i in range(n):
                if self._stop.is_set():
                    return
                for ax in axes:
                    st = self._state(ax)
                    if st is None:
                        continue
                    b = buf[ax]
                    b["position"].append(st.position)
                    b["following_error"].append(st.following_error)
                    b["current_a"].append(st.current_a)
                    b["speed_rad_s"].append(st.speed_rad_s)
                    gains[ax], state[ax] = st.gains, st.state
                time.sleep(max(0.0, t0 + (i + 1) * period - time.time()))
            for ax in axes:
                if ax in gains and buf[ax]["position"] and ax in self._pubs:
                    blk = MonitorBlock(machine_id=self.a.machine_id, axis=ax, seq=self.seq, t0_s=t0,
                                       rate_hz=d.monitor_rate_hz, gains=gains[ax], state=state[ax],
                                       **buf[ax])
                    self._pubs[ax].put(blk.to_bytes())
            self.seq += 1

    def _state(self, ax: str):
        if self.a.drv.busy:   # the driver thread is exciting or applying: report nothing
            return None
        try:
            return self.a.drv.driver.read_state(ax)
        except Exception:
            return None

    async def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:
                pass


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


class Recommendations:
    """Receives recommendations, checks them, applies them as the policy allows."""

    name = "recommendations"

    def __init__(self, agent: Agent, presence: Presence):
        self.a, self.presence = agent, presence
        self._sub = None
        self._seen_path = agent.state_dir / "last_seq.json"
        self._one = asyncio.Lock()   # one recommendation at a time, in arrival order
        self.verifier = self._verifier()

    def _verifier(self):
        sec = self.a.cfg.security
        if not sec.public_keys:
            return None
        from machdr.shared import signing
        keys = {}
        for p in sec.public_keys:
            k = signing.load_public_key(self.a.cfg.path(p))
            keys[signing.key_id(k)] = k
        return signing.Verifier(keys, state_path=self.a.state_dir / "signing-state.json")

    def _unwrap(self, data: bytes) -> bytes:
        """The recommendation bytes, the signature verified first (before anything parses the
        payload). Unsigned bytes pass only when no key is configured and none is required."""
        from machdr.shared import signing
        try:
            doc = json.loads(data)
        except (ValueError, RecursionError):   # deeply nested JSON: the model parse refuses it
            doc = None
        signed = isinstance(doc, dict) and "signature_b64" in doc
        if signed and self.verifier is None:
            raise signing.SignatureError("unknown_key", "signed recommendation, but no cloud "
                                         "public key is configured", hint="set [security] public_keys")
        if signed:
            return self.verifier.verify(data, self.a.machine_id)
        if self.verifier is not None or self.a.cfg.security.require_signature:
            raise signing.SignatureError("malformed", "unsigned recommendation refused",
                                         hint="the cloud needs [signing] private_key")
        return data

    async def start(self, daemon: Daemon) -> None:
        self.daemon = daemon

        def declare() -> None:
            self._sub = zx.declare_advanced_subscriber(
                self.a.z.session, topics.recommendations(self.a.machine_id),
                lambda smp: daemon.post(self._spawn, smp.payload.to_bytes(), str(smp.key_expr)),
                history=zx.HistoryConfig(detect_late_publishers=True, max_samples=1),
                recovery=zx.RecoveryConfig(heartbeat=True, periodic_queries=None),
                subscriber_detection=True)
        self.a.z.on_ready(declare)

    def _spawn(self, data: bytes, key: str) -> None:
        self.daemon.spawn(self.handle(data, key), f"rec:{key}")

    def _last_seq(self) -> int:
        try:
            return int(json.loads(self._seen_path.read_text())["seq"])
        except (OSError, ValueError, KeyError):
            return 0

    def _remember(self, seq: int) -> None:
        tmp = self._seen_path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"seq": seq}))
        tmp.replace(self._seen_path)

    async def handle(self, data: bytes, key: str) -> dict:
        async with self._one:
            return await self._handle(data, key)

    async def _handle(self, data: bytes, key: str) -> dict:
        a = self.a
        try:
            data = self._unwrap(data)
        except MachdrError as exc:
            a.record("refused", reason=f"signature check failed on {key}: {exc.oneline()}")
            return {"status": "refused", "reason": exc.oneline()}
        try:
            rec = Recommendation.from_bytes(data, key)
        except MessageError as exc:
            a.record("refused", reason=f"malformed recommendation on {key}: {exc.oneline()}")
            return {"status": "refused"}
        if rec.machine_id != a.machine_id:
            a.record("refused", rec_id=rec.rec_id, reason=f"for machine {rec.machine_id}")
            return {"status": "refused"}
        if rec.seq <= self._last_seq():
            log.info("recommendation %s (seq %d) already handled", rec.rec_id, rec.seq)
            return {"status": "duplicate"}
        self._remember(rec.seq)
        a.last["recommendation"] = rec.rec_id
        a.record("received", rec_id=rec.rec_id, reason=f"seq {rec.seq}: {rec.reason}")
        current = await a.drv.call(a.drv.gains)
        problems = check(a.machine, rec, current, a.policy)
        if problems:
            why = "; ".join(r for rs in problems.values() for r in rs)
            for ax, reasons in problems.items():
                a.record("refused", axis=None if ax == "*" else ax, rec_id=rec.rec_id,
                         reason="; ".join(reasons))
            log.warning("recommendation %s refused: %s", rec.rec_id, why)
            return {"status": "refused", "reason": why}
        if a.policy.mode == "manual":
            (a.pending_dir / f"{rec.rec_id}.json").write_bytes(rec.to_bytes())
            a.record("pending", rec_id=rec.rec_id, reason="manual policy: `machdr-agent apply "
                     f"{rec.rec_id}` to apply")
            self.presence.publish()
            return {"status": "pending"}
        return await self.apply(rec, reason="auto policy: every check passed")

    async def apply(self, rec: Recommendation, reason: str) -> dict:
        a = self.a
        targets = {x.axis: x.after for x in rec.axes}
        a.drv.busy = True
        try:
            res = await a.drv.call(ap.apply, a.drv.driver, a.audit, targets, rec_id=rec.rec_id,
                                   reason=reason)
        finally:
            a.drv.busy = False
        for cid in res.change_ids:
            e = a.audit.get(cid)
            if e:
                a.publish_audit(e)
        (a.pending_dir / f"{rec.rec_id}.json").unlink(missing_ok=True)
        if not res.applied:
            return {"status": "failed", "reason": res.reason}
        a.last["applied"] = rec.rec_id
        out = {"status": "applied", "axes": list(targets)}
        if a.cfg.daemon.verify:
            out["verification"] = await self.verify(rec, res)
        self.presence.publish()
        return out

    async def verify(self, rec: Recommendation, res) -> dict:
        """Re-capture the position loop of each applied axis; roll back on a mismatch."""
        a = self.a
        a.drv.busy = True
        try:
            report = await a.drv.call(verify_applied, a.drv.driver, a.machine, a.cfg, rec,
                                      a.out_dir, a.machine_id)
        finally:
            a.drv.busy = False
        for path in report.get("files", []):
            a.spool.add(path)
        if report["ok"]:
            a.record("verified", rec_id=rec.rec_id, reason=report["summary"])
            return report
        a.drv.busy = True
        try:
            ids = await a.drv.call(ap.restore, a.drv.driver, a.audit, res.before, rec_id=rec.rec_id,
                                   reason=f"verification failed: {report['summary']}")
        finally:
            a.drv.busy = False
        for cid in ids:
            e = a.audit.get(cid)
            if e:
                a.publish_audit(e)
        return report

    async def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()


class Control:
    """The control socket's handlers (capture, pending, apply, rollback, status)."""

    def __init__(self, agent: Agent, recs: Recommendations, uploads: Uploads, presence: Presence):
        self.a, self.recs, self.uploads, self.presence = agent, recs, uploads, presence

    def handlers(self) -> dict:
        return {"capture": self.capture, "pending": self.pending, "apply": self.apply,
                "rollback": self.rollback, "status": self.status}

    async def capture(self, req: dict) -> dict:
        a = self.a
        axis = str(req.get("axis", "")).upper()
        a.machine.axis(axis)
        loops = cap.loop_names(req.get("loop", "both"))
        parts = set(a.out_dir.glob("*.part"))
        failed = None
        a.drv.busy = True
        try:
            result = await a.drv.call(self._capture, axis, loops, req.get("duration_s"))
        except OSError as exc:   # out_dir full or read-only
            failed = exc.strerror or str(exc)
        finally:
            a.drv.busy = False
        if failed is not None:   # outside the except block: the exception is released
            raise await self._write_failed(axis, failed, parts)
        a.last["capture"] = result.capture_id
        a.record("capture" if not result.aborted else "aborted", axis=axis,
                 reason=f"{result.capture_id} {','.join(loops)}" + (f": {result.reason}" if result.aborted else ""))
        published = False
        if req.get("publish", True):
            a.spool.add(result.path)
            res = await self.uploads.flush()
            published = any(r.capture_id == result.capture_id and r.delivered for r in res)
        return {"capture_id": result.capture_id, "files": [str(result.path.resolve())],
                "published": published, "aborted": result.aborted, "reason": result.reason,
                "upload": "published and acknowledged" if published else "upload pending (spooled)"}

    async def _write_failed(self, axis: str, error: str, parts: set) -> MachdrError:
        """A capture that could not be written (disk full, read-only out_dir): before this the
        daemon logged nothing, wrote no audit entry and left the half-written ``.part`` in
        out_dir (holding the space of a full disk). Remove that file, log and audit one line."""
        import gc
        # The failed writer's open file sits in a reference cycle (frame -> exception ->
        # traceback -> frame) and would hold the disk space (and keep a remount busy) until
        # some later collection: collect now, on the driver thread (after the failed work item
        # has let go of the exception) and after this task has yielded (asyncio's step holds
        # the exception while it runs).
        await self.a.drv.call(gc.collect)
        for p in set(self.a.out_dir.glob("*.part")) - parts:
            p.unlink(missing_ok=True)
        why = f"cannot write the capture file in {self.a.out_dir}: {error}"
        log.error("capture of %s failed: %s; partial file removed", axis, why)
        try:
            self.a.record("aborted", axis=axis, reason=f"capture failed: {why}; partial file removed")
        except MachdrError as err:   # the audit log may sit on the same full disk
            log.error("%s", err.oneline())
        return MachdrError(f"capture of {axis} failed: {why}",
                           hint=f"free space in or make {self.a.out_dir} writable, then capture again")

    def _capture(self, axis, loops, duration_s):
        d = self.a.drv.driver
        plan = cap.plan_capture(self.a.machine, axis, loops, self.a.cfg, d.read_gains(axis),
                                d.read_state(axis).position, duration_s=duration_s,
                                machine_id=self.a.machine_id)
        plan.check()
        return cap.run(d, plan, self.a.out_dir, driver_name=self.a.drv.drv_name)

    async def pending(self, req: dict) -> dict:
        return {"pending": [r.model_dump(mode="json") for r in self.a.pending()]}

    async def apply(self, req: dict) -> dict:
        rid = str(req.get("rec_id", ""))
        recs = {r.rec_id: r for r in self.a.pending()}
        if rid not in recs:
            raise ConfigError(f"no pending recommendation {rid!r}",
                              hint="`machdr-agent pending` lists them")
        rec = recs[rid]
        current = await self.a.drv.call(self.a.drv.gains)
        problems = check(self.a.machine, rec, current, self.a.policy)
        if problems:   # the machine may have changed since it was received
            why = "; ".join(r for rs in problems.values() for r in rs)
            self.a.record("refused", rec_id=rid, reason=f"at apply time: {why}")
            raise MachdrError(f"recommendation {rid} no longer passes its checks: {why}")
        who = req.get("who") or "operator"
        return await self.recs.apply(rec, reason=f"approved by {who}")

    async def rollback(self, req: dict) -> dict:
        a = self.a
        to = req.get("to")
        applied = [e for e in a.audit.entries() if e.action in ("applied", "rolled_back")]
        if not applied:
            raise ConfigError("nothing to roll back: no gain change in the audit log")
        if to:
            e = a.audit.get(to)
            if e is None or e.before is None:
                raise ConfigError(f"change {to!r} is not a gain change in the audit log",
                                  hint="`machdr-agent log` lists change ids")
            targets = {e.axis: Gains(**e.before)}
        else:   # undo the last recommendation applied: every axis it changed
            last = [e for e in applied if e.action == "applied"]
            if not last:
                raise ConfigError("nothing to roll back: no applied recommendation")
            rid = last[-1].rec_id
            targets = {e.axis: Gains(**e.before) for e in last if e.rec_id == rid}
        a.drv.busy = True
        try:
            res = await a.drv.call(ap.apply, a.drv.driver, a.audit, targets, rec_id=None,
                                   reason=f"rollback requested by {req.get('who') or 'operator'}",
                                   action="rolled_back")
        finally:
            a.drv.busy = False
        for cid in res.change_ids:
            e = a.audit.get(cid)
            if e:
                a.publish_audit(e)
        if not res.applied:
            raise MachdrError(f"rollback failed: {res.reason}")
        self.presence.publish()
        return {"rolled_back": {k: ap.as_dict(v) for k, v in targets.items()}}

    async def status(self, req: dict) -> dict:
        return self.presence.status().model_dump(mode="json")


class RemoteRequests:
    """The control handlers offered over Zenoh to the cloud (dashboard approvals, captures).

    The same handlers as the local socket, so a remote approval passes exactly the checks of
    ``machdr-agent apply``; who asked is recorded in the audit log. Who may ask is decided by the
    router's access control (only the cloud role may query ``machdr/<m>/agent/**``).
    """

    name = "remote"
    OPS = ("apply", "capture", "pending", "status")

    def __init__(self, agent: Agent, handlers: dict):
        self.a, self.handlers = agent, handlers
        self._qs: list = []

    async def start(self, daemon: Daemon) -> None:
        self.daemon = daemon

        def declare() -> None:
            self._qs = [self.a.z.session.declare_queryable(
                topics.agent_request(self.a.machine_id, op), self._on_query(op)) for op in self.OPS]
        self.a.z.on_ready(declare)

    def _on_query(self, op: str):
        def cb(q: zenoh.Query) -> None:
            try:
                req = json.loads(q.payload.to_bytes()) if q.payload is not None else {}
                if not isinstance(req, dict):
                    raise ValueError("request must be a JSON object")
            except (ValueError, RecursionError) as exc:   # deeply nested JSON too
                log.warning("agent request on %s refused: malformed (%s)", q.key_expr,
                            type(exc).__name__)
                q.reply_err(f"malformed request: {exc}".encode())
                return
            fut = asyncio.run_coroutine_threadsafe(self._answer(op, req), self.daemon.loop)
            try:
                reply = fut.result(timeout=600)
                q.reply(q.key_expr, json.dumps(reply, default=str).encode(), encoding=JSON)
            except Exception as exc:
                q.reply_err(f"{type(exc).__name__}: {exc}".encode())
        return cb

    async def _answer(self, op: str, req: dict) -> dict:
        try:
            return {"ok": True, **(await self.handlers[op](req))}
        except MachdrError as exc:
            return {"ok": False, "error": exc.oneline()}

    async def close(self) -> None:
        for q in self._qs:
            try:
                q.undeclare()
            except Exception:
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
