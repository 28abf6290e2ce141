"""Actions that change a machine, forwarded to its agent, and the dashboard's own record of them.

The dashboard never writes gains itself: ``approve`` and ``capture`` are queries on the agent's
``machdr/<m>/agent/<what>`` queryables (``shared.topics.agent_request``), which run the same
checks as ``machdr-agent apply`` / ``capture`` and write the agent's audit log with ``who``. The
dashboard keeps every request that passed authentication, with its outcome, in
``<data_dir>/dashboard.db`` so the history shows who asked for what, also when the agent refused.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
import uuid
from pathlib import Path

from machdr.shared import topics
from machdr.shared.messages import MessageError
from machdr.shared.zconf import PayloadCaps, payload_bytes

# How long to wait for the agent: an approval applies (and may verify) before it answers; a
# capture runs its excitation and uploads first.
TIMEOUT_S = {"apply": 300.0, "capture": 300.0, "pending": 10.0, "status": 10.0}


class RequestLog:
    """The dashboard's requests (SQLite, WAL; one table, versioned by ``user_version``)."""

    VERSION = 1

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self.db = sqlite3.connect(str(self.path), check_same_thread=False, timeout=10.0,
                                  isolation_level=None)
        self.db.row_factory = sqlite3.Row
        self.db.execute("PRAGMA journal_mode=WAL")
        if self.db.execute("PRAGMA user_version").fetchone()[0] < 1:
            self.db.execute("CREATE TABLE IF NOT EXISTS requests (request_id TEXT PRIMARY KEY, "
                            "at REAL, machine_id TEXT, action TEXT, who TEXT, client TEXT, "
                            "axis TEXT, rec_id TEXT, request TEXT, outcome TEXT, detail TEXT, "
                            "reply TEXT)")
            self.db.execute("CREATE INDEX IF NOT EXISTS requests_machine ON requests(machine_id, at)")
            self.db.execute(f"PRAGMA user_version = {self.VERSION}")

    def add(self, machine_id: str, action: str, who: str, client: str, request: dict,
            outcome: str, detail: str = "", reply: dict | None = None) -> dict:
        row = {"request_id": uuid.uuid4().hex, "at": time.time(), "machine_id": machine_id,
               "action": action, "who": who, "client": client, "axis": request.get("axis"),
               "rec_id": request.get("rec_id"), "request": json.dumps(request, default=str),
               "outcome": outcome, "detail": detail, "reply": json.dumps(reply, default=str)}
        with self._lock:
            self.db.execute(f"INSERT INTO requests ({', '.join(row)}) VALUES "
                            f"({', '.join('?' for _ in row)})", list(row.values()))
        return self._out(row)

    @staticmethod
    def _out(r) -> dict:
        d = dict(r)
        d["request"], d["reply"] = json.loads(d["request"]), json.loads(d["reply"])
        return d

    def entries(self, machine_id: str | None = None) -> list[dict]:
        q, args = "SELECT * FROM requests", []
        if machine_id is not None:
            q, args = q + " WHERE machine_id = ?", [machine_id]
        with self._lock:
            return [self._out(r) for r in self.db.execute(q + " ORDER BY at", args).fetchall()]

    def close(self) -> None:
        with self._lock:
            self.db.close()


class AgentUnreachable(RuntimeError):
    """No agent answered (not running, not connected, or it timed out)."""


def ask_agent(session, machine_id: str, what: str, payload: dict,
              timeout_s: float | None = None) -> dict:
    """One query to the agent; its JSON reply (``{"ok": ...}``). Raises AgentUnreachable."""
    timeout_s = TIMEOUT_S.get(what, 30.0) if timeout_s is None else timeout_s
    replies = session.get(topics.agent_request(machine_id, what),
                          payload=json.dumps(payload).encode(), timeout=timeout_s)
    for r in replies:
        if r.ok is not None:
            try:
                out = json.loads(payload_bytes(r.ok, "reply", PayloadCaps()))
            except MessageError as exc:
                raise AgentUnreachable(f"the agent's reply was refused: {exc}") from None
            except ValueError:
                raise AgentUnreachable("the agent sent a reply that is not JSON") from None
            return out if isinstance(out, dict) else {"ok": False, "error": "unexpected reply"}
        err = r.err.payload.to_string()
        if err.strip().lower() == "timeout":
            raise AgentUnreachable(f"the agent of {machine_id} did not answer within {timeout_s:g} s")
        return {"ok": False, "error": err}
    raise AgentUnreachable(f"no running agent of {machine_id} answered (is it connected?)")
