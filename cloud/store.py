"""Cloud history: one interface, two backends (SQLite file, the default; PostgreSQL by URL).

Tables: machines, captures, models, recommendations, changes (as reported back by agents),
monitoring summaries, refusals (captures refused by ingest), jobs (the work queue) and meta (the
history epoch). SQLite: versioned migrations m001.. (cloud/migrations.py), WAL, every
read-modify-write inside ``BEGIN IMMEDIATE`` (one writer at a time: ``../shared/notes/stack.md``
§4). PostgreSQL: the same schema from cloud/store_pg.py's migrations; the same SQL, a
per-machine advisory lock where SQLite's single writer already serialises (seq allocation), and
``FOR UPDATE SKIP LOCKED`` to claim jobs. Capture files stay files (under the shared data dir);
the database holds their rows.
"""

from __future__ import annotations

import json
import os
import re
import socket
import sqlite3
import threading
import time
import zlib
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator


from machdr.shared.errors import MachdrError
from machdr.shared.sqlitedb import open_db

from . import store_pg
from .migrations import migrations, now_us, plan_id_of

class StoreError(MachdrError, RuntimeError):
    """The history database cannot be opened or written."""

    hint = "check that the data directory is writable and not full; `machdr-cloud run --help`"


class JobLost(StoreError):
    """A job's lease was lost (another worker holds it now): its effect was not committed."""

    hint = "raise [store] lease_s if jobs outlive it while their worker is alive"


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


def _cols(row: dict) -> tuple[str, str]:
    return ", ".join(f'"{k}"' for k in row), ", ".join("?" for _ in row)


def _put(db, table: str, row: dict, returning: str | None = None):
    """INSERT inside our own transaction (sqlite-utils' writes would commit it early)."""
    cols, marks = _cols(row)
    ret = f" RETURNING {returning}" if returning else ""
    return db.execute(f'INSERT INTO {table} ({cols}) VALUES ({marks}){ret}', list(row.values()))


def _upsert(db, table: str, row: dict, key: tuple[str, ...], keep: tuple[str, ...] = ()) -> None:
    """INSERT, or UPDATE every column but ``key`` and ``keep`` (SQLite >= 3.24 and PostgreSQL)."""
    cols, marks = _cols(row)
    sets = ", ".join(f'"{k}" = excluded."{k}"' for k in row if k not in key + keep)
    db.execute(f'INSERT INTO {table} ({cols}) VALUES ({marks}) ON CONFLICT '
               f'({", ".join(key)}) DO UPDATE SET {sets}', list(row.values()))


def _dicts(cur) -> list[dict]:
    names = [d[0] for d in cur.description] if cur.description else []
    return [dict(zip(names, r)) for r in cur.fetchall()]


def claimer(role: str) -> str:
    """Who holds a job: ``host:pid:role``."""
    return f"{socket.gethostname()}:{os.getpid()}:{role}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Store:
    """The cloud's history; safe to share between threads of one process and between processes.

    ``Store(path)``: the SQLite file (created with its folder); ``Store("postgresql://...")``:
    a PostgreSQL database (its migrations applied). ``lease_s``: how long a claimed job is held
    without a renewal before another worker may take it.
    """

    def __init__(self, where: str | Path, *, lease_s: float = 30.0):
        self.lease_s = float(lease_s)
        self._lock = threading.RLock()
        self.url = str(where) if store_pg.is_url(where) else None
        if self.url:
            self.path = None
            self.db = store_pg.connect(self.url, StoreError)
        else:
            self.path = Path(where)
            self.db = open_db(self.path, migrations, StoreError, "history database")

    @property
    def backend(self) -> str:
        return "postgresql" if self.url else "sqlite"

    def where(self) -> str:
        """The database for log lines (a URL without its password, or the file)."""
        return store_pg.redact(self.url) if self.url else str(self.path)

    def migrations_applied(self) -> list[str]:
        with self._lock:
            if self.url:
                return store_pg.applied(self.db)
            return [m.name for m in migrations.applied(self.db)]

    def close(self) -> None:
        with self._lock:
            self.db.conn.close()

    @contextmanager
    def tx(self) -> Iterator:
        """A write transaction: read-modify-write without lost updates (SQLite: ``BEGIN
        IMMEDIATE``, the single writer; PostgreSQL: ``BEGIN``, read committed, with row and
        advisory locks where a read decides a write)."""
        with self._lock:
            try:
                if self.url:
                    self.db.ensure()
                self.db.execute("BEGIN" if self.url else "BEGIN IMMEDIATE")
            except sqlite3.Error as exc:
                raise StoreError(f"history database busy or read-only: {exc}") from None
            except Exception as exc:
                raise StoreError(f"history database unavailable: {exc}") from None
            try:
                yield self.db
            except BaseException:
                self.db.execute("ROLLBACK")
                raise
            else:
                self.db.execute("COMMIT")

    def _read(self, sql: str, args):
        try:
            if self.url:
                self.db.ensure()
            return self.db.execute(sql, list(args))
        except (sqlite3.Error, StoreError):
            raise
        except Exception as exc:   # psycopg's errors: the server is down or unreachable
            if self.url is None:
                raise
            raise StoreError(f"history database {self.where()} unavailable: {exc}") from None

    def _rows(self, sql: str, args=()) -> list[dict]:
        with self._lock:
            return _dicts(self._read(sql, args))

    def _one(self, sql: str, args=()):
        with self._lock:
            return self._read(sql, args).fetchone()

    def _lock_machine(self, db, machine_id: str) -> None:
        """Serialise writers of one machine where a read decides the write (seq allocation):
        SQLite's immediate transaction already does; PostgreSQL takes a transaction advisory
        lock on the machine."""
        if self.url:
            db.execute("SELECT pg_advisory_xact_lock(?)", [zlib.crc32(machine_id.encode())])

    @contextmanager
    def publish_lock(self, machine_id: str) -> Iterator[None]:
        """Held from storing a recommendation to publishing it, across processes, so that seq
        n+1 never reaches the agent before n (PostgreSQL: a session advisory lock; SQLite: one
        process writes at a time, its in-process lock is the caller's)."""
        if not self.url:
            yield
            return
        key = zlib.crc32(b"publish:" + machine_id.encode())
        with self._lock:
            self.db.execute("SELECT pg_advisory_lock(?)", [key])
            try:
                yield
            finally:
                self.db.execute("SELECT pg_advisory_unlock(?)", [key])

    def integrity_ok(self) -> bool:
        if self.url:
            return self._one("SELECT 1")[0] == 1
        return self._one("PRAGMA integrity_check")[0] == "ok"

    # --- history epoch --------------------------------------------------------------------
    def epoch(self) -> int:
        """The history epoch recommendations are signed with (unix us when it began)."""
        return int(self._one("select value from meta where key = 'epoch'")[0])

    def new_epoch(self) -> int:
        """Start a new epoch (now, and always above the current one); returns it. Agents then
        accept the next recommendation whatever its seq (after restoring an older backup)."""
        with self.tx() as db:
            old = int(db.execute("select value from meta where key = 'epoch' for update"
                                 if self.url else "select value from meta where key = 'epoch'").fetchone()[0])
            new = max(now_us(), old + 1)
            db.execute("update meta set value = ? where key = 'epoch'", [str(new)])
            return new

    # --- machines ---------------------------------------------------------------------------
    def seen(self, machine_id: str, *, alive: bool = True, name: str = "", info: dict | None = None) -> None:
        with self.tx() as db:
            self._seen(db, machine_id, alive, name, info, time.time())

    @staticmethod
    def _seen(db, machine_id: str, alive: bool, name: str, info: dict | None, now: float) -> None:
        # one statement: first_seen kept, name and info kept unless given
        db.execute("INSERT INTO machines (machine_id, name, first_seen, last_seen, alive, info) "
                   "VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (machine_id) DO UPDATE SET "
                   "last_seen = excluded.last_seen, alive = excluded.alive, "
                   "name = CASE WHEN excluded.name <> '' THEN excluded.name ELSE machines.name END, "
                   "info = CASE WHEN ? THEN excluded.info ELSE machines.info END",
                   [machine_id, name, now, now, int(alive), _j(info) if info is not None else "{}",
                    info is not None])

    def machine_ids(self) -> list[str]:
        """Every machine the history knows of: seen, or with captures."""
        rows = self._rows("SELECT machine_id FROM machines UNION SELECT DISTINCT machine_id FROM captures")
        return sorted(r["machine_id"] for r in rows)

    def machines(self) -> list[dict]:
        return [dict(r, info=json.loads(r["info"] or "{}"))
                for r in self._rows("SELECT * FROM machines ORDER BY machine_id")]

    # --- captures ---------------------------------------------------------------------------
    def add_capture(self, capture_id: str, machine_id: str, axis: str, loops: list[str], sha256: str,
                    path: str, nbytes: int, aborted: bool, meta: dict, *, seen: bool = False,
                    job: dict | None = None) -> bool:
        """Record a stored capture; False (and nothing written) if it is already there.

        In the same transaction (one commit per capture, and no capture without its job after a
        crash): with ``seen`` the machine is marked seen and alive; ``job`` (job_id, kind,
        detail, claim: as :meth:`add_job`) queues the job that identifies it.
        """
        now = time.time()
        row = {"capture_id": capture_id, "machine_id": machine_id, "axis": axis,
               "loops": _j(loops), "sha256": sha256, "path": path, "bytes": nbytes,
               "aborted": int(aborted), "received_at": now, "meta": _j(meta),
               "plan_id": plan_id_of(meta)}
        cols, marks = _cols(row)
        with self.tx() as db:
            if db.execute(f"INSERT INTO captures ({cols}) VALUES ({marks}) ON CONFLICT "
                          "(capture_id) DO NOTHING RETURNING capture_id",
                          list(row.values())).fetchone() is None:
                return False
            if seen:
                self._seen(db, machine_id, True, "", None, now)
            if job is not None:
                self._add_job(db, machine_id=machine_id, now=now, **job)
            return True

    def has_capture(self, capture_id: str) -> dict | None:
        rows = self._rows("SELECT * FROM captures WHERE capture_id = ?", [capture_id])
        return self._capture(rows[0]) if rows else None

    def captures(self, machine_id: str, axis: str | None = None, *,
                 plan_id: str | None = None) -> list[dict]:
        """The stored captures of a machine (of ``axis``; of the capture plan ``plan_id``),
        oldest first."""
        where, args = "machine_id = ?", [machine_id]
        if axis:
            where, args = where + " and axis = ?", args + [axis]
        if plan_id:
            where, args = where + " and plan_id = ?", args + [plan_id]
        return [self._capture(r) for r in
                self._rows(f"SELECT * FROM captures WHERE {where} ORDER BY received_at", args)]

    @staticmethod
    def _capture(r: dict) -> dict:
        return dict(r, loops=json.loads(r["loops"]), meta=json.loads(r["meta"]), aborted=bool(r["aborted"]))

    # --- models -----------------------------------------------------------------------------
    def add_model(self, machine_id: str, axis: str, capture_ids: list[str], model: dict,
                  drift: dict | None = None, *, job: tuple[str, str] | None = None,
                  done: bool = False) -> int:
        """Store a model; returns its id. One model per input set: the id of the stored one if
        these captures were modelled already (two workers identifying the same axis).

        ``job`` (job id, claimer): written only while that claim holds (else :class:`JobLost`
        and nothing written); with ``done`` the job is marked done in the same transaction.
        """
        ids = _j(capture_ids)
        with self.tx() as db:
            self._lock_machine(db, machine_id)
            self._fence(db, job, done)
            row = db.execute("select model_id from models where machine_id = ? and axis = ? and "
                             "capture_ids = ? order by model_id limit 1", [machine_id, axis, ids]).fetchone()
            if row is not None:
                return int(row[0])
            return int(_put(db, "models", {"machine_id": machine_id, "axis": axis,
                                           "created_at": time.time(), "capture_ids": ids,
                                           "model": _j(model), "drift": _j(drift or {})},
                            returning="model_id").fetchone()[0])

    def models(self, machine_id: str, axis: str | None = None) -> list[dict]:
        where, args = "machine_id = ?", [machine_id]
        if axis:
            where, args = where + " and axis = ?", args + [axis]
        rows = self._rows(f"SELECT * FROM models WHERE {where} ORDER BY model_id", args)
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
                           model_ids: list | None = None, design: dict | None = None,
                           job: tuple[str, str] | None = None) -> int | None:
        """Store a recommendation under the machine's next seq; returns that seq.

        ``payload`` is the wire message; ``design`` the tuner's result it was built from,
        ``group`` and ``model_ids`` the sync group and the models it was tuned from (columns of
        their own, not inside the message). The seq (``max(seq) + 1`` of the machine) is
        allocated in the write transaction that inserts the row (on PostgreSQL under the
        machine's advisory lock) and is written into the stored payload's ``seq``, so two
        overlapping tunes (two workers, two cloud processes) never share one; the caller builds
        the message it publishes with the returned seq. None, and nothing written, if ``rec_id``
        is stored already or a recommendation of this machine was tuned for the same group from
        the same models (one group tuned twice at once). ``job`` (job id, claimer): the job is
        marked done in the same transaction, and nothing is written if its claim was lost
        (:class:`JobLost`).
        """
        g, ids = _compact(group), _compact(model_ids)
        with self.tx() as db:
            self._lock_machine(db, machine_id)
            self._fence(db, job, True)
            if db.execute("select 1 from recommendations where rec_id = ?", [rec_id]).fetchone():
                return None
            if g is not None and ids is not None and db.execute(
                    "select 1 from recommendations where machine_id = ? and group_axes = ? and "
                    "model_ids = ?", [machine_id, g, ids]).fetchone():
                return None
            seq = int(db.execute("select coalesce(max(seq), 0) + 1 from recommendations "
                                 "where machine_id = ?", [machine_id]).fetchone()[0])
            _put(db, "recommendations", {"rec_id": rec_id, "machine_id": machine_id,
                                         "created_at": time.time(), "status": status,
                                         "bw_hz": bw_hz, "payload": _j({**payload, "seq": seq}),
                                         "seq": seq, "group_axes": g, "model_ids": ids,
                                         "design": _j(design) if design is not None else None})
            return seq

    def tuned_from(self, machine_id: str, group: list[str]) -> list | None:
        """The model ids the newest recommendation of this sync group was tuned from (None if the
        group has none); reads one row, not every stored design."""
        row = self._one("select model_ids from recommendations where machine_id = ? and "
                        "group_axes = ? order by created_at desc, seq desc limit 1",
                        [machine_id, _compact(group)])
        return json.loads(row[0]) if row and row[0] is not None else None

    def set_recommendation_status(self, rec_id: str, status: str) -> None:
        with self.tx() as db:
            db.execute("update recommendations set status = ? where rec_id = ?", [status, rec_id])

    def recommendations(self, machine_id: str) -> list[dict]:
        rows = self._rows("SELECT * FROM recommendations WHERE machine_id = ? ORDER BY created_at, seq",
                          [machine_id])
        return [_recommendation(r) for r in rows]

    # --- changes reported by agents ---------------------------------------------------------
    def add_change(self, change: dict) -> bool:
        """Record an agent's audit entry (apply, refuse, rollback); idempotent by change_id."""
        row = {k: change.get(k) for k in ("change_id", "machine_id", "axis", "rec_id", "action",
                                          "reason", "at")}
        row["before"], row["after"] = _j(change.get("before")), _j(change.get("after"))
        cols, marks = _cols(row)
        with self.tx() as db:
            if db.execute(f"INSERT INTO changes ({cols}) VALUES ({marks}) ON CONFLICT (change_id) "
                          "DO NOTHING RETURNING change_id", list(row.values())).fetchone() is None:
                return False
            if row["rec_id"] and row["action"] in ("applied", "refused", "rolled_back", "pending"):
                db.execute("update recommendations set status = ? where rec_id = ?",
                           [row["action"], row["rec_id"]])
            return True

    def changes(self, machine_id: str) -> list[dict]:
        rows = self._rows('SELECT * FROM changes WHERE machine_id = ? ORDER BY "at"', [machine_id])
        return [dict(r, before=json.loads(r["before"]), after=json.loads(r["after"])) for r in rows]

    # --- refusals ---------------------------------------------------------------------------
    def add_refusal(self, machine_id: str, axis: str, item_id: str, reason: str, message: str,
                    key_expr: str, key_id: str = "", what: str = "capture") -> int:
        """Record something refused on a machine's keys (a capture: unsigned, forged, another
        machine's key); shown by ``history``."""
        with self.tx() as db:
            return int(_put(db, "refusals", {"machine_id": machine_id, "axis": axis, "item_id": item_id,
                                             "what": what, "at": time.time(), "reason": reason,
                                             "message": message, "key_expr": key_expr, "key_id": key_id},
                            returning="refusal_id").fetchone()[0])

    def refusals(self, machine_id: str) -> list[dict]:
        return self._rows('SELECT * FROM refusals WHERE machine_id = ? ORDER BY "at"', [machine_id])

    # --- monitoring summaries ---------------------------------------------------------------
    _MON = ("machine_id", "axis", "t0", "t1", "n", "fe_rms", "fe_max", "current_rms")

    def add_monitoring(self, machine_id: str, axis: str, t0: float, t1: float, n: int,
                       fe_rms: float, fe_max: float, current_rms: float) -> None:
        self.add_monitoring_many([(machine_id, axis, t0, t1, n, fe_rms, fe_max, current_rms)])

    def add_monitoring_many(self, rows: list[tuple]) -> int:
        """Many summaries (machine, axis, t0, t1, n, fe_rms, fe_max, current_rms) in one transaction."""
        with self.tx() as db:
            for r in rows:
                _upsert(db, "monitoring", dict(zip(self._MON, r)), key=("machine_id", "axis", "t0"))
        return len(rows)

    def monitoring(self, machine_id: str) -> list[dict]:
        """The stored monitoring summaries of a machine, oldest first."""
        return self._rows("SELECT * FROM monitoring WHERE machine_id = ? ORDER BY t0, axis", [machine_id])

    # --- jobs (crash-safe work queue, claimed with a lease) ---------------------------------
    def job(self, job_id: str, kind: str, machine_id: str, state: str, detail: dict | None = None) -> None:
        """Write a job's state (unclaimed): created, or updated keeping its created_at."""
        now = time.time()
        with self.tx() as db:
            _upsert(db, "jobs", {"job_id": job_id, "kind": kind, "machine_id": machine_id,
                                 "state": state, "created_at": now, "updated_at": now,
                                 "detail": _j(detail or {})}, key=("job_id",), keep=("created_at",))

    def add_job(self, job_id: str, kind: str, machine_id: str, detail: dict | None = None, *,
                claim: str | None = None) -> bool:
        """Queue a job (False, nothing written, if that id exists); with ``claim`` (a
        :func:`claimer`) it is queued already held by that process (which runs it next)."""
        with self.tx() as db:
            return self._add_job(db, job_id, kind, machine_id, detail, claim, time.time())

    def _add_job(self, db, job_id: str, kind: str, machine_id: str, detail: dict | None,
                 claim: str | None, now: float) -> bool:
        row = {"job_id": job_id, "kind": kind, "machine_id": machine_id,
               "state": "running" if claim else "queued", "created_at": now, "updated_at": now,
               "detail": _j(detail or {}), "claimed_by": claim,
               "lease_until": now + self.lease_s if claim else None, "attempts": 1 if claim else 0}
        cols, marks = _cols(row)
        return db.execute(f"INSERT INTO jobs ({cols}) VALUES ({marks}) ON CONFLICT (job_id) "
                          "DO NOTHING RETURNING job_id", list(row.values())).fetchone() is not None

    def claim_job(self, who: str, job_id: str | None = None) -> dict | None:
        """Take the oldest open job (or ``job_id``): queued, or running past its lease (its
        worker died or hung). PostgreSQL: ``SELECT ... FOR UPDATE SKIP LOCKED``, so concurrent
        workers take different jobs without waiting; SQLite: the immediate transaction is the
        single writer, stated. Returns the job (``attempts`` counts claims) or None."""
        now = time.time()
        where = "(state = 'queued' OR (state = 'running' AND (lease_until IS NULL OR lease_until < ?)))"
        args: list = [now]
        if job_id is not None:
            where, args = where + " AND job_id = ?", args + [job_id]
        lock = " FOR UPDATE SKIP LOCKED" if self.url else ""
        with self.tx() as db:
            row = db.execute(f"SELECT job_id FROM jobs WHERE {where} ORDER BY created_at LIMIT 1{lock}",
                             args).fetchone()
            if row is None:
                return None
            got = _dicts(db.execute("UPDATE jobs SET state = 'running', claimed_by = ?, lease_until = ?, "
                                    "updated_at = ?, attempts = coalesce(attempts, 0) + 1 "
                                    "WHERE job_id = ? RETURNING *", [who, now + self.lease_s, now, row[0]]))
        return dict(got[0], detail=json.loads(got[0]["detail"] or "{}"))

    def renew_jobs(self, who: str) -> int:
        """Extend the lease of every job ``who`` holds; returns how many it holds."""
        now = time.time()
        with self.tx() as db:
            return len(db.execute("UPDATE jobs SET lease_until = ? WHERE claimed_by = ? AND "
                                  "state = 'running' RETURNING job_id", [now + self.lease_s, who]).fetchall())

    def finish_job(self, job_id: str, who: str, state: str = "done", detail: dict | None = None) -> bool:
        """Mark a held job done or failed; False if ``who`` no longer holds it."""
        sets, args = "state = ?, updated_at = ?, lease_until = NULL", [state, time.time()]
        if detail is not None:
            sets, args = sets + ", detail = ?", args + [_j(detail)]
        with self.tx() as db:
            return db.execute(f"UPDATE jobs SET {sets} WHERE job_id = ? AND claimed_by = ? AND "
                              "state = 'running' RETURNING job_id", args + [job_id, who]).fetchone() is not None

    def release_dead(self, host: str | None = None) -> list[str]:
        """Re-queue the running jobs of processes on this host that no longer exist (a restart
        after SIGKILL resumes at once instead of after the lease); returns their ids. A job of
        this very pid is a previous incarnation's (the process just started)."""
        host = host or socket.gethostname()
        out = []
        for r in self._rows("SELECT job_id, claimed_by FROM jobs WHERE state = 'running'"):
            parts = (r["claimed_by"] or "").split(":")
            if len(parts) == 3 and parts[0] == host and parts[1].isdigit():
                pid = int(parts[1])
                if pid == os.getpid() or not _pid_alive(pid):
                    out.append(r["job_id"])
        for jid in out:
            with self.tx() as db:
                db.execute("UPDATE jobs SET state = 'queued', lease_until = NULL WHERE job_id = ? "
                           "AND state = 'running'", [jid])
        return out

    def _fence(self, db, job: tuple[str, str] | None, done: bool) -> None:
        """Inside a write: the job must still be held by its claimer (else JobLost, rollback)."""
        if job is None:
            return
        sets = "state = 'done', lease_until = NULL, updated_at = ?" if done else "updated_at = ?"
        if db.execute(f"UPDATE jobs SET {sets} WHERE job_id = ? AND claimed_by = ? AND "
                      "state = 'running' RETURNING job_id", [time.time(), *job]).fetchone() is None:
            raise JobLost(f"job {job[0]} is no longer held by {job[1]}; its result is not stored")

    def open_jobs(self) -> list[dict]:
        rows = self._rows("SELECT * FROM jobs WHERE state in ('queued', 'running') ORDER BY created_at")
        return [dict(r, detail=json.loads(r["detail"])) for r in rows]

    def jobs(self) -> list[dict]:
        """Every job, oldest first (who holds it, until when)."""
        return [dict(r, detail=json.loads(r["detail"])) for r in
                self._rows("SELECT * FROM jobs ORDER BY created_at")]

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
