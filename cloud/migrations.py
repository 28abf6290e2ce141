"""The SQLite history's versioned migrations, m001.. in order (sqlite_utils' Migrations, applied
when a Store opens; cloud/store_pg.py has PostgreSQL's), and the helpers they share with the
store."""

from __future__ import annotations

import time

from sqlite_utils import Database, Migrations

migrations = Migrations("machdr.cloud")


def plan_id_of(meta: dict) -> str | None:
    """The capture plan a capture's metadata names (None: a single capture)."""
    return (meta.get("capture_plan") or {}).get("plan_id")


@migrations()
def m001_initial(db: Database) -> None:
    db["machines"].create({"machine_id": str, "name": str, "first_seen": float, "last_seen": float,
                           "alive": int, "info": str}, pk="machine_id")
    db["captures"].create({"capture_id": str, "machine_id": str, "axis": str, "loops": str,
                           "sha256": str, "path": str, "bytes": int, "aborted": int,
                           "received_at": float, "meta": str}, pk="capture_id")
    db["captures"].create_index(["machine_id", "axis"])
    db["models"].create({"model_id": int, "machine_id": str, "axis": str, "created_at": float,
                         "capture_ids": str, "model": str, "drift": str}, pk="model_id")
    db["models"].create_index(["machine_id", "axis"])
    db["recommendations"].create({"rec_id": str, "machine_id": str, "created_at": float,
                                  "status": str, "bw_hz": float, "payload": str}, pk="rec_id")
    db["recommendations"].create_index(["machine_id"])
    db["changes"].create({"change_id": str, "machine_id": str, "axis": str, "rec_id": str,
                          "action": str, "before": str, "after": str, "reason": str, "at": float},
                         pk="change_id")
    db["changes"].create_index(["machine_id"])
    db["monitoring"].create({"machine_id": str, "axis": str, "t0": float, "t1": float, "n": int,
                             "fe_rms": float, "fe_max": float, "current_rms": float},
                            pk=("machine_id", "axis", "t0"))


@migrations()
def m002_jobs(db: Database) -> None:
    # Work that must survive a crash: a tuning interrupted by SIGKILL runs again after restart.
    db["jobs"].create({"job_id": str, "kind": str, "machine_id": str, "state": str,
                       "created_at": float, "updated_at": float, "detail": str}, pk="job_id")


@migrations()
def m003_recommendation_seq(db: Database) -> None:
    # A recommendation's seq (the agent refuses one not above the last it handled) becomes a
    # column, allocated as max + 1 per machine in the transaction that inserts the row, and
    # unique per machine. Before, it was counted outside any transaction, so two overlapping
    # tunes could both issue the same seq; the agent dropped the later one as a replay. Such
    # duplicates in an old history keep the seq on the first one only (NULL on the others).
    db.execute("ALTER TABLE recommendations ADD COLUMN seq INTEGER")
    db.execute("UPDATE recommendations SET seq = json_extract(payload, '$.seq')")
    db.execute("UPDATE recommendations SET seq = NULL WHERE rowid IN ("
               "SELECT r.rowid FROM recommendations r JOIN recommendations e "
               "ON e.machine_id = r.machine_id AND e.seq = r.seq "
               "AND (e.created_at < r.created_at OR (e.created_at = r.created_at AND e.rowid < r.rowid)))")
    db.execute("CREATE UNIQUE INDEX recommendations_machine_seq ON recommendations (machine_id, seq)")


@migrations()
def m004_recommendation_design(db: Database) -> None:
    # The tuner's result, the sync group and the model ids a recommendation was tuned from get
    # columns of their own; before, they rode inside the stored wire payload as _doc, _group
    # and _model_ids (and every reader dug them out again).
    for col in ("group_axes", "model_ids", "design"):
        db.execute(f"ALTER TABLE recommendations ADD COLUMN {col} TEXT")
    db.execute("UPDATE recommendations SET group_axes = json_extract(payload, '$._group'), "
               "model_ids = json_extract(payload, '$._model_ids'), "
               "design = json_extract(payload, '$._doc'), "
               "payload = json_remove(payload, '$._group', '$._model_ids', '$._doc')")
    db.execute("CREATE INDEX recommendations_group ON recommendations (machine_id, group_axes)")


def now_us() -> int:
    """Unix time in whole microseconds (a history epoch)."""
    return time.time_ns() // 1000


@migrations()
def m005_epoch_refusals(db: Database) -> None:
    # The history epoch (unix us when this history began) is signed into every recommendation:
    # an agent accepts a newer epoch whatever its seq, so a cloud that lost its history (a new
    # data dir) is followed again, while an older epoch is refused (docs/security.md). A history
    # migrated to it gets now as well: no agent has seen an epoch from it yet.
    db["meta"].create({"key": str, "value": str}, pk="key")
    db.execute("INSERT INTO meta (key, value) VALUES ('epoch', ?)", [str(now_us())])
    # Captures ingest refused (unsigned, forged, another machine's key): who, why, on which key.
    db["refusals"].create({"refusal_id": int, "machine_id": str, "axis": str, "item_id": str,
                           "what": str, "at": float, "reason": str, "message": str,
                           "key_expr": str, "key_id": str}, pk="refusal_id")
    db["refusals"].create_index(["machine_id"])


@migrations()
def m006_job_claims(db: Database) -> None:
    # Jobs are claimed by a process (claimed_by "host:pid:role") until lease_until (unix s); a
    # claim that outlives its lease is taken by another worker (docs/daemons.md, roles).
    db.execute("ALTER TABLE jobs ADD COLUMN claimed_by TEXT")
    db.execute("ALTER TABLE jobs ADD COLUMN lease_until REAL")
    db.execute("ALTER TABLE jobs ADD COLUMN attempts INTEGER DEFAULT 0")
    db.execute("CREATE INDEX jobs_open ON jobs (state, created_at)")


@migrations()
def m007_capture_plan(db: Database) -> None:
    # The capture plan a capture belongs to (CaptureMeta.capture_plan.plan_id, absent for a
    # single capture) gets a column of its own, so the captures of one plan are one indexed
    # query: the repeats whose run-to-run spread a recommendation carries (docs/daemons.md).
    db.execute("ALTER TABLE captures ADD COLUMN plan_id TEXT")
    db.execute("UPDATE captures SET plan_id = json_extract(meta, '$.capture_plan.plan_id')")
    db.execute("CREATE INDEX captures_plan ON captures (machine_id, axis, plan_id)")
