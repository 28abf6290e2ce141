"""A throwaway PostgreSQL server for the fleet bench: Debian's initdb/pg_ctl on 127.0.0.1.

As root, initdb and pg_ctl (which refuse root) run as the package's ``postgres`` user (else
``nobody``) via runuser, on a data dir that user owns; ``$MACHDR_BENCH_PG_URL`` uses an existing
server instead (each run then creates its own database there).
"""

from __future__ import annotations

import itertools
import os
import pwd
import shutil
import subprocess
import tempfile
from pathlib import Path

from ._fleet import free_port


def _pg_bin() -> Path:
    """The newest installed server's bin folder (Debian puts each major version in its own)."""
    if os.environ.get("MACHDR_PG_BIN"):
        return Path(os.environ["MACHDR_PG_BIN"])
    versions = [p for p in Path("/usr/lib/postgresql").glob("*/bin") if p.parent.name.isdigit()]
    return max(versions, key=lambda p: int(p.parent.name), default=Path("/usr/lib/postgresql/15/bin"))


PG_BIN = _pg_bin()
_ids = itertools.count(1)


class PgError(RuntimeError):
    pass


class Server:
    def __init__(self, base_url: str, root: Path | None = None, prefix=(), data: Path | None = None):
        self.base_url, self.root, self.prefix, self.data = base_url, root, list(prefix), data

    def create_db(self) -> str:
        import psycopg
        name = f"bench{os.getpid()}_{next(_ids)}"
        with psycopg.connect(self.base_url, autocommit=True) as c:
            c.execute(f"CREATE DATABASE {name}")
        return self.base_url.rsplit("/", 1)[0] + "/" + name

    def stop(self) -> None:
        if self.root is None:
            return
        subprocess.run(self.prefix + [str(PG_BIN / "pg_ctl"), "-D", str(self.data), "-m", "fast",
                                      "-w", "stop"], capture_output=True, timeout=60)
        shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def start() -> Server:
    if os.environ.get("MACHDR_BENCH_PG_URL"):
        return Server(os.environ["MACHDR_BENCH_PG_URL"])
    if not (PG_BIN / "initdb").exists():
        raise PgError(f"PostgreSQL is not installed ({PG_BIN}/initdb): apt-get install -y postgresql")
    prefix, user = [], None
    if os.geteuid() == 0:
        for name in ("postgres", "nobody"):
            try:
                pwd.getpwnam(name)
            except KeyError:
                continue
            prefix, user = ["runuser", "-u", name, "--"], name
            break
    root = Path(tempfile.mkdtemp(prefix="machdr-bench-pg-"))
    if user:
        pw = pwd.getpwnam(user)
        os.chown(root, pw.pw_uid, pw.pw_gid)
    data = root / "data"
    r = subprocess.run(prefix + [str(PG_BIN / "initdb"), "-D", str(data), "-U", "machdr", "--auth=trust",
                                 "-E", "UTF8"], capture_output=True, text=True, timeout=120)
    if r.returncode:
        shutil.rmtree(root, ignore_errors=True)
        raise PgError(f"initdb failed: {r.stderr.strip()[-400:]}")
    port = free_port()
    # durable commits as a server would run them (fsync on): the figures are a real database's
    opts = f"-h 127.0.0.1 -p {port} -k {root} -c max_connections=200"
    r = subprocess.run(prefix + [str(PG_BIN / "pg_ctl"), "-D", str(data), "-o", opts, "-l",
                                 str(root / "server.log"), "-w", "-t", "60", "start"],
                       capture_output=True, text=True, timeout=90)
    if r.returncode:
        shutil.rmtree(root, ignore_errors=True)
        raise PgError(f"pg_ctl start failed: {r.stderr.strip()[-400:]}")
    return Server(f"postgresql://machdr@127.0.0.1:{port}/postgres", root, prefix, data)
