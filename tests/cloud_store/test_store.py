"""Cloud history: migrations recorded, idempotent ingest, no lost updates across processes."""

import multiprocessing as mp
import sqlite3

import pytest

from machdr.cloud.store import Store, StoreError, migrations


def test_migrations_are_recorded_and_reapplying_is_a_no_op(tmp_path):
    s = Store(tmp_path / "h.db")
    applied = [m.name for m in migrations.applied(s.db)]
    assert applied == ["m001_initial", "m002_jobs"]
    s.close()
    s2 = Store(tmp_path / "h.db")
    assert [m.name for m in migrations.applied(s2.db)] == applied
    assert s2.integrity_ok()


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
