"""Bad input refused, the cloud (the agent: test_fuzz_agent.py): every subscriber and queryable
of the cloud and the agent gets >= 10,000 generated malformed payloads over real Zenoh sessions
(or, for the agent's recommendation handler and control socket, through their real entry points)
and must not crash, must log (or reply) a reason for each refusal, must change nothing, and must
not grow in memory.

Payloads come from ``fuzz_payloads.py`` (seeded: a failure is reproducible from its seed); the
recommendation handler also gets hypothesis-generated perturbations of a valid recommendation.

Memory bound: retained Python memory is measured with tracemalloc across a second batch (after a
warm-up batch filled every cache) and must stay below ``LEAK_BYTES`` — 1 MiB for 10,000 payloads,
i.e. about 100 bytes per payload. The payloads average ~5 kB (random bytes up to 2 kB, MB-sized
ones among them), so keeping even a small fraction of them, or one log record or exception per
payload (~500 B each), would exceed it, while allocator noise and logging's own caches stay well
below. Process RSS is checked too (Zenoh's Rust buffers are not seen by tracemalloc), bounded at
64 MiB growth: the batch itself is ~55 MB, so keeping the payloads would exceed it.
"""

from __future__ import annotations

import json
import random
import time
from collections import Counter

import pytest
import zenoh

from machdr.shared import topics, zconf
from machdr.shared.messages import CaptureChunk, CaptureManifest, MessageError
from machdr.shared.recommendation import AgentStatus, AuditReport, MonitorBlock, Recommendation

from tests.reliability import fuzz_payloads as fp
from tests.reliability.fuzzkit import WARMUP, N, assert_bounded, measure, report, running, wait_until
from tests.testkit import free_port

pytestmark = pytest.mark.slow

MODELS = {"machdr.AgentStatus": AgentStatus, "machdr.AuditReport": AuditReport,
          "machdr.MonitorBlock": MonitorBlock, "machdr.CaptureManifest": CaptureManifest,
          "machdr.CaptureChunk": CaptureChunk, "machdr.Recommendation": Recommendation}



# --- the corpus itself ---------------------------------------------------------------------------

@pytest.mark.parametrize("model", sorted(MODELS))
def test_corpus_is_really_malformed(model):
    """Every generated payload is refused by the model's own parser with a one-line reason, and
    every kind of damage is present (so the handler tests below count real refusals)."""
    cls = MODELS[model]
    cls.from_bytes(json.dumps(fp.DOCS[model]()))   # the base document is valid
    batch = fp.corpus(model, 2000, seed=7)
    assert {k for k, _ in batch} == set(fp.KINDS)
    accepted = []
    for kind, data in batch:
        try:
            cls.from_bytes(data, "fuzz")
            accepted.append((kind, data[:200]))
        except MessageError as exc:
            line = exc.oneline()
            assert "\n" not in line and len(line) < 400 and model in line, line
    assert not accepted, accepted[:3]


# --- the cloud: real daemon components on a real router ------------------------------------------

@pytest.fixture
def cloud(tmp_path):
    """The cloud daemon's real components (service.build), hosting the router on 127.0.0.1."""
    from machdr.cloud import config as cloud_config
    from machdr.cloud import service
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = cloud_config.parse({"cloud": {"data_dir": "data"}, "zenoh": {"listen": [ep]},
                              "monitor": {"summary_s": 3600.0}}, base_dir=str(tmp_path))
    daemon, parts = service.build(cfg)
    with running(daemon):
        wait_until(lambda: parts["ingest"].ingest is not None and parts["agents"]._subs,
                   10, "the cloud's subscriptions")
        parts["endpoint"] = ep
        yield parts


@pytest.fixture
def sender(cloud):
    with zconf.session("client", connect=[cloud["endpoint"]], connect_timeout_ms=5000) as s:
        time.sleep(0.3)   # declarations reach the client before the first put
        yield s


def put_all(session, key: str, payloads, attachment=None) -> None:
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        for p in payloads:
            if attachment is None:
                pub.put(p)
            else:
                pub.put(p, attachment=attachment(p))
    finally:
        pub.undeclare()


def split(batch):
    return [p for _, p in batch[:WARMUP]], [p for _, p in batch[WARMUP:WARMUP + N]]


SEEDS = {"status": 1, "audit": 2, "manifest": 3}
SUBSCRIBERS = {
    # name: (model, key the agent m1 publishes on, logger:level of the refusal, text in it)
    "status": ("machdr.AgentStatus", topics.status("m1"), "machdr.cloud:WARNING",
               "not a valid machdr.AgentStatus"),
    "audit": ("machdr.AuditReport", topics.audit("m1", "c0001"), "machdr.cloud:WARNING",
              "not a valid machdr.AuditReport"),
    "manifest": ("machdr.CaptureManifest", topics.capture_manifest("m1", "Y", "cap0001"),
                 "machdr.cloud.ingest:WARNING", "not a valid machdr.CaptureManifest"),
}


@pytest.mark.parametrize("name", sorted(SUBSCRIBERS))
def test_cloud_subscriber_refuses_every_malformed_payload(name, cloud, sender, refusals):
    refusals.claim()
    model, key, tag, text = SUBSCRIBERS[name]
    warm, batch = split(fp.corpus(model, WARMUP + N, seed=SEEDS[name]))
    put_all(sender, key, warm)
    wait_until(lambda: refusals.matching(tag) >= WARMUP, 60, "warm-up refusals")
    m = measure(lambda: (put_all(sender, key, batch),
                         wait_until(lambda: refusals.matching(tag) >= WARMUP + N, 120,
                                    f"{N} refusals")))
    report(name, N, m)
    time.sleep(0.2)
    assert refusals.matching(tag) == WARMUP + N, refusals.count      # one per payload, no more
    assert all(text in s for s in refusals.samples[tag]), refusals.samples[tag]
    assert refusals.multiline == 0
    assert not refusals.count["machdr.cloud:ERROR"] and not refusals.count["machdr.cloud.ingest:ERROR"]
    watch, store = cloud["agents"], cloud["store"]
    assert watch.status == {} and store.machines() == [] and store.changes("m1") == []
    ing = cloud["ingest"].ingest
    assert ing._asm == {} and ing.stats.stored == ing.stats.rejected == 0
    assert store.integrity_ok()
    assert_bounded(m)


def test_cloud_monitor_subscriber_survives_malformed_payloads(cloud, sender, refusals):
    """Monitoring blocks: nothing kept, the periodic summary still runs, memory flat. (That each
    refusal is logged is the next test.)"""
    refusals.claim()
    key = topics.monitor("m1", "Y")
    warm, batch = split(fp.corpus("machdr.MonitorBlock", WARMUP + N, seed=11))
    watch = cloud["agents"]
    probe = json.dumps(fp.monitor_doc()).encode()

    def sent_and_drained(payloads):
        put_all(sender, key, payloads + [probe])   # in order: the probe arrives last
        wait_until(lambda: watch._mon, 60, "the valid probe block")
        assert list(watch._mon) == [("m1", "Y")]     # only the probe is being summarised
        watch._summarise()

    sent_and_drained(warm)
    m = measure(lambda: sent_and_drained(batch))
    report("monitor", N, m)
    db = cloud["store"].db
    wait_until(lambda: db.execute("select count(*) from monitoring").fetchone()[0] >= 1, 10,
               "the summary row")
    ns = [r[0] for r in db.execute("select n from monitoring").fetchall()]
    assert ns and set(ns) == {len(fp.monitor_doc()["position"])}, ns   # the probe's samples only
    assert cloud["store"].integrity_ok()
    assert not refusals.count["machdr:ERROR"] and not refusals.count["machdr.cloud:ERROR"]
    assert_bounded(m)


# Was a bug (fixed in b66343e): cloud/service.py AgentWatch._on_monitor drops a malformed
#  MonitorBlock without logging or counting it (`except MessageError: return`), so a broken agent's
#  monitoring silently disappears
def test_cloud_monitor_refusals_are_logged(cloud, sender, refusals):
    refusals.claim()
    batch = [p for _, p in fp.corpus("machdr.MonitorBlock", 200, seed=12)]
    put_all(sender, topics.monitor("m1", "Y"), batch)
    time.sleep(1.0)
    assert sum(v for k, v in refusals.count.items() if k.startswith("machdr.cloud")) >= len(batch)


def test_ingest_chunks_refuse_every_malformed_header_and_body(cloud, sender, refusals):
    """Chunks: missing attachment, malformed CaptureChunk headers (the corpus), a body that does
    not match its header's hash, and a header naming another capture than the key."""
    refusals.claim()
    key = topics.capture_chunk("m1", "Y", "cap0001", 0)
    tag = "machdr.cloud.ingest:WARNING"
    rng = random.Random(5)
    headers = [p for _, p in fp.corpus("machdr.CaptureChunk", WARMUP + N, seed=13)]
    # body/hash mismatch and wrong capture id, with valid headers: 10 % of the batch each
    for i in range(0, len(headers), 10):
        headers[i] = json.dumps(fp.chunk_doc(data=b"other")).encode()
    for i in range(5, len(headers), 10):
        headers[i] = json.dumps(fp.chunk_doc(capture_id="cap0002", data=b"x")).encode()
    bodies = [b"x" if i % 10 == 5 else rng.randbytes(rng.randint(0, 4096)) for i in range(len(headers))]
    it = iter(headers)
    pub = sender.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        for b in bodies[:200]:          # no attachment at all
            pub.put(b)
        for b, h in zip(bodies[:WARMUP], it):
            pub.put(b, attachment=h)
        wait_until(lambda: refusals.matching(tag) >= WARMUP + 200, 60, "warm-up refusals")

        def batch():
            for b, h in zip(bodies[WARMUP:], it):
                pub.put(b, attachment=h)
            wait_until(lambda: refusals.matching(tag) >= WARMUP + 200 + N, 120, f"{N} refusals")
        m = measure(batch)
    finally:
        pub.undeclare()
    report("chunk", N, m)
    time.sleep(0.2)
    assert refusals.matching(tag) == WARMUP + 200 + N
    texts = " | ".join(refusals.samples[tag])
    assert "chunk without header attachment" in texts
    assert refusals.multiline == 0
    ing = cloud["ingest"].ingest
    # No chunk data is kept. (A refused chunk still leaves one empty assembly per capture id
    # behind, made before its hash check: part of the unbounded-partial-uploads bug below.)
    assert all(not a.chunks and a.manifest is None for a in ing._asm.values()) and len(ing._asm) <= 1
    assert ing.stats == type(ing.stats)()
    assert_bounded(m)


# --- queryables ----------------------------------------------------------------------------------

def _bad_ids(rng: random.Random, n: int) -> list[str]:
    """Machine ids that are valid key chunks but not Machine Dr. ids (or are unknown ones)."""
    pool = ["m" * 129, "m" * 5000, "ünïcødé", "a b", "a;DROP TABLE machines;--", "'", '"', "%",
            "..", "\\x00", "m1'--", "NaN", "null", "-1", "🙂", "a" * 64]
    alphabet = "abcXYZ019_-.~!@%^&()+=[]{}|;:',<>\"`éü€"
    out = []
    for i in range(n):
        if i < len(pool):
            out.append(pool[i])
        else:
            out.append("".join(rng.choice(alphabet) for _ in range(rng.randint(1, 40))))
    return out


def test_queryables_answer_every_bad_query_once(cloud, sender, refusals):
    """10,000 queries with garbage machine ids, parameters and payloads on every service: each
    gets exactly one reply (an answer for an unknown machine, or an error), none is lost, nothing
    is written, the service still answers a good query after."""
    refusals.claim()
    rng = random.Random(21)
    what = list(cloud["queries"].WHAT) + ["bogus", "gains_", "x" * 300]
    ids = _bad_ids(rng, N)
    corpus = fp.corpus("machdr.AgentStatus", N, seed=22)
    outcomes: Counter = Counter()
    errors: list[str] = []

    def ask(lo: int, hi: int) -> None:
        pending = []
        for i in range(lo, hi):
            sel = f"machdr/svc/{ids[i]}/{rng.choice(what)}"
            if i % 3 == 0:
                sel += "?" + rng.choice(["axis=Y", "a=" + "b" * 2000, "x", ";;;", "axis=Y;axis=Z"])
            payload = corpus[i][1] if i % 2 else None
            try:
                h = sender.get(sel, payload=payload, timeout=10.0)
            except zenoh.ZError as exc:     # a selector Zenoh itself refuses
                outcomes["zenoh-refused"] += 1
                errors.append(str(exc)[:120])
                continue
            pending.append((sel, h))
        for sel, h in pending:
            replies = list(h)
            assert len(replies) <= 1, (sel, replies)
            if not replies:                  # no queryable matches the key: nobody answers
                outcomes["no queryable"] += 1
                continue
            r = replies[0]
            if r.ok is not None:
                json.loads(r.ok.payload.to_bytes())
                outcomes["answered"] += 1
            else:
                msg = r.err.payload.to_string()
                assert msg != "Timeout", sel
                outcomes["error reply"] += 1

    def batch():
        for lo in range(WARMUP, N, 250):
            ask(lo, min(lo + 250, N))
    ask(0, WARMUP)
    m = measure(batch)
    report("queries", N - WARMUP, m)
    print(dict(outcomes), errors[:2])
    assert sum(outcomes.values()) == N
    assert outcomes["answered"] > 0 and outcomes["no queryable"] > 0
    store = cloud["store"]
    assert store.machines() == [] and store.integrity_ok()
    good = list(sender.get("machdr/svc/m1/machines", timeout=5.0))
    assert len(good) == 1 and json.loads(good[0].ok.payload.to_bytes()) == []
    assert_bounded(m)


# Was a bug (fixed in b66343e): cloud/service.py Queries._on_query answers a query for a machine id
#  that is not a Machine Dr. id (e.g. 129 characters, spaces, quotes) with a normal reply
#  (`null`/`[]`) instead of refusing it with reply_err and a reason; nothing is logged
def test_queries_with_invalid_machine_ids_are_refused_with_a_reason(cloud, sender):
    for mid in ("m" * 129, "a b", "a;DROP"):
        r = list(sender.get(f"machdr/svc/{mid}/status", timeout=5.0))
        assert len(r) == 1 and r[0].err is not None, mid


# --- schema-valid nonsense the handlers must refuse -------------------------------------------------

# Was a bug (fixed in b66343e): cloud/service.py AgentWatch._on_status/_on_audit/_on_monitor never
#  compare the payload's machine_id with the key's machine: an agent allowed to publish only under
#  machdr/m1/** (ACL) can overwrite m2's status and gains, write audit entries (and recommendation
#  states) for m2, and get them acked on m2's ack key
@pytest.mark.parametrize("name", ["status", "audit"])
def test_payload_for_another_machine_is_refused(name, cloud, sender, refusals):
    refusals.claim()
    model, key, _, _ = SUBSCRIBERS[name]
    put_all(sender, key, [fp.semantic(model, "m1")["other_machine"]])
    time.sleep(0.5)
    store = cloud["store"]
    assert "m2" not in cloud["agents"].status and store.changes("m2") == []


# Was a bug (fixed in b66343e): shared/recommendation.py AuditReport.at and AgentStatus.at are
#  plain floats (NaN/inf accepted) and cloud/service.py stores them: a NaN time lands in the
#  history (changes.at, machines.info), which sorts history() arbitrarily; use
#  Field(allow_inf_nan=False) on time stamps
@pytest.mark.parametrize("name", ["status", "audit"])
def test_nan_time_stamps_are_refused(name, cloud, sender, refusals):
    refusals.claim()
    model, key, _, _ = SUBSCRIBERS[name]
    put_all(sender, key, [fp.semantic(model, "m1")["nan_at"]])
    time.sleep(0.5)
    assert cloud["agents"].status == {} and cloud["store"].changes("m1") == []


# Was a bug (fixed in b66343e): cloud/ingest.py Ingest._collect keeps every partial upload
#  (manifest or chunks, any count, any size) for stale_s=120 s with no cap on the number of
#  assemblies or their bytes: chunks with valid self-consistent headers for 10,000 capture ids are
#  all held in memory; cap in-flight uploads per machine (e.g. 4) and their total bytes, refusing
#  the rest with a log line
def test_ingest_memory_is_bounded_under_a_flood_of_partial_uploads(cloud, sender, refusals):
    refusals.claim()
    body = b"z" * 1024
    for i in range(N):
        cid = f"flood{i:05d}"
        head = dict(fp.chunk_doc(capture_id=cid, data=body), n_chunks=2)
        sender.put(topics.capture_chunk("m1", "Y", cid, 0), body,
                   attachment=json.dumps(head).encode(),
                   congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(0.5)
    ing = cloud["ingest"].ingest
    held = sum(len(b) for a in list(ing._asm.values()) for b in a.chunks.values())
    assert len(ing._asm) <= 100 and held <= 64 << 20, (len(ing._asm), held)
