"""Store-and-forward spool: a capture stays on disk here until the cloud acknowledges it.

    <spool>/pending/<cid>.mcap    the capture (hard link to the output file, or a copy)
    <spool>/pending/<cid>.json    its CaptureManifest, written just before the .mcap gets its name
    <spool>/rejected/<cid>.*      files the cloud rejected (kept for a human; never re-sent)
    <spool>/acked.jsonl           one CaptureAck per line, append-only

An ack only removes an entry when its capture id *and* sha256 match the manifest. A capture the
agent just made is spooled from what its writer knows (size, sha256, metadata: the file is not
read or hashed again). The ``.json`` is written before the ``.mcap`` gets its name, so the
uploader never sees a capture without its manifest; a ``.mcap`` without one (put there by an
older agent or by hand) is adopted on the next look, reading and hashing it then.
"""

from __future__ import annotations

import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from machdr.shared import capturefile
from machdr.shared.capturefile import Written
from machdr.shared.errors import CaptureFileError
from machdr.shared.files import write_atomic
from machdr.shared.messages import CaptureAck, CaptureManifest, MessageError

log = logging.getLogger("machdr.agent.spool")


@dataclass(frozen=True)
class SpoolEntry:
    manifest: CaptureManifest
    path: Path

    @property
    def capture_id(self) -> str:
        return self.manifest.capture_id


def manifest_for(src: str | Path | Written, chunk_size: int = 1 << 20) -> CaptureManifest:
    """The manifest of a complete capture file: from what its writer knows of it (``Written``:
    nothing is read or hashed), or by reading it strictly (a bad file is not spooled) and
    hashing it (a file of unknown origin, or adopted without its manifest)."""
    if isinstance(src, Written):
        path, cap, size, sha = src.path, src.capture, src.size_bytes, src.sha256
    else:
        path = Path(src)
        cap, size, sha = capturefile.read(path), path.stat().st_size, capturefile.sha256_file(path)
    return CaptureManifest(capture_id=cap.meta.capture_id, machine_id=cap.meta.machine_id,
                           axis=cap.meta.axis, loops=list(cap.recordings), filename=path.name,
                           size_bytes=size, sha256=sha,
                           chunk_size=chunk_size, n_chunks=max(1, -(-size // chunk_size)),
                           aborted=cap.meta.aborted, meta=cap.meta)


class Spool:
    def __init__(self, root: str | Path, chunk_size: int = 1 << 20):
        self.root = Path(root)
        self.pending_dir = self.root / "pending"
        self.rejected_dir = self.root / "rejected"
        self.chunk_size = chunk_size
        self.pending_dir.mkdir(parents=True, exist_ok=True)

    def add(self, capture: str | Path | Written) -> SpoolEntry:
        """Spool a finished capture file (``Written``, as the capture just made it, or a path);
        idempotent for the same file."""
        src = capture.path if isinstance(capture, Written) else Path(capture)
        man = manifest_for(capture, self.chunk_size)
        dst = self.pending_dir / f"{man.capture_id}.mcap"
        js = self.pending_dir / f"{man.capture_id}.json"
        if dst.exists():
            if not os.path.samefile(src, dst) and capturefile.sha256_file(dst) != man.sha256:
                raise CaptureFileError(f"{dst}: spooled copy differs from {src}",
                                       hint="remove the stale spool entry and spool again")
            write_atomic(js, man.to_bytes())
            return SpoolEntry(man, dst)
        tmp = dst.with_name(dst.name + ".tmp")
        tmp.unlink(missing_ok=True)
        try:
            os.link(src, tmp)
        except OSError:  # another file system, or links not allowed
            shutil.copyfile(src, tmp)
        # The manifest before the file's final name: the uploader, looking at the spool from
        # another thread in between, never finds a capture without its manifest (which it would
        # adopt: read and hash the file again).
        write_atomic(js, man.to_bytes())
        os.replace(tmp, dst)
        return SpoolEntry(man, dst)

    def pending(self) -> list[SpoolEntry]:
        """Entries waiting for an ack, oldest first (adopting orphaned files)."""
        out = []
        for mcap in sorted(self.pending_dir.glob("*.mcap"), key=lambda p: p.stat().st_mtime):
            js = mcap.with_suffix(".json")
            try:
                if js.exists():
                    man = CaptureManifest.from_bytes(js.read_bytes(), str(js))
                else:
                    log.warning("adopting spooled capture %s without manifest", mcap.name)
                    man = manifest_for(mcap, self.chunk_size)
                    write_atomic(js, man.to_bytes())
            except (CaptureFileError, MessageError, OSError) as exc:
                log.error("spool entry %s is unusable, moving it to rejected/: %s", mcap.name, exc)
                self._move_rejected(mcap.stem, f"unusable in spool: {exc}")
                continue
            out.append(SpoolEntry(man, mcap))
        return out

    def get(self, capture_id: str) -> SpoolEntry | None:
        return next((e for e in self.pending() if e.capture_id == capture_id), None)

    def acknowledge(self, ack: CaptureAck) -> bool:
        """Apply a cloud ack: accepted → unspool, rejected → move aside, refused → kept (sent
        again: the refusal may be a configuration fixed later, or a third party's copy). False
        if it matches no pending entry (unknown id or a different hash: the entry stays)."""
        js = self.pending_dir / f"{ack.capture_id}.json"
        if not js.exists():
            return False
        man = CaptureManifest.from_bytes(js.read_bytes(), str(js))
        if man.sha256 != ack.sha256:
            log.warning("ack for %s carries hash %s, spooled file has %s; kept",
                        ack.capture_id, ack.sha256[:12], man.sha256[:12])
            return False
        if ack.status == "refused":
            log.warning("capture %s refused by the cloud, kept in the spool: %s", ack.capture_id,
                        ack.reason)
            return True
        with open(self.root / "acked.jsonl", "ab") as f:
            f.write(ack.to_bytes() + b"\n")
        if ack.accepted:
            (self.pending_dir / f"{ack.capture_id}.mcap").unlink(missing_ok=True)
            js.unlink(missing_ok=True)
        else:
            self._move_rejected(ack.capture_id, ack.reason)
        return True

    def _move_rejected(self, cid: str, reason: str) -> None:
        self.rejected_dir.mkdir(parents=True, exist_ok=True)
        for suffix in (".mcap", ".json"):
            p = self.pending_dir / f"{cid}{suffix}"
            if p.exists():
                os.replace(p, self.rejected_dir / p.name)
        (self.rejected_dir / f"{cid}.reason.txt").write_text(reason + "\n", encoding="utf-8")

    def acked(self) -> list[CaptureAck]:
        p = self.root / "acked.jsonl"
        if not p.exists():
            return []
        return [CaptureAck.from_bytes(line, str(p)) for line in p.read_bytes().splitlines() if line]
