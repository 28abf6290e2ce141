"""Local control socket of the agent daemon, so the driver has one owner.

``machdr-agent capture|pending|apply|rollback`` talk to a running daemon through a Unix socket in
its state directory (JSON, one request and one reply per connection); without a daemon they act
directly. Only local users with access to the state directory can reach it (mode 0600).
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
from pathlib import Path
from typing import Any, Awaitable, Callable

from machdr.shared.errors import MachdrError, describe

Handler = Callable[[dict], Awaitable[dict]]
MAX_REQUEST = 1 << 20


class ControlError(MachdrError, RuntimeError):
    """The running agent refused or failed a request."""


def socket_path(state_dir: str | Path) -> Path:
    return Path(state_dir) / "agent.sock"


class ControlServer:
    """Serves ``{"op": ..., ...}`` requests with ``handlers[op]``; replies ``{"ok": bool, ...}``."""

    name = "control"

    def __init__(self, path: str | Path, handlers: dict[str, Handler]):
        self.path, self.handlers = Path(path), handlers
        self._server: asyncio.AbstractServer | None = None

    async def start(self, daemon) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists():
            if _alive(self.path):
                raise ControlError(f"another agent is already running on {self.path}",
                                   hint="stop it first (systemctl stop machdr-agent)")
            self.path.unlink()
        self._server = await asyncio.start_unix_server(self._serve, path=str(self.path),
                                                       limit=MAX_REQUEST)
        os.chmod(self.path, 0o600)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            line = await reader.readline()
            if not line.strip():   # a liveness probe (daemon_running) connects and hangs up
                return
            reply = await self._handle(line)
        except Exception as exc:  # never let a bad client take the daemon down
            reply = {"ok": False, "error": describe(exc)}
        try:
            writer.write(json.dumps(reply, default=str).encode() + b"\n")
            await writer.drain()
        except ConnectionError:   # the client gave up waiting; the work is done and logged
            pass
        finally:
            writer.close()

    async def _handle(self, line: bytes) -> dict:
        try:
            req = json.loads(line)
            op = req.pop("op")
        except (ValueError, KeyError, AttributeError, TypeError):
            return {"ok": False, "error": "malformed request: expected a JSON object with 'op'"}
        if op not in self.handlers:
            return {"ok": False, "error": f"unknown op {op!r}; one of {sorted(self.handlers)}"}
        try:
            return {"ok": True, **(await self.handlers[op](req))}
        except MachdrError as exc:
            return {"ok": False, "error": exc.oneline()}

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        if self.path.exists():
            self.path.unlink()


def _alive(path: Path) -> bool:
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(1.0)
            s.connect(str(path))
        return True
    except OSError:
        return False


def daemon_running(state_dir: str | Path) -> bool:
    p = socket_path(state_dir)
    return p.exists() and _alive(p)


def request(state_dir: str | Path, op: str, timeout_s: float = 600.0, **args: Any) -> dict:
    """Send one request to the running daemon; raises ControlError with the daemon's reason."""
    p = socket_path(state_dir)
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(timeout_s)
            s.connect(str(p))
            s.sendall(json.dumps({"op": op, **args}).encode() + b"\n")
            data = b""
            while not data.endswith(b"\n"):
                part = s.recv(65536)
                if not part:
                    break
                data += part
    except OSError as exc:
        raise ControlError(f"cannot reach the agent daemon at {p}: {exc}",
                           hint="is `machdr-agent run` running with the same state directory?") from None
    try:
        reply = json.loads(data)
    except ValueError:
        raise ControlError("the agent daemon sent no valid reply") from None
    if not reply.pop("ok", False):
        raise ControlError(reply.get("error", "request failed"))
    return reply
