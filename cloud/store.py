"""Cloud history in SQLite (sqlite-utils): versioned migrations, WAL, idempotent writes.

Tables: machines, captures, models, recommendations, changes (as reported back by agents),
monitoring summaries, refusals (captures refused by ingest) and meta (the history epoch). Every
read-modify-write runs inside ``BEGIN IMMEDIATE`` so two writers can
never lose an update (``../shared/notes/stack.md`` §4).
"""

from __future__ import annotations

import json
import re
import sqlite3
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from sqlite_utils import Database, Migrations

from machdr.shared.errors import MachdrError
from machdr.shared.sqlitedb import open_db

migrations = Migrations("machdr.cloud")


class StoreError(MachdrError, RuntimeError):
    """The history database cannot be opened or written."""

    hint = "check that the data directory is writable and not full; `machdr-cloud run --help`"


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


def _recommendation(r: dict) -> dict:
    """A recommendations row with its JSON columns parsed (``group`` for ``group_axes``)."""
    load = lambda v: json.loads(v) if v is not None else None  # noqa: E731
    return dict(r, payload=json.loads(r["payload"]), design=load(r.get("design")),
                group=load(r.get("group_axes")), model_ids=load(r.get("model_ids")))


def _compact(obj: Any) -> str | None:
    """JSON as SQLite's json functions write it (compared as text: one spelling)."""
    return None if obj is None else json.dumps(obj, separators=(",", ":"))


def _j(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, default=str)


def _put(db: Database, table: str, row: dict, replace: bool = False) -> None:
    """Raw INSERT inside our own transaction (sqlite-utils' writes would commit it early)."""
    cols = ", ".join(f"[{k}]" for k in row)
    marks = ", ".join("?" for _ in row)
    verb = "INSERT OR REPLACE" if replace else "INSERT"
    db.execute(f"{verb} INTO [{table}] ({cols}) VALUES ({marks})", list(row.values()))


class Store:
    """The cloud's history; safe to share between threads of one process and between processes."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock = threading.RLock()
        self.db = open_db(self.path, migrations, StoreError, "history database")

    def close(self) -> None:
        with self._lock:
            self.db.conn.close()

    @contextmanager
    def tx(self) -> Iterator[Database]:
        """An immediate (write-locked) transaction: read-modify-write without lost updates."""
        with self._lock:
            try:
                self.db.execute("BEGIN IMMEDIATE")
            except sqlite3.Error as exc:
                raise StoreError(f"history database busy or read-only: {exc}") from None
            try:
                yield self.db
            except BaseException:
                self.db.execute("ROLLBACK")
                raise
            else:
                self.db.execute("COMMIT")

    def integrity_ok(self) -> bool:
        with self._lock:
            return self.db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"

    # --- history epoch --------------------------------------------------------------------
    def epoch(self) -> int:
        """The history epoch recommendations are signed with (unix us when it began)."""
        with self._lock:
            return int(self.db.execute("select value from meta where key = 'epoch'").fetchone()[0])

    def new_epoch(self) -> int:
        """Start a new epoch (now, and always above the current one); returns it. Agents then
        accept the next recommendation whatever its seq (after restoring an older backup)."""
        with self.tx() as db:
            old = int(db.execute("select value from meta where key = 'epoch'").fetchone()[0])
            new = max(now_us(), old + 1)
            db.execute("update meta set value = ? where key = 'epoch'", [str(new)])
            return new

    # --- machines ---------------------------------------------------------------------------
    def seen(self, machine_id: str, *, alive: bool = True, name: str = "", info: dict | None = None) -> None:
        now = time.time()
        with self.tx() as db:
            row = db.execute("select first_seen, name, info from machines where machine_id = ?",
                             [machine_id]).fetchone()
            first = row[0] if row else now
            _put(db, "machines", replace=True, row={"machine_id": machine_id, "name": name or (row[1] if row else ""),
                                   "first_seen": first, "last_seen": now, "alive": int(alive),
                                   "info": _j(info) if info is not None else (row[2] if row else "{}")},
                                  )

    def machine_ids(self) -> list[str]:
        """Every machine the history knows of: seen, or with captures."""
        with self._lock:
            rows = self.db.execute("SELECT machine_id FROM machines UNION "
                                   "SELECT DISTINCT machine_id FROM captures").fetchall()
        return sorted(r[0] for r in rows)

    def machines(self) -> list[dict]:
        with self._lock:
            return [dict(r, info=json.loads(r["info"] or "{}"))
                    for r in self.db["machines"].rows_where(order_by="machine_id")]

    # --- captures ---------------------------------------------------------------------------
    def add_capture(self, capture_id: str, machine_id: str, axis: str, loops: list[str], sha256: str,
                    path: str, nbytes: int, aborted: bool, meta: dict) -> bool:
        """Record a stored capture; False (and nothing written) if it is already there."""
        with self.tx() as db:
            if db.execute("select 1 from captures where capture_id = ?", [capture_id]).fetchone():
                return False
            _put(db, "captures", row={"capture_id": capture_id, "machine_id": machine_id, "axis": axis,
                                   "loops": _j(loops), "sha256": sha256, "path": path,
                                   "bytes": nbytes, "aborted": int(aborted),
                                   "received_at": time.time(), "meta": _j(meta)})
            return True

    def has_capture(self, capture_id: str) -> dict | None:
        with self._lock:
            rows = list(self.db["captures"].rows_where("capture_id = ?", [capture_id]))
        return self._capture(rows[0]) if rows else None

    def captures(self, machine_id: str, axis: str | None = None) -> list[dict]:
        where, args = "machine_id = ?", [machine_id]
        if axis:
            where, args = where + " and axis = ?", args + [axis]
        with self._lock:
            return [self._capture(r) for r in
                    self.db["captures"].rows_where(where, args, order_by="received_at")]

    @staticmethod
    def _capture(r: dict) -> dict:
        return dict(r, loops=json.loads(r["loops"]), meta=json.loads(r["meta"]), aborted=bool(r["aborted"]))

    # --- models -----------------------------------------------------------------------------
    def add_model(self, machine_id: str, axis: str, capture_ids: list[str], model: dict,
                  drift: dict | None = None) -> int:
        with self.tx() as db:
            _put(db, "models", row={"machine_id": machine_id, "axis": axis, "created_at": time.time(),
                                 "capture_ids": _j(capture_ids), "model": _j(model),
                                 "drift": _j(drift or {})})
            return int(db.execute("select last_insert_rowid()").fetchone()[0])

    def models(self, machine_id: str, axis: str | None = None) -> list[dict]:
        where, args = "machine_id = ?", [machine_id]
        if axis:
            where, args = where + " and axis = ?", args + [axis]
        with self._lock:
            rows = self.db["models"].rows_where(where, args, order_by="model_id")
            return [dict(r, capture_ids=json.loads(r["capture_ids"]), model=json.loads(r["model"]),
                         drift=json.loads(r["drift"])) for r in rows]

    def latest_models(self, machine_id: str) -> dict[str, dict]:
        """The newest model of each axis."""
        out: dict[str, dict] = {}
        for m in self.models(machine_id):
            out[m["axis"]] = m
        return out

    # --- recommendations --------------------------------------------------------------------
    def add_recommendation(self, rec_id: str, machine_id: str, bw_hz: float | None, payload: dict,
                           status: str = "published", *, group: list[str] | None = None,
                           model_ids: list | None = None, design: dict | None = None) -> int | None:
        """Store a recommendation under the machine's next seq; returns that seq.

        ``payload`` is the wire message; ``design`` the tuner's result it was built from,
        ``group`` and ``model_ids`` the sync group and the models it was tuned from (columns of
        their own, not inside the message). The seq (``max(seq) + 1`` of the machine) is
        allocated in the write transaction that inserts the row and is written into the stored
        payload's ``seq``, so two overlapping tunes (two workers, two cloud processes) never share
        one; the caller builds the message it publishes with the returned seq. None, and nothing
        written, if ``rec_id`` is stored already or a recommendation of this machine was tuned
        for the same group from the same models (one group tuned twice at once).
        """
        g, ids = _compact(group), _compact(model_ids)
        with self.tx() as db:
            if db.execute("select 1 from recommendations where rec_id = ?", [rec_id]).fetchone():
                return None
            if g is not None and ids is not None and db.execute(
                    "select 1 from recommendations where machine_id = ? and group_axes = ? and "
                    "model_ids = ?", [machine_id, g, ids]).fetchone():
                return None
            seq = int(db.execute("select coalesce(max(seq), 0) + 1 from recommendations "
                                 "where machine_id = ?", [machine_id]).fetchone()[0])
            _put(db, "recommendations", row={"rec_id": rec_id, "machine_id": machine_id,
                                          "created_at": time.time(), "status": status,
                                          "bw_hz": bw_hz, "payload": _j({**payload, "seq": seq}),
                                          "seq": seq, "group_axes": g, "model_ids": ids,
                                          "design": _j(design) if design is not None else None})
            return seq

    def tuned_from(self, machine_id: str, group: list[str]) -> list | None:
        """The model ids the newest recommendation of this sync group was tuned from (None if the
        group has none); reads one row, not every stored design."""
        with self._lock:
            row = self.db.execute("select model_ids from recommendations where machine_id = ? and "
                                  "group_axes = ? order by created_at desc, seq desc limit 1",
                                  [machine_id, _compact(group)]).fetchone()
        return json.loads(row[0]) if row and row[0] is not None else None

    def set_recommendation_status(self, rec_id: str, status: str) -> None:
        with self.tx() as db:
            db.execute("update recommendations set status = ? where rec_id = ?", [status, rec_id])

    def recommendations(self, machine_id: str) -> list[dict]:
        with self._lock:
            rows = self.db["recommendations"].rows_where("machine_id = ?", [machine_id],
                                                         order_by="created_at, seq")
            return [_recommendation(r) for r in rows]

    # --- changes reported by agents ---------------------------------------------------------
    def add_change(self, change: dict) -> bool:
        """Record an agent's audit entry (apply, refuse, rollback); idempotent by change_id."""
        row = {k: change.get(k) for k in ("change_id", "machine_id", "axis", "rec_id", "action",
                                          "reason", "at")}
        row["before"], row["after"] = _j(change.get("before")), _j(change.get("after"))
        with self.tx() as db:
            if db.execute("select 1 from changes where change_id = ?", [row["change_id"]]).fetchone():
                return False
            _put(db, "changes", row=row)
            if row["rec_id"] and row["action"] in ("applied", "refused", "rolled_back", "pending"):
                db.execute("update recommendations set status = ? where rec_id = ?",
                           [row["action"], row["rec_id"]])
            return True

    def changes(self, machine_id: str) -> list[dict]:
        with self._lock:
            rows = self.db["changes"].rows_where("machine_id = ?", [machine_id], order_by="at")
            return [dict(r, before=json.loads(r["before"]), after=json.loads(r["after"])) for r in rows]

    # --- refusals ---------------------------------------------------------------------------
    def add_refusal(self, machine_id: str, axis: str, item_id: str, reason: str, message: str,
                    key_expr: str, key_id: str = "", what: str = "capture") -> int:
        """Record something refused on a machine's keys (a capture: unsigned, forged, another
        machine's key); shown by ``history``."""
        with self.tx() as db:
            _put(db, "refusals", row={"machine_id": machine_id, "axis": axis, "item_id": item_id,
                                      "what": what, "at": time.time(), "reason": reason,
                                      "message": message, "key_expr": key_expr, "key_id": key_id})
            return int(db.execute("select last_insert_rowid()").fetchone()[0])

    def refusals(self, machine_id: str) -> list[dict]:
        with self._lock:
            return list(self.db["refusals"].rows_where("machine_id = ?", [machine_id], order_by="at"))

    # --- monitoring summaries ---------------------------------------------------------------
    def add_monitoring(self, machine_id: str, axis: str, t0: float, t1: float, n: int,
                       fe_rms: float, fe_max: float, current_rms: float) -> None:
        with self.tx() as db:
            _put(db, "monitoring", replace=True, row={"machine_id": machine_id, "axis": axis, "t0": t0, "t1": t1,
                                     "n": n, "fe_rms": fe_rms, "fe_max": fe_max,
                                     "current_rms": current_rms})

    def add_monitoring_many(self, rows: list[tuple]) -> int:
        """Many summaries (machine, axis, t0, t1, n, fe_rms, fe_max, current_rms) in one transaction."""
        with self.tx() as db:
            for r in rows:
                db.execute("INSERT OR REPLACE INTO monitoring (machine_id, axis, t0, t1, n, fe_rms,"
                           " fe_max, current_rms) VALUES (?, ?, ?, ?, ?, ?, ?, ?)", list(r))
        return len(rows)

    # --- jobs (crash-safe work queue) -------------------------------------------------------
    def job(self, job_id: str, kind: str, machine_id: str, state: str, detail: dict | None = None) -> None:
        now = time.time()
        with self.tx() as db:
            row = db.execute("select created_at from jobs where job_id = ?", [job_id]).fetchone()
            _put(db, "jobs", replace=True, row={"job_id": job_id, "kind": kind, "machine_id": machine_id,
                               "state": state, "created_at": row[0] if row else now,
                               "updated_at": now, "detail": _j(detail or {})})

    def open_jobs(self) -> list[dict]:
        with self._lock:
            rows = self.db["jobs"].rows_where("state in ('queued', 'running')", order_by="created_at")
            return [dict(r, detail=json.loads(r["detail"])) for r in rows]

    def history(self, machine_id: str) -> list[dict]:
        """Captures, models, recommendations, changes and refusals of a machine in time order.

        One event per capture. The agent also reports every capture it takes (audit action
        ``capture``, or ``aborted``, with the reason "<capture id> <loops>[: why]"); that report
        is not a second capture: it is left out once the file has arrived, and until then it
        stands for the capture (``detail.received`` false: there is no file to link to yet).
        """
        caps = self.captures(machine_id)
        stored = {c["capture_id"] for c in caps}
        ev = [{"at": c["received_at"], "kind": "capture", "axis": c["axis"], "id": c["capture_id"],
               "detail": {"loops": c["loops"], "aborted": c["aborted"], "received": True,
                          **({"reason": c["meta"].get("reason") or ""} if c["aborted"] else {})}}
              for c in caps]
        ev += [{"at": m["created_at"], "kind": "model", "axis": m["axis"], "id": str(m["model_id"]),
                "detail": {"drift": m["drift"]}} for m in self.models(machine_id)]
        ev += [{"at": r["created_at"], "kind": "recommendation", "axis": None, "id": r["rec_id"],
                "detail": {"status": r["status"], "bw_hz": r["bw_hz"]}} for r in self.recommendations(machine_id)]
        ev += [{"at": r["at"], "kind": f"{r['what']}_refused", "axis": r["axis"] or None,
                "id": r["item_id"], "detail": {
                    "reason": f"{r['reason']}: {r['message']} (signed by "
                              f"{r['key_id'] or 'no key'}, on {r['key_expr']})",
                    "code": r["reason"], "key_id": r["key_id"], "key_expr": r["key_expr"]}}
               for r in self.refusals(machine_id)]
        reported: set[str] = set()
        for c in self.changes(machine_id):
            cap = _CAPTURE_REPORT.fullmatch(c["reason"] or "") if c["action"] in ("capture", "aborted") else None
            if cap is not None:
                cid = cap["cid"]
                if cid not in stored and cid not in reported:
                    reported.add(cid)
                    ev.append({"at": c["at"], "kind": "capture", "axis": c["axis"], "id": cid,
                               "detail": {"loops": cap["loops"].split(","),
                                          "aborted": c["action"] == "aborted", "received": False,
                                          **({"reason": cap["why"]} if cap["why"] else {})}})
                continue
            ev.append({"at": c["at"], "kind": c["action"], "axis": c["axis"], "id": c["change_id"],
                       "detail": {"rec_id": c["rec_id"], "before": c["before"], "after": c["after"],
                                  "reason": c["reason"]}})
        return sorted(ev, key=lambda e: e["at"] or 0.0)


# The agent's audit reason for a capture it took (agent/handlers.py): "<capture id> <loops>",
# then ": <why>" if it was aborted.
_CAPTURE_REPORT = re.compile(r"(?P<cid>[A-Za-z0-9_-]+) (?P<loops>(?:velocity|position)"
                             r"(?:,(?:velocity|position))*)(?:: (?P<why>.*))?", re.S)
