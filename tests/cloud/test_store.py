"""Cloud history: migrations recorded, idempotent ingest, no lost updates across processes."""

import json
import multiprocessing as mp
import sqlite3

import pytest

from machdr.cloud.store import Store, StoreError, migrations


def test_migrations_are_recorded_and_reapplying_is_a_no_op(tmp_path):
    s = Store(tmp_path / "h.db")
    applied = [m.name for m in migrations.applied(s.db)]
    assert applied == ["m001_initial", "m002_jobs", "m003_recommendation_seq",
                       "m004_recommendation_design", "m005_epoch_refusals"]
    s.close()
    s2 = Store(tmp_path / "h.db")
    assert [m.name for m in migrations.applied(s2.db)] == applied
    assert s2.integrity_ok()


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


def test_capture_ingest_is_idempotent(tmp_path):
    s = Store(tmp_path / "h.db")
    args = dict(capture_id="c1", machine_id="m1", axis="X", loops=["velocity"], sha256="ab",
                path="/x", nbytes=10, aborted=False, meta={"k": 1})
    assert s.add_capture(**args) is True
    assert s.add_capture(**args) is False
    assert len(s.captures("m1")) == 1 and s.captures("m1")[0]["meta"] == {"k": 1}


def test_change_updates_recommendation_status_atomically(tmp_path):
    s = Store(tmp_path / "h.db")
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


def test_history_has_one_event_per_capture_whatever_the_agent_reported(tmp_path):
    """The agent's audit report of a capture ("<id> <loops>[: why]") is folded into the stored
    capture; before the file arrives it stands for it, marked not received."""
    s = Store(tmp_path / "h.db")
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
