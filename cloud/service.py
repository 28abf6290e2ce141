"""`machdr-cloud run`: the cloud daemon's components on one event loop.

zenoh (in-process router or a client of a router mesh) → ingest (verify, store, ack) → pipeline
(identify, tune; worker pool) → recommendations published back; agents watched (liveliness,
status, audit reports, monitoring summaries); queryables answer remote clients.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
import threading
import time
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
from .store import Store, StoreError

log = logging.getLogger("machdr.cloud")
MACHINE_ID = re.compile(r"^[a-z0-9_-]{1,64}$")   # as [machine] id in a machine file
JSON = zenoh.Encoding.APPLICATION_JSON


class SqlCaptureStore:
    """Ingest's capture store over the SQLite history: files under data_dir/captures.

    ``on_new(row, capture)`` is called with each stored capture's row and the capture ingest
    decoded (its path the stored file), so that identification need not read it again.
    """

    def __init__(self, store: Store, data_dir: Path, on_new):
        self.store, self.data_dir, self.on_new = store, Path(data_dir), on_new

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
        self.store.seen(manifest.machine_id, alive=True)
        self.store.add_capture(manifest.capture_id, manifest.machine_id, manifest.axis,
                               list(manifest.loops), manifest.sha256, str(rel), len(data),
                               manifest.aborted, manifest.meta.model_dump(mode="json"))
        row = self.lookup(manifest.capture_id)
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
                             lambda row, cap: daemon.post(self.work.capture_stored, row, cap))
        log.info("%s", self.keys.summary())
        self.z.on_ready(lambda: setattr(self, "ingest", Ingest(self.z.session, cs, caps=self.z.caps,
                                                               keys=self.keys).start()))

    async def close(self) -> None:
        if self.ingest:
            self.ingest.close()


class Work:
    """Schedules identification and tuning in the worker pool; publishes recommendations."""

    name = "pipeline"

    def __init__(self, z: ZenohComponent, store: Store, pipeline: Pipeline, cfg: CloudConfig):
        self.z, self.store, self.pipeline, self.cfg = z, store, pipeline, cfg
        self.daemon: Daemon | None = None
        self._key = None
        self._pubs: dict[str, object] = {}
        self._pub_lock = threading.Lock()
        self.published: list[str] = []

    async def start(self, daemon: Daemon) -> None:
        self.daemon = daemon
        if self.cfg.signing.private_key:
            from machdr.shared import signing
            key = signing.load_private_key(self.cfg.path(self.cfg.signing.private_key))
            self._key = (key, signing.key_id(key.public_key()))
            log.info("recommendations are signed with key %s, history epoch %d", self._key[1],
                     self.store.epoch())
        else:
            log.warning("no [signing] private_key: recommendations are sent unsigned; agents "
                        "that require signatures will refuse them")
        resumed = set()
        for job in self.store.open_jobs():   # interrupted by a crash: run again
            log.info("resuming %s job %s", job["kind"], job["job_id"])
            resumed.add((job["machine_id"], job["detail"]["axis"]))
            daemon.spawn(self._run(job["machine_id"], job["detail"]["axis"], job["job_id"]), job["job_id"])
        # A crash between a capture's row and its job's row leaves a full capture that no job
        # names: any axis with captures newer than its model is identified again at start.
        for mid, axis in self._unmodelled() - resumed:
            jid = f"axis:{mid}:{axis}:start-{int(time.time())}"
            log.info("%s/%s: captures without a model; identifying", mid, axis)
            self.store.job(jid, "identify+tune", mid, "queued", {"axis": axis})
            daemon.spawn(self._run(mid, axis, jid), jid)

    def _unmodelled(self) -> set[tuple[str, str]]:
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
                    out.add((mid, axis))
        return out

    def capture_stored(self, row: StoredCapture, capture: capturefile.Capture | None = None) -> None:
        """A new capture in the history; ``capture``: as ingest decoded it (handed to the
        identification, which then does not read the file again)."""
        # Only a full capture (both loops) starts identification and tuning: a position-only
        # capture (e.g. the agent's after-apply verification) is history, not a new model,
        # which would otherwise retune after every verification.
        if row is None or row.aborted or not {"velocity", "position"} <= set(row.loops):
            return
        jid = f"axis:{row.machine_id}:{row.axis}:{row.capture_id}"
        self.store.job(jid, "identify+tune", row.machine_id, "queued", {"axis": row.axis})
        decoded = {row.capture_id: capture} if capture is not None else None
        self.daemon.spawn(self._run(row.machine_id, row.axis, jid, decoded), jid)

    async def _run(self, machine_id: str, axis: str, jid: str,
                   decoded: dict[str, capturefile.Capture] | None = None) -> None:
        self.store.job(jid, "identify+tune", machine_id, "running", {"axis": axis})
        try:
            res = await self.daemon.offload(self.pipeline.identify, machine_id, axis, decoded)
            if res and "model_id" in res:
                log.info("%s/%s: model %s stored", machine_id, axis, res["model_id"])
            if self.cfg.tuning.auto_tune:
                # published from the worker, as soon as stored: in seq order (Pipeline.tune)
                await self.daemon.offload(self.pipeline.tune, machine_id, axis, self.publish)
            self.store.job(jid, "identify+tune", machine_id, "done", {"axis": axis})
        except Exception as exc:
            msg = describe(exc)
            log.error("%s/%s: %s", machine_id, axis, msg)
            self.store.job(jid, "identify+tune", machine_id, "failed", {"axis": axis, "error": msg})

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

    def __init__(self, z: ZenohComponent, store: Store, cfg: CloudConfig):
        self.z, self.store, self.cfg = z, store, cfg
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
            self._subs = [
                s.liveliness().declare_subscriber(topics.alive("*"), self._on_alive, history=True),
                s.declare_subscriber(topics.status("*"), self._on_status),
                s.declare_subscriber(topics.audits("*"), self._on_audit),
                s.declare_subscriber(topics.monitor("*", "*"), self._on_monitor),
            ]
        self.z.on_ready(declare)
        daemon.every(self.cfg.monitor.summary_s, self._summarise, "monitor-summary")

    def _on_alive(self, smp: zenoh.Sample) -> None:
        mid = str(smp.key_expr).rsplit("/", 1)[-1]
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
        blk = self._accept(MonitorBlock, smp, "axis")
        if blk is None:
            return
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
        """Store one summary row per (machine, axis), all in one transaction, off the loop."""
        with self._mon_lock:
            batch, self._mon = self._mon, {}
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

    def answer(self, machine_id: str, what: str):
        s = self.store
        if what == "machines":
            return [dict(m, alive=self.watch.alive.get(m["machine_id"], False)) for m in s.machines()]
        if what == "status":
            return self.watch.status.get(machine_id)
        if what == "gains":
            st = self.watch.status.get(machine_id)
            return st["gains"] if st else None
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


def build(cfg: CloudConfig) -> tuple[Daemon, dict]:
    """The daemon and its components (returned for tests and the CLI)."""
    keys = CaptureKeys.from_config(cfg)   # a bad key file: refused before anything opens
    z = ZenohComponent.of(cfg.zenoh, cfg.path, "machdr-cloud", may_listen=True)  # refused first
    data = cfg.path(cfg.cloud.data_dir)
    store = Store(data / "history.db")
    pipeline = Pipeline(cfg, store, data)
    work = Work(z, store, pipeline, cfg)
    watch = AgentWatch(z, store, cfg)
    ingest = IngestComponent(z, store, data, work, keys)
    parts = {"zenoh": z, "ingest": ingest, "pipeline": work,
             "agents": watch, "queries": Queries(z, store, watch), "store": store}

    class StoreComponent:
        name = "history"

        async def start(self, daemon):
            log.info("history at %s", store.path)

        async def close(self):
            store.close()

    parts["dashboard"] = DashboardComponent(cfg, store, z)   # idle unless [http] enabled
    comps = [StoreComponent(), z, work, watch, parts["queries"], parts["ingest"], parts["dashboard"]]
    return Daemon("machdr-cloud", comps, workers=cfg.cloud.workers), parts
