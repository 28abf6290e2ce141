"""The fleet tests' PostgreSQL server (tests/fleet/pgkit.py)."""

from tests.fleet.pgkit import pg_server, pg_url  # noqa: F401
