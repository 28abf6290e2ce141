"""The fleet tests' PostgreSQL server (tests/cloud/fleet/pgkit.py)."""

from tests.cloud.fleet.pgkit import pg_server, pg_url  # noqa: F401
