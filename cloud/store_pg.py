"""The history on PostgreSQL (psycopg 3): connection, versioned migrations, SQL dialect.

The schema is the SQLite history's after its last migration (cloud/store.py), created by the
``pg*`` migrations below, each recorded in ``machdr_migrations`` and applied under an advisory
lock, so processes of every role may start at once against an empty database.
"""

from __future__ import annotations

import re
import time

from machdr.shared.errors import MachdrError

MIGRATION_LOCK = 0x6D616368   # pg_advisory_lock key while migrating ("mach")
_ARG = re.compile(r"\?")


def _pg001_initial(cur) -> None:
    for sql in (
        "CREATE TABLE machines (machine_id TEXT PRIMARY KEY, name TEXT, first_seen DOUBLE PRECISION,"
        " last_seen DOUBLE PRECISION, alive INTEGER, info TEXT)",
        "CREATE TABLE captures (capture_id TEXT PRIMARY KEY, machine_id TEXT, axis TEXT, loops TEXT,"
        " sha256 TEXT, path TEXT, bytes BIGINT, aborted INTEGER, received_at DOUBLE PRECISION, meta TEXT)",
        "CREATE INDEX captures_machine_axis ON captures (machine_id, axis)",
        "CREATE TABLE models (model_id BIGSERIAL PRIMARY KEY, machine_id TEXT, axis TEXT,"
        " created_at DOUBLE PRECISION, capture_ids TEXT, model TEXT, drift TEXT)",
        "CREATE INDEX models_machine_axis ON models (machine_id, axis)",
        "CREATE TABLE recommendations (rec_id TEXT PRIMARY KEY, machine_id TEXT, created_at DOUBLE"
        " PRECISION, status TEXT, bw_hz DOUBLE PRECISION, payload TEXT, seq BIGINT, group_axes TEXT,"
        " model_ids TEXT, design TEXT)",
        "CREATE INDEX recommendations_machine ON recommendations (machine_id)",
        "CREATE UNIQUE INDEX recommendations_machine_seq ON recommendations (machine_id, seq)",
        "CREATE INDEX recommendations_group ON recommendations (machine_id, group_axes)",
        'CREATE TABLE changes (change_id TEXT PRIMARY KEY, machine_id TEXT, axis TEXT, rec_id TEXT,'
        ' action TEXT, "before" TEXT, "after" TEXT, reason TEXT, "at" DOUBLE PRECISION)',
        "CREATE INDEX changes_machine ON changes (machine_id)",
        "CREATE TABLE monitoring (machine_id TEXT, axis TEXT, t0 DOUBLE PRECISION, t1 DOUBLE PRECISION,"
        " n INTEGER, fe_rms DOUBLE PRECISION, fe_max DOUBLE PRECISION, current_rms DOUBLE PRECISION,"
        " PRIMARY KEY (machine_id, axis, t0))",
        "CREATE TABLE jobs (job_id TEXT PRIMARY KEY, kind TEXT, machine_id TEXT, state TEXT,"
        " created_at DOUBLE PRECISION, updated_at DOUBLE PRECISION, detail TEXT, claimed_by TEXT,"
        " lease_until DOUBLE PRECISION, attempts INTEGER DEFAULT 0)",
        "CREATE INDEX jobs_open ON jobs (state, created_at)",
        "CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT)",
        'CREATE TABLE refusals (refusal_id BIGSERIAL PRIMARY KEY, machine_id TEXT, axis TEXT,'
        ' item_id TEXT, what TEXT, "at" DOUBLE PRECISION, reason TEXT, message TEXT, key_expr TEXT,'
        ' key_id TEXT)',
        "CREATE INDEX refusals_machine ON refusals (machine_id)",
    ):
        cur.execute(sql)
    cur.execute("INSERT INTO meta (key, value) VALUES ('epoch', %s)", [str(time.time_ns() // 1000)])


def _pg002_capture_plan(cur) -> None:
    # as SQLite's m007_capture_plan: the capture plan a capture belongs to, indexed
    cur.execute("ALTER TABLE captures ADD COLUMN plan_id TEXT")
    cur.execute("UPDATE captures SET plan_id = (meta::json -> 'capture_plan') ->> 'plan_id'")
    cur.execute("CREATE INDEX captures_plan ON captures (machine_id, axis, plan_id)")


MIGRATIONS = [("pg001_initial", _pg001_initial), ("pg002_capture_plan", _pg002_capture_plan)]


class PgCursor:
    """A cursor over ``?`` placeholders (the SQL the store shares with SQLite)."""

    def __init__(self, cur):
        self._cur = cur

    @property
    def description(self):
        return self._cur.description

    def fetchone(self):
        return self._cur.fetchone() if self._cur.description else None

    def fetchall(self):
        return self._cur.fetchall() if self._cur.description else []


class PgDb:
    """What the store calls ``db`` on PostgreSQL: ``execute(sql, args)`` with ``?`` placeholders
    (translated to psycopg's ``%s``) on one autocommit connection; transactions are explicit."""

    def __init__(self, conn, url: str):
        self.conn, self.url = conn, url

    def ensure(self) -> None:
        """Reconnect if the server closed the connection (a restart, a failover): called only
        between transactions, never inside one (its statements would then autocommit)."""
        if self.conn.broken or self.conn.closed:
            import psycopg
            self.conn = psycopg.connect(self.url, autocommit=True, connect_timeout=10)

    def execute(self, sql: str, args=()) -> PgCursor:
        cur = self.conn.cursor()
        cur.execute(_ARG.sub("%s", sql.replace("%", "%%")), list(args))
        return PgCursor(cur)


def connect(url: str, error: type[MachdrError]) -> PgDb:
    """An autocommit connection to ``url`` with the migrations applied; ``error`` on failure."""
    import psycopg
    try:
        conn = psycopg.connect(url, autocommit=True, connect_timeout=10)
    except psycopg.Error as exc:
        raise error(f"cannot open history database {redact(url)}: {str(exc).strip().splitlines()[0]}") from None
    try:
        migrate(conn)
    except psycopg.Error as exc:
        conn.close()
        raise error(f"cannot migrate history database {redact(url)}: {exc}") from None
    return PgDb(conn, url)


def migrate(conn) -> list[str]:
    """Apply the migrations not yet recorded, each in its own transaction; returns those applied."""
    done: list[str] = []
    with conn.cursor() as cur:
        cur.execute("SELECT pg_advisory_lock(%s)", [MIGRATION_LOCK])
        try:
            cur.execute("CREATE TABLE IF NOT EXISTS machdr_migrations (name TEXT PRIMARY KEY,"
                        " applied_at DOUBLE PRECISION)")
            cur.execute("SELECT name FROM machdr_migrations")
            have = {r[0] for r in cur.fetchall()}
            for name, fn in MIGRATIONS:
                if name in have:
                    continue
                with conn.transaction():
                    fn(cur)
                    cur.execute("INSERT INTO machdr_migrations (name, applied_at) VALUES (%s, %s)",
                                [name, time.time()])
                done.append(name)
        finally:
            cur.execute("SELECT pg_advisory_unlock(%s)", [MIGRATION_LOCK])
    return done


def applied(db: PgDb) -> list[str]:
    return [r[0] for r in db.execute("SELECT name FROM machdr_migrations ORDER BY name").fetchall()]


def redact(url: str) -> str:
    """The URL without its password (for log lines and errors)."""
    return re.sub(r"(//[^:/@]+):[^@]*@", r"\1:***@", url)


def is_url(where) -> bool:
    return isinstance(where, str) and where.startswith(("postgresql://", "postgres://"))
