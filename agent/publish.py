"""Publishing captures over Zenoh: manifest plus chunks, then wait for the cloud's ack.

Protocol (docs/capture.md, "Upload"): the agent subscribes to its ack key first, waits (up to
``match_timeout_s``) until a cloud subscriber matches the manifest key, puts the manifest and the
chunks (congestion control BLOCK: nothing dropped), and waits for a CaptureAck carrying the same
capture id and sha256. No subscriber or no ack → the entry stays in the spool ("upload pending")
and is sent again later; the cloud is idempotent, so a repeat costs bandwidth, never a duplicate.
Only channel subscribers are used (no callbacks), so a process can always exit.

With ``[security] capture_key`` the manifest goes inside a SignedEnvelope of kind ``capture``
(machine key, epoch 0, seq 0), signed anew at every put so that a capture spooled for days is
still fresh (``CAPTURE_TTL_S``); the manifest names the file's sha256, so the chunks are
authenticated through it (docs/security.md, "Signed captures").
"""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import dataclass

import zenoh

from machdr.shared import signing, topics
from machdr.shared.messages import CaptureAck, CaptureChunk, CaptureManifest, MessageError
from machdr.shared.zconf import PayloadCaps, payload_bytes

from .config import AgentConfig, UploadSection
from .spool import Spool, SpoolEntry

log = logging.getLogger("machdr.agent.publish")
CAPTURE_TTL_S = 600.0   # a signed manifest is valid this long after its put (transit + skew)


def capture_signer(cfg: AgentConfig) -> signing.Signer | None:
    """The signer of this machine's capture manifests (``[security] capture_key``), or None."""
    p = cfg.security.capture_key
    return None if p is None else signing.Signer.load(cfg.path(p), "capture", CAPTURE_TTL_S)


@dataclass(frozen=True)
class UploadResult:
    capture_id: str
    ack: CaptureAck | None
    note: str = ""          # why there is no ack, or the ack's reason

    @property
    def delivered(self) -> bool:
        return self.ack is not None and self.ack.accepted


class Uploader:
    """Sends spooled captures of one machine through an open session."""

    def __init__(self, session: zenoh.Session, machine_id: str,
                 settings: UploadSection | None = None, caps: PayloadCaps | None = None,
                 signer: signing.Signer | None = None):
        self.session, self.machine_id = session, machine_id
        self.settings = settings if settings is not None else UploadSection()
        self.caps = caps if caps is not None else PayloadCaps()
        self.signer = signer

    def send(self, entry: SpoolEntry) -> UploadResult:
        man = entry.manifest
        data = entry.path.read_bytes()
        # The file's sha256 was computed once, as it was written (the manifest's); the cloud
        # checks the bytes it receives against it, so it is not computed again here.
        if len(data) != man.size_bytes:
            return UploadResult(man.capture_id, None, "spooled file does not match its manifest")
        chunks = self._chunks(man, data)
        key = topics.capture_manifest(self.machine_id, man.axis, man.capture_id)
        pub = self.session.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_JSON,
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        acks = self.session.declare_subscriber(topics.capture_ack(self.machine_id, man.capture_id))
        try:
            if not self._wait_match(pub):
                return UploadResult(man.capture_id, None, f"no cloud subscriber on {key}")
            per_try = self.settings.ack_timeout_s / self.settings.attempts
            for attempt in range(self.settings.attempts):
                self._put_all(pub, man, chunks)
                ack = self._wait_ack(acks, man.capture_id, man.sha256, per_try, self.caps)
                if ack is not None:
                    return UploadResult(man.capture_id, ack, ack.reason)
                log.info("no ack for %s after attempt %d", man.capture_id, attempt + 1)
            return UploadResult(man.capture_id, None,
                                f"no ack within {self.settings.ack_timeout_s:g} s")
        finally:
            acks.undeclare()
            pub.undeclare()

    def _wait_match(self, pub) -> bool:
        deadline = time.monotonic() + self.settings.match_timeout_s
        while not pub.matching_status.matching:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    @staticmethod
    def _chunks(man, data: bytes) -> list[tuple[bytes, bytes]]:
        """(bytes, CaptureChunk header) of every chunk, hashed once per send, not per attempt."""
        size = man.chunk_size
        out = []
        for i in range(man.n_chunks):
            part = data[i * size:(i + 1) * size]
            head = CaptureChunk(capture_id=man.capture_id, sha256=man.sha256, index=i,
                                n_chunks=man.n_chunks, offset=i * size,
                                chunk_sha256=hashlib.sha256(part).hexdigest())
            out.append((part, head.to_bytes()))
        return out

    def _manifest_bytes(self, man: CaptureManifest) -> bytes:
        """The manifest as put: plain, or signed now (a fresh nonce and lifetime per put)."""
        return man.to_bytes() if self.signer is None else self.signer.sign(man.to_bytes())

    def _put_all(self, pub, man, chunks: list[tuple[bytes, bytes]]) -> None:
        pub.put(self._manifest_bytes(man))
        for i, (part, head) in enumerate(chunks):
            self.session.put(topics.capture_chunk(self.machine_id, man.axis, man.capture_id, i),
                             part, encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM,
                             congestion_control=zenoh.CongestionControl.BLOCK, attachment=head)

    @staticmethod
    def _wait_ack(acks, cid: str, sha: str, timeout_s: float, caps: PayloadCaps) -> CaptureAck | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            smp = acks.try_recv()
            if smp is None:
                time.sleep(0.01)
                continue
            try:
                ack = CaptureAck.from_bytes(payload_bytes(smp, "ack", caps), str(smp.key_expr))
            except MessageError as exc:
                log.warning("ignoring a bad ack: %s", exc)
                continue
            if ack.capture_id == cid and ack.sha256 == sha:
                return ack
        return None


def flush(spool: Spool, session: zenoh.Session, machine_id: str,
          settings: UploadSection | None = None, only: set[str] | None = None,
          caps: PayloadCaps | None = None, signer: signing.Signer | None = None
          ) -> list[UploadResult]:
    """Send every pending entry (or those in ``only``); acknowledged ones leave the spool.
    ``signer``: sign the manifests (:func:`capture_signer`)."""
    up = Uploader(session, machine_id, settings, caps, signer)
    results = []
    for entry in spool.pending():
        if only is not None and entry.capture_id not in only:
            continue
        if entry.manifest.machine_id != machine_id:
            results.append(UploadResult(entry.capture_id, None,
                                        f"spooled for machine {entry.manifest.machine_id}"))
            continue
        res = up.send(entry)
        if res.ack is not None:
            spool.acknowledge(res.ack)
        results.append(res)
        refused = res.ack is not None and res.ack.status == "refused"
        if refused or (res.ack is None and res.note.startswith("no cloud subscriber")):
            # nobody is listening, or the cloud refuses this machine's captures (a key not
            # configured, a clock far off): the rest would fare no better until the next round
            note = f"not sent: the cloud refused {entry.capture_id}" if refused else res.note
            results.extend(UploadResult(e.capture_id, None, note) for e in spool.pending()
                           if e.capture_id != entry.capture_id
                           and (only is None or e.capture_id in only)
                           and e.capture_id not in {r.capture_id for r in results})
            break
    return results
