"""Ed25519-signed envelopes: the cloud signs recommendations, a machine may sign its captures.

A :class:`SignedEnvelope` carries the payload (a Recommendation's or a CaptureManifest's JSON,
base64) with a header the signature also covers: its ``kind`` (a capture envelope is never a
recommendation and vice versa), key id, machine id, the signer's history ``epoch`` and ``seq``
(read from the payload at signing time), a random nonce, and issue/expiry times in integer unix
seconds. The signed bytes are a fixed domain prefix plus the canonical JSON of every field but
the signature, so a verifier never trusts the envelope's own byte layout (docs/security.md,
"Signed envelopes", has the exact bytes).

:class:`Verifier` refuses, each with its own :attr:`SignatureError.reason`: malformed envelopes,
unknown keys, bad signatures (forged or tampered), the other kind, expired or not-yet-valid
envelopes, another machine's envelope (or a machine key signing for another machine), a payload
whose machine/seq differ from the signed header, a nonce seen before, and for recommendations an
epoch older than the last accepted one for the machine, or in the same epoch a seq not above the
last. A newer epoch restarts the sequence (the cloud's history was re-created). Its replay state
(epoch and last seq per machine, nonces until they expire) is one small JSON file replaced
atomically on every accept, so a restart does not reopen the replay window.

Secrets: private keys live in PEM files (mode 0600) and in ``Ed25519PrivateKey`` objects, whose
repr shows no key material; no log line or exception text here includes a key, and errors about
key files name the path only.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import logging
import secrets
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Literal

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .errors import MachdrError
from .files import write_atomic
from .messages import Ident

log = logging.getLogger("machdr.signing")

DOMAIN = b"machdr.signed-envelope.v2\n"
MAX_TTL_S = 24 * 3600
MAX_INT = 2**53 - 1   # every integer field: read exactly by any JSON implementation
Kind = Literal["recommendation", "capture"]
Reason = Literal["malformed", "unsigned", "unknown_key", "bad_signature", "wrong_kind", "expired",
                 "not_yet_valid", "wrong_machine", "payload_mismatch", "replayed_nonce",
                 "stale_epoch", "stale_seq"]
NEW_EPOCH = "machdr-cloud new-epoch --config /etc/machdr/cloud.toml"
HINTS: dict[Kind, str] = {
    "recommendation": "the recommendation was not applied; check the cloud's signing key and "
                      "the agent's clock",
    "capture": "the capture was not stored; check the agent's [security] capture_key, the "
               "cloud's [machines.<id>] capture_keys and both clocks",
}


class SignatureError(MachdrError, ValueError):
    """A signed envelope was refused; ``reason`` says why (one of :data:`Reason`)."""

    hint = HINTS["recommendation"]

    def __init__(self, reason: Reason, message: str, hint: str | None = None):
        super().__init__(f"{reason}: {message}", hint)
        self.reason = reason


class KeyFileError(MachdrError, ValueError):
    """A key file is missing, unreadable or not an Ed25519 key in PEM (the text never shows it)."""

    hint = "generate keys with machdr.shared.signing.generate_key / save_private_key"


class SignedEnvelope(BaseModel):
    """A signed payload as it crosses the wire (the Zenoh payload of a recommendation, or of a
    capture manifest where the machine signs its captures)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)
    NAME: ClassVar[str] = "machdr.SignedEnvelope"

    schema_version: Literal[2] = 2
    kind: Kind
    alg: Literal["ed25519"] = "ed25519"
    key_id: Ident
    machine_id: Ident
    epoch: int = Field(ge=0, le=MAX_INT, description="the signer's history epoch (unix µs when "
                       "the cloud's history was created); 0 on captures")
    seq: int = Field(ge=0, le=MAX_INT, description="a recommendation's seq; 0 on captures")
    nonce: str = Field(pattern=r"^[0-9a-f]{32}$")
    issued_s: int = Field(ge=0, le=MAX_INT, description="unix seconds")
    expires_s: int = Field(ge=0, le=MAX_INT, description="unix seconds; refused after this")
    payload_b64: str
    signature_b64: str

    def signed_bytes(self) -> bytes:
        """What the signature covers: the domain prefix and every other field, canonically."""
        fields = self.model_dump(exclude={"signature_b64"})
        return DOMAIN + json.dumps(fields, sort_keys=True, separators=(",", ":")).encode()

    def to_bytes(self) -> bytes:
        return self.model_dump_json().encode()

    def payload(self) -> bytes:
        return _b64decode(self.payload_b64, "payload_b64")


def _b64decode(text: str, what: str) -> bytes:
    """Strict base64: only the canonical encoding of a byte string is accepted, so two different
    envelopes can never carry the same bytes (unused low bits of the last symbol must be zero)."""
    try:
        raw = base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise SignatureError("malformed", f"{what} is not base64") from None
    if base64.b64encode(raw).decode() != text:
        raise SignatureError("malformed", f"{what} is not canonical base64")
    return raw


# --- keys ------------------------------------------------------------------------------------------

def generate_key() -> Ed25519PrivateKey:
    return Ed25519PrivateKey.generate()


def key_id(public_key: Ed25519PublicKey) -> str:
    """A short stable id of a public key: the first 16 hex digits of sha256 of its raw bytes."""
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return "ed25519-" + hashlib.sha256(raw).hexdigest()[:16]


def save_private_key(key: Ed25519PrivateKey, path: str | Path, password: bytes | None = None) -> None:
    """Write the private key as PKCS#8 PEM (encrypted if ``password``), mode 0600."""
    enc = (serialization.BestAvailableEncryption(password) if password
           else serialization.NoEncryption())
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, enc)
    write_atomic(path, pem, mode=0o600)


def save_public_key(key: Ed25519PublicKey | Ed25519PrivateKey, path: str | Path) -> None:
    pub = key.public_key() if isinstance(key, Ed25519PrivateKey) else key
    pem = pub.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    write_atomic(path, pem, mode=0o644)


def _read(path: str | Path, what: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise KeyFileError(f"cannot read {what} {path}: {exc.strerror}") from None


def load_private_key(path: str | Path, password: bytes | None = None) -> Ed25519PrivateKey:
    data = _read(path, "private key")
    try:
        key = serialization.load_pem_private_key(data, password=password)
    except (ValueError, TypeError):  # the message may quote the file: never pass it on
        raise KeyFileError(f"{path}: not a PEM private key, or the password is wrong") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise KeyFileError(f"{path}: not an Ed25519 private key")
    return key


def load_public_key(path: str | Path) -> Ed25519PublicKey:
    data = _read(path, "public key")
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError):
        raise KeyFileError(f"{path}: not a PEM public key") from None
    if not isinstance(key, Ed25519PublicKey):
        raise KeyFileError(f"{path}: not an Ed25519 public key")
    return key


# --- signing -----------------------------------------------------------------------------------------

def _header_from_payload(payload: bytes, kind: Kind) -> tuple[str, int]:
    """(machine_id, seq) for the header: a recommendation names both, a capture manifest its
    machine (its seq is 0)."""
    try:
        obj = json.loads(payload)
        return obj["machine_id"], (obj["seq"] if kind == "recommendation" else 0)
    except (ValueError, KeyError, TypeError):
        what = "machine_id and seq" if kind == "recommendation" else "machine_id"
        raise SignatureError("malformed", f"the payload is not a JSON object with {what}",
                             hint="sign a Recommendation's or CaptureManifest's to_bytes()") from None


def sign(payload: bytes, private_key: Ed25519PrivateKey, key_id: str, ttl_s: float, *,
         kind: Kind = "recommendation", epoch: int = 0,
         clock: Callable[[], float] = time.time) -> bytes:
    """A signed envelope (bytes, JSON) around ``payload``, valid for ``ttl_s`` seconds.

    ``payload`` is a JSON object with ``machine_id`` and ``seq`` (a Recommendation's
    ``to_bytes()``; ``kind="capture"``: a CaptureManifest's, with ``machine_id`` only); they are
    copied into the signed header so the verifier checks machine and replay before it parses the
    payload. ``epoch`` is the cloud's history epoch (:meth:`machdr.cloud.store.Store.epoch`);
    captures carry 0.
    """
    if not 0 < ttl_s <= MAX_TTL_S:
        raise ValueError(f"ttl_s must be in (0, {MAX_TTL_S}] s, got {ttl_s}")
    if kind == "capture" and epoch != 0:
        raise ValueError("a capture envelope has epoch 0")
    machine_id, seq = _header_from_payload(payload, kind)
    now = int(clock())
    unsigned = SignedEnvelope(kind=kind, key_id=key_id, machine_id=machine_id, epoch=epoch, seq=seq,
                              nonce=secrets.token_hex(16), issued_s=now,
                              expires_s=now + int(max(1, round(ttl_s))),
                              payload_b64=base64.b64encode(payload).decode(), signature_b64="")
    sig = private_key.sign(unsigned.signed_bytes())
    return unsigned.model_copy(update={"signature_b64": base64.b64encode(sig).decode()}).to_bytes()


@dataclass(frozen=True)
class Signer:
    """A private key with its id, signing payloads of one kind with one lifetime."""

    private_key: Ed25519PrivateKey = field(repr=False)
    key_id: str
    kind: Kind
    ttl_s: float

    @classmethod
    def load(cls, path: str | Path, kind: Kind, ttl_s: float) -> "Signer":
        key = load_private_key(path)
        return cls(key, key_id(key.public_key()), kind, ttl_s)

    def sign(self, payload: bytes, epoch: int = 0, clock: Callable[[], float] = time.time) -> bytes:
        return sign(payload, self.private_key, self.key_id, self.ttl_s, kind=self.kind,
                    epoch=epoch, clock=clock)


# --- verifying ---------------------------------------------------------------------------------------

class Verifier:
    """Checks envelopes against configured public keys and remembers what it accepted.

    ``public_keys`` maps key id → Ed25519 public key (several during a key rotation, or one per
    machine on the cloud). ``owners`` maps a key id to the one machine it may sign for (a
    machine's capture key); a key without an owner signs for any machine (the cloud's).
    ``clock`` returns unix seconds. ``state_path`` holds the replay state (JSON, replaced
    atomically; None: in memory); ``leeway_s`` tolerates that much clock skew on ``issued_s``.
    """

    def __init__(self, public_keys: Mapping[str, Ed25519PublicKey], clock: Callable[[], float] = time.time,
                 state_path: str | Path | None = None, leeway_s: int = 30, *,
                 owners: Mapping[str, str] | None = None):
        if not public_keys:
            raise ValueError("a Verifier needs at least one public key")
        self.public_keys = dict(public_keys)
        self.owners = dict(owners or {})
        self.clock = clock
        self.state_path = Path(state_path) if state_path is not None else None
        self.leeway_s = int(leeway_s)
        self._lock = threading.Lock()
        self._last: dict[str, tuple[int, int]] = {}   # machine -> (epoch, seq) last accepted
        self._nonces: dict[str, int] = {}  # nonce -> expires_s (kept until then, plus leeway)
        self._load()

    def __repr__(self) -> str:
        return f"Verifier(keys={sorted(self.public_keys)}, state={self.state_path})"

    # state ---------------------------------------------------------------------------------------
    def _load(self) -> None:
        if self.state_path is None or not self.state_path.exists():
            return
        try:
            st = json.loads(self.state_path.read_text())
            version = st.get("version")
            if version == 1:     # seq only: read as epoch 0, written back as version 2
                self._last = {str(k): (0, int(v)) for k, v in st["last_seq"].items()}
            elif version == 2:
                self._last = {str(k): (int(v["epoch"]), int(v["seq"])) for k, v in st["machines"].items()}
            else:
                raise ValueError(f"unknown version {version!r}")
            self._nonces = {str(k): int(v) for k, v in st["nonces"].items()}
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            # Refuse to start rather than forget: an empty state would re-accept old envelopes.
            raise MachdrError(f"replay state {self.state_path} is unreadable ({exc})",
                              hint="restore it from backup; deleting it re-opens replays "
                                   "of still-valid envelopes") from None

    def _save(self) -> None:
        if self.state_path is None:
            return
        machines = {m: {"epoch": e, "seq": s} for m, (e, s) in self._last.items()}
        data = json.dumps({"version": 2, "machines": machines, "nonces": self._nonces},
                          sort_keys=True).encode()
        write_atomic(self.state_path, data, mode=0o600)

    def last_seq(self, machine_id: str) -> int | None:
        last = self._last.get(machine_id)
        return None if last is None else last[1]

    def last_epoch(self, machine_id: str) -> int | None:
        last = self._last.get(machine_id)
        return None if last is None else last[0]

    # checks --------------------------------------------------------------------------------------
    def verify(self, envelope_bytes: bytes, machine_id: str, seq: int | None = None, *,
               kind: Kind) -> bytes:
        """The verified payload bytes, or :class:`SignatureError`; the envelope is then consumed.

        ``machine_id`` is the machine the envelope must be for (the agent's own; on the cloud the
        one in the key expression); ``kind`` what the caller expects; ``seq``, if given, must
        equal the signed seq (the caller's cross-check once it has parsed the payload). Order:
        parse, key, signature, kind, time, machine, payload binding, nonce, then for a
        recommendation epoch and seq; nothing but the parse runs on unauthenticated data.
        Every refusal is logged once, at WARNING, with its reason.
        """
        try:
            return self.check(envelope_bytes, machine_id, seq, kind=kind)
        except SignatureError as exc:
            log.warning("signed envelope refused: %s", exc)
            raise

    def check(self, envelope_bytes: bytes, machine_id: str, seq: int | None = None, *,
              kind: Kind) -> bytes:
        """:meth:`verify` without its log line, for a caller that reports the refusal itself."""
        hint = HINTS[kind]
        try:
            env = SignedEnvelope.model_validate_json(envelope_bytes)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
            raise SignatureError("malformed", f"not a valid {SignedEnvelope.NAME}: {loc}: "
                                 f"{err['type']}", hint) from None
        pub = self.public_keys.get(env.key_id)
        if pub is None:
            raise SignatureError("unknown_key", f"key id {env.key_id!r} is not configured", hint)
        sig = _b64decode(env.signature_b64, "signature_b64")
        try:
            pub.verify(sig, env.signed_bytes())
        except InvalidSignature:
            raise SignatureError("bad_signature", f"signature does not match (key {env.key_id})",
                                 hint) from None
        if env.kind != kind:
            raise SignatureError("wrong_kind", f"a {env.kind} envelope, expected a {kind}", hint)
        payload = env.payload()
        now = self.clock()
        if now > env.expires_s:
            raise SignatureError("expired", f"expired {now - env.expires_s:.0f} s ago", hint)
        if env.issued_s > now + self.leeway_s or env.expires_s - env.issued_s > MAX_TTL_S:
            raise SignatureError("not_yet_valid", "issued in the future or valid too long; check clocks",
                                 hint)
        if env.machine_id != machine_id:
            raise SignatureError("wrong_machine", f"for machine {env.machine_id!r}, this is {machine_id!r}",
                                 hint)
        owner = self.owners.get(env.key_id)
        if owner is not None and owner != env.machine_id:
            raise SignatureError("wrong_machine", f"key {env.key_id} belongs to machine {owner!r}, "
                                 f"the envelope is for {env.machine_id!r}", hint)
        if not _bound(env, payload) or (seq is not None and seq != env.seq):
            raise SignatureError("payload_mismatch", "payload machine_id/seq differ from the signed header",
                                 hint)
        with self._lock:
            if env.nonce in self._nonces:
                seen = f" (seq {env.seq})" if kind == "recommendation" else ""
                raise SignatureError("replayed_nonce", f"nonce already used{seen}", hint)
            last = self._last.get(env.machine_id) if kind == "recommendation" else None
            if last is not None and env.epoch < last[0]:
                raise SignatureError("stale_epoch", f"epoch {env.epoch} is older than the last "
                                     f"accepted {last[0]}",
                                     hint="the cloud's history is older than one this agent "
                                          f"already followed (restored from a backup?): run `{NEW_EPOCH}` "
                                          "on the cloud")
            if last is not None and env.epoch == last[0] and env.seq <= last[1]:
                raise SignatureError("stale_seq", f"seq {env.seq} is not above the last accepted {last[1]}",
                                     hint="a replay; or, if the cloud's history was restored from a "
                                          f"backup, run `{NEW_EPOCH}` on the cloud")
            if kind == "recommendation":
                self._last[env.machine_id] = (env.epoch, env.seq)
            self._nonces[env.nonce] = env.expires_s
            horizon = int(now) - self.leeway_s
            self._nonces = {n: e for n, e in self._nonces.items() if e >= horizon}
            self._save()
        if last is not None and env.epoch > last[0]:
            if last[0] == 0:   # a state of before epochs (version 1), or a signer without one
                log.info("history epoch %d adopted for machine %s (seq %d)", env.epoch,
                         env.machine_id, env.seq)
            else:
                log.warning("new history epoch %d for machine %s (was %d): the cloud's history "
                            "was re-created; sequence restarts at seq %d", env.epoch,
                            env.machine_id, last[0], env.seq)
        log.info("signed %s accepted: machine %s epoch %d seq %d key %s", env.kind, env.machine_id,
                 env.epoch, env.seq, env.key_id)
        return payload


def _bound(env: SignedEnvelope, payload: bytes) -> bool:
    """The payload names the signed header's machine (and a recommendation its seq; a capture
    envelope has epoch and seq 0)."""
    try:
        obj = json.loads(payload)
        mid, seq = obj.get("machine_id"), obj.get("seq")
    except (ValueError, AttributeError, RecursionError):
        return False
    if env.kind == "capture":
        return mid == env.machine_id and env.epoch == 0 and env.seq == 0
    return (mid, seq) == (env.machine_id, env.seq) and type(seq) is int
