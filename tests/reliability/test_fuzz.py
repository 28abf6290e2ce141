"""Bad input refused: every subscriber and queryable of the cloud and the agent gets >= 10,000
generated malformed payloads over real Zenoh sessions (or, for the agent's recommendation handler
and control socket, through their real entry points) and must not crash, must log (or reply) a
reason for each refusal, must change nothing, and must not grow in memory.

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

import asyncio
import gc
import json
import logging
import os
import random
import re
import sys
import tempfile
import threading
import time
import tracemalloc
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

sys.path.insert(0, str(Path(__file__).parent))
import fuzz_payloads as fp  # noqa: E402

from machdr.shared import topics, zconf  # noqa: E402
from machdr.shared.messages import CaptureChunk, CaptureManifest, MessageError  # noqa: E402
from machdr.shared.recommendation import (AgentStatus, AuditReport, MonitorBlock,  # noqa: E402
                                          Recommendation)
from testkit import free_port

N = 10_000
WARMUP = 1_000
TRACED = 1_000
LEAK_BYTES = 1 << 20
RSS_BYTES = 64 << 20
MODELS = {"machdr.AgentStatus": AgentStatus, "machdr.AuditReport": AuditReport,
          "machdr.MonitorBlock": MonitorBlock, "machdr.CaptureManifest": CaptureManifest,
          "machdr.CaptureChunk": CaptureChunk, "machdr.Recommendation": Recommendation}


# --- helpers -------------------------------------------------------------------------------------


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def fast_dir(prefix: str) -> Path:
    """A scratch folder on tmpfs when there is one: the agent's audit log commits (fsyncs) once
    per refusal, 0.86 ms each on this VM's disk vs 0.03 ms on /dev/shm; the test is about
    refusals, not disk latency."""
    base = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
    return Path(tempfile.mkdtemp(prefix=prefix, dir=base))


class LoopThread:
    """An asyncio loop on its own thread, standing in for the daemon's loop (no signal handlers)."""

    def __init__(self):
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="fuzz-loop", daemon=True)
        self.thread.start()

    def run(self, coro, timeout: float = 60.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()


async def _cancel(tasks) -> None:
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


@contextmanager
def running(daemon):
    """Start a Daemon's components on a LoopThread, as Daemon.run does; close them in reverse."""
    lt = LoopThread()
    daemon.loop = lt.loop
    started = []
    try:
        for c in daemon.components:
            lt.run(c.start(daemon))
            started.append(c)
        yield lt
    finally:
        lt.run(_cancel(list(daemon._tasks)))
        for c in reversed(started):
            try:
                lt.run(c.close())
            except Exception:  # pragma: no cover - reported by the test that caused it
                logging.getLogger("fuzz").exception("closing %s", c.name)
        daemon.pool.shutdown(wait=True, cancel_futures=True)
        lt.stop()


class Refusals(logging.Handler):
    """Counts log records per logger, keeps a few samples; nothing per record is retained."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.count: Counter = Counter()
        self.samples: dict[str, list[str]] = {}
        self.multiline = 0
        self._lock2 = threading.Lock()

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        tag = f"{record.name}:{record.levelname}"
        with self._lock2:
            self.count[tag] += 1
            if "\n" in msg:
                self.multiline += 1
            s = self.samples.setdefault(tag, [])
            if len(s) < 5:
                s.append(msg[:300])

    def claim(self) -> "Refusals":
        """Detach pytest's own capture handler, which it adds to non-propagating loggers at the
        start of each test phase (it would keep every one of the 10k records)."""
        lg = logging.getLogger("machdr")
        for h in [h for h in lg.handlers if h is not self]:
            lg.removeHandler(h)
        return self

    def matching(self, tag: str) -> int:
        with self._lock2:
            return self.count[tag]


@pytest.fixture
def refusals():
    """Machine Dr.'s log records go to a counter only (pytest's capture would keep 10k records)."""
    lg = logging.getLogger("machdr")
    h = Refusals()
    old = (lg.level, lg.propagate)
    lg.addHandler(h)
    lg.setLevel(logging.INFO)
    lg.propagate = False
    try:
        yield h
    finally:
        lg.removeHandler(h)
        lg.setLevel(old[0])
        lg.propagate = old[1]


def wait_until(pred, timeout_s: float = 60.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


@dataclass
class Measured:
    py_growth: int
    rss_growth: int
    seconds: float


def measure(batch, untraced=None) -> Measured:
    """Run ``untraced()`` (if given) and then ``batch()`` under tracemalloc; the growth of retained
    Python memory over ``batch`` and of RSS over both. (tracemalloc slows the agent's handlers
    ~8x, so there the first part of the batch runs untraced and only the tail is traced.)"""
    gc.collect()
    rss0, t0 = rss_bytes(), time.perf_counter()
    if untraced is not None:
        untraced()
        gc.collect()
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    try:
        batch()
        gc.collect()
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    return Measured(after - before, rss_bytes() - rss0, time.perf_counter() - t0)


def report(name: str, n: int, m: Measured) -> None:
    print(f"\n{name}: {n} payloads in {m.seconds:.2f} s ({n / m.seconds:.0f}/s), "
          f"python +{m.py_growth / 1024:.0f} KiB, rss +{m.rss_growth / 2**20:.1f} MiB")


def assert_bounded(m: Measured, traced: int = N) -> None:
    leak = LEAK_BYTES * traced // N
    assert m.py_growth < leak, f"retained {m.py_growth} B of Python memory over {traced} payloads"
    assert m.rss_growth < RSS_BYTES, f"RSS grew {m.rss_growth / 2**20:.1f} MiB over the batch"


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
        return {a: self.agent.drv.driver.read_gains(a) for a in self.agent.machine.axes}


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
            out.append((kind, rig.signed(payload, ttl_s=60, clock=lambda: time.time() + shift)))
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
    bodies = [p for _, p in fp.corpus("machdr.AuditReport", WARMUP + N, seed=52)]

    def send(lo, hi):
        for i in range(lo, hi):
            s.put(f"machdr/mcu5x/ack/audit/{ids[i]}", bodies[i],
                  congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: refusals.matching(tag) >= hi, 60, "ignored acks")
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
    >= 10,000 malformed request payloads (the control-socket corpus without its deep nesting) spread over its ops, 250 in flight; each gets exactly one
    reply (an error, or ``ok: false`` with a reason, or a read-only answer for pending/status),
    nothing is captured, audited or written."""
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
    assert len(r) == 1 and r[0].err is not None
    assert r[0].err.payload.to_string() != "Timeout"
