"""Which capture manifests ingest admits: signed by the machine's own key where it has one.

Where a deployment cannot use TLS with the router's ACL, nothing else proves that a capture of
machine M comes from M's agent. A machine with ``[machines.<id>] capture_keys`` (its Ed25519
public keys) must send its manifest inside a :class:`~machdr.shared.signing.SignedEnvelope` of
kind ``capture`` signed by one of them; with ``[ingest] require_signed_captures`` every machine
must (one without keys then has none of its captures stored). The manifest carries the whole
file's sha256, so the chunks are authenticated through it.

A refusal (:class:`CaptureRefused`) carries what ingest needs to acknowledge it on the capture's
ack key and to record it in the history: the machine, axis and capture id of the key expression,
the sha256 the sender named (unverified: only to address the ack), the reason and the key id.
Nothing about a refused manifest is kept: no assembly, no nonce, no ignore entry.
"""

from __future__ import annotations

import base64
import binascii
import json
import re
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import NoReturn

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from machdr.shared import signing, topics
from machdr.shared.errors import ConfigError, MachdrError
from machdr.shared.messages import CaptureManifest

SHA256 = re.compile(r"^[0-9a-f]{64}$")


@dataclass(frozen=True)
class Refusal:
    machine_id: str          # the key expression's
    axis: str
    capture_id: str
    sha256: str | None       # as the sender named it (unverified), to address the ack; None: no ack
    reason: str              # a signing.Reason
    message: str             # one line, without the reason
    key_expr: str
    key_id: str = ""         # the envelope's key id; "" when unsigned or unreadable


class CaptureRefused(MachdrError, ValueError):
    """A capture manifest was refused: unsigned where signing is required, forged, another
    machine's key, expired, replayed. Nothing of it is stored."""

    hint = signing.HINTS["capture"]

    def __init__(self, refusal: Refusal):
        super().__init__(f"capture {refusal.capture_id} refused: {refusal.reason}: {refusal.message}")
        self.refusal = refusal


class CaptureKeys:
    """The machines' capture keys and the signing policy; :meth:`manifest` applies them.

    ``keys`` maps machine id → {key id: public key}; a key may belong to one machine only.
    """

    def __init__(self, keys: Mapping[str, Mapping[str, Ed25519PublicKey]] | None = None,
                 require_signed: bool = False, clock: Callable[[], float] = time.time):
        self.keys = {m: dict(ks) for m, ks in (keys or {}).items() if ks}
        self.require_signed = require_signed
        owners: dict[str, str] = {}
        for m, ks in self.keys.items():
            for kid in ks:
                if owners.setdefault(kid, m) != m:
                    raise ConfigError(f"capture key {kid} is configured for machines {owners[kid]} "
                                      f"and {m}", hint="give each machine its own key pair")
        pubs = {kid: pub for ks in self.keys.values() for kid, pub in ks.items()}
        # Nonces in memory: a cloud restart re-opens replays for at most the capture TTL, and a
        # replayed capture is the machine's own, stored once (a duplicate).
        self.verifier = signing.Verifier(pubs, clock, owners=owners) if pubs else None

    @classmethod
    def from_config(cls, cfg) -> "CaptureKeys":
        """From a CloudConfig: ``[machines.<id>] capture_keys`` and ``[ingest]``."""
        keys = {}
        for mid, entry in cfg.machines.items():
            ks = {}
            for p in entry.capture_keys:
                pub = signing.load_public_key(cfg.path(p))
                ks[signing.key_id(pub)] = pub
            keys[mid] = ks
        return cls(keys, cfg.ingest.require_signed_captures)

    def required(self, machine_id: str) -> bool:
        """Must this machine's captures be signed?"""
        return self.require_signed or machine_id in self.keys

    def summary(self) -> str:
        """One line for the log at start: whose captures must be signed."""
        signed = ", ".join(sorted(self.keys))
        if self.require_signed:
            return ("every capture must be signed by its machine's key (keys for: "
                    f"{signed or 'no machine'}; a machine without one gets no capture stored)")
        if signed:
            return f"captures of {signed} must be signed by their machine's key; other machines' need no signature"
        return "no capture keys: captures need no signature (under TLS the router's ACL admits each machine's own)"

    def manifest(self, payload: bytes, key: topics.CaptureKey, key_expr: str) -> CaptureManifest:
        """The manifest a manifest sample carries, or :class:`CaptureRefused`.

        A signed envelope is verified whatever the policy (a machine that signs while the cloud
        knows no key of it is misconfigured: refused); an unsigned manifest passes only where
        nothing requires signing, and is then parsed as before (MessageError if it is none)."""
        try:
            doc = json.loads(payload)
        except (ValueError, RecursionError):
            doc = None
        if isinstance(doc, dict) and "signature_b64" in doc:
            kid = doc.get("key_id") if isinstance(doc.get("key_id"), str) else ""
            if self.verifier is None:
                self._refuse(key, key_expr, "unknown_key", f"signed by {kid!r}, but the cloud knows "
                             "no capture key", _signed_sha(doc), kid)
            try:
                data = self.verifier.check(payload, key.machine, kind="capture")
            except signing.SignatureError as exc:
                self._refuse(key, key_expr, exc.reason, str(exc).split(": ", 1)[-1],
                             _signed_sha(doc), kid)
            return CaptureManifest.from_bytes(data, key_expr)
        if self.required(key.machine):
            if isinstance(doc, dict):
                sha = doc.get("sha256") if isinstance(doc.get("sha256"), str) else None
                self._refuse(key, key_expr, "unsigned", f"machine {key.machine} must sign its captures",
                             sha if sha and SHA256.match(sha) else None)
            self._refuse(key, key_expr, "malformed", f"the manifest payload is not a JSON object "
                         f"({len(payload)} bytes)", None)
        return CaptureManifest.from_bytes(payload, key_expr)

    @staticmethod
    def _refuse(key, key_expr: str, reason: str, message: str, sha: str | None,
                kid: str = "") -> NoReturn:
        raise CaptureRefused(Refusal(key.machine, key.axis, key.capture_id, sha, reason,
                                     " ".join(message.split()), key_expr, kid))


def _signed_sha(doc: dict) -> str | None:
    """The sha256 named inside an envelope's payload, unverified (to address the ack)."""
    try:
        inner = json.loads(base64.b64decode(doc.get("payload_b64", ""), validate=True))
        sha = inner.get("sha256")
    except (ValueError, TypeError, AttributeError, RecursionError, binascii.Error):
        return None
    return sha if isinstance(sha, str) and SHA256.match(sha) else None
