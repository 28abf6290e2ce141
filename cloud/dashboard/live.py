"""Live updates for the browser: Zenoh samples → server-sent events.

:class:`LiveFleet` is the monitor's :class:`~machdr.cloud.monitor.Fleet` (the same subscribers and
snapshot) that also tells :class:`Hub` of every sample. The hub hands each event to every
connected client's bounded queue on that client's event loop (Zenoh callbacks run on Zenoh's
threads); a slow client loses its oldest events, never the server's memory. Monitoring blocks
are thinned to at most ``MAX_POINTS`` samples per signal before they leave.
"""

from __future__ import annotations

import asyncio
import json
import threading
from typing import AsyncIterator

import numpy as np

from ..monitor import Fleet

MAX_POINTS = 100          # samples per signal and block sent to a browser
QUEUE = 2000              # events buffered per client before the oldest are dropped
KEEPALIVE_S = 15.0


def _thin(x: list[float]) -> list[float]:
    if len(x) <= MAX_POINTS:
        return [float(v) for v in x]
    idx = np.linspace(0, len(x) - 1, MAX_POINTS).round().astype(int)
    return [float(x[i]) for i in idx]


class Client:
    """One SSE connection: what it wants and its queue (on its own loop)."""

    def __init__(self, machine: str | None, monitor: bool):
        self.machine, self.monitor = machine, monitor
        self.loop = asyncio.get_running_loop()
        self.queue: asyncio.Queue = asyncio.Queue(QUEUE)
        self.dropped = 0

    def wants(self, event: str, machine: str) -> bool:
        if self.machine is not None and machine != self.machine:
            return False
        return event != "monitor" or self.monitor

    def put(self, item) -> None:   # on the client's loop
        if self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(item)


class Hub:
    """Fan-out of live events to SSE clients; thread-safe ``publish``."""

    def __init__(self):
        self._clients: set[Client] = set()
        self._lock = threading.Lock()
        self.closed = False
        self.counts: dict[str, int] = {}

    def publish(self, event: str, machine: str, data: dict) -> None:
        self.counts[event] = self.counts.get(event, 0) + 1
        with self._lock:
            clients = [c for c in self._clients if c.wants(event, machine)]
        if not clients:
            return
        item = (event, json.dumps(data, default=str, allow_nan=False))
        for c in clients:
            try:
                c.loop.call_soon_threadsafe(c.put, item)
            except RuntimeError:   # its loop is closed: the connection is gone
                pass

    def close(self) -> None:
        """End every stream (at shutdown, so the HTTP server does not wait for them)."""
        self.closed = True
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            try:
                c.loop.call_soon_threadsafe(c.put, None)
            except RuntimeError:
                pass

    async def stream(self, machine: str | None, monitor: bool, hello: dict) -> AsyncIterator[str]:
        """The text of one SSE response: a ``hello`` event, then events until closed."""
        c = Client(machine, monitor)
        with self._lock:
            self._clients.add(c)
        try:
            yield "retry: 2000\n\n" + _sse("hello", json.dumps(hello, default=str))
            while not self.closed:
                try:
                    item = await asyncio.wait_for(c.queue.get(), KEEPALIVE_S)
                except asyncio.TimeoutError:
                    yield ": keep-alive\n\n"
                    continue
                if item is None:
                    return
                yield _sse(*item)
        finally:
            with self._lock:
                self._clients.discard(c)

    @property
    def clients(self) -> int:
        return len(self._clients)


def _sse(event: str, data: str) -> str:
    return f"event: {event}\ndata: {data}\n\n"


class LiveFleet(Fleet):
    """The fleet view with every sample also published to the hub."""

    def __init__(self, hub: Hub, caps=None, machine: str = "*"):
        super().__init__(machine, caps)
        self.hub = hub

    def _on_alive(self, smp) -> None:
        super()._on_alive(smp)
        mid = str(smp.key_expr).rsplit("/", 1)[-1]
        self.hub.publish("alive", mid, {"machine_id": mid, "alive": self.alive.get(mid, False)})

    def _on_status(self, smp) -> None:
        super()._on_status(smp)
        mid = str(smp.key_expr).split("/")[1]
        st = self.status.get(mid)
        if st is not None:
            self.hub.publish("status", mid, {"machine_id": mid, "status": st})

    def _on_audit(self, smp) -> None:
        super()._on_audit(smp)
        mid = str(smp.key_expr).split("/")[1]
        last = (self.changes.get(mid) or [None])[-1]
        if last is not None:
            self.hub.publish("audit", mid, {"machine_id": mid, "change": last})

    def _on_rec(self, smp) -> None:
        super()._on_rec(smp)
        mid = str(smp.key_expr).split("/")[1]
        if mid in self.recs:
            self.hub.publish("recommendation", mid, {"machine_id": mid, **self.recs[mid]})

    def _on_monitor(self, smp) -> None:
        super()._on_monitor(smp)
        try:
            from machdr.shared.recommendation import MonitorBlock
            from machdr.shared.zconf import payload_bytes
            b = MonitorBlock.from_bytes(payload_bytes(smp, "monitor", self.caps))
        except Exception:   # malformed: Fleet ignored it as well
            return
        n = len(b.following_error)
        step = n / min(n, MAX_POINTS) if n else 1.0
        self.hub.publish("monitor", b.machine_id, {
            "machine_id": b.machine_id, "axis": b.axis, "seq": b.seq, "t0_s": b.t0_s,
            "rate_hz": b.rate_hz / step, "n": n, "state": b.state, "activity": b.activity,
            "following_error": _thin(b.following_error), "current_a": _thin(b.current_a)})
