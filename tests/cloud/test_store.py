"""Cloud history: migrations recorded, idempotent ingest, no lost updates across processes, jobs
claimed with a lease; the same suite on both backends (``where``: SQLite file, PostgreSQL URL)."""

import json
import multiprocessing as mp
import sqlite3
import time

import pytest

from machdr.cloud.migrations import migrations
from machdr.cloud.store import JobLost, Store, StoreError

from tests.cloud.fleet.pgkit import pg_server  # noqa: F401  (the session's PostgreSQL server)


@pytest.fixture(params=["sqlite", "postgresql"])
def where(request, tmp_path):
    """Where a fresh history lives: the SQLite file, or a new database on the test server."""
    if request.param == "sqlite":
        return str(tmp_path / "h.db")
    return request.getfixturevalue("pg_server").create_db()


def test_migrations_are_recorded_and_reapplying_is_a_no_op(where):
    s = Store(where)
    applied = s.migrations_applied()
    assert applied == (["pg001_initial", "pg002_capture_plan"] if s.backend == "postgresql" else
                       ["m001_initial", "m002_jobs", "m003_recommendation_seq",
                        "m004_recommendation_design", "m005_epoch_refusals", "m006_job_claims",
                        "m007_capture_plan"])
    epoch = s.epoch()
    s.close()
    s2 = Store(where)
    assert s2.migrations_applied() == applied and s2.epoch() == epoch
    assert s2.integrity_ok()
    s2.close()


def _plan_meta(plan_id: str | None) -> dict:
    return {"axis": "Y"} if plan_id is None else {
        "axis": "Y", "capture_plan": {"schema_version": 1, "plan_id": plan_id, "position_index": 0,
                                      "positions": 1, "repeat": 0, "repeats": 3}}


def test_the_captures_of_one_plan_are_one_query(where):
    s = Store(where)
    for cid, axis, plan in (("c1", "Y", "p1"), ("c2", "Y", None), ("c3", "Y", "p1"),
                            ("c4", "X", "p1"), ("c5", "Y", "p2")):
        assert s.add_capture(cid, "m1", axis, ["velocity", "position"], "0" * 64, f"{cid}.mcap",
                             10, False, _plan_meta(plan))
    assert [c["capture_id"] for c in s.captures("m1", "Y", plan_id="p1")] == ["c1", "c3"]
    assert [c["capture_id"] for c in s.captures("m1", plan_id="p1")] == ["c1", "c3", "c4"]
    assert [c["capture_id"] for c in s.captures("m1", "Y")] == ["c1", "c2", "c3", "c5"]
    assert s.has_capture("c2")["plan_id"] is None and s.has_capture("c5")["plan_id"] == "p2"
    s.close()


def test_an_old_history_finds_the_plan_in_the_stored_metadata(tmp_path):
    """m007: a capture stored before the plan_id column has its plan read from its metadata."""
    from sqlite_utils import Database
    path = tmp_path / "h.db"
    db = Database(sqlite3.connect(str(path), isolation_level=None))
    migrations.apply(db, stop_before="m007_capture_plan")
    for cid, plan in (("c1", "p1"), ("c2", None)):
        db.execute("INSERT INTO captures (capture_id, machine_id, axis, loops, sha256, path, bytes, "
                   "aborted, received_at, meta) VALUES (?, 'm1', 'Y', '[]', '', '', 0, 0, 1.0, ?)",
                   [cid, json.dumps(_plan_meta(plan))])
    db.conn.close()
    s = Store(path)
    assert [c["capture_id"] for c in s.captures("m1", "Y", plan_id="p1")] == ["c1"]
    assert s.has_capture("c2")["plan_id"] is None
    s.close()


def test_an_old_history_moves_the_design_out_of_the_wire_payload(tmp_path):
    """m004: _doc, _group and _model_ids inside a stored payload become the design, group_axes
    and model_ids columns; the payload keeps only the message; new rows find the old group."""
    from sqlite_utils import Database
    path = tmp_path / "h.db"
    db = Database(sqlite3.connect(str(path), isolation_level=None))
    migrations.apply(db, stop_before="m004_recommendation_design")
    old = {"seq": 1, "axes": [], "_group": ["X", "Y"], "_model_ids": [3, 4],
           "_doc": {"machine": "m1", "axes": [], "circle": [{"plane": "XY"}]}}
    db.execute("INSERT INTO recommendations (rec_id, machine_id, created_at, status, bw_hz, "
               "payload, seq) VALUES ('r1', 'm1', 1.0, 'published', 8.0, ?, 1)", [json.dumps(old)])
    db.conn.close()
    s = Store(path)
    r = s.recommendations("m1")[0]
    assert r["payload"] == {"seq": 1, "axes": []}
    assert r["group"] == ["X", "Y"] and r["model_ids"] == [3, 4]
    assert r["design"]["circle"] == [{"plane": "XY"}]
    # the same group from the same models is recognised across the migration
    assert s.add_recommendation("r2", "m1", 8.0, {"axes": []}, group=["X", "Y"],
                                model_ids=[3, 4]) is None
    assert s.add_recommendation("r3", "m1", 8.0, {"axes": []}, group=["X", "Y"],
                                model_ids=[3, 5]) == 2
    s.close()


def test_capture_ingest_is_idempotent(where):
    s = Store(where)
    args = dict(capture_id="c1", machine_id="m1", axis="X", loops=["velocity"], sha256="ab",
                path="/x", nbytes=10, aborted=False, meta={"k": 1})
    assert s.add_capture(**args) is True
    assert s.add_capture(**args) is False
    assert len(s.captures("m1")) == 1 and s.captures("m1")[0]["meta"] == {"k": 1}


def test_change_updates_recommendation_status_atomically(where):
    s = Store(where)
    s.add_recommendation("r1", "m1", 12.0, {"axes": []})
    assert s.add_change({"change_id": "ch1", "machine_id": "m1", "axis": "X", "rec_id": "r1",
                         "action": "applied", "before": {"kpp": 1}, "after": {"kpp": 2},
                         "reason": "auto", "at": 1.0})
    assert s.recommendations("m1")[0]["status"] == "applied"
    kinds = [e["kind"] for e in s.history("m1")]
    assert kinds == ["applied", "recommendation"] or set(kinds) == {"applied", "recommendation"}


def _bump(path, n):
    s = Store(path)
    for _ in range(n):
        with s.tx() as db:
            row = db.execute("select detail from jobs where job_id = 'ctr'").fetchone()
            v = int(row[0]) if row else 0
            db.execute("insert or replace into jobs (job_id, kind, machine_id, state, created_at,"
                       " updated_at, detail) values ('ctr', 'k', 'm', 'done', 0, 0, ?)", [str(v + 1)])
    s.close()


@pytest.mark.slow
def test_two_processes_never_lose_an_update(tmp_path):
    path = tmp_path / "h.db"
    Store(path).close()
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_bump, args=(path, 300)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    v = sqlite3.connect(path).execute("select detail from jobs where job_id = 'ctr'").fetchone()[0]
    assert int(v) == 600


def test_unusable_location_is_a_store_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(StoreError, match="cannot open history database"):
        Store(blocker / "h.db")


def test_corrupt_database_file_is_a_store_error_and_is_left_alone(tmp_path):
    bad = tmp_path / "h.db"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(StoreError):
        Store(bad)
    assert bad.read_bytes() == b"this is not sqlite" * 100


def test_cloud_start_identifies_captures_that_no_job_names(tmp_path):
    """A crash between a capture's row and its job's row: at start the cloud finds the axis with
    captures newer than its model and identifies it anyway."""
    import asyncio

    from machdr.agent import capture as cap
    from machdr.agent import config as agent_config
    from machdr.cloud import config as cloud_config
    from machdr.cloud.service import build
    from machdr.shared import capturefile, machine
    from machdr.simulator.tnc640 import SimulatedTNC640

    m = machine.load("mcu5x")
    drv = SimulatedTNC640(m, realism=False)
    acfg = agent_config.default()
    plan = cap.plan_capture(m, "X", ["velocity", "position"], acfg, drv.read_gains("X"),
                            drv.read_state("X").position, duration_s=2.0)
    res = cap.run(drv, plan, tmp_path / "caps")
    data = tmp_path / "data"
    dest = data / "captures" / "mcu5x" / "X" / res.path.name
    dest.parent.mkdir(parents=True)
    dest.write_bytes(res.path.read_bytes())
    store = Store(data / "history.db")   # the row is there, the job row is not
    store.add_capture(res.capture_id, "mcu5x", "X", ["velocity", "position"],
                      capturefile.sha256_file(dest), str(dest.relative_to(data)), dest.stat().st_size,
                      False, res.meta.model_dump(mode="json"))
    store.close()
    cfg = cloud_config.parse({"cloud": {"data_dir": str(data)}, "zenoh": {"listen": [],
                              "connect": ["tcp/127.0.0.1:9"]}, "tuning": {"auto_tune": False}})
    daemon, parts = build(cfg)

    async def go():
        daemon.loop = asyncio.get_running_loop()
        await parts["pipeline"].start(daemon)
        for _ in range(100):
            if parts["store"].latest_models("mcu5x"):
                break
            await asyncio.sleep(0.1)
        for t in daemon._tasks:
            t.cancel()
    asyncio.run(go())
    assert "X" in parts["store"].latest_models("mcu5x")
    parts["store"].close()


def _report(change_id, action, reason, at):
    return {"change_id": change_id, "machine_id": "m1", "axis": "X", "rec_id": None,
            "action": action, "before": None, "after": None, "reason": reason, "at": at}


def test_history_has_one_event_per_capture_whatever_the_agent_reported(where):
    """The agent's audit report of a capture ("<id> <loops>[: why]") is folded into the stored
    capture; before the file arrives it stands for it, marked not received."""
    s = Store(where)
    s.add_capture("m1-X-1", "m1", "X", ["velocity", "position"], "ab", "c/1.mcap", 10, False, {})
    s.add_capture("m1-X-2", "m1", "X", ["position"], "cd", "c/2.mcap", 10, True,
                  {"reason": "following error 5.1 mm > 5 mm"})
    s.add_change(_report("a1", "capture", "m1-X-1 velocity,position", 1.0))
    s.add_change(_report("a2", "aborted", "m1-X-2 position: following error 5.1 mm > 5 mm", 2.0))
    s.add_change(_report("a3", "capture", "m1-X-3 velocity", 3.0))            # not arrived yet
    s.add_change(_report("a4", "aborted", "capture failed: disk full; partial file removed", 4.0))
    ev = s.history("m1")
    assert sorted(e["id"] for e in ev if e["kind"] == "capture") == ["m1-X-1", "m1-X-2", "m1-X-3"]
    caps = [(e["id"], e["detail"]["received"], e["detail"]["aborted"]) for e in ev
            if e["kind"] == "capture"]
    assert sorted(caps) == [("m1-X-1", True, False), ("m1-X-2", True, True), ("m1-X-3", False, False)]
    assert [e["id"] for e in ev if e["kind"] == "aborted"] == ["a4"]   # not a capture: kept
    assert next(e for e in ev if e["id"] == "m1-X-2")["detail"]["reason"].startswith("following")
    s.add_capture("m1-X-3", "m1", "X", ["velocity"], "ef", "c/3.mcap", 10, False, {})
    assert [e["detail"]["received"] for e in s.history("m1") if e["id"] == "m1-X-3"] == [True]
    s.close()


def test_machines_keep_first_seen_name_and_info_unless_given(where):
    s = Store(where)
    s.seen("m1", name="Mill 1", info={"gains": {"X": 1}})
    first = s.machines()[0]
    time.sleep(0.01)
    s.seen("m1", alive=False)
    m = s.machines()[0]
    assert (m["name"], m["info"], m["alive"], m["first_seen"]) == ("Mill 1", {"gains": {"X": 1}}, 0,
                                                                   first["first_seen"])
    assert m["last_seen"] > first["last_seen"]
    s.add_capture("c1", "m2", "X", ["velocity"], "ab", "p", 1, False, {})
    assert s.machine_ids() == ["m1", "m2"]
    s.close()


def test_models_refusals_monitoring_and_epoch(where):
    s = Store(where)
    a = s.add_model("m1", "X", ["c1", "c2"], {"k": 1}, {"flag": False})
    assert s.add_model("m1", "X", ["c1", "c2"], {"k": 2}) == a     # the same inputs: one model
    b = s.add_model("m1", "X", ["c3"], {"k": 3})
    assert b > a and s.latest_models("m1")["X"]["model"] == {"k": 3}
    assert s.add_refusal("m1", "X", "c9", "unsigned", "no signature", "machdr/m1/X/capture/c9") >= 1
    assert s.refusals("m1")[0]["reason"] == "unsigned"
    s.add_monitoring_many([("m1", "X", 1.0, 2.0, 100, 1e-6, 2e-6, 0.5)])
    s.add_monitoring("m1", "X", 1.0, 2.5, 150, 1e-6, 3e-6, 0.5)      # the same block: replaced
    assert [(r["t1"], r["n"]) for r in s.monitoring("m1")] == [(2.5, 150)]
    old = s.epoch()
    assert s.new_epoch() > old and s.epoch() > old
    s.close()


def test_seq_is_allocated_in_the_database_per_machine(where):
    s = Store(where)
    assert [s.add_recommendation(f"r{i}", "m1", 8.0, {"axes": []}) for i in range(3)] == [1, 2, 3]
    assert s.add_recommendation("q1", "m2", 8.0, {"axes": []}) == 1
    assert s.add_recommendation("r1", "m1", 8.0, {"axes": []}) is None
    assert [r["payload"]["seq"] for r in s.recommendations("m1")] == [1, 2, 3]
    s.close()


def _recommend(where, tag, n):
    s = Store(where)
    for i in range(n):
        s.add_recommendation(f"{tag}-{i}", "m1", 8.0, {"axes": []})
    s.close()


@pytest.mark.slow
def test_two_processes_allocate_every_seq_once(where):
    """Two processes storing recommendations of one machine at once: seqs 1..2n, none twice."""
    Store(where).close()
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_recommend, args=(where, t, 60)) for t in ("a", "b")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    s = Store(where)
    assert sorted(r["seq"] for r in s.recommendations("m1")) == list(range(1, 121))
    s.close()


def test_a_job_is_claimed_once_and_reclaimed_after_its_lease(where):
    s = Store(where, lease_s=0.3)
    assert s.add_job("j1", "identify+tune", "m1", {"axis": "X"})
    assert not s.add_job("j1", "identify+tune", "m1", {"axis": "X"})   # queued once
    got = s.claim_job("h:1:worker")
    assert (got["job_id"], got["claimed_by"], got["attempts"], got["detail"]) == \
        ("j1", "h:1:worker", 1, {"axis": "X"})
    assert got["lease_until"] > time.time()
    assert s.claim_job("h:2:worker") is None             # held
    assert s.renew_jobs("h:1:worker") == 1
    time.sleep(0.4)                                      # its worker stopped renewing: lease over
    again = s.claim_job("h:2:worker")
    assert (again["job_id"], again["attempts"]) == ("j1", 2)
    # the first worker comes back: its result is refused, nothing written
    with pytest.raises(JobLost):
        s.add_model("m1", "X", ["c1"], {"k": 1}, job=("j1", "h:1:worker"))
    assert s.models("m1") == []
    assert not s.finish_job("j1", "h:1:worker")
    # the holder's effect and its done mark commit together
    seq = s.add_recommendation("r1", "m1", 8.0, {"axes": []}, job=("j1", "h:2:worker"))
    assert seq == 1 and [j["state"] for j in s.jobs()] == ["done"]
    assert s.claim_job("h:3:worker") is None
    s.close()


def test_a_job_queued_held_and_the_jobs_of_dead_processes(where):
    s = Store(where)
    assert s.add_job("j1", "identify+tune", "m1", {"axis": "X"}, claim="h:1:all")
    assert s.claim_job("h:2:worker") is None
    assert s.claim_job("h:2:worker", job_id="nope") is None
    import os
    import socket
    host = socket.gethostname()
    s.add_job("j2", "identify+tune", "m1", {"axis": "Y"}, claim=f"{host}:{os.getpid()}:all")
    s.add_job("j3", "identify+tune", "m1", {"axis": "Z"}, claim=f"{host}:{2 ** 22 + 7}:all")
    assert sorted(s.release_dead()) == ["j2", "j3"]    # this pid is a previous incarnation's
    assert {s.claim_job("me")["job_id"], s.claim_job("me")["job_id"]} == {"j2", "j3"}
    assert s.finish_job("j2", "me", "failed", {"axis": "Y", "error": "x"})
    assert {j["job_id"]: j["state"] for j in s.jobs()} == {"j1": "running", "j2": "failed",
                                                            "j3": "running"}
    assert [j["job_id"] for j in s.open_jobs()] == ["j1", "j3"]
    s.close()


def _claim_all(where, who, out):
    s = Store(where)
    got = []
    while (j := s.claim_job(who)) is not None:
        got.append(j["job_id"])
        s.finish_job(j["job_id"], who)
    s.close()
    out.put(got)


@pytest.mark.slow
def test_concurrent_workers_take_every_job_exactly_once(where):
    s = Store(where)
    for i in range(80):
        s.add_job(f"j{i:03d}", "identify+tune", "m1", {"axis": "X"})
    s.close()
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_claim_all, args=(where, f"h:{i}:worker", q)) for i in range(3)]
    for p in procs:
        p.start()
    got = [q.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(30)
    flat = sorted(j for g in got for j in g)
    assert flat == [f"j{i:03d}" for i in range(80)]


def test_an_unreachable_database_is_a_store_error_without_the_password():
    with pytest.raises(StoreError, match="cannot open history database") as e:
        Store("postgresql://machdr:secret@127.0.0.1:9/none")
    assert "secret" not in str(e.value)


def test_a_postgresql_store_reconnects_after_the_server_dropped_it(request):
    import psycopg
    server = request.getfixturevalue("pg_server")
    s = Store(server.create_db())
    s.seen("m1")
    pid = s.db.conn.info.backend_pid
    with psycopg.connect(server.url(), autocommit=True) as admin:
        admin.execute("SELECT pg_terminate_backend(%s)", [pid])
    with pytest.raises(StoreError):   # the statement the drop interrupted fails, in one line
        s.seen("m2")
    s.seen("m3")                      # the next transaction opens a new connection
    assert s.machine_ids() == ["m1", "m3"]
    s.close()
