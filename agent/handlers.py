"""What the agent does on request: the control socket's and the remote queryables' handlers."""

from __future__ import annotations

import asyncio
import json
import logging
from typing import TYPE_CHECKING

import zenoh

from pydantic import ValidationError

from machdr.shared import tomlconfig, topics
from machdr.shared.daemon import Daemon, undeclare
from machdr.shared.errors import ConfigError, MachdrError, describe
from machdr.shared.messages import CapturePlan
from machdr.shared.schedule import settings_of
from machdr.shared.zconf import PayloadTooLarge, payload_bytes

from . import apply as ap
from . import capture as cap
from .policy import check

log = logging.getLogger("machdr.agent")
JSON = zenoh.Encoding.APPLICATION_JSON

if TYPE_CHECKING:
    from .components import Presence, Uploads
    from .state import Agent
    from .recommendations import Recommendations


class Control:
    """The control socket's handlers (capture, pending, apply, rollback, status)."""

    def __init__(self, agent: Agent, recs: Recommendations, uploads: Uploads, presence: Presence):
        self.a, self.recs, self.uploads, self.presence = agent, recs, uploads, presence

    def handlers(self) -> dict:
        return {"capture": self.capture, "pending": self.pending, "apply": self.apply,
                "rollback": self.rollback, "status": self.status}

    async def capture(self, req: dict) -> dict:
        """The capture workflow (:class:`~machdr.agent.capture.AxisCapture`) split over the
        threads: the gains and position read on the driver's thread, the plan (a model
        prediction) computed off it, which meanwhile keeps the monitoring fed, the excitation on
        it again (refused if the gains changed in between), then spooled and sent."""
        a = self.a
        axis = str(req.get("axis", "")).upper()
        a.machine.axis(axis)
        publish = req.get("publish", True)
        job = cap.AxisCapture(a.machine, axis, cap.loop_names(req.get("loop", "both")), a.cfg,
                              machine_id=a.machine_id, duration_s=req.get("duration_s"),
                              driver_name=a.drv_name, spool=a.spool if publish else None,
                              position=_position(req),
                              payload_kg=_position(req, "payload_kg"),
                              capture_plan=_capture_plan(req))
        parts = set(a.out_dir.glob("*.part"))
        start = await a.drv.call(job.start, a.drv.driver)
        plan = await asyncio.to_thread(job.plan, start)
        try:
            result = await a.drv.exclusive("capture", axis, job.excite, a.drv.driver, plan,
                                           a.out_dir)
        except OSError as exc:   # out_dir full or read-only
            raise self._write_failed(axis, exc.strerror or str(exc), parts) from None
        a.last["capture"] = result.capture_id
        a.record("capture" if not result.aborted else "aborted", axis=axis,
                 reason=f"{result.capture_id} {','.join(job.loops)}" + (f": {result.reason}" if result.aborted else ""))
        published = False
        if publish:
            job.spool_result(result)
            res = await self.uploads.flush()
            published = any(r.capture_id == result.capture_id and r.delivered for r in res)
        return {"capture_id": result.capture_id, "files": [str(result.path.resolve())],
                "start_position": result.meta.start_position,
                "published": published, "aborted": result.aborted, "reason": result.reason,
                "upload": "published and acknowledged" if published else "upload pending (spooled)"}

    def _write_failed(self, axis: str, error: str, parts: set) -> MachdrError:
        """A capture that could not be written (disk full, read-only out_dir): before this the
        daemon logged nothing, wrote no audit entry and left the half-written ``.part`` in
        out_dir (holding the space of a full disk). Remove that file (its writer has closed it,
        so the space is free at once), log and audit one line."""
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
        running = await self.a.drv.call(self.a.drv.schedules) if any(x.schedule for x in rec.axes) else None
        problems = check(self.a.machine, rec, current, self.a.policy, self.a.drv.driver, running)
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
            targets = {e.axis: settings_of(e.before)}
        else:   # undo the last recommendation applied: every axis it changed
            last = [e for e in applied if e.action == "applied"]
            if not last:
                raise ConfigError("nothing to roll back: no applied recommendation")
            rid = last[-1].rec_id
            targets = {e.axis: settings_of(e.before) for e in last if e.rec_id == rid}
        res = await a.drv.exclusive("rollback", list(targets), ap.apply, a.drv.driver, a.audit,
                                    targets, rec_id=None, action="rolled_back",
                                    reason=f"rollback requested by {req.get('who') or 'operator'}")
        a.announce(res.change_ids)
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
                answer(q)
            finally:   # finalise now: a refusal's traceback could keep the query alive until a
                q.drop()   # garbage collection, and the caller would also get "Timeout"

        def answer(q: zenoh.Query) -> None:
            try:
                data = payload_bytes(q, "request", self.a.z.caps)
                req = json.loads(data) if data else {}
                if not isinstance(req, dict):
                    raise ValueError("request must be a JSON object")
            except PayloadTooLarge as exc:
                log.warning("agent request refused: %s", exc)
                q.reply_err(str(exc).encode())
                return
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
                q.reply_err(describe(exc).encode())
        return cb

    async def _answer(self, op: str, req: dict) -> dict:
        try:
            return {"ok": True, **(await self.handlers[op](req))}
        except MachdrError as exc:
            return {"ok": False, "error": exc.oneline()}

    async def close(self) -> None:
        undeclare(*self._qs)


def _position(req: dict, key: str = "position") -> float | None:
    """A request's capture position (m or rad), or ``key``'s number (payload_kg, >= 0),
    checked: a finite number or absent."""
    import math
    v = req.get(key)
    if v is None:
        return None
    if (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
            or (key == "payload_kg" and v < 0)):
        what = "capture position" if key == "position" else key
        raise ConfigError(f"{what} must be a finite number{' >= 0' if key != 'position' else ''}"
                          f"{' (m or rad)' if key == 'position' else ''}, got {v!r}",
                          hint=f"e.g. {{\"{key}\": 0.1}}")
    return float(v)


def _capture_plan(req: dict) -> CapturePlan | None:
    """A request's place in a capture plan (``capture_plan``: CapturePlan's fields), checked."""
    v = req.get("capture_plan")
    if v is None:
        return None
    try:
        return CapturePlan.model_validate(v)
    except ValidationError as exc:
        raise ConfigError(tomlconfig.describe_invalid(exc, "capture_plan"),
                          hint='e.g. {"plan_id": "p1", "position_index": 0, "positions": 1, '
                               '"repeat": 0, "repeats": 3}') from None
