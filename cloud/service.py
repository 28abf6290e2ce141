"""`machdr-cloud run`: the cloud daemon's components on one event loop, all or one role of them.

zenoh (in-process router or a client of a router mesh) → ingest (verify, store, ack) → jobs →
pipeline (identify, tune; worker pool) → recommendations published back; agents watched
(liveliness, status, audit reports, monitoring summaries); queryables answer remote clients.
``--role all`` runs every part in one process (the default); ``ingest``, ``monitor``, ``worker``
and ``router`` run one part each, any number of them, sharing the history ([store] url) and the
capture files (data_dir); ``router`` is only a Zenoh router (docs/deploy.md, fleet).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import re
import threading
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import zenoh
import zenoh.ext as zx

from machdr.shared import capturefile, topics
from machdr.shared.daemon import Daemon, ZenohComponent, undeclare
from machdr.shared.errors import describe
from machdr.shared.files import write_atomic
from machdr.shared.messages import CaptureManifest, MessageError
from machdr.shared.recommendation import AgentStatus, AuditReport, MonitorBlock, Recommendation
from machdr.shared.zconf import payload_bytes

from .capturekeys import CaptureKeys, Refusal
from .config import CloudConfig
from .dashboard.component import DashboardComponent
from .ingest import Ingest, StoredCapture
from .pipeline import Pipeline
from .store import JobLost, Store, StoreError, claimer

log = logging.getLogger("machdr.cloud")
MACHINE_ID = re.compile(r"^[a-z0-9_-]{1,64}$")   # as [machine] id in a machine file
JSON = zenoh.Encoding.APPLICATION_JSON


class SqlCaptureStore:
    """Ingest's capture store over the SQLite history: files under data_dir/captures.

    ``on_new(row, capture)`` is called with each stored capture's row and the capture ingest
    decoded (its path the stored file), so that identification need not read it again.
    """

    def __init__(self, store: Store, data_dir: Path, on_new, job_for=None):
        self.store, self.data_dir, self.on_new, self.job_for = store, Path(data_dir), on_new, job_for

    @staticmethod
    def _row(c: dict) -> StoredCapture:
        return StoredCapture(capture_id=c["capture_id"], sha256=c["sha256"], machine_id=c["machine_id"],
                             axis=c["axis"], path=c["path"], size_bytes=c["bytes"],
                             aborted=c["aborted"], loops=c["loops"],
                             stored_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(c["received_at"])))

    def lookup(self, capture_id: str) -> StoredCapture | None:
        c = self.store.has_capture(capture_id)
        return self._row(c) if c else None

    def list(self) -> list[StoredCapture]:
        return [self._row(c) for m in self.store.machines() for c in self.store.captures(m["machine_id"])]

    def put(self, manifest: CaptureManifest, data: bytes,
            capture: capturefile.Capture | None = None) -> StoredCapture:
        rel = Path("captures") / manifest.machine_id / manifest.axis / f"{manifest.capture_id}.mcap"
        dst = self.data_dir / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        try:   # file first, then the row: a crash leaves no row without file
            write_atomic(dst, data)
        except OSError as exc:
            # A full or read-only data dir (write_atomic leaves no half-written file to keep the
            # space): say so in one line; ingest does not ack, so the agent re-sends.
            raise StoreError(f"cannot store capture {manifest.capture_id} under {self.data_dir}: "
                             f"{exc.strerror or exc}") from None
        # the row, the machine seen and the capture's job: one transaction, one commit
        job = self.job_for(manifest) if self.job_for is not None else None
        fresh = self.store.add_capture(manifest.capture_id, manifest.machine_id, manifest.axis,
                                       list(manifest.loops), manifest.sha256, str(rel), len(data),
                                       manifest.aborted, manifest.meta.model_dump(mode="json"),
                                       seen=True, job=job)
        row = self.lookup(manifest.capture_id)
        if fresh:
            self.on_new(row, None if capture is None else dataclasses.replace(capture, path=dst))
        return row

    def refused(self, r: Refusal) -> None:
        self.store.add_refusal(r.machine_id, r.axis, r.capture_id, r.reason, r.message,
                               r.key_expr, r.key_id)


class IngestComponent:
    name = "ingest"

    def __init__(self, z: ZenohComponent, store: Store, data_dir: Path, work: "Work",
                 keys: CaptureKeys | None = None):
        self.z, self.store, self.data_dir, self.work = z, store, data_dir, work
        self.keys = keys if keys is not None else CaptureKeys()
        self.ingest: Ingest | None = None

    async def start(self, daemon: Daemon) -> None:
        cs = SqlCaptureStore(self.store, self.data_dir,
                             lambda row, cap: daemon.post(self.work.capture_stored, row, cap),
                             self.work.job_for)
        log.info("%s", self.keys.summary())
        self.z.on_ready(lambda: setattr(self, "ingest", Ingest(self.z.session, cs, caps=self.z.caps,
                                                               keys=self.keys).start()))

    async def close(self) -> None:
        if self.ingest:
            self.ingest.close()


class Work:
    """Jobs in the history, run in the worker pool; publishes recommendations.

    A new capture becomes a queued ``identify+tune`` job. A process that runs jobs (role all or
    worker) claims it with a lease (renewed while it runs), identifies, tunes, and commits the
    recommendation together with the job's done mark; another such process takes a job whose
    lease ran out. Role all claims the job of a capture it just stored at once (with the capture
    ingest decoded); role ingest only queues it.
    """

    name = "pipeline"
    KIND = "identify+tune"

    def __init__(self, z: ZenohComponent, store: Store, pipeline: Pipeline, cfg: CloudConfig,
                 role: str = "all"):
        self.z, self.store, self.pipeline, self.cfg = z, store, pipeline, cfg
        self.role, self.runs_jobs = role, role in ("all", "worker")
        self.me = claimer(role)
        self.daemon: Daemon | None = None
        self._key = None
        self._pubs: dict[str, object] = {}
        self._pub_lock = threading.Lock()
        self._running: set[str] = set()
        self._wake: asyncio.Event | None = None   # set when a job ends: claim the next at once
        self._poll_failed = False
        self.published: list[str] = []

    async def start(self, daemon: Daemon) -> None:
        self.daemon = daemon
        if not self.runs_jobs:
            return
        if self.cfg.signing.private_key:
            from machdr.shared import signing
            key = signing.load_private_key(self.cfg.path(self.cfg.signing.private_key))
            self._key = (key, signing.key_id(key.public_key()))
            log.info("recommendations are signed with key %s, history epoch %d", self._key[1],
                     self.store.epoch())
        else:
            log.warning("no [signing] private_key: recommendations are sent unsigned; agents "
                        "that require signatures will refuse them")
        for jid in self.store.release_dead():   # this host's processes killed while holding them
            log.info("job %s was held by a process that is gone: queued again", jid)
        # A crash between a capture's row and its job's row leaves a full capture that no job
        # names: any axis with captures newer than its model is identified again at start.
        busy = {(j["machine_id"], j["detail"].get("axis")) for j in self.store.open_jobs()}
        for mid, axis, cid in self._unmodelled():
            if (mid, axis) not in busy and self.store.add_job(f"axis:{mid}:{axis}:start-{cid}",
                                                              self.KIND, mid, {"axis": axis}):
                log.info("%s/%s: captures without a model; identifying", mid, axis)
        daemon.spawn(self._poll(), "jobs")
        daemon.every(self.cfg.store.lease_s / 3, self._renew, "job-leases")

    def _unmodelled(self) -> set[tuple[str, str, str]]:
        """(machine, axis, newest full capture) of every axis with captures newer than its model."""
        out = set()
        for mid in self.store.machine_ids():
            try:
                machine = self.pipeline.machine(mid)
            except Exception as exc:   # an unknown or broken machine file: say so, go on
                log.warning("%s: %s", mid, describe(exc))
                continue
            models = self.store.latest_models(mid)
            for axis in (machine.axes if machine else ()):
                # the same rule as at run time: only a full capture (both loops) starts a model
                full = [c for c in self.store.captures(mid, axis)
                        if not c["aborted"] and {"velocity", "position"} <= set(c["loops"])]
                model = models.get(axis)
                if full and (model is None or full[-1]["received_at"] > model["created_at"]):
                    out.add((mid, axis, full[-1]["capture_id"]))
        return out

    @staticmethod
    def _full(aborted: bool, loops) -> bool:
        # Only a full capture (both loops) starts identification and tuning: a position-only
        # capture (e.g. the agent's after-apply verification) is history, not a new model,
        # which would otherwise retune after every verification.
        return not aborted and {"velocity", "position"} <= set(loops)

    @staticmethod
    def _ends_plan(aborted: bool, meta) -> bool:
        # an aborted capture of a capture plan cuts the plan off: the captures it completed are
        # tuned then (Pipeline.tune), rather than waiting for a last capture that never comes
        return aborted and bool((meta or {}).get("capture_plan"))

    def job_for(self, man: CaptureManifest) -> dict | None:
        """The job a new capture queues, stored with its row (None: it starts none); held by
        this process at once if it runs jobs (role all), else queued for a worker. A full capture
        starts one, and so does an aborted capture of a capture plan (its end)."""
        if not (self._full(man.aborted, man.loops)
                or self._ends_plan(man.aborted, man.meta.model_dump(mode="json"))):
            return None
        return {"job_id": f"axis:{man.machine_id}:{man.axis}:{man.capture_id}", "kind": self.KIND,
                "detail": {"axis": man.axis}, "claim": self.me if self.runs_jobs else None}

    def capture_stored(self, row: StoredCapture, capture: capturefile.Capture | None = None) -> None:
        """A new capture in the history, its job stored with it; ``capture``: as ingest decoded
        it (handed to the identification, which then does not read the file again)."""
        if row is None or not self.runs_jobs:
            return   # a worker process claims the job
        if not self._full(row.aborted, row.loops) and not (
                row.aborted and self._ends_plan(True, (self.store.has_capture(row.capture_id) or {}).get("meta"))):
            return   # nothing to identify or tune
        jid = f"axis:{row.machine_id}:{row.axis}:{row.capture_id}"
        decoded = {row.capture_id: capture} if capture is not None else None
        self._start({"job_id": jid, "machine_id": row.machine_id, "detail": {"axis": row.axis},
                     "kind": self.KIND, "attempts": 1}, decoded)

    async def _poll(self) -> None:
        """Claim open jobs while a worker thread is free (queued, or past their lease)."""
        self._wake = asyncio.Event()
        while True:
            job = None
            if len(self._running) < self.cfg.cloud.workers:
                try:
                    job = await self.daemon.offload(self.store.claim_job, self.me)
                    if self._poll_failed:
                        log.warning("the job queue answers again")
                        self._poll_failed = False
                except Exception as exc:
                    if not self._poll_failed:
                        log.error("cannot claim jobs: %s (retrying)", describe(exc))
                        self._poll_failed = True
            if job is not None:
                self._start(job)
                continue
            self._wake.clear()
            try:
                await asyncio.wait_for(self._wake.wait(), self.cfg.store.poll_s)
            except asyncio.TimeoutError:
                pass

    def _renew(self) -> None:
        if self._running:
            self.store.renew_jobs(self.me)

    def _start(self, job: dict, decoded: dict | None = None) -> None:
        if job.get("attempts", 1) > 1:
            log.info("resuming %s job %s", job["kind"], job["job_id"])
        self._running.add(job["job_id"])
        self.daemon.spawn(self._run(job["machine_id"], job["detail"]["axis"], job["job_id"], decoded),
                          job["job_id"])

    async def _run(self, machine_id: str, axis: str, jid: str,
                   decoded: dict[str, capturefile.Capture] | None = None) -> None:
        """Identify and tune; the recommendation and the job's done mark commit together, and
        nothing is written once another process holds the job (its lease ran out)."""
        held = (jid, self.me)
        auto = self.cfg.tuning.auto_tune
        try:
            res = await self.daemon.offload(self.pipeline.identify, machine_id, axis, decoded, held,
                                            not auto)
            if res and "model_id" in res:
                log.info("%s/%s: model %s stored", machine_id, axis, res["model_id"])
            if auto:
                # published from the worker, as soon as stored: in seq order (Pipeline.tune)
                await self.daemon.offload(self.pipeline.tune, machine_id, axis, self.publish, held,
                                          decoded)
            self.store.finish_job(jid, self.me)   # no-op if the commit above marked it done
        except JobLost as exc:
            log.warning("%s/%s: %s", machine_id, axis, exc)
        except Exception as exc:
            msg = describe(exc)
            log.error("%s/%s: %s", machine_id, axis, msg)
            self.store.finish_job(jid, self.me, "failed", {"axis": axis, "error": msg})
        finally:
            self._running.discard(jid)
            if self._wake is not None:
                self._wake.set()

    def publish(self, rec: Recommendation) -> None:
        """Publish with a cache, so an agent that was offline gets the latest on reconnect.

        Called from a worker thread (Pipeline.tune, right after the row is stored)."""
        group = "".join(rec.axes[i].axis for i in range(len(rec.axes)))
        key = topics.recommendation(rec.machine_id, group)
        with self._pub_lock:
            pub = self._pubs.get(key)
            if pub is None:
                pub = zx.declare_advanced_publisher(
                    self.z.session, key, encoding=JSON, cache=zx.CacheConfig(max_samples=1),
                    sample_miss_detection=zx.MissDetectionConfig(heartbeat=1.0, sporadic_heartbeat=None),
                    publisher_detection=True)
                self._pubs[key] = pub
            data = rec.to_bytes()   # the seq the store allocated: signed as stored
            if self._key is not None:
                from machdr.shared import signing
                data = signing.sign(data, self._key[0], self._key[1], self.cfg.signing.ttl_s,
                                    epoch=self.store.epoch())
            pub.put(data)
            self.published.append(rec.rec_id)
        log.info("%s: recommendation %s published on %s", rec.machine_id, rec.rec_id, key)

    async def close(self) -> None:
        with self._pub_lock:
            undeclare(*self._pubs.values())
            self._pubs.clear()


_KIND = {AgentStatus: "status", AuditReport: "audit", MonitorBlock: "monitor"}   # payload caps


class AgentWatch:
    """What the agents say: liveliness, status, audit reports (acked), monitoring summaries."""

    name = "agents"

    def __init__(self, z: ZenohComponent, store: Store, cfg: CloudConfig, *, audits: bool = True,
                 agents: bool = True, recover: bool = False):
        """``audits``: take the audit reports (role all, ingest); ``agents``: liveliness, status
        and monitoring of the machines ``[monitor]`` assigns to this process (role all,
        monitor); ``recover``: monitoring through an advanced subscriber that recovers lost
        blocks from the agents' caches and counts, per machine, the gaps it could not."""
        self.z, self.store, self.cfg = z, store, cfg
        self.audits, self.agents, self.recover = audits, agents, recover
        self.owns = cfg.monitor.owns
        self.gaps: dict[str, int] = defaultdict(int)   # blocks lost for good, per machine
        self.blocks = 0                                 # monitoring blocks taken
        self._gaps_told = 0
        self.status: dict[str, dict] = {}
        self.alive: dict[str, bool] = {}
        self._subs: list = []
        # running sums per (machine, axis): O(1) memory whatever the monitoring rate
        self._mon: dict[tuple[str, str], dict] = {}
        self._mon_lock = threading.Lock()
        self._failed_writes = 0   # history writes failed since the last one that worked
        # History writes leave the Zenoh receive threads (a busy database must not stall every
        # subscription, which made the router drop monitoring blocks): one writer thread, in order.
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="history-writer")

    def _write(self, fn, *a, then=None, **kw) -> None:
        def job():
            if self._guard(fn, *a, **kw) is not None and then is not None:
                then()
        try:
            self._writer.submit(job)
        except RuntimeError:   # closing
            pass

    async def start(self, daemon: Daemon) -> None:
        def declare() -> None:
            s = self.z.session
            subs = []
            if self.audits:
                subs.append(s.declare_subscriber(topics.audits("*"), self._on_audit))
            if self.agents:
                # an explicit machine list subscribes to those machines only; a hash shard
                # takes every key and drops the others' samples before parsing them
                ms = self.cfg.monitor.machines or ["*"]
                for m in ms:
                    subs += [s.liveliness().declare_subscriber(topics.alive(m), self._on_alive, history=True),
                             s.declare_subscriber(topics.status(m), self._on_status)]
                    subs += self._monitor_subs(s, m)
            self._subs = subs
        self.z.on_ready(declare)
        if self.agents:
            log.info("monitoring %s", self.cfg.monitor.described())
            daemon.every(self.cfg.monitor.summary_s, self._summarise, "monitor-summary")

    def _monitor_subs(self, s, machine: str) -> list:
        if not self.recover:
            return [s.declare_subscriber(topics.monitor(machine, "*"), self._on_monitor)]
        sub = zx.declare_advanced_subscriber(
            s, topics.monitor(machine, "*"), self._on_monitor,
            history=zx.HistoryConfig(detect_late_publishers=True, max_samples=1),
            recovery=zx.RecoveryConfig(heartbeat=True, periodic_queries=None),
            subscriber_detection=False)
        return [sub, sub.sample_miss_listener(lambda miss: self._on_miss(miss, machine))]

    def _on_miss(self, miss, machine: str) -> None:
        # a miss names its publisher (an entity id), not its key: counted under the machine
        # subscribed to (an explicit shard list), or under that publisher for "*"
        with self._mon_lock:
            self.gaps[machine if machine != "*" else f"publisher {miss.source}"] += int(miss.nb)

    def _mine(self, key) -> bool:
        parts = str(key).split("/")
        return len(parts) > 1 and self.owns(parts[1])

    def _on_alive(self, smp: zenoh.Sample) -> None:
        mid = str(smp.key_expr).rsplit("/", 1)[-1]
        if not self.owns(mid):
            return
        if not MACHINE_ID.match(mid):
            log.warning("liveliness token %s: not a machine id; ignored", smp.key_expr)
            return
        up = smp.kind == zenoh.SampleKind.PUT
        if self.alive.get(mid) != up:
            log.info("agent %s %s", mid, "alive" if up else "gone")
        self.alive[mid] = up
        self._write(self.store.seen, mid, alive=up)

    def _accept(self, model, smp: zenoh.Sample, leaf: str | None = None):
        """The payload as ``model`` if it parses and belongs on its key, else None (logged).

        An agent may publish only under its own machine's keys, so the payload must name that
        machine, and ``leaf`` (a field: change id, axis) must be the key's last segment.
        """
        key = str(smp.key_expr)
        try:
            msg = model.from_bytes(payload_bytes(smp, _KIND[model], self.z.caps), key)
        except MessageError as exc:
            log.warning("%s", exc.oneline())
            return None
        parts = key.split("/")
        if parts[1] != msg.machine_id:
            log.warning("%s: payload names machine %r, the key %r; refused", key, msg.machine_id, parts[1])
            return None
        if leaf is not None and parts[-1] != getattr(msg, leaf):
            log.warning("%s: payload %s %r differs from the key; refused", key, leaf, getattr(msg, leaf))
            return None
        return msg

    def _on_status(self, smp: zenoh.Sample) -> None:
        if not self._mine(smp.key_expr):
            return
        st = self._accept(AgentStatus, smp)
        if st is None:
            return
        self.status[st.machine_id] = st.model_dump(mode="json")
        self._write(self.store.seen, st.machine_id, alive=True, name=st.machine_name,
                    info=self.status[st.machine_id])

    def _on_audit(self, smp: zenoh.Sample) -> None:
        rep = self._accept(AuditReport, smp, "change_id")
        if rep is None:
            return
        ack = topics.audit_ack(rep.machine_id, rep.change_id)
        self._write(self.store.add_change, rep.model_dump(mode="json"),
                    then=lambda: self.z.session.put(ack, b"ok"))   # acked once stored

    def _on_monitor(self, smp: zenoh.Sample) -> None:
        if not self._mine(smp.key_expr):
            return
        blk = self._accept(MonitorBlock, smp, "axis")
        if blk is None:
            return
        self.blocks += 1
        fe, cur = np.asarray(blk.following_error, float), np.asarray(blk.current_a, float)
        if not fe.size:
            return
        t1 = blk.t0_s + fe.size / blk.rate_hz
        with self._mon_lock:
            acc = self._mon.setdefault((blk.machine_id, blk.axis), {
                "t0": blk.t0_s, "t1": t1, "n": 0, "fe2": 0.0, "fe_max": 0.0, "cur2": 0.0})
            acc["t1"] = max(acc["t1"], t1)
            acc["n"] += int(fe.size)
            acc["fe2"] += float(np.sum(fe**2))
            acc["fe_max"] = max(acc["fe_max"], float(np.max(np.abs(fe))))
            acc["cur2"] += float(np.sum(cur**2)) if cur.size == fe.size else 0.0

    def _summarise(self) -> None:
        """Store one summary row per (machine, axis), all in one transaction, off the loop; say
        so when blocks were lost for good (this process falls behind: add a monitor process)."""
        with self._mon_lock:
            batch, self._mon = self._mon, {}
            lost = sum(self.gaps.values())
        if lost > self._gaps_told:
            log.warning("monitoring: %d blocks lost for good so far (%d since the last summary) "
                        "of %s: this monitor process falls behind; add one and split the shard "
                        "([monitor] shard)", lost, lost - self._gaps_told, self.cfg.monitor.described())
            self._gaps_told = lost
        rows = [(mid, axis, a["t0"], a["t1"], a["n"], (a["fe2"] / a["n"]) ** 0.5, a["fe_max"],
                 (a["cur2"] / a["n"]) ** 0.5) for (mid, axis), a in batch.items() if a["n"]]
        if rows:
            self._write(self.store.add_monitoring_many, rows)

    def _guard(self, fn, *a, **kw):
        # A store error must not kill the subscriber. Logged once per state change (failing /
        # working again): with a full disk every status, audit and summary write fails, which
        # was a dozen identical ERROR lines a second.
        try:
            out = fn(*a, **kw)
        except Exception as exc:
            self._failed_writes += 1
            if self._failed_writes == 1:
                log.error("history write failed: %s (further failures are counted, not logged)",
                          describe(exc))
            return None
        if self._failed_writes:
            log.warning("history writes work again (%d failed meanwhile)", self._failed_writes)
            self._failed_writes = 0
        return out

    async def close(self) -> None:
        undeclare(*self._subs)
        self._subs = []
        self._summarise()
        self._writer.shutdown(wait=True)


class Queries:
    """Queryables for remote clients: machdr/svc/<machine>/<what>."""

    name = "queries"
    WHAT = ("machines", "gains", "models", "recommendation", "history", "captures", "status")

    def __init__(self, z: ZenohComponent, store: Store, watch: AgentWatch):
        self.z, self.store, self.watch = z, store, watch
        self._qs: list = []

    async def start(self, daemon: Daemon) -> None:
        self.z.on_ready(lambda: setattr(self, "_qs", [
            self.z.session.declare_queryable(topics.service("*", w), self._on_query)
            for w in self.WHAT]))

    def _live(self, machine_id: str) -> bool:
        """Whether this process watches the machine (role all, or its monitor shard)."""
        return self.watch.agents and self.watch.owns(machine_id)

    def _status(self, machine_id: str) -> dict | None:
        """The latest status: this process's if it watches the machine, else the shared
        history's (another monitor process stored it)."""
        if self._live(machine_id):
            return self.watch.status.get(machine_id)
        return next((m["info"] or None for m in self.store.machines() if m["machine_id"] == machine_id), None)

    def answer(self, machine_id: str, what: str):
        s = self.store
        if what == "machines":
            return [dict(m, alive=self.watch.alive.get(m["machine_id"], False) if self._live(m["machine_id"])
                         else bool(m["alive"])) for m in s.machines()]
        if what == "status":
            return self._status(machine_id)
        if what == "gains":
            st = self._status(machine_id)
            return st.get("gains") if st else None
        if what == "models":
            return {a: m for a, m in s.latest_models(machine_id).items()}
        if what == "recommendation":
            recs = s.recommendations(machine_id)
            return recs[-1] if recs else None
        if what == "history":
            return s.history(machine_id)
        if what == "captures":
            return [{k: c[k] for k in ("capture_id", "axis", "loops", "bytes", "aborted", "received_at")}
                    for c in s.captures(machine_id)]
        return None

    def _on_query(self, q: zenoh.Query) -> None:
        parts = str(q.key_expr).split("/")
        if len(parts) != 4 or not MACHINE_ID.match(parts[2]) or parts[3] not in self.WHAT:
            why = (f"{q.key_expr}: not a Machine Dr. query (machine ids are [a-z0-9_-]{{1,64}}, "
                   f"services {', '.join(self.WHAT)})")
            log.warning("%s", why)
            q.reply_err(why.encode())
            return
        try:
            doc = self.answer(parts[2], parts[3])
            q.reply(q.key_expr, json.dumps(doc, default=str).encode(), encoding=JSON)
        except Exception as exc:
            q.reply_err(describe(exc).encode())

    async def close(self) -> None:
        undeclare(*self._qs)
        self._qs = []


ROLES = ("all", "ingest", "monitor", "worker", "router")


def open_store(cfg: CloudConfig) -> Store:
    """The history the config names: [store] url (PostgreSQL), else <data_dir>/history.db."""
    return Store(cfg.store.url or cfg.path(cfg.cloud.data_dir) / "history.db", lease_s=cfg.store.lease_s)


class StoreComponent:
    name = "history"

    def __init__(self, store: Store, role: str):
        self.store, self.role = store, role

    async def start(self, daemon):
        log.info("role %s; history at %s (%s)", self.role, self.store.where(), self.store.backend)

    async def close(self):
        self.store.close()


def build(cfg: CloudConfig, role: str | None = None) -> tuple[Daemon, dict]:
    """The daemon and its components for ``role`` (default [cloud] role; returned for tests
    and the CLI). all: every part; ingest: captures and audits in; monitor: liveliness, status
    and monitoring of its shard, the queryables and the dashboard; worker: the jobs; router:
    only the Zenoh router."""
    role = role or cfg.cloud.role
    if role not in ROLES:
        raise ValueError(f"role {role!r} is not one of {', '.join(ROLES)}")
    if role == "router":
        z = ZenohComponent.of(cfg.zenoh, cfg.path, "machdr-cloud router", may_listen=True)
        if not z.hosts_router:
            from machdr.shared.errors import ConfigError
            raise ConfigError("--role router needs a router to host: [zenoh] listen or a router role file",
                              hint="give --listen tcp/127.0.0.1:7447 (and --connect to the mesh's other routers)")
        return Daemon("machdr-cloud", [z], workers=1), {"zenoh": z}
    keys = CaptureKeys.from_config(cfg) if role in ("all", "ingest") else None  # refused first
    z = ZenohComponent.of(cfg.zenoh, cfg.path, "machdr-cloud", may_listen=True)  # refused first
    data = cfg.path(cfg.cloud.data_dir)
    store = open_store(cfg)
    pipeline = Pipeline(cfg, store, data)
    work = Work(z, store, pipeline, cfg, role)
    watch = AgentWatch(z, store, cfg, audits=role in ("all", "ingest"), agents=role in ("all", "monitor"),
                       recover=role == "monitor")
    ingest = IngestComponent(z, store, data, work, keys)
    queries = Queries(z, store, watch)
    dashboard = DashboardComponent(cfg, store, z)   # idle unless [http] enabled
    parts = {"zenoh": z, "ingest": ingest, "pipeline": work, "agents": watch, "queries": queries,
             "store": store, "dashboard": dashboard}
    wanted = {"all": (work, watch, queries, ingest, dashboard), "ingest": (work, watch, ingest),
              "monitor": (watch, queries, dashboard), "worker": (work,)}[role]
    comps = [StoreComponent(store, role), z, *wanted]
    return Daemon("machdr-cloud", comps, workers=cfg.cloud.workers), parts
