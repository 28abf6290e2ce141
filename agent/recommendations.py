"""Recommendations on the agent: verify the signature, check, apply as the policy allows, verify."""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
from typing import TYPE_CHECKING

import zenoh.ext as zx

from machdr.shared import topics
from machdr.shared.daemon import Daemon, undeclare
from machdr.shared.errors import MachdrError
from machdr.shared.files import write_atomic
from machdr.shared.messages import MessageError
from machdr.shared.zconf import payload_bytes
from machdr.shared.recommendation import Recommendation

from . import apply as ap
from .policy import check
from .verify import verify_applied

log = logging.getLogger("machdr.agent")
HANDLED_KEPT = 16   # digests of handled recommendations remembered across restarts

if TYPE_CHECKING:
    from .components import Presence
    from .state import Agent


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
        payload). Unsigned bytes pass only when no key is configured and none is required; then
        the refusal says whether they were no JSON at all (malformed) or a JSON object that is
        no signed envelope (unsigned)."""
        from machdr.shared import signing
        try:
            doc = json.loads(data)
        except ValueError:
            doc, why = None, f"the recommendation payload is not JSON ({len(data)} bytes)"
        except RecursionError:   # deeply nested JSON: the model parse refuses it too
            doc, why = None, f"the recommendation payload is nested too deeply ({len(data)} bytes)"
        else:
            why = f"the recommendation payload is JSON but not an object ({len(data)} bytes)"
        signed = isinstance(doc, dict) and "signature_b64" in doc
        if signed and self.verifier is None:
            raise signing.SignatureError("unknown_key", "signed recommendation, but no cloud "
                                         "public key is configured", hint="set [security] public_keys")
        if signed:
            return self.verifier.verify(data, self.a.machine_id, kind="recommendation")
        if self.verifier is not None or self.a.cfg.security.require_signature:
            if not isinstance(doc, dict):
                raise signing.SignatureError("malformed", why, hint="the cloud publishes a "
                                             "SignedEnvelope's JSON on this key; nothing else is read")
            raise signing.SignatureError("unsigned", "unsigned recommendation refused",
                                         hint="the cloud needs [signing] private_key")
        return data

    async def start(self, daemon: Daemon) -> None:
        self.daemon = daemon

        def declare() -> None:
            self._sub = zx.declare_advanced_subscriber(
                self.a.z.session, topics.recommendations(self.a.machine_id),
                self._on_sample,
                history=zx.HistoryConfig(detect_late_publishers=True, max_samples=1),
                recovery=zx.RecoveryConfig(heartbeat=True, periodic_queries=None),
                subscriber_detection=True)
        self.a.z.on_ready(declare)

    def _on_sample(self, smp) -> None:
        """Zenoh's thread: the size is checked before the payload is copied or parsed."""
        try:
            data = payload_bytes(smp, "recommendation", self.a.z.caps)
        except MessageError as exc:
            why = exc.oneline()
            self.daemon.post(lambda: self.a.record("refused", reason=why))
            return
        self.daemon.post(self._spawn, data, str(smp.key_expr))

    def _spawn(self, data: bytes, key: str) -> None:
        self.daemon.spawn(self.handle(data, key), f"rec:{key}")

    def _seen(self) -> dict:
        try:
            doc = json.loads(self._seen_path.read_text())
            return {"seq": int(doc["seq"]), "handled": [str(h) for h in doc.get("handled", [])]}
        except (OSError, ValueError, KeyError, TypeError):
            return {"seq": 0, "handled": []}

    def _last_seq(self) -> int:
        return self._seen()["seq"]

    def _remember(self, seq: int, digest: str) -> None:
        """The newest seq taken (unsigned mode; with signatures the verifier keeps it), and the
        digests of the last messages handled (the cloud's publisher cache re-sends its last one
        to every agent that (re)connects)."""
        handled = (self._seen()["handled"] + [digest])[-HANDLED_KEPT:]
        write_atomic(self._seen_path, json.dumps({"seq": seq, "handled": handled}).encode())

    async def handle(self, data: bytes, key: str) -> dict:
        async with self._one:
            return await self._handle(data, key)

    async def _handle(self, data: bytes, key: str) -> dict:
        a = self.a
        digest = hashlib.sha256(data).hexdigest()
        if digest in self._seen()["handled"]:   # the very bytes handled before: nothing to say
            log.debug("recommendation on %s already handled (%s)", key, digest[:12])
            return {"status": "duplicate"}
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
        if self.verifier is None and rec.seq <= self._last_seq():
            log.info("recommendation %s (seq %d) already handled", rec.rec_id, rec.seq)
            return {"status": "duplicate"}
        # one replay state: with signatures the verifier's (it refused a stale seq above)
        self._remember(rec.seq if self.verifier is None else 0, digest)
        a.last["recommendation"] = rec.rec_id
        a.record("received", rec_id=rec.rec_id, reason=f"seq {rec.seq}: {rec.reason}")
        current = await a.drv.call(a.drv.gains)
        running = await a.drv.call(a.drv.schedules) if any(x.schedule for x in rec.axes) else None
        problems = check(a.machine, rec, current, a.policy, a.drv.driver, running)
        if problems:
            why = "; ".join(r for rs in problems.values() for r in rs)
            for ax, reasons in problems.items():
                a.record("refused", axis=None if ax == "*" else ax, rec_id=rec.rec_id,
                         reason="; ".join(reasons))
            log.warning("recommendation %s refused: %s", rec.rec_id, why)
            return {"status": "refused", "reason": why}
        if a.policy.mode == "manual":
            write_atomic(a.pending_dir / f"{rec.rec_id}.json", rec.to_bytes())
            a.record("pending", rec_id=rec.rec_id, reason="manual policy: `machdr-agent apply "
                     f"{rec.rec_id}` to apply")
            self.presence.publish()
            return {"status": "pending"}
        return await self.apply(rec, reason="auto policy: every check passed")

    async def apply(self, rec: Recommendation, reason: str) -> dict:
        a = self.a
        targets = {x.axis: x.schedule or x.after for x in rec.axes}
        res = await a.drv.exclusive("apply", list(targets), ap.apply, a.drv.driver, a.audit,
                                    targets, rec_id=rec.rec_id, reason=reason)
        a.announce(res.change_ids)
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
        axes = [x.axis for x in rec.axes]
        report = await a.drv.exclusive("verify", axes, verify_applied, a.drv.driver, a.machine,
                                       a.cfg, rec, a.out_dir, a.machine_id, a.spool)
        if report["ok"]:
            a.record("verified", rec_id=rec.rec_id, reason=report["summary"])
            return report
        ids = await a.drv.exclusive("rollback", axes, ap.restore, a.drv.driver, a.audit,
                                    res.before, rec_id=rec.rec_id,
                                    reason=f"verification failed: {report['summary']}")
        a.announce(ids)
        return report

    async def close(self) -> None:
        undeclare(self._sub)
