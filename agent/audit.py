"""The agent's audit log: an append-only local SQLite record of everything done to the machine.

Each entry is written (and committed) *before* it is published, so a lost network never loses
history; an outbox table remembers which entries the cloud has not confirmed yet. UPDATE and
DELETE on entries are refused by triggers, so the log cannot be rewritten by accident.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import get_args

from sqlite_utils import Database, Migrations

from machdr.shared.errors import MachdrError
from machdr.shared.recommendation import Action
from machdr.shared.sqlitedb import open_db

migrations = Migrations("machdr.agent.audit")


class AuditError(MachdrError, RuntimeError):
    """The audit log cannot be opened or written; nothing is changed on the machine then."""

    hint = "check the agent's state directory (permissions, free space)"


@migrations()
def m001_entries(db: Database) -> None:
    db["entries"].create({"seq": int, "change_id": str, "at": float, "machine_id": str, "axis": str,
                          "action": str, "rec_id": str, "before": str, "after": str,
                          "reason": str}, pk="seq")
    db["entries"].create_index(["change_id"], unique=True)
    db["outbox"].create({"change_id": str}, pk="change_id")
    db.execute("CREATE TRIGGER entries_no_update BEFORE UPDATE ON entries "
               "BEGIN SELECT RAISE(ABORT, 'audit log is append-only'); END")
    db.execute("CREATE TRIGGER entries_no_delete BEFORE DELETE ON entries "
               "BEGIN SELECT RAISE(ABORT, 'audit log is append-only'); END")


@dataclass(frozen=True)
class Entry:
    """One audit entry (gains as {"kpp","kvp","kvi"} dicts)."""

    seq: int
    change_id: str
    at: float
    machine_id: str
    axis: str | None
    action: Action
    rec_id: str | None
    before: dict | None
    after: dict | None
    reason: str

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class AuditLog:
    """Append-only log; thread-safe within the agent process."""

    def __init__(self, path: str | Path, machine_id: str):
        self.path, self.machine_id = Path(path), machine_id
        self._lock = threading.Lock()
        self.db = open_db(self.path, migrations, AuditError, "audit log")

    def close(self) -> None:
        with self._lock:
            self.db.conn.close()

    def append(self, action: Action, *, axis: str | None = None, rec_id: str | None = None,
               before: dict | None = None, after: dict | None = None, reason: str = "",
               change_id: str | None = None) -> Entry:
        """Write one entry durably (and queue it for publishing); returns it."""
        if action not in get_args(Action):
            raise ValueError(f"unknown audit action {action!r}")
        cid = change_id or uuid.uuid4().hex
        row = [cid, time.time(), self.machine_id, axis, action, rec_id,
               json.dumps(before), json.dumps(after), reason]
        with self._lock:
            try:
                self.db.execute("BEGIN IMMEDIATE")
                cur = self.db.execute(
                    "INSERT INTO entries (change_id, at, machine_id, axis, action, rec_id, before,"
                    " after, reason) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)", row)
                self.db.execute("INSERT INTO outbox (change_id) VALUES (?)", [cid])
                self.db.execute("COMMIT")
            except sqlite3.Error as exc:
                if self.db.conn.in_transaction:
                    self.db.execute("ROLLBACK")
                raise AuditError(f"cannot write audit log {self.path}: {exc}") from None
        return Entry(cur.lastrowid, cid, row[1], self.machine_id, axis, action, rec_id, before,
                     after, reason)

    def entries(self, *, axis: str | None = None, action: Action | None = None,
                limit: int | None = None) -> list[Entry]:
        where, args = [], []
        if axis:
            where.append("axis = ?"), args.append(axis)
        if action:
            where.append("action = ?"), args.append(action)
        sql = "SELECT * FROM entries" + (" WHERE " + " AND ".join(where) if where else "")
        sql += " ORDER BY seq" + (f" DESC LIMIT {int(limit)}" if limit else "")
        with self._lock:
            rows = self.db.execute(sql, args).fetchall()
        out = [Entry(r[0], r[1], r[2], r[3], r[4], r[5], r[6], json.loads(r[7]), json.loads(r[8]), r[9])
               for r in rows]
        return sorted(out, key=lambda e: e.seq)

    def get(self, change_id: str) -> Entry | None:
        with self._lock:
            r = self.db.execute("SELECT * FROM entries WHERE change_id = ?", [change_id]).fetchone()
        if r is None:
            return None
        return Entry(r[0], r[1], r[2], r[3], r[4], r[5], r[6], json.loads(r[7]), json.loads(r[8]), r[9])

    def unpublished(self) -> list[Entry]:
        with self._lock:
            ids = [r[0] for r in self.db.execute("SELECT change_id FROM outbox").fetchall()]
        return [e for e in (self.get(i) for i in ids) if e is not None]

    def mark_published(self, change_id: str) -> None:
        with self._lock:
            self.db.execute("DELETE FROM outbox WHERE change_id = ?", [change_id])
