"""A throwaway PostgreSQL server for tests: Debian's initdb/pg_ctl on 127.0.0.1, as a non-root user.

``pg_server`` (session scope) starts one cluster in a temp dir (about 1-2 s) and stops it at the
end; ``pg_url`` gives each test a fresh empty database on it. Without the package the tests
skip, naming the install command. As root, initdb and pg_ctl (which refuse root) run as the
package's ``postgres`` user (else ``nobody``) via runuser, on a data dir that user owns.
"""

from __future__ import annotations

import itertools
import os
import pwd
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from bench._pg import _pg_bin
from tests.testkit import free_port

PG_BIN = _pg_bin()
INSTALL = "apt-get install -y postgresql"
_ids = itertools.count(1)


def _as_user() -> tuple[list[str], str | None]:
    """(command prefix, user name) to run the server's tools as a non-root user."""
    if os.geteuid() != 0:
        return [], None
    for name in ("postgres", "nobody"):
        try:
            pwd.getpwnam(name)
        except KeyError:
            continue
        return ["runuser", "-u", name, "--"], name
    pytest.skip("running as root and no non-root user (postgres, nobody) to run PostgreSQL as")


class PgServer:
    """A running cluster: ``url(db)``, ``create_db()``, ``stop()``."""

    def __init__(self, root: Path, port: int, prefix: list[str]):
        self.root, self.port, self.prefix = root, port, prefix
        self.data = root / "data"

    def url(self, db: str = "postgres") -> str:
        return f"postgresql://machdr@127.0.0.1:{self.port}/{db}"

    def create_db(self) -> str:
        import psycopg
        name = f"t{os.getpid()}_{next(_ids)}"
        with psycopg.connect(self.url(), autocommit=True) as c:
            c.execute(f"CREATE DATABASE {name}")
        return self.url(name)

    def stop(self) -> None:
        subprocess.run(self.prefix + [str(PG_BIN / "pg_ctl"), "-D", str(self.data), "-m", "immediate",
                                      "-w", "stop"], capture_output=True, timeout=30)
        shutil.rmtree(self.root, ignore_errors=True)


def start_server() -> PgServer:
    """initdb + pg_ctl start on a free loopback port (retried once if the port was taken)."""
    if not (PG_BIN / "initdb").exists():
        pytest.skip(f"PostgreSQL is not installed ({PG_BIN}/initdb missing): {INSTALL}")
    try:
        import psycopg  # noqa: F401
    except ImportError:
        pytest.skip("psycopg is not installed: make .venv")
    prefix, user = _as_user()
    root = Path(tempfile.mkdtemp(prefix="machdr-pg-"))
    if user:
        pw = pwd.getpwnam(user)
        os.chown(root, pw.pw_uid, pw.pw_gid)
    os.chmod(root, 0o700)
    data = root / "data"
    r = subprocess.run(prefix + [str(PG_BIN / "initdb"), "-D", str(data), "-U", "machdr",
                                 "--auth=trust", "-E", "UTF8", "--no-sync"],
                       capture_output=True, text=True, timeout=120)
    if r.returncode:
        shutil.rmtree(root, ignore_errors=True)
        pytest.fail(f"initdb failed: {r.stderr.strip()[-500:]}")
    for _ in range(3):
        port = free_port()
        opts = f"-h 127.0.0.1 -p {port} -k {root} -F -c max_connections=200 -c fsync=off"
        r = subprocess.run(prefix + [str(PG_BIN / "pg_ctl"), "-D", str(data), "-o", opts, "-l",
                                     str(root / "server.log"), "-w", "-t", "30", "start"],
                           capture_output=True, text=True, timeout=60)
        if r.returncode == 0:
            return PgServer(root, port, prefix)
    log = (root / "server.log").read_text(errors="replace")[-500:] if (root / "server.log").exists() else ""
    shutil.rmtree(root, ignore_errors=True)
    pytest.fail(f"pg_ctl start failed: {r.stderr.strip()[-300:]} {log}")


@pytest.fixture(scope="session")
def pg_server():
    srv = start_server()
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture
def pg_url(pg_server) -> str:
    return pg_server.create_db()
