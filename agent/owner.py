"""The driver's one owner: every call to the control runs on one thread, in order.

A real control behind a socket protocol (LSV-2, a HAL session) cannot take concurrent calls, so
nothing else in the daemon may touch the driver: the event loop awaits :meth:`DriverOwner.call`
or :meth:`DriverOwner.exclusive`, and the monitor and the status read the latest state of every
axis from a snapshot that only the driver thread writes. The snapshot is refreshed when the
thread is free and, during a long operation (a capture, an apply, a verification), between the
driver calls and after every excitation block of that operation, so monitoring of every axis
keeps flowing while one axis is excited.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable

from machdr.shared.errors import DriverError
from machdr.shared.driver import AxisState, Driver
from machdr.shared.gains import Gains

log = logging.getLogger("machdr.agent")


@dataclass(frozen=True)
class Snapshot:
    """The state of one axis read at unix time ``at_s`` and what the agent is doing with it."""

    at_s: float
    state: AxisState
    activity: str   # "" | "capture" | "apply" | "verify" | "rollback" | "recovery"


class WrongThread(RuntimeError):
    """A driver call from a thread other than the owner's (a bug in the daemon)."""


class OwnedDriver:
    """The driver as the owner hands it to the operations it runs: every call checks it is on
    the owner's thread and lets the owner refresh its snapshot (excitation blocks included)."""

    def __init__(self, raw: Driver, owner: "DriverOwner"):
        self._raw, self._owner = raw, owner
        self.machine, self.name = raw.machine, raw.name

    def __getattr__(self, name):
        """Plain attributes (``sample_rate_hz``); a method not wrapped here is not offered, so
        nothing reaches the control around the thread check."""
        value = getattr(self._raw, name)
        if callable(value):
            raise AttributeError(f"driver method {name!r} is not offered through its owner")
        return value

    def _guard(self) -> None:
        if threading.current_thread() is not self._owner.thread:
            raise WrongThread(f"driver called from thread {threading.current_thread().name!r}, "
                              "not its owner's")

    def _wrap(self, check):
        def blockwise(rec):
            self._owner.tick()
            return check(rec) if check is not None else None
        return blockwise

    def read_gains(self, axis: str) -> Gains:
        self._guard()
        return self._raw.read_gains(axis)

    def setting_reasons(self, axis: str, gains: Gains, schedule=None) -> list[str]:
        """What the control cannot run (a driver's own rule, without touching the control:
        any thread); none where the driver has no such rule. A ``schedule`` (settings along the
        travel) needs a driver with ``write_schedule``."""
        fn = getattr(self._raw, "setting_reasons", None)
        out = [] if fn is None else list(fn(axis, gains) if schedule is None
                                         else fn(axis, gains, schedule=schedule))
        if schedule is not None and not out and not hasattr(self._raw, "write_schedule"):
            out.append(f"axis {axis}: the {getattr(self._raw, 'name', 'driver')} driver does not "
                       "support position-scheduled settings; tune without --schedule")
        return out

    def read_schedule(self, axis: str):
        """The settings scheduled along the travel (None: one set, or no schedules here)."""
        self._guard()
        fn = getattr(self._raw, "read_schedule", None)
        return fn(axis) if fn is not None else None

    def write_schedule(self, axis: str, schedule) -> None:
        self._guard()
        fn = getattr(self._raw, "write_schedule", None)
        if fn is None:
            raise DriverError(f"axis {axis}: this control does not support position-scheduled settings",
                              hint="tune without --schedule")
        try:
            fn(axis, schedule)
        finally:
            self._owner.tick(force=True)

    def read_state(self, axis: str) -> AxisState:
        self._guard()
        return self._raw.read_state(axis)

    def write_gains(self, axis: str, gains: Gains) -> None:
        self._guard()
        try:
            self._raw.write_gains(axis, gains)
        finally:
            self._owner.tick(force=True)   # the status shows the new gains at once

    def excite(self, axis, loop, command, check=None, block: int = 1000):
        self._guard()
        return self._raw.excite(axis, loop, command, check=self._wrap(check), block=block)

    def stop(self, axis: str) -> None:
        self._guard()
        self._raw.stop(axis)
        self._owner.tick()

    def close(self) -> None:
        self._guard()
        self._raw.close()


class DriverOwner:
    """Opens the driver on its own thread and runs every call there; keeps the snapshot.

    Parameters
    ----------
    axes : the machine's axis names.
    opener : called on the driver thread, returns the driver.
    refresh_s : the snapshot is read again at most this often (the monitor's sample period).
    """

    name = "driver"

    def __init__(self, axes, opener: Callable[[], Driver], refresh_s: float = 0.01):
        self.axes = list(axes)
        self._opener = opener
        self.refresh_s = float(refresh_s)
        self.driver: OwnedDriver | None = None
        self.thread: threading.Thread | None = None
        self._ex = ThreadPoolExecutor(max_workers=1, thread_name_prefix="driver")
        self._lock = threading.Lock()
        self._snap: dict[str, tuple[float, AxisState]] = {}   # axis -> (read at, state)
        self._activity: dict[str, str] = {}
        self._queued = False       # a refresh is waiting in the executor
        self._running = 0          # calls on the driver thread now (0 or 1) plus queued ones
        self._last = 0.0

    async def start(self, daemon=None) -> None:
        self.driver = await self.call(self._open)
        await self.call(self.tick, True)

    def _open(self) -> OwnedDriver:
        self.thread = threading.current_thread()
        return OwnedDriver(self._opener(), self)

    async def call(self, fn, *args, **kw):
        """``fn(*args, **kw)`` on the driver thread, after every call queued before it."""
        loop = asyncio.get_running_loop()
        with self._lock:
            self._running += 1
        try:
            return await loop.run_in_executor(self._ex, lambda: fn(*args, **kw))
        finally:
            with self._lock:
                self._running -= 1

    async def exclusive(self, activity: str, axes, fn, *args, **kw):
        """Run a long operation (capture, apply, verification, rollback) on the driver thread,
        its axes marked with ``activity`` in the snapshot while it runs."""
        axes = [axes] if isinstance(axes, str) else list(axes)
        with self._lock:
            for ax in axes:
                self._activity[ax] = activity
        try:
            return await self.call(fn, *args, **kw)
        finally:
            with self._lock:
                for ax in axes:
                    self._activity.pop(ax, None)

    def gains(self) -> dict[str, Gains]:
        """Every axis's gains read from the control (on the driver thread only)."""
        return {a: self.driver.read_gains(a) for a in self.axes}

    def schedules(self) -> dict:
        """Every axis's running schedule, None where it runs one set (driver thread only)."""
        return {a: self.driver.read_schedule(a) for a in self.axes}

    # --- the snapshot -------------------------------------------------------------------------
    def tick(self, force: bool = False) -> None:
        """Read every axis's state into the snapshot if the last read is ``refresh_s`` old
        (driver thread only: operations call it between their driver calls)."""
        now = time.time()
        if not force and now - self._last < self.refresh_s:
            return
        self._last = now
        raw = self.driver._raw if self.driver is not None else None
        if raw is None:
            return
        states = {}
        for ax in self.axes:
            try:
                states[ax] = raw.read_state(ax)
            except Exception as exc:   # a fault on one axis must not stop the others' monitoring
                log.debug("read_state(%s) failed: %s", ax, exc)
        with self._lock:
            for ax, st in states.items():
                self._snap[ax] = (now, st)

    def _queued_tick(self) -> None:
        with self._lock:
            self._queued = False
        self.tick()

    def poll(self) -> None:
        """From any thread: queue a snapshot refresh if the driver thread is free (a busy
        thread refreshes between the calls of what it runs)."""
        with self._lock:
            if self._queued or self._running or self.driver is None:
                return
            self._queued = True
        try:
            self._ex.submit(self._queued_tick)
        except RuntimeError:   # shut down
            pass

    def snapshot(self) -> dict[str, Snapshot]:
        """The latest read of every axis (any thread)."""
        with self._lock:
            return {ax: Snapshot(at, st, self._activity.get(ax, ""))
                    for ax, (at, st) in self._snap.items()}

    def last_gains(self) -> dict[str, Gains]:
        """The gains of the latest snapshot (for the status: no driver call)."""
        return {ax: s.state.gains for ax, s in self.snapshot().items()}

    async def close(self) -> None:
        if self.driver is not None:
            await self.call(self.driver.close)
        self._ex.shutdown(wait=True)
