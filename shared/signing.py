"""Ed25519-signed recommendations: the cloud signs, the agent verifies before any other check.

A :class:`SignedEnvelope` carries the payload (a Recommendation's JSON, base64) with a header the
signature also covers: key id, machine id and seq (read from the payload at signing time), a
random nonce, and issue/expiry times in integer unix seconds. The signed bytes are a fixed domain
prefix plus the canonical JSON of every field but the signature, so a verifier never trusts the
envelope's own byte layout.

:class:`Verifier` refuses, each with its own :attr:`SignatureError.reason`: malformed envelopes,
unknown keys, bad signatures (forged or tampered), expired or not-yet-valid envelopes, another
machine's envelope, a nonce seen before, a seq not above the last one accepted for the machine,
and a payload whose machine/seq differ from the signed header. Its replay state (last seq per
machine, nonces until they expire) is one small JSON file replaced atomically on every accept,
so a restart does not reopen the replay window.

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

DOMAIN = b"machdr.signed-envelope.v1\n"
MAX_TTL_S = 24 * 3600
Reason = Literal["malformed", "unknown_key", "bad_signature", "expired", "not_yet_valid",
                 "wrong_machine", "replayed_nonce", "stale_seq", "payload_mismatch"]


class SignatureError(MachdrError, ValueError):
    """A signed envelope was refused; ``reason`` says why (one of :data:`Reason`)."""

    hint = "the recommendation was not applied; check the cloud's signing key and the agent's clock"

    def __init__(self, reason: Reason, message: str, hint: str | None = None):
        super().__init__(f"{reason}: {message}", hint)
        self.reason = reason


class KeyFileError(MachdrError, ValueError):
    """A key file is missing, unreadable or not an Ed25519 key in PEM (the text never shows it)."""

    hint = "generate keys with machdr.shared.signing.generate_key / save_private_key"


class SignedEnvelope(BaseModel):
    """A signed payload as it crosses the wire (the Zenoh payload of a recommendation)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)
    NAME: ClassVar[str] = "machdr.SignedEnvelope"

    schema_version: Literal[1] = 1
    alg: Literal["ed25519"] = "ed25519"
    key_id: Ident
    machine_id: Ident
    seq: int = Field(ge=0)
    nonce: str = Field(pattern=r"^[0-9a-f]{32}$")
    issued_s: int = Field(ge=0, description="unix seconds")
    expires_s: int = Field(ge=0, description="unix seconds; refused after this")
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

def _header_from_payload(payload: bytes) -> tuple[str, int]:
    try:
        obj = json.loads(payload)
        return obj["machine_id"], obj["seq"]
    except (ValueError, KeyError, TypeError):
        raise SignatureError("malformed", "the payload is not a JSON object with machine_id and seq",
                             hint="sign a Recommendation's to_bytes()") from None


def sign(payload: bytes, private_key: Ed25519PrivateKey, key_id: str, ttl_s: float, *,
         clock: Callable[[], float] = time.time) -> bytes:
    """A signed envelope (bytes, JSON) around ``payload``, valid for ``ttl_s`` seconds.

    ``payload`` is a JSON object with ``machine_id`` and ``seq`` (a Recommendation's
    ``to_bytes()``); both are copied into the signed header so the agent checks machine and replay
    before it parses the payload.
    """
    if not 0 < ttl_s <= MAX_TTL_S:
        raise ValueError(f"ttl_s must be in (0, {MAX_TTL_S}] s, got {ttl_s}")
    machine_id, seq = _header_from_payload(payload)
    now = int(clock())
    unsigned = SignedEnvelope(key_id=key_id, machine_id=machine_id, seq=seq,
                              nonce=secrets.token_hex(16), issued_s=now,
                              expires_s=now + int(max(1, round(ttl_s))),
                              payload_b64=base64.b64encode(payload).decode(), signature_b64="")
    sig = private_key.sign(unsigned.signed_bytes())
    return unsigned.model_copy(update={"signature_b64": base64.b64encode(sig).decode()}).to_bytes()


# --- verifying ---------------------------------------------------------------------------------------

class Verifier:
    """Checks envelopes against configured public keys and remembers what it accepted.

    ``public_keys`` maps key id → Ed25519 public key (several during a key rotation).
    ``clock`` returns unix seconds. ``state_path`` holds the replay state (JSON, replaced
    atomically); ``leeway_s`` tolerates that much clock skew on ``issued_s``.
    """

    def __init__(self, public_keys: Mapping[str, Ed25519PublicKey], clock: Callable[[], float] = time.time,
                 state_path: str | Path | None = None, leeway_s: int = 30):
        if not public_keys:
            raise ValueError("a Verifier needs at least one public key")
        self.public_keys = dict(public_keys)
        self.clock = clock
        self.state_path = Path(state_path) if state_path is not None else None
        self.leeway_s = int(leeway_s)
        self._lock = threading.Lock()
        self._last_seq: dict[str, int] = {}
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
            if st.get("version") != 1:
                raise ValueError("unknown version")
            self._last_seq = {str(k): int(v) for k, v in st["last_seq"].items()}
            self._nonces = {str(k): int(v) for k, v in st["nonces"].items()}
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            # Refuse to start rather than forget: an empty state would re-accept old envelopes.
            raise MachdrError(f"replay state {self.state_path} is unreadable ({exc})",
                              hint="restore it from backup; deleting it re-opens replays "
                                   "of still-valid envelopes") from None

    def _save(self) -> None:
        if self.state_path is None:
            return
        data = json.dumps({"version": 1, "last_seq": self._last_seq, "nonces": self._nonces},
                          sort_keys=True).encode()
        write_atomic(self.state_path, data, mode=0o600)

    def last_seq(self, machine_id: str) -> int | None:
        return self._last_seq.get(machine_id)

    # checks --------------------------------------------------------------------------------------
    def verify(self, envelope_bytes: bytes, machine_id: str, seq: int | None = None) -> bytes:
        """The verified payload bytes, or :class:`SignatureError`; the envelope is then consumed.

        ``machine_id`` is this agent's machine; ``seq``, if given, must equal the signed seq (the
        caller's cross-check once it has parsed the payload). Order: parse, key, signature, time,
        machine, payload binding, nonce, seq; nothing but the parse runs on unauthenticated data.
        Every refusal is logged once, at WARNING, with its reason.
        """
        try:
            return self._verify(envelope_bytes, machine_id, seq)
        except SignatureError as exc:
            log.warning("signed envelope refused: %s", exc)
            raise

    def _verify(self, envelope_bytes: bytes, machine_id: str, seq: int | None) -> bytes:
        try:
            env = SignedEnvelope.model_validate_json(envelope_bytes)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
            raise SignatureError("malformed",
                                 f"not a valid {SignedEnvelope.NAME}: {loc}: {err['type']}") from None
        pub = self.public_keys.get(env.key_id)
        if pub is None:
            raise SignatureError("unknown_key", f"key id {env.key_id!r} is not configured")
        sig = _b64decode(env.signature_b64, "signature_b64")
        try:
            pub.verify(sig, env.signed_bytes())
        except InvalidSignature:
            raise SignatureError("bad_signature", f"signature does not match (key {env.key_id})") from None
        payload = env.payload()
        now = self.clock()
        if now > env.expires_s:
            raise SignatureError("expired", f"expired {now - env.expires_s:.0f} s ago")
        if env.issued_s > now + self.leeway_s or env.expires_s - env.issued_s > MAX_TTL_S:
            raise SignatureError("not_yet_valid", "issued in the future or valid too long; check clocks")
        if env.machine_id != machine_id:
            raise SignatureError("wrong_machine", f"for machine {env.machine_id!r}, this is {machine_id!r}")
        if (env.machine_id, env.seq) != _payload_header(payload) or (seq is not None and seq != env.seq):
            raise SignatureError("payload_mismatch", "payload machine_id/seq differ from the signed header")
        with self._lock:
            if env.nonce in self._nonces:
                raise SignatureError("replayed_nonce", f"nonce already used (seq {env.seq})")
            last = self._last_seq.get(env.machine_id)
            if last is not None and env.seq <= last:
                raise SignatureError("stale_seq", f"seq {env.seq} is not above the last accepted {last}")
            self._last_seq[env.machine_id] = env.seq
            self._nonces[env.nonce] = env.expires_s
            horizon = int(now) - self.leeway_s
            self._nonces = {n: e for n, e in self._nonces.items() if e >= horizon}
            self._save()
        log.info("signed envelope accepted: machine %s seq %d key %s", env.machine_id, env.seq, env.key_id)
        return payload


def _payload_header(payload: bytes) -> tuple[object, object]:
    try:
        obj = json.loads(payload)
        return obj.get("machine_id"), obj.get("seq")
    except (ValueError, AttributeError):
        return None, None
