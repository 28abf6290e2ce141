"""Cloud-side capture receiver: reassemble, verify, store, acknowledge; idempotent.

    ingest = Ingest(session, DirStore(data_dir)); ingest.start() ... ingest.close()

Subscribes to every machine's capture keys (``topics.captures()``). The Zenoh callback only collects
bytes; a worker thread verifies a complete upload (sizes, per-chunk and whole-file sha256, the strict
capture reader over the bytes in memory, ids in the file = ids in the key and manifest), stores it
with the capture it decoded (which identification then uses: decoded once on the cloud), and
publishes a CaptureAck on the machine's ack key. The same capture id with the same hash is acknowledged as
``duplicate`` and stored once; the same id with another hash is ``rejected``. A transfer that fails
its hash check is dropped without an ack, so the agent sends it again.

A manifest is admitted by :class:`~machdr.cloud.capturekeys.CaptureKeys` as it is parsed: where
a machine must sign its captures, an unsigned, forged or other machine's manifest is refused
before it touches any upload in flight, logged once, recorded (``CaptureStore.refused``) and
acknowledged ``refused`` (the agent keeps it spooled).

The store is an interface (:class:`CaptureStore`); :class:`DirStore` keeps files under a folder
with an ``index.json``. The cloud daemon will replace it with its SQLite history.
"""

from __future__ import annotations

import hashlib
import json
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import zenoh

from machdr.shared import capturefile, topics
from machdr.shared.errors import CaptureFileError, MachdrError, describe
from machdr.shared.files import write_atomic
from machdr.shared.messages import CaptureAck, CaptureChunk, CaptureManifest, MessageError
from machdr.shared.zconf import PayloadCaps, payload_bytes

from .capturekeys import CaptureKeys, CaptureRefused, Refusal

log = logging.getLogger("machdr.cloud.ingest")
HEADER_MAX_BYTES = 4096   # a CaptureChunk header is about 300 bytes


# --- store -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class StoredCapture:
    capture_id: str
    sha256: str
    machine_id: str
    axis: str
    path: str
    size_bytes: int
    aborted: bool
    loops: list[str]
    stored_utc: str


class CaptureStore(Protocol):
    """Where ingest keeps verified captures. ``put`` gets the file's bytes and the capture they
    decode to (ingest has decoded them once to check them), to pass on to what identifies it."""

    def lookup(self, capture_id: str) -> StoredCapture | None: ...
    def put(self, manifest: CaptureManifest, data: bytes,
            capture: capturefile.Capture | None = None) -> StoredCapture: ...
    def list(self) -> list[StoredCapture]: ...
    def refused(self, refusal: Refusal) -> None: ...


class DirStore:
    """``<root>/<machine>/<axis>/<capture_id>.mcap`` plus ``<root>/index.json`` (atomic rewrites)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self._index_path = self.root / "index.json"
        self._lock = threading.Lock()
        self._index: dict[str, dict] = (json.loads(self._index_path.read_text("utf-8"))
                                        if self._index_path.exists() else {})

    def lookup(self, capture_id: str) -> StoredCapture | None:
        with self._lock:
            row = self._index.get(capture_id)
        return StoredCapture(**row) if row else None

    def list(self) -> list[StoredCapture]:
        with self._lock:
            return [StoredCapture(**r) for r in self._index.values()]

    def put(self, manifest: CaptureManifest, data: bytes,
            capture: capturefile.Capture | None = None) -> StoredCapture:
        rel = Path(manifest.machine_id) / manifest.axis / f"{manifest.capture_id}.mcap"
        dst = self.root / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(dst, data)
        row = StoredCapture(capture_id=manifest.capture_id, sha256=manifest.sha256,
                            machine_id=manifest.machine_id, axis=manifest.axis, path=str(rel),
                            size_bytes=len(data), aborted=manifest.aborted,
                            loops=list(manifest.loops),
                            stored_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        with self._lock:
            self._index[row.capture_id] = row.__dict__
            write_atomic(self._index_path,
                         json.dumps(self._index, indent=1, sort_keys=True).encode("utf-8"))
        return row

    def refused(self, refusal: Refusal) -> None:
        """One JSON line per refusal in ``<root>/refusals.jsonl``."""
        line = json.dumps({**refusal.__dict__, "at": time.time()}, sort_keys=True)
        with self._lock, open(self.root / "refusals.jsonl", "a", encoding="utf-8") as f:
            f.write(line + "\n")


# --- ingest ------------------------------------------------------------------------------------

@dataclass
class _Assembly:
    machine: str
    axis: str
    capture_id: str
    sha256: str
    manifest: CaptureManifest | None = None
    chunks: dict[int, bytes] = field(default_factory=dict)
    n_chunks: int | None = None
    touched: float = field(default_factory=time.monotonic)

    def complete(self) -> bool:
        return self.manifest is not None and len(self.chunks) == self.manifest.n_chunks


@dataclass
class IngestStats:
    stored: int = 0
    duplicate: int = 0
    rejected: int = 0
    refused: int = 0        # manifests refused by the signing policy (not stored)
    dropped: int = 0        # transfers that failed verification in transit (no ack: resend)


class Ingest:
    """The receiver component: ``start()`` subscribes, ``close()`` undeclares and stops the worker."""

    def __init__(self, session: zenoh.Session, store: CaptureStore, *, machine: str = "*",
                 stale_s: float = 120.0, max_uploads_per_machine: int = 4,
                 max_inflight_bytes: int = 512 << 20, caps: PayloadCaps | None = None,
                 keys: CaptureKeys | None = None):
        self.session, self.store, self.machine = session, store, machine
        self.caps = caps if caps is not None else PayloadCaps()   # checked before any parse
        self.keys = keys if keys is not None else CaptureKeys()
        self.stale_s = stale_s
        # Bounded memory: an agent uploads one capture at a time, so a few in flight per machine
        # is plenty; anything beyond is refused (logged) and re-sent later by a well-behaved agent.
        self.max_uploads_per_machine = max_uploads_per_machine
        self.max_inflight_bytes = max_inflight_bytes
        self._inflight_bytes = 0
        self.stats = IngestStats()
        self._asm: dict[tuple[str, str], _Assembly] = {}
        self._ignore: dict[tuple[str, str], float] = {}  # known uploads: drop their chunks
        self._lock = threading.Lock()
        self._jobs: queue.Queue = queue.Queue()
        self._sub = None
        self._worker: threading.Thread | None = None

    def start(self) -> "Ingest":
        self._worker = threading.Thread(target=self._work, name="ingest-worker", daemon=True)
        self._worker.start()
        self._sub = self.session.declare_subscriber(topics.captures(self.machine), self._on_sample)
        return self

    def close(self) -> None:
        if self._sub is not None:  # a callback subscriber left declared hangs the exit
            try:
                self._sub.undeclare()
            finally:
                self._sub = None
        if self._worker is not None:
            self._jobs.put(None)
            self._worker.join(timeout=30)
            self._worker = None

    def __enter__(self) -> "Ingest":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_idle(self, timeout_s: float = 10.0) -> bool:
        """Block until the worker queue is empty (tests, orderly shutdown)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._jobs.unfinished_tasks == 0:
                return True
            time.sleep(0.01)
        return False

    # --- Zenoh callback: collect only ------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._collect(sample)
        except Exception as exc:  # never let a bad sample kill the subscriber
            log.warning("ignoring sample on %s: %s", sample.key_expr, exc)

    def _collect(self, sample: zenoh.Sample) -> None:
        key = topics.parse_capture(str(sample.key_expr))
        if key is None:
            return
        payload = payload_bytes(sample, key.part, self.caps)   # "manifest" | "chunk"
        if key.part == "manifest":
            man = self._manifest(payload, key, str(sample.key_expr))
            ident = (man.capture_id, man.sha256)
        else:
            if sample.attachment is None:
                raise MessageError("chunk without header attachment")
            if len(sample.attachment) > HEADER_MAX_BYTES:
                raise MessageError(f"chunk header of {len(sample.attachment)} bytes on {sample.key_expr} "
                                   f"exceeds {HEADER_MAX_BYTES} bytes; dropped unread")
            head = CaptureChunk.from_bytes(sample.attachment.to_bytes(), "chunk attachment")
            ident = (head.capture_id, head.sha256)
        if ident[0] != key.capture_id:
            raise MessageError(f"capture id {ident[0]} differs from the key's {key.capture_id}")
        done = None
        with self._lock:
            self._purge()
            if key.part == "chunk" and ident in self._ignore:
                return
            asm = self._asm.get(ident)
            if asm is None:
                n = sum(1 for a in self._asm.values() if a.machine == key.machine)
                if n >= self.max_uploads_per_machine:
                    raise MessageError(f"machine {key.machine} already has {n} uploads in flight; "
                                       f"{ident[0]} refused (it is re-sent later)")
                asm = self._asm[ident] = _Assembly(key.machine, key.axis, *ident)
            asm.touched = time.monotonic()
            if key.part == "manifest":
                asm.manifest = man
                if self._known(man):
                    self._release(self._asm.pop(ident))
                    self._ignore[ident] = time.monotonic()
                    self._jobs.put(("duplicate", asm))
                    return
            else:
                if hashlib.sha256(payload).hexdigest() != head.chunk_sha256:
                    raise MessageError(f"chunk {head.index} of {head.capture_id} fails its hash")
                if self._inflight_bytes + len(payload) > self.max_inflight_bytes:
                    raise MessageError(f"{self._inflight_bytes >> 20} MiB of uploads in flight; "
                                       f"chunk {head.index} of {head.capture_id} refused")
                if head.index not in asm.chunks:
                    self._inflight_bytes += len(payload)
                asm.chunks[head.index] = payload
            if asm.complete():
                done = self._asm.pop(ident)
                self._release(done)
        if done is not None:
            self._jobs.put(("verify", done))

    def _manifest(self, payload: bytes, key: topics.CaptureKey, key_expr: str) -> CaptureManifest:
        """The manifest as the signing policy admits it; a refused one goes to the worker (record,
        ack) and raises, so that the callback logs it once and keeps nothing of it."""
        try:
            return self.keys.manifest(payload, key, key_expr)
        except CaptureRefused as exc:
            self._jobs.put(("refused", exc.refusal))
            raise

    def _known(self, man: CaptureManifest) -> bool:
        row = self.store.lookup(man.capture_id)
        return row is not None and row.sha256 == man.sha256

    def _release(self, asm: _Assembly) -> None:
        self._inflight_bytes -= sum(len(c) for c in asm.chunks.values())

    def _purge(self) -> None:
        now = time.monotonic()
        for k in [k for k, a in self._asm.items() if now - a.touched > self.stale_s]:
            log.info("dropping incomplete upload %s", k[0])
            self._release(self._asm.pop(k))
        for k in [k for k, t in self._ignore.items() if now - t > self.stale_s]:
            self._ignore.pop(k)

    # --- worker ------------------------------------------------------------------------------

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            try:
                if job is None:
                    return
                kind, asm = job
                if kind == "duplicate":
                    self._ack(asm, "duplicate", "already stored")
                elif kind == "refused":
                    self._refused(asm)
                else:
                    self._verify_store(asm)
            except Exception as exc:
                log.exception("ingest job failed: %s", exc)
            finally:
                self._jobs.task_done()

    def _verify_store(self, asm: _Assembly) -> None:
        """The one hash and the one decode of an upload on the cloud: the whole file's sha256
        against the manifest, then the strict reader over the bytes in memory; the decoded
        capture goes with the file to the store (and so to identification)."""
        man = asm.manifest
        data = b"".join(asm.chunks[i] for i in range(man.n_chunks))
        if len(data) != man.size_bytes or hashlib.sha256(data).hexdigest() != man.sha256:
            self.stats.dropped += 1
            log.warning("upload %s fails size/hash; dropped (the agent resends)", man.capture_id)
            return
        row = self.store.lookup(man.capture_id)
        if row is not None:
            if row.sha256 == man.sha256:
                return self._ack(asm, "duplicate", "already stored", row.path)
            return self._ack(asm, "rejected", f"capture id already stored with hash {row.sha256}")
        cap, problem = self._check_file(asm, man, data)
        if problem:
            return self._ack(asm, "rejected", problem)
        try:
            row = self.store.put(man, data, cap)
        except (MachdrError, OSError) as exc:
            # The store cannot write now (disk full, read-only): one line, no ack, so the agent
            # keeps the capture spooled and sends it again; a traceback per re-send says nothing.
            log.error("capture %s not stored, not acknowledged (the agent re-sends it): %s",
                      man.capture_id, describe(exc))
            return
        self._ack(asm, "stored", "", row.path)

    def _refused(self, r: Refusal) -> None:
        """Record a refused manifest in the history and say so on its ack key (when the sender
        named a hash to address it by)."""
        try:
            self.store.refused(r)
        except (MachdrError, OSError) as exc:
            log.error("refusal of capture %s not recorded: %s", r.capture_id, describe(exc))
        if r.sha256 is None:
            self.stats.refused += 1
            return
        try:   # (_ack counts it)
            self._ack(_Assembly(r.machine_id, r.axis, r.capture_id, r.sha256), "refused",
                      f"{r.reason}: {r.message}")
        except ValueError as exc:   # ids no ack can carry: nobody waits for one
            log.info("capture %s: refused, no ack (%s)", r.capture_id, describe(exc))

    @staticmethod
    def _check_file(asm: _Assembly, man: CaptureManifest,
                    data: bytes) -> tuple[capturefile.Capture | None, str]:
        """(the decoded capture, "") or (None, why it is rejected)."""
        if (man.machine_id, man.axis) != (asm.machine, asm.axis):
            return None, f"manifest names {man.machine_id}/{man.axis}, key {asm.machine}/{asm.axis}"
        try:
            cap = capturefile.decode(data, man.filename)
        except CaptureFileError as exc:
            return None, exc.oneline()
        m = cap.meta
        if (m.capture_id, m.machine_id, m.axis) != (man.capture_id, man.machine_id, man.axis):
            return None, "the file's capture id, machine or axis differ from the manifest"
        return cap, ""

    def _ack(self, asm: _Assembly, status: str, reason: str = "", stored_as: str = "") -> None:
        setattr(self.stats, status, getattr(self.stats, status) + 1)
        ack = CaptureAck(capture_id=asm.capture_id, sha256=asm.sha256, machine_id=asm.machine,
                         status=status, reason=reason, stored_as=stored_as)
        self.session.put(topics.capture_ack(asm.machine, asm.capture_id), ack.to_bytes(),
                         encoding=zenoh.Encoding.APPLICATION_JSON,
                         congestion_control=zenoh.CongestionControl.BLOCK)
        log.info("capture %s: %s %s", asm.capture_id, status, reason)
