"""Bad input refused, the agent: its recommendation handler, control socket, audit-ack subscriber
and queryables get >= 10,000 malformed payloads each through their real entry points (the
method and the memory bound: test_fuzz_cloud.py and fuzzkit.py)."""

from __future__ import annotations

import asyncio
import json
import random
import re
import time
from collections import Counter
from dataclasses import dataclass

import pytest
import zenoh

from machdr.shared import topics
from machdr.shared.recommendation import Recommendation

from tests.reliability import fuzz_payloads as fp
from tests.reliability.fuzzkit import (TRACED, WARMUP, LoopThread, N, assert_bounded, fast_dir, measure,
                                       report, running, wait_until)

pytestmark = pytest.mark.slow



# --- the agent: built from a temp config with the simulated driver ---------------------------------

@dataclass
class AgentRig:
    agent: object
    daemon: object
    loop: LoopThread
    recs: object
    control: object
    key: object          # the cloud's signing key the agent trusts
    key_id: str
    writes: list
    gains0: dict
    seq: int = 0

    def signed(self, payload: bytes, **kw) -> bytes:
        from machdr.shared import signing
        return signing.sign(payload, kw.pop("key", self.key), kw.pop("key_id", self.key_id),
                            kw.pop("ttl_s", 300), **kw)

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def handle(self, data: bytes, key: str = "machdr/mcu5x/recommendation/XY") -> dict:
        return self.loop.run(self.recs.handle(data, key))

    def gains(self) -> dict:
        """The control's gains, read on the driver's own thread (its owner refuses others)."""
        return self.loop.run(self.agent.drv.call(self.agent.drv.gains))


@pytest.fixture
def agent_rig(zenoh_router):
    """A real agent daemon (agent.daemon.build): auto policy, signatures required, simulated
    TNC640 without realism, state on tmpfs; every driver write is recorded."""
    import shutil

    from machdr.agent import config as agent_config
    from machdr.agent import daemon as agent_daemon
    from machdr.agent.control import ControlServer
    from machdr.shared import signing
    d = fast_dir("machdr-fuzz-agent-")
    key = signing.generate_key()
    signing.save_public_key(key, d / "cloud.pub")
    cfg = agent_config.parse({
        "agent": {"machine": "mcu5x", "driver": "sim"}, "zenoh": {"connect": [zenoh_router]},
        "daemon": {"state_dir": "state", "policy": "auto", "verify": False,
                   "resend_period_s": 3600.0, "status_period_s": 3600.0},
        "security": {"public_keys": ["cloud.pub"], "require_signature": True},
        "sim": {"realism": False, "seed": 1}}, base_dir=str(d))
    daemon, agent = agent_daemon.build(cfg)
    comps = {type(c).__name__: c for c in daemon.components}
    try:
        with running(daemon) as lt:
            wait_until(lambda: agent.z.session is not None and comps["Recommendations"]._sub,
                       15, "the agent's Zenoh session")
            drv = agent.drv.driver
            writes: list = []
            real = drv.write_gains

            def spy(axis, gains):
                writes.append((axis, gains))
                return real(axis, gains)
            drv.write_gains = spy
            rig = AgentRig(agent, daemon, lt, comps["Recommendations"],
                           next(c for c in daemon.components if isinstance(c, ControlServer)),
                           key, signing.key_id(key.public_key()), writes, {})
            rig.gains0 = rig.gains()
            yield rig
    finally:
        shutil.rmtree(d, ignore_errors=True)


def _envelopes(rig: AgentRig, n: int, seed: int) -> list[tuple[str, bytes]]:
    """Signed-envelope damage: tampered, mutated, forged, expired, replayed, other machine, and
    validly signed payloads that are not valid recommendations."""
    from machdr.shared import signing
    rng = random.Random(seed)
    other = signing.generate_key()
    good = [rig.signed(json.dumps(fp.recommendation_doc(seq=10**6 + i)).encode()) for i in range(20)]
    rec_corpus = fp.corpus("machdr.Recommendation", n, seed=seed + 1)
    out = []
    for i in range(n):
        kind = rng.choice(["tamper", "mutate", "forged", "expired", "future", "other_machine",
                           "signed_garbage", "unknown_key"])
        env = json.loads(rng.choice(good))
        if kind == "tamper":
            field = rng.choice(["payload_b64", "signature_b64", "nonce", "seq", "machine_id",
                                "issued_s", "expires_s", "key_id"])
            v = env[field]
            if isinstance(v, int):
                env[field] = v + rng.choice([1, -1, 10**6])
            else:
                j = rng.randrange(len(v))
                env[field] = v[:j] + ("A" if v[j] != "A" else "B") + v[j + 1:]
            out.append((kind, json.dumps(env).encode()))
        elif kind == "mutate":
            mk = rng.choice([k for k in fp.KINDS if k not in ("wrong_model", "deep_nesting")])
            out.append((kind, fp.malformed("machdr.Recommendation", rng, mk, doc=env)))
        elif kind in ("forged", "unknown_key"):
            payload = json.dumps(fp.recommendation_doc(seq=2 * 10**6 + i)).encode()
            kid = rig.key_id if kind == "forged" else "k" + "0" * 15
            out.append((kind, signing.sign(payload, other, kid, 300)))
        elif kind in ("expired", "future"):
            payload = json.dumps(fp.recommendation_doc(seq=3 * 10**6 + i)).encode()
            shift = -7200 if kind == "expired" else 7200
            out.append((kind, rig.signed(payload, ttl_s=60, clock=lambda shift=shift: time.time() + shift)))
        elif kind == "other_machine":
            payload = json.dumps(fp.recommendation_doc(seq=4 * 10**6 + i, machine_id="m2")).encode()
            out.append((kind, rig.signed(payload)))
        else:   # a genuine signature over a payload that is no valid Recommendation
            _, bad = rec_corpus[i]
            try:
                doc = json.loads(bad)
            except (ValueError, RecursionError):
                doc = None
            if not isinstance(doc, dict):
                doc = {"machine_id": "mcu5x", "seq": 0, "garbage": bad[:64].hex()}
            doc["machine_id"], doc["seq"] = "mcu5x", 5 * 10**6 + i
            try:   # the repair above may have undone the damage: then damage it again
                Recommendation.model_validate_json(json.dumps(doc))
                doc["garbage"] = True
            except Exception:
                pass
            try:
                out.append((kind, rig.signed(json.dumps(doc).encode())))
            except (ValueError, RecursionError):
                out.append((kind, rig.signed(b'{"machine_id": "mcu5x", "seq": %d}' % (6 * 10**6 + i))))
    return out


NOT_DEEP = tuple(k for k in fp.KINDS if k != "deep_nesting")


def test_recommendation_handler_refuses_every_malformed_payload(agent_rig, refusals):
    """10,000 payloads on the recommendation handler of an agent that requires signatures: 60 %
    unsigned garbage (the corpus), 40 % damaged or hostile signed envelopes. Each is refused with
    one audit entry giving the reason; nothing reaches the driver; memory stays flat. (Deeply
    nested JSON is the next test.)"""
    refusals.claim()
    rig = agent_rig
    n_plain = int(0.6 * N)
    plain = fp.corpus("machdr.Recommendation", WARMUP + n_plain, seed=31, kinds=NOT_DEEP)
    signed = _envelopes(rig, N - n_plain, seed=32)
    warm = [p for _, p in plain[:WARMUP]]
    # interleaved at random, the signed ones kept in order (their seqs increase, so the ones
    # with a genuine signature get past the replay check to the payload parser)
    rng = random.Random(33)
    slots = set(rng.sample(range(N), len(signed)))
    it_plain, it_signed = iter(plain[WARMUP:]), iter(signed)
    batch = [next(it_signed if i in slots else it_plain)[1] for i in range(N)]
    audit = rig.agent.audit

    def run(payloads):
        async def go():
            out = Counter()
            for p in payloads:
                out[(await rig.recs.handle(p, "machdr/mcu5x/recommendation/XYZAC"))["status"]] += 1
            return out
        return rig.loop.run(go(), timeout=300)

    assert run(warm) == {"refused": WARMUP}
    box = {}
    m = measure(lambda: box.update(tail=run(batch[-TRACED:])),
                untraced=lambda: box.update(res=run(batch[:-TRACED])))
    report("recommendations", N, m)
    assert box["res"] + box["tail"] == {"refused": N}, (box["res"], box["tail"])
    refused = audit.entries(action="refused")
    assert len(refused) == WARMUP + N
    assert all(e.reason and "\n" not in e.reason for e in refused)
    reasons = Counter(e.reason.split(":")[0] for e in refused)
    assert set(reasons) == {"signature check failed on machdr/mcu5x/recommendation/XYZAC",
                            "malformed recommendation on machdr/mcu5x/recommendation/XYZAC"}, reasons
    why = Counter(re.search(r"XYZAC: (\w+)", e.reason)[1] for e in refused)
    print(dict(why))
    assert {"malformed", "bad_signature", "unknown_key", "expired", "not_yet_valid",
            "wrong_machine"} <= set(why), why
    assert audit.entries(action="received") == [] and audit.entries(action="applied") == []
    assert rig.writes == [] and rig.gains() == rig.gains0
    assert_bounded(m, TRACED)


# Was a bug (fixed in b66343e): agent/daemon.py Recommendations._unwrap calls json.loads(data)
#  catching only ValueError: a payload of >= ~1000 nested brackets raises RecursionError out of
#  handle(), so the recommendation task crashes ('task rec:... crashed') with no 'refused' audit
#  entry; catch RecursionError too (or parse with SignedEnvelope.model_validate_json, which refuses
#  depth > 200 with a ValidationError)
@pytest.mark.parametrize("depth", [1000, 100_000])
def test_deeply_nested_recommendation_is_refused_in_the_audit_log(agent_rig, depth):
    res = agent_rig.handle(b"[" * depth + b"]" * depth)
    assert res["status"] == "refused"
    assert len(agent_rig.agent.audit.entries(action="refused")) == 1


def _perturb(doc: dict, how: str, value) -> dict:
    d = json.loads(json.dumps(doc))
    ax = d["axes"][0]
    if how == "gain":
        g, f = value
        ax["after"][g] = ax["after"][g] * f if isinstance(f, float) else f
    elif how == "axis":
        ax["axis"] = value
    elif how == "kind":
        ax["model"]["kind"] = "rotary" if ax["model"]["kind"] == "linear" else "linear"
    elif how == "model":
        p, f = value
        ax["model"][p] = ax["model"][p] * f if isinstance(f, float) else f
    elif how == "extra":
        ax[value] = 1
    elif how == "drop":
        del ax[value]
    elif how == "machine":
        d["machine_id"] = value
    elif how == "empty_axes":
        d["axes"] = []
    return d


def perturbations():
    from hypothesis import strategies as st
    gains = st.sampled_from(["kpp", "kvp", "kvi"])
    bad_factor = st.one_of(st.floats(2.05, 1e6), st.floats(1e-6, 0.48))
    bad_value = st.sampled_from([0, -1.0, "NaN", "Infinity", "-Infinity", 1e308, -1e-9, "x", None])
    return st.one_of(
        st.tuples(st.just("gain"), st.tuples(gains, st.one_of(bad_factor, bad_value))),
        st.tuples(st.just("axis"), st.sampled_from(["B", "U", "W", "x", "XY", "Y" * 200, "*"])),
        st.tuples(st.just("kind"), st.none()),
        st.tuples(st.just("model"), st.tuples(st.just("kt"), st.floats(30.0, 1000.0))),
        st.tuples(st.just("model"), st.tuples(st.sampled_from(["jm", "kt", "r_m_rad", "current_loop_hz"]),
                                               st.sampled_from([0, -1.0, "NaN", "Infinity", None]))),
        st.tuples(st.just("extra"), st.sampled_from(["gains", "force", "Kpp"])),
        st.tuples(st.just("drop"), st.sampled_from(["after", "model", "axis", "before"])),
        st.tuples(st.just("machine"), st.sampled_from(["mcu5y", "MCU5X", "m2", "mcu5x_"])),
        st.tuples(st.just("empty_axes"), st.none()),
    )


def test_signed_but_unsafe_recommendations_are_refused_and_never_written(agent_rig, refusals):
    """Property: a correctly signed recommendation with one field perturbed out of what is safe
    (gain beyond bounds or steps, NaN/inf/0/negative, unknown axis, wrong model kind, a model
    with a much stiffer drive, missing or extra fields, another machine, no axes) is refused with
    an audit entry naming why, and the driver is never written. Auto policy: a check that let it
    through would apply it."""
    from hypothesis import HealthCheck, given, settings
    refusals.claim()
    rig = agent_rig
    audit = rig.agent.audit
    seen: Counter = Counter()

    @settings(max_examples=100, deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
    @given(p=perturbations())
    def prop(p):
        how, value = p
        seq = rig.next_seq()
        doc = _perturb(fp.recommendation_doc(seq=seq), how, value)
        before = len(audit.entries(action="refused"))
        res = rig.handle(rig.signed(json.dumps(doc).encode()))
        assert res["status"] == "refused", (p, res)
        new = audit.entries(action="refused")[before:]
        assert new and all(e.reason for e in new), (p, new)
        assert rig.writes == [], (p, rig.writes)
        seen[how] += 1
    prop()
    print(dict(seen))
    assert rig.gains() == rig.gains0
    assert audit.entries(action="applied") == []


def test_the_same_rig_applies_a_safe_signed_recommendation(agent_rig):
    """Positive control: the refusals above are the checks' doing, not a broken rig."""
    rig = agent_rig
    res = rig.handle(rig.signed(json.dumps(fp.recommendation_doc(seq=rig.next_seq())).encode()))
    assert res["status"] == "applied", res
    assert {a for a, _ in rig.writes} == {"X"}
    assert rig.gains()["X"].kpp == pytest.approx(rig.gains0["X"].kpp * 1.05)


# Was a bug (fixed in b66343e): agent/daemon.py Recommendations._handle: for an axis named ''
#  check() returns {'': [...]} and `problems[ax or '*']` looks up '*' -> KeyError; the task crashes
#  after the 'received' entry, with no 'refused' entry (nothing is written). Use `problems[ax if ax
#  is not None else '*']`, and constrain AxisRecommendation.axis to the machine axis names
def test_recommendation_for_an_empty_axis_name_is_refused(agent_rig):
    doc = _perturb(fp.recommendation_doc(seq=agent_rig.next_seq()), "axis", "")
    res = agent_rig.handle(agent_rig.signed(json.dumps(doc).encode()))
    assert res["status"] == "refused" and agent_rig.agent.audit.entries(action="refused")
    assert agent_rig.writes == []


def _control_lines(n: int, seed: int) -> list[bytes]:
    rng = random.Random(seed)
    out = []
    for i in range(n):
        kind = rng.randrange(9)
        if kind == 0:
            line = rng.randbytes(rng.randint(1, 512)).replace(b"\n", b" ")
        elif kind == 1:
            line = rng.choice([b"null", b"[]", b"1", b'"op"', b"true", b"[1,2]", b"{}"])
        elif kind == 2:
            line = json.dumps({"opp": "status", "x": i}).encode()
        elif kind == 3:
            line = json.dumps({"op": rng.choice(["format", "shell", "", "STATUS", "capture "])}).encode()
        elif kind == 4:
            line = json.dumps({"op": rng.choice([5, None, [], {}, 1.5, True])}).encode()
        elif kind == 5:
            line = json.dumps({"op": "capture", "axis": rng.choice(["W", "B", 5, [], None, "", "XX",
                                                                  "x" * 5000, "../etc"])}).encode()
        elif kind == 6:
            line = json.dumps({"op": "apply", "rec_id": rng.choice(["nope", 5, None, [], "../../x",
                                                                   "r" * 1000])}).encode()
        elif kind == 7:
            line = json.dumps({"op": "rollback", "to": rng.choice(["nope", 3, [], "x" * 100])}).encode()
        else:
            depth = rng.choice([1000, 100_000])
            line = (b"[" * depth + b"]" * depth) if rng.random() < 0.5 else \
                b'{"op": "status", "x": ' + b"[" * depth + b"]" * depth + b"}"
        out.append(line + b"\n")
    out[7] = b"x" * (2 << 20) + b"\n"        # longer than the 1 MiB request limit
    return out


def test_control_socket_refuses_every_malformed_request(agent_rig):
    """10,000 malformed requests on the agent's Unix control socket (the real ControlServer with
    the daemon's handlers): each gets one {"ok": false, "error": ...} line with a reason, the
    daemon keeps serving, nothing is captured or written."""
    rig = agent_rig
    path = str(rig.control.path)
    lines = _control_lines(WARMUP + N, seed=41)

    async def ask(batch):
        replies = Counter()
        for line in batch:
            r, w = await asyncio.open_unix_connection(path, limit=1 << 22)
            try:
                w.write(line)
                await w.drain()
                reply = json.loads(await r.readline())
            except ConnectionResetError:    # the server refused a line over its 1 MiB limit
                assert len(line) > (1 << 20)  # and hung up while we were still sending
                replies["reset: request too long"] += 1
                continue
            finally:
                w.close()
            assert reply["ok"] is False and reply["error"] and "\n" not in reply["error"], (line[:80], reply)
            replies[reply["error"].split(":")[0][:40]] += 1
        return replies

    rig.loop.run(ask(lines[:WARMUP]), timeout=120)
    box = {}
    m = measure(lambda: box.update(t=rig.loop.run(ask(lines[-TRACED:]), timeout=300)),
                untraced=lambda: box.update(r=rig.loop.run(ask(lines[WARMUP:-TRACED]), timeout=300)))
    report("control", N, m)
    got = box["r"] + box["t"]
    print(dict(got.most_common(8)))
    assert sum(got.values()) == N
    status = rig.loop.run(ask_ok(path, {"op": "status"}))
    assert status["ok"] and status["machine_id"] == "mcu5x"
    assert rig.writes == [] and rig.gains() == rig.gains0
    assert rig.agent.audit.entries() == []       # no capture, no change, nothing to audit
    assert_bounded(m, TRACED)


async def ask_ok(path: str, req: dict) -> dict:
    r, w = await asyncio.open_unix_connection(path)
    w.write(json.dumps(req).encode() + b"\n")
    await w.drain()
    reply = json.loads(await r.readline())
    w.close()
    return reply


def test_audit_ack_subscriber_ignores_garbage_acks(agent_rig, zenoh_client, refusals):
    """10,000 acks with garbage change ids and payloads on the agent's audit-ack key: the outbox
    of entries the cloud has not confirmed is untouched, each is logged as ignored, nothing
    crashes."""
    refusals.claim()
    tag = "machdr.agent:WARNING"
    rig = agent_rig
    a = rig.agent
    for i in range(5):          # entries waiting for the cloud's ack
        a.audit.append("refused", reason=f"outbox probe {i}")
    outbox0 = {e.change_id for e in a.audit.unpublished()}
    s = zenoh_client()
    time.sleep(0.3)
    rng = random.Random(51)
    ids = [rng.choice(["x", "0" * 32, "c" * 200, "ü", "'--", "a b"]) + str(i) for i in range(WARMUP + N)]
    # bodies over the agent's transport cap (1 MiB) never reach it (test_secure_deploy.py): not here
    bodies = [p for _, p in fp.corpus("machdr.AuditReport", 2 * (WARMUP + N), seed=52)
              if len(p) <= 1 << 20][:WARMUP + N]

    def send(lo, hi):
        for i in range(lo, hi):
            s.put(f"machdr/mcu5x/ack/audit/{ids[i]}", bodies[i],
                  congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: refusals.matching(tag) >= hi, 60,
                   f"ignored acks ({refusals.matching(tag)} of {hi}; {refusals.count})")
    send(0, WARMUP)
    m = measure(lambda: send(WARMUP, WARMUP + N))
    report("audit acks", N, m)
    assert {e.change_id for e in a.audit.unpublished()} == outbox0
    assert refusals.matching(tag) == WARMUP + N
    assert all("ignoring a malformed audit ack" in x for x in refusals.samples[tag])
    assert_bounded(m)


# Was a bug (fixed in b66343e): agent/daemon.py AuditComponent takes any sample on
#  machdr/<m>/ack/audit/<change_id> as the cloud's ack, whatever its payload (the cloud sends
#  b'ok'): a malformed or empty ack clears an entry from the outbox, so an audit entry the cloud
#  never stored is never re-sent; check the payload (or make the ack a typed message) and log
#  refused acks
def test_a_malformed_ack_does_not_clear_the_outbox(agent_rig, zenoh_client):
    rig = agent_rig
    e = rig.agent.audit.append("refused", reason="waiting for the cloud")
    s = zenoh_client()
    time.sleep(0.3)
    s.put(f"machdr/mcu5x/ack/audit/{e.change_id}", b"\x00garbage")
    time.sleep(0.5)
    rig.loop.run(asyncio.sleep(0))
    assert e.change_id in {x.change_id for x in rig.agent.audit.unpublished()}


def test_agent_queryables_answer_every_malformed_request_once(agent_rig, zenoh_client):
    """The agent's remote requests (``machdr/<m>/agent/<op>``, the control handlers over Zenoh):
    >= 10,000 malformed request payloads (the control-socket corpus without its deep nesting)
    spread over its ops, 250 in flight; each gets exactly one reply (an error, or ``ok: false``
    with a reason, or a read-only answer for pending/status), nothing is captured, audited or
    written."""
    rig = agent_rig
    s = zenoh_client()
    time.sleep(0.3)
    ops = ["apply", "capture", "pending", "status"]
    lines = [ln.rstrip(b"\n") for ln in _control_lines(N + 1500, seed=61)]
    lines = [ln for ln in lines if len(ln) < (1 << 20) and b"[[[[" not in ln] + [b"", b"{}"]
    rng = random.Random(62)
    got: Counter = Counter()

    def ask(batch):
        pending = [(op, s.get(topics.agent_request("mcu5x", op), payload=p, timeout=30.0))
                   for op, p in batch]
        for op, h in pending:
            replies = list(h)
            assert len(replies) == 1, (op, replies)
            r = replies[0]
            if r.err is not None:
                msg = r.err.payload.to_string()
                assert msg and msg != "Timeout", (op, msg)
                got["error reply"] += 1
            else:
                doc = json.loads(r.ok.payload.to_bytes())
                assert doc["ok"] is False or op in ("pending", "status"), (op, doc)
                got[f"ok={doc['ok']}"] += 1

    reqs = [(rng.choice(ops), p) for p in lines]
    t0 = time.perf_counter()
    for lo in range(0, len(reqs), 250):
        ask(reqs[lo:lo + 250])
    print(f"\nagent queryables: {len(reqs)} requests in {time.perf_counter() - t0:.1f} s", dict(got))
    assert sum(got.values()) == len(reqs) >= N     # deeply nested ones: the next test
    assert rig.writes == [] and rig.gains() == rig.gains0
    assert rig.agent.audit.entries() == []


@pytest.mark.parametrize("depth", [1000, 100_000])
def test_agent_queryable_refuses_a_deeply_nested_request(agent_rig, zenoh_client, depth):
    s = zenoh_client()
    time.sleep(0.3)
    r = list(s.get(topics.agent_request("mcu5x", "status"), payload=b"[" * depth + b"]" * depth,
                   timeout=3.0))
    assert len(r) >= 1 and r[0].err is not None, [x.err.payload.to_string() for x in r if x.err]
    assert r[0].err.payload.to_string() != "Timeout", [x.err.payload.to_string() for x in r]
    assert len(r) == 1, [x.err.payload.to_string() if x.err else x.ok for x in r]
