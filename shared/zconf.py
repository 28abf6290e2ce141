"""Zenoh session configuration, built in one place (see ../shared/notes/stack.md §1).

Always explicit endpoints and multicast scouting off, so a process talks only to the router it is
given. Clients wait for the router for ``connect_timeout_ms`` (-1: forever, for daemons; a finite
value for one-shot commands, which then report "upload pending" instead of hanging).
"""

from __future__ import annotations

import ipaddress
import json
import logging
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Literal

import zenoh
from pydantic import Field, model_validator

from .errors import ConfigError, MachdrError
from . import tomlconfig
from .messages import MessageError
from .tomlconfig import Strict
from .zsecurity import RoleFile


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
    where = ", ".join(connect or listen) or "(no endpoint)"
    with opened(config(mode, listen, connect, connect_timeout_ms, lease_ms), f"{mode} session to {where}") as s:
        yield s


@contextmanager
def opened(cfg: zenoh.Config, what: str) -> Iterator[zenoh.Session]:
    """``zenoh.open(cfg)``, closed on exit; a failure is a ZenohError naming ``what``."""
    try:
        s = zenoh.open(cfg)
    except zenoh.ZError as exc:
        why = str(exc).split(" at /")[0]  # drop the Rust source location
        raise ZenohError(f"cannot open a Zenoh {what}: {why}") from None
    try:
        yield s
    finally:
        s.close()


def router(listen: Sequence[str]):
    """An in-process router listening on ``listen`` (a context manager, as zenoh.open)."""
    return session("router", listen=listen)


# --- the [zenoh] section every command and daemon reads -------------------------------------------

KiB, MiB = 1 << 10, 1 << 20
Cap = Annotated[int, Field(ge=256, le=256 * MiB)]
_LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock")
_SECURE_PROTOCOLS = ("tls", "quic")
log = logging.getLogger("machdr.zenoh")


class InsecureConfig(ConfigError):
    """A session would be open to the network without TLS, mutual authentication or access control."""

    hint = ("use a role file ([zenoh] role_file = \"agent\" | \"router\" | \"monitor\": TLS with mutual "
            "authentication and access control, docs/security.md), or set [zenoh] allow_insecure = "
            "true to accept the risk")


class PayloadCaps(Strict):
    """[zenoh.max_payload_bytes]: the largest payload taken per message kind, checked before
    anything reads it (larger ones are dropped with a warning naming key, size and cap)."""

    recommendation: Cap = 256 * KiB
    ack: Cap = 16 * KiB
    audit: Cap = 256 * KiB
    status: Cap = 256 * KiB
    monitor: Cap = 1 * MiB
    manifest: Cap = 256 * KiB
    chunk: Cap = 16 * MiB
    request: Cap = 64 * KiB
    reply: Cap = 64 * MiB


class PayloadTooLarge(MessageError):
    """A payload is larger than its kind's cap; it was not read."""

    hint = "raise [zenoh.max_payload_bytes] on the receiving side if such messages are legitimate"


def payload_bytes(sample, kind: str, caps: PayloadCaps) -> bytes:
    """The payload of a sample, query or reply (anything with ``.payload``) as bytes, after
    checking its length against ``caps.<kind>``: an oversized payload is never copied or parsed."""
    z = sample.payload
    if z is None:
        return b""
    n, cap = len(z), getattr(caps, kind)
    if n > cap:
        where = getattr(sample, "key_expr", "?")
        raise PayloadTooLarge(f"{kind} payload of {n} bytes on {where} exceeds its cap of {cap} "
                              f"bytes ([zenoh.max_payload_bytes] {kind}); dropped unread")
    return z.to_bytes()


class ZenohSection(RoleFile, Strict):
    """[zenoh]: how a process reaches the others, the same for every daemon and command.

    Plain endpoints (``connect``/``listen``) or a role file (TLS with mutual authentication and
    access control, which replaces them). Multicast scouting is always off. Plain links off
    loopback are refused unless ``allow_insecure``.
    """

    mode: Literal["client", "peer"] = "client"
    connect: list[str] = []
    listen: list[str] = []
    connect_timeout_ms: int = Field(5000, ge=-1, description="one-shot commands give up after this "
                                    "(-1: wait for the router forever)")
    lease_ms: int | None = Field(None, gt=0)
    allow_insecure: bool = Field(False, description="accept plain TCP, or TLS without mutual "
                                 "authentication, on a non-loopback address (logged as a warning)")
    max_message_bytes: Annotated[int, Field(ge=4 * KiB, le=1 << 30)] = Field(
        64 * MiB + 64 * KiB, description="the transport drops a larger message before it is "
        "reassembled (transport/link/rx/max_message_size)")
    max_payload_bytes: PayloadCaps = PayloadCaps()

    @model_validator(mode="after")
    def _endpoints(self):
        for e in self.connect + self.listen:
            if "/" not in e or e.split("/", 1)[0] not in ("tcp", "udp", "tls", "quic", "unixsock-stream"):
                raise ValueError(f"endpoint {e!r} must look like tcp/127.0.0.1:7447")
        given = [k for k in ("connect", "listen") if k in self.model_fields_set and getattr(self, k)]
        if self.role_file and given:
            raise ValueError(f"role_file replaces {' and '.join(given)}: give one or the other")
        return self

    def router_mode(self) -> bool:
        """Whether plain settings host a router (only the cloud's section can)."""
        return False

    def zenoh_config(self, resolve, connect_timeout_ms: int | None = None) -> zenoh.Config:
        """The session's zenoh.Config: the role file's, or one from the plain endpoints; with the
        transport's message cap. ``resolve`` turns a relative path into one beside the file."""
        c = self.role_config(resolve)
        if c is None:
            mode = "router" if self.router_mode() else self.mode
            timeout = self.connect_timeout_ms if connect_timeout_ms is None else connect_timeout_ms
            c = config(mode, self.listen, self.connect, timeout, self.lease_ms)
        c.insert_json5("transport/link/rx/max_message_size", str(self.max_message_bytes))
        # Shared memory would carry a large payload past that cap (measured: a 10 MB put reached
        # a 1 MiB-capped subscriber on the same host) and maps other processes' buffers.
        c.insert_json5("transport/shared_memory/enabled", "false")
        return c

    def checked_config(self, resolve, who: str, may_listen: bool = False,
                       connect_timeout_ms: int | None = None) -> zenoh.Config:
        """:meth:`zenoh_config`, refused (InsecureConfig) if it exposes the process; with
        ``allow_insecure`` each exposure is logged at WARNING instead."""
        c = self.zenoh_config(resolve, connect_timeout_ms)
        problems = exposure(c, may_listen)
        if problems and not self.allow_insecure:
            raise InsecureConfig(f"{who}: [zenoh] {problems[0]}"
                                 + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))
        for p in problems:
            log.warning("INSECURE %s: %s (allow_insecure = true)", who, p)
        return c

    def described(self) -> str:
        """Where this section connects or listens, for log lines and errors."""
        if self.role_file:
            return f"role file {self.role_file}"
        return ", ".join(self.connect + self.listen) or "(no endpoint)"


def client_section(path, connect: Sequence[str] | None, who: str,
                   default: Sequence[str] = ("tcp/127.0.0.1:7447",)) -> tuple[ZenohSection, object]:
    """The [zenoh] table of a TOML file (other tables are the other programs'), or plain
    ``connect`` endpoints, for a command that joins a router as a client: (section, resolver)."""
    if path is None or connect:
        return ZenohSection(connect=list(connect or default)), Path
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config {str(path)!r} not found",
                          hint="give a TOML file with a [zenoh] section, e.g. deploy/monitor.toml")
    doc = tomlconfig.loads(tomlconfig.read_text(p, "config"), str(p))
    table = doc.get("zenoh")
    if not isinstance(table, dict):
        raise ConfigError(f"{p}: no [zenoh] section", hint="see deploy/monitor.toml")
    hint = "fix the named key; see deploy/monitor.toml"
    sec = tomlconfig.validate(ZenohSection, table, f"{p} [zenoh]", hint=hint)
    if sec.role_file is None and not sec.connect:
        raise ConfigError(f"{p}: [zenoh] has no connect endpoint or role_file for {who}, which "
                          "joins a router (a cloud.toml that hosts the router is no client config)",
                          hint="give a monitor config such as deploy/monitor.toml")

    def resolve(q):
        q = Path(q).expanduser()
        return q if q.is_absolute() else p.parent / q
    return sec, resolve


@contextmanager
def client_session(section: ZenohSection, resolve, who: str) -> Iterator[zenoh.Session]:
    """A client session from a [zenoh] section (checked as the daemons' are), closed on exit."""
    cfg = section.checked_config(resolve, who, may_listen=False)
    if json.loads(cfg.get_json("mode")) == "router":
        raise ConfigError(f"{who}: [zenoh] role file {section.role_file} is a router's",
                          hint="use role_file = \"monitor\" (or \"agent\") for a client")
    with opened(cfg, f"session to {section.described()}") as s:
        yield s


def _endpoint_list(config: zenoh.Config, key: str) -> list[str]:
    v = json.loads(config.get_json(key))
    if isinstance(v, dict):   # per-mode lists: {router: [...], peer: [...]}
        return [e for lst in v.values() for e in (lst or [])]
    return list(v or [])


def _host(endpoint: str) -> str:
    addr = endpoint.split("/", 1)[1].split("#", 1)[0].split("?", 1)[0]
    if addr.startswith("["):
        return addr[1:addr.find("]")]
    return addr.rsplit(":", 1)[0]


def is_loopback_host(host: str) -> bool:
    """Whether ``host`` is only reachable from this computer: 127.0.0.0/8, ::1 or localhost (a
    name, 0.0.0.0 or :: is reachable from the network)."""
    if host.lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def is_loopback(endpoint: str) -> bool:
    """True for endpoints that only this host can reach (127.0.0.0/8, ::1, localhost, sockets)."""
    if endpoint.split("/", 1)[0] in _LOCAL_PROTOCOLS:
        return True
    return is_loopback_host(_host(endpoint))


def off_host(config: zenoh.Config) -> list[str]:
    """The session's endpoints that other hosts can reach (or that reach other hosts)."""
    return [e for k in ("connect/endpoints", "listen/endpoints") for e in _endpoint_list(config, k)
            if not is_loopback(e)]


def exposure(config: zenoh.Config, may_listen: bool = True) -> list[str]:
    """What makes a session reachable or readable by others on the network (empty: nothing).

    Plain (non-TLS) links off loopback; TLS listeners without mutual authentication; a router
    listening off loopback without access control; any listener where the role needs none.
    """
    mode = json.loads(config.get_json("mode"))
    tls = json.loads(config.get_json("transport/link/tls")) or {}
    acl = json.loads(config.get_json("access_control")) or {}
    out: list[str] = []
    listen = _endpoint_list(config, "listen/endpoints")
    for e in _endpoint_list(config, "connect/endpoints") + listen:
        if not is_loopback(e) and e.split("/", 1)[0] not in _SECURE_PROTOCOLS:
            out.append(f"plain {e} is not on loopback: anyone on the network can read it and "
                       "publish recommendations or captures")
    for e in listen:
        if is_loopback(e):
            continue
        if not may_listen:
            out.append(f"listens on {e}: nobody needs to dial in to this process")
        elif e.split("/", 1)[0] in _SECURE_PROTOCOLS and not tls.get("enable_mtls"):
            out.append(f"TLS listener {e} without mutual authentication (enable_mtls)")
        elif mode == "router" and not acl.get("enabled"):
            out.append(f"router listens on {e} without access control")
    return out
