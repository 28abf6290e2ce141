"""Security: Ed25519-signed envelopes (recommendations and captures), their replay state and
history epochs, and no secret in logs, errors, reprs or capture metadata (shared/signing.py;
docs/security.md). TLS and access control: test_security.py.
"""


import base64
import datetime as dt
import hashlib
import json
import logging
import os
import re
from pathlib import Path

import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from machdr.shared import signing, zsecurity
from machdr.shared.errors import MachdrError


pytestmark = pytest.mark.slow


# --- signed recommendations ---------------------------------------------------------------------------

class Clock:
    def __init__(self, t: float = 1_800_000_000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def rec_bytes(machine_id: str = "m1", seq: int = 1) -> bytes:
    """A real Recommendation (one axis of the mcu5x machine file)."""
    from machdr.shared import machine
    from machdr.shared.recommendation import AxisModel, AxisRecommendation, LoopPrediction, Recommendation
    mcu = machine.load("mcu5x")
    ax = mcu.axes["Y"]
    return Recommendation(
        rec_id=f"r{seq}", machine_id=machine_id, seq=seq,
        created_utc=dt.datetime.now(dt.timezone.utc).isoformat(),
        axes=[AxisRecommendation(axis="Y", before=ax.gains, after=ax.gains,
                                 model=AxisModel.from_axis("Y", ax),
                                 predicted={"velocity": LoopPrediction(), "position": LoopPrediction()})],
    ).to_bytes()


@pytest.fixture(scope="module")
def keys():
    k = signing.generate_key()
    return k, signing.key_id(k.public_key())


def verifier(keys, clock, state=None):
    k, kid = keys
    return signing.Verifier({kid: k.public_key()}, clock=clock, state_path=state)


REC = "recommendation"


def reason(fn, *args, kind: str = REC) -> str:
    with pytest.raises(signing.SignatureError) as ei:
        fn(*args, kind=kind)
    return ei.value.reason


def test_sign_verify_round_trip_with_a_recommendation(keys, tmp_path):
    from machdr.shared.recommendation import Recommendation
    k, kid = keys
    clock = Clock()
    payload = rec_bytes(seq=7)
    env = signing.sign(payload, k, kid, ttl_s=300, clock=clock)
    v = verifier(keys, clock, tmp_path / "state.json")
    got = v.verify(env, "m1", seq=7, kind=REC)
    assert got == payload and Recommendation.from_bytes(got).seq == 7
    assert v.last_seq("m1") == 7


def test_forged_tampered_expired_replayed_and_misdirected_are_refused(keys, tmp_path):
    k, kid = keys
    clock = Clock()
    v = verifier(keys, clock, tmp_path / "state.json")
    good = signing.sign(rec_bytes(seq=5), k, kid, ttl_s=60, clock=clock)

    # Forged: signed by another key, under the configured key id, or under its own unknown id.
    other = signing.generate_key()
    assert reason(v.verify, signing.sign(rec_bytes(seq=5), other, kid, 60, clock=clock), "m1") == "bad_signature"
    assert reason(v.verify, signing.sign(rec_bytes(seq=5), other, "ed25519-0000000000000000", 60,
                                         clock=clock), "m1") == "unknown_key"
    # Tampered: one byte of the payload changed, the envelope re-encoded.
    env = json.loads(good)
    raw = bytearray(base64.b64decode(env["payload_b64"]))
    raw[len(raw) // 2] ^= 0x01
    assert reason(v.verify, json.dumps({**env, "payload_b64": base64.b64encode(bytes(raw)).decode()}).encode(),
                  "m1") == "bad_signature"
    # Header fields are signed too.
    assert reason(v.verify, json.dumps({**env, "seq": 99}).encode(), "m1") == "bad_signature"
    assert reason(v.verify, json.dumps({**env, "expires_s": env["expires_s"] + 3600}).encode(),
                  "m1") == "bad_signature"
    assert reason(v.verify, good[:-5], "m1") == "malformed"
    assert reason(v.verify, b"\xff" * 10, "m1") == "malformed"
    # Wrong machine: a valid envelope for m2 shown to m1's agent.
    assert reason(v.verify, signing.sign(rec_bytes("m2", 5), k, kid, 60, clock=clock), "m1") == "wrong_machine"
    # The caller's parsed seq must be the signed one.
    assert reason(v.verify, good, "m1", 6) == "payload_mismatch"
    # Expired: one second past its expiry.
    late = Clock(clock.t)
    vl = verifier(keys, late)
    late.t = env["expires_s"] + 1
    assert reason(vl.verify, good, "m1") == "expired"
    future = signing.sign(rec_bytes(seq=5), k, kid, 60, clock=Clock(clock.t + 3600))
    assert reason(v.verify, future, "m1") == "not_yet_valid"

    # None of the refusals consumed anything: the genuine envelope still passes, once.
    assert v.verify(good, "m1", kind=REC) == base64.b64decode(env["payload_b64"])
    assert reason(v.verify, good, "m1") == "replayed_nonce"
    # Replayed with a fresh nonce but an old or equal seq (e.g. a re-signed old recommendation).
    assert reason(v.verify, signing.sign(rec_bytes(seq=5), k, kid, 60, clock=clock), "m1") == "stale_seq"
    assert reason(v.verify, signing.sign(rec_bytes(seq=4), k, kid, 60, clock=clock), "m1") == "stale_seq"
    assert v.verify(signing.sign(rec_bytes(seq=6), k, kid, 60, clock=clock), "m1", kind=REC)
    # A signer refuses a payload that names no machine and seq, and an unbounded lifetime.
    with pytest.raises(signing.SignatureError, match="machine_id and seq"):
        signing.sign(b"[1, 2]", k, kid, 60)
    with pytest.raises(ValueError, match="ttl_s"):
        signing.sign(rec_bytes(), k, kid, 10 * 24 * 3600)


def test_replay_state_survives_a_restart(keys, tmp_path):
    k, kid = keys
    clock = Clock()
    state = tmp_path / "replay.json"
    first = signing.sign(rec_bytes(seq=10), k, kid, 600, clock=clock)
    verifier(keys, clock, state).verify(first, "m1", kind=REC)
    assert oct(state.stat().st_mode & 0o777) == "0o600"
    assert not list(tmp_path.glob(".*.tmp"))  # replaced atomically, nothing left behind
    v2 = verifier(keys, clock, state)                    # the agent restarted
    assert v2.last_seq("m1") == 10
    assert reason(v2.verify, first, "m1") == "replayed_nonce"
    assert reason(v2.verify, signing.sign(rec_bytes(seq=9), k, kid, 600, clock=clock), "m1") == "stale_seq"
    v2.verify(signing.sign(rec_bytes(seq=11), k, kid, 600, clock=clock), "m1", kind=REC)
    assert verifier(keys, clock, state).last_seq("m1") == 11
    # Nonces are forgotten once their envelope has expired anyway; the seq still guards.
    clock.t += 601 + 30
    v3 = verifier(keys, clock, state)
    v3.verify(signing.sign(rec_bytes(seq=12), k, kid, 600, clock=clock), "m1", kind=REC)
    assert len(json.loads(state.read_text())["nonces"]) == 1
    # A damaged state file stops the verifier instead of silently forgetting what it saw.
    state.write_text("{not json")
    with pytest.raises(MachdrError, match="replay state .* is unreadable"):
        verifier(keys, clock, state)


# --- envelope v2: kind and history epoch ---------------------------------------------------------

E1, E2 = 1_765_000_000_000_000, 1_766_000_000_000_000   # two history epochs (unix us)


def manifest_bytes(machine_id: str = "m1") -> bytes:
    """A CaptureManifest's JSON (what a machine signs as a capture)."""
    from tests.agent.caphelp import meta
    from machdr.shared.messages import CaptureManifest
    m = meta().model_copy(update={"machine_id": machine_id})
    return CaptureManifest(capture_id=m.capture_id, machine_id=machine_id, axis="Y",
                           loops=["velocity"], filename="c.mcap", size_bytes=10, sha256="0" * 64,
                           chunk_size=1 << 20, n_chunks=1, aborted=False, meta=m).to_bytes()


def test_envelope_v2_signs_exactly_the_documented_bytes(keys):
    """What docs/security.md says is signed: the domain prefix, then the canonical JSON (sorted
    keys, "," and ":" separators) of every field but signature_b64; checked here without the
    module's own code, as an independent verifier would."""
    k, kid = keys
    env = json.loads(signing.sign(rec_bytes(seq=7), k, kid, 300, epoch=E1, clock=Clock()))
    assert set(env) == {"schema_version", "kind", "alg", "key_id", "machine_id", "epoch", "seq",
                        "nonce", "issued_s", "expires_s", "payload_b64", "signature_b64"}
    assert (env["schema_version"], env["kind"], env["epoch"], env["seq"]) == (2, "recommendation", E1, 7)
    unsigned = {f: v for f, v in env.items() if f != "signature_b64"}
    msg = b"machdr.signed-envelope.v2\n" + json.dumps(unsigned, sort_keys=True,
                                                       separators=(",", ":")).encode()
    assert signing.SignedEnvelope.model_validate(env).signed_bytes() == msg
    k.public_key().verify(base64.b64decode(env["signature_b64"], validate=True), msg)  # raises if not
    v = verifier(keys, Clock())
    # kind and epoch are signed: changing either breaks the signature
    for field, value in (("kind", "capture"), ("epoch", E2), ("epoch", 0)):
        assert reason(v.verify, json.dumps({**env, field: value}).encode(), "m1") == "bad_signature"
    # a version 1 envelope (or one without kind or epoch) is not an envelope any more
    v1 = {f: x for f, x in env.items() if f not in ("kind", "epoch")}
    assert reason(v.verify, json.dumps({**v1, "schema_version": 1}).encode(), "m1") == "malformed"
    assert reason(v.verify, json.dumps(v1).encode(), "m1") == "malformed"
    assert json.loads(v.verify(json.dumps(env).encode(), "m1", kind=REC))["seq"] == 7


def test_the_worked_example_in_the_docs_verifies():
    """docs/security.md's example envelope, key and signed bytes are what the code produces and
    accepts (so the doc cannot drift from the implementation)."""
    doc = (Path(__file__).resolve().parents[2] / "docs" / "security.md").read_text()
    blocks = dict(re.findall(r"<!-- example:(\w+) -->\n```[a-z]*\n(.*?)```", doc, re.S))
    assert {"public_pem", "signed_bytes", "envelope"} <= set(blocks), sorted(blocks)
    pub = serialization.load_pem_public_key(blocks["public_pem"].encode())
    env_bytes = blocks["envelope"].strip().encode()
    env = signing.SignedEnvelope.model_validate_json(env_bytes)
    assert env.signed_bytes() == blocks["signed_bytes"].rstrip("\n").replace("\\n", "\n", 1).encode()
    pub.verify(base64.b64decode(env.signature_b64), env.signed_bytes())
    # the key is the one the doc says (seed 00 01 .. 1f), with the raw bytes, id and hash it names
    seed = Ed25519PrivateKey.from_private_bytes(bytes(range(32)))
    assert seed.public_key().public_bytes_raw() == pub.public_bytes_raw()
    for named in (pub.public_bytes_raw().hex(), signing.key_id(pub), env.key_id,
                  hashlib.sha256(env.signed_bytes()).hexdigest()):
        assert named in doc
    assert seed.sign(env.signed_bytes()) == base64.b64decode(env.signature_b64)   # deterministic
    v = signing.Verifier({signing.key_id(pub): pub}, clock=Clock(env.issued_s))
    assert json.loads(v.verify(env_bytes, "m1", kind=REC)) == {"machine_id": "m1", "seq": 4}


def test_a_newer_epoch_restarts_the_sequence_and_an_older_one_is_refused(keys, tmp_path, caplog):
    k, kid = keys
    clock = Clock()
    state = tmp_path / "state.json"
    v = verifier(keys, clock, state)

    def env(seq, epoch):
        return signing.sign(rec_bytes(seq=seq), k, kid, 600, epoch=epoch, clock=clock)

    v.verify(env(3, E1), "m1", kind=REC)
    old = env(4, E1)                                   # signed before the history was lost
    # The cloud lost its history: in the same epoch its restarted seq is refused (the bug) ...
    assert reason(v.verify, env(1, E1), "m1") == "stale_seq"
    # ... a new history has a new, newer epoch: accepted whatever its seq, logged once
    caplog.set_level(logging.INFO, "machdr.signing")
    caplog.clear()
    v.verify(env(1, E2), "m1", kind=REC)
    v.verify(env(2, E2), "m1", kind=REC)
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warned == [f"new history epoch {E2} for machine m1 (was {E1}): the cloud's history was "
                      "re-created; sequence restarts at seq 1"]
    assert (v.last_epoch("m1"), v.last_seq("m1")) == (E2, 2)
    # within the new epoch the seq guards again
    assert reason(v.verify, env(2, E2), "m1") == "stale_seq"
    # an envelope of the old epoch (a replay, or a cloud restored from an older backup) is refused
    with pytest.raises(signing.SignatureError) as ei:
        v.verify(old, "m1", kind=REC)
    assert ei.value.reason == "stale_epoch"
    assert "machdr-cloud new-epoch --config /etc/machdr/cloud.toml" in ei.value.oneline()
    assert reason(v.verify, env(99, E1), "m1") == "stale_epoch"
    # the stale_seq hint names the same recovery (a backup restored within one epoch)
    with pytest.raises(signing.SignatureError) as ei:
        v.verify(env(1, E2), "m1", kind=REC)
    assert ei.value.reason == "stale_seq" and "machdr-cloud new-epoch" in ei.value.oneline()
    # the state file is version 2: epoch and seq per machine, and survives a restart
    st = json.loads(state.read_text())
    assert st["version"] == 2 and st["machines"] == {"m1": {"epoch": E2, "seq": 2}}
    v2 = verifier(keys, clock, state)
    assert (v2.last_epoch("m1"), v2.last_seq("m1")) == (E2, 2)
    assert reason(v2.verify, env(5, E1), "m1") == "stale_epoch"
    v2.verify(env(3, E2), "m1", kind=REC)
    # epochs are per machine: m2 still follows its own
    v2.verify(signing.sign(rec_bytes("m2", 1), k, kid, 600, epoch=E1, clock=clock), "m2", kind=REC)
    assert v2.last_epoch("m2") == E1 and v2.last_epoch("m1") == E2


def test_a_version_1_state_file_is_migrated_as_epoch_0(keys, tmp_path, caplog):
    k, kid = keys
    clock = Clock()
    state = tmp_path / "signing-state.json"
    seen = json.loads(signing.sign(rec_bytes(seq=3), k, kid, 600, clock=clock))
    state.write_text(json.dumps({"version": 1, "last_seq": {"m1": 3},
                                 "nonces": {seen["nonce"]: seen["expires_s"]}}))
    v = verifier(keys, clock, state)
    assert (v.last_epoch("m1"), v.last_seq("m1")) == (0, 3)
    assert reason(v.verify, json.dumps(seen).encode(), "m1") == "replayed_nonce"   # nonces kept
    assert reason(v.verify, signing.sign(rec_bytes(seq=3), k, kid, 60, clock=clock), "m1") == "stale_seq"
    # the upgraded cloud's first envelope carries its epoch: adopted, without a warning
    caplog.set_level(logging.INFO, "machdr.signing")
    caplog.clear()
    v.verify(signing.sign(rec_bytes(seq=1), k, kid, 60, epoch=E1, clock=clock), "m1", kind=REC)
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert any(f"history epoch {E1} adopted" in r.getMessage() for r in caplog.records)
    st = json.loads(state.read_text())
    assert st["version"] == 2 and st["machines"]["m1"] == {"epoch": E1, "seq": 1}
    assert seen["nonce"] in st["nonces"]
    # an unknown version is refused, not guessed at
    state.write_text(json.dumps({"version": 3, "machines": {}, "nonces": {}}))
    with pytest.raises(MachdrError, match="unknown version 3"):
        verifier(keys, clock, state)


def test_kind_confusion_is_refused_both_ways(keys):
    """A capture envelope is never a recommendation, a recommendation never a capture, even
    under one key (domain separation by the signed kind); neither refusal consumes it."""
    k, kid = keys
    clock = Clock()
    v = verifier(keys, clock)
    cap = signing.sign(manifest_bytes(), k, kid, 60, kind="capture", clock=clock)
    rec = signing.sign(rec_bytes(seq=2), k, kid, 60, epoch=E1, clock=clock)
    assert reason(v.verify, cap, "m1") == "wrong_kind"
    assert reason(v.verify, rec, "m1", kind="capture") == "wrong_kind"
    assert json.loads(v.verify(cap, "m1", kind="capture"))["machine_id"] == "m1"
    assert json.loads(v.verify(rec, "m1", kind=REC))["seq"] == 2
    assert v.last_seq("m1") == 2   # a capture leaves the recommendation sequence alone
    # a capture names its machine only; its header has epoch 0 and seq 0
    env = json.loads(cap)
    assert (env["kind"], env["epoch"], env["seq"]) == ("capture", 0, 0)
    with pytest.raises(ValueError, match="epoch 0"):
        signing.sign(manifest_bytes(), k, kid, 60, kind="capture", epoch=E1)
    with pytest.raises(signing.SignatureError, match="machine_id"):
        signing.sign(b'{"seq": 1}', k, kid, 60, kind="capture")


def test_a_machine_key_signs_only_for_its_machine(keys):
    """owners: the capture key of m2 signing an envelope that says m1 is refused."""
    k, kid = keys
    m2 = signing.generate_key()
    m2id = signing.key_id(m2.public_key())
    clock = Clock()
    v = signing.Verifier({kid: k.public_key(), m2id: m2.public_key()}, clock=clock,
                         owners={kid: "m1", m2id: "m2"})
    forged = signing.sign(manifest_bytes("m1"), m2, m2id, 60, kind="capture", clock=clock)
    assert reason(v.verify, forged, "m1", kind="capture") == "wrong_machine"
    own = signing.sign(manifest_bytes("m2"), m2, m2id, 60, kind="capture", clock=clock)
    assert reason(v.verify, own, "m1", kind="capture") == "wrong_machine"   # on m1's key
    assert v.verify(own, "m2", kind="capture")


_ENVELOPE: dict = {}


def _envelope(keys) -> bytes:
    if "b" not in _ENVELOPE:
        k, kid = keys
        _ENVELOPE["b"] = signing.sign(rec_bytes(seq=3), k, kid, 600, clock=Clock())
    return _ENVELOPE["b"]


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_any_single_bit_flip_is_refused(keys, data):
    env = _envelope(keys)
    bit = data.draw(st.integers(0, len(env) * 8 - 1))
    flipped = bytearray(env)
    flipped[bit // 8] ^= 1 << (bit % 8)
    v = verifier(keys, Clock())
    with pytest.raises(signing.SignatureError):
        v.verify(bytes(flipped), "m1", kind=REC)
    assert v.verify(env, "m1", kind=REC)  # and the original still passes on a fresh verifier


def test_every_bit_flip_of_the_signature_and_header_is_refused(keys):
    """Exhaustive over the whole envelope (about 10,000 flips): no byte is unprotected."""
    env = _envelope(keys)
    v = verifier(keys, Clock())
    accepted = []
    for bit in range(len(env) * 8):
        b = bytearray(env)
        b[bit // 8] ^= 1 << (bit % 8)
        try:
            v.verify(bytes(b), "m1", kind=REC)
            accepted.append(bit)
        except signing.SignatureError:
            pass
    assert accepted == []


# --- no secrets in logs, errors, reprs or metadata -----------------------------------------------------

def test_no_secret_in_logs_errors_reprs_or_metadata(keys, tmp_path, caplog):
    k, kid = keys
    raw = k.private_bytes_raw()
    pem_path = tmp_path / "cloud-signing.key"
    signing.save_private_key(k, pem_path)
    pem = pem_path.read_text()
    body = "".join(pem.splitlines()[1:-1])
    secrets_ = [raw.hex(), base64.b64encode(raw).decode(), body, body[:24]]
    assert oct(pem_path.stat().st_mode & 0o777) == "0o600"
    assert signing.load_private_key(pem_path).private_bytes_raw() == raw

    texts: list[str] = [repr(k), str(k), repr(signing.load_private_key(pem_path))]
    caplog.set_level(logging.DEBUG)
    clock = Clock()
    v = verifier(keys, clock, tmp_path / "state.json")
    env = signing.sign(rec_bytes(seq=1), k, kid, 60, clock=clock)
    texts += [env.decode(), repr(signing.SignedEnvelope.model_validate_json(env)), repr(v)]
    v.verify(env, "m1", kind=REC)
    for bad in (env, b"junk", signing.sign(rec_bytes("m2", 2), k, kid, 60, clock=clock)):
        try:
            v.verify(bad, "m1", kind=REC)
        except signing.SignatureError as exc:
            texts += [str(exc), exc.oneline(), repr(exc)]
    # Key files that are corrupt, encrypted with another password, or not Ed25519.
    broken = tmp_path / "broken.key"
    broken.write_text(pem.replace(body[10:20], "A" * 10))
    enc = tmp_path / "enc.key"
    signing.save_private_key(k, enc, password=b"correct horse")
    for fn, args in ((signing.load_private_key, (broken,)), (signing.load_private_key, (enc, b"wrong")),
                     (signing.load_public_key, (pem_path,)), (signing.load_private_key, (tmp_path / "none",))):
        with pytest.raises(signing.KeyFileError) as ei:
            fn(*args)
        texts += [str(ei.value), ei.value.oneline(), repr(ei.value)]
        assert ei.value.__cause__ is None and ei.value.__suppress_context__  # no chained traceback
    texts += [r.getMessage() for r in caplog.records]
    texts += [json.dumps(zsecurity.summary(zsecurity.load_role("router", {
        "LISTEN_HOST": "127.0.0.1", "LISTEN_PORT": 1, "CA_CERT": pem_path, "ROUTER_CERT": pem_path,
        "ROUTER_KEY": pem_path}, {"upstream": [], "machine": ["m1"], "monitor": [], "router": []})))]
    # MCAP metadata: a capture file written in a process holding the key carries none of it.
    texts += [_capture_metadata(tmp_path, raw.hex())]
    joined = "\n".join(texts)
    assert any("refused" in r.getMessage() for r in caplog.records)
    for s in secrets_:
        assert s not in joined
    assert "correct horse" not in joined


def _capture_metadata(tmp_path: Path, secret: str) -> str:
    """Header, metadata records and channel metadata of a capture file written while the secret
    is in the environment (where a careless writer would pick it up), as one text."""
    import numpy as np
    from mcap.reader import make_reader

    from machdr.shared.capturefile import CaptureWriter
    from machdr.shared.driver import Recording
    from machdr.shared.gains import Gains
    from machdr.shared.messages import SIGNALS, CaptureMeta, Excitation

    exc = Excitation(loop="velocity", f0_hz=1, f1_hz=200, duration_s=0.1, amplitude=1.0,
                     amplitude_unit="rad/s", fade_s=0.01, periods=1)
    meta = CaptureMeta(capture_id="m1-Y-sec-000001", machine_id="m1", axis="Y", axis_kind="linear",
                       loops=["velocity"], gains=Gains(kpp=30, kvp=10, kvi=1000), driver="test",
                       sample_rate_hz=1000.0, block_size=100, excitation={"velocity": exc},
                       software_version="test", created_utc="2026-12-13T00:00:00Z")
    os.environ["MACHDR_SIGNING_KEY_SECRET"] = secret
    try:
        w = CaptureWriter(tmp_path / "cap.mcap", meta)
        w.add_block(Recording(axis="Y", loop="velocity", sample_rate_hz=1000.0,
                              **{s: np.zeros(100) for s in SIGNALS}))
        w.end_loop("velocity", False, "")
        path = w.finish(False, "")
    finally:
        del os.environ["MACHDR_SIGNING_KEY_SECRET"]
    with open(path, "rb") as fh:
        r = make_reader(fh)
        out = [repr(r.get_header())]
        out += [json.dumps(m.metadata) for m in r.iter_metadata()]
        out += [json.dumps(c.metadata) for c in r.get_summary().channels.values()]
    assert any("m1-Y-sec-000001" in s for s in out)  # the metadata was really read
    return "\n".join(out)
