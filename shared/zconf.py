"""Zenoh session configuration, built in one place (see ../shared/notes/stack.md §1).

Always explicit endpoints and multicast scouting off, so a process talks only to the router it is
given. Clients wait for the router for ``connect_timeout_ms`` (-1: forever, for daemons; a finite
value for one-shot commands, which then report "upload pending" instead of hanging).
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import zenoh

from .errors import MachdrError


class ZenohError(MachdrError, RuntimeError):
    """A Zenoh session could not be opened (router down, bad endpoint)."""

    hint = "check that the router is up and the endpoint (e.g. tcp/127.0.0.1:7447) is right"


def config(mode: str = "client", listen: Sequence[str] = (), connect: Sequence[str] = (),
           connect_timeout_ms: int = -1, lease_ms: int | None = None) -> zenoh.Config:
    """A zenoh.Config per the project's rules (mode router | peer | client)."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if mode == "client":
        c.insert_json5("connect/timeout_ms", str(int(connect_timeout_ms)))
    if lease_ms:
        c.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return c


@contextmanager
def session(mode: str = "client", listen: Sequence[str] = (), connect: Sequence[str] = (),
            connect_timeout_ms: int = -1, lease_ms: int | None = None) -> Iterator[zenoh.Session]:
    """An open session, closed on exit (also on exceptions). Raises ZenohError if it cannot open."""
    try:
        s = zenoh.open(config(mode, listen, connect, connect_timeout_ms, lease_ms))
    except zenoh.ZError as exc:
        where = ", ".join(connect or listen) or "(no endpoint)"
        why = str(exc).split(" at /")[0]  # drop the Rust source location
        raise ZenohError(f"cannot open a Zenoh {mode} session to {where}: {why}") from None
    try:
        yield s
    finally:
        s.close()


def router(listen: Sequence[str]):
    """An in-process router listening on ``listen`` (a context manager, as zenoh.open)."""
    return session("router", listen=listen)
