"""Opening a project SQLite database: WAL, autocommit (transactions are ours), migrations applied."""

from __future__ import annotations

import sqlite3
from pathlib import Path

from sqlite_utils import Database, Migrations


def open_db(path: Path, migrations: Migrations, error: type[Exception], what: str) -> Database:
    """The database at ``path`` (created with its folder), or ``error`` with one line."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        conn = sqlite3.connect(str(path), check_same_thread=False, timeout=10.0,
                               isolation_level=None)
        db = Database(conn)
        db.enable_wal()
        migrations.apply(db)
        return db
    except (sqlite3.Error, OSError) as exc:
        raise error(f"cannot open {what} {path}: {exc}") from None
