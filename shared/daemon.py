"""Daemons as components on one asyncio loop (after Moonraker): start in order, close in reverse.

SIGTERM and SIGINT set a stop event; every component's ``close`` runs, guarded, so one failing
close does not keep the others from closing. Zenoh callbacks arrive on Zenoh's threads: hand them
to the loop with :meth:`Daemon.post`. Heavy numerics go to :meth:`Daemon.offload`.
"""

from __future__ import annotations

import asyncio
import json
import logging
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Awaitable, Callable, Protocol, Sequence

import zenoh

from .errors import describe
from .zconf import PayloadCaps, ZenohSection

log = logging.getLogger("machdr")


class Component(Protocol):
    name: str

    async def start(self, daemon: "Daemon") -> None: ...

    async def close(self) -> None: ...


def setup_logging(level: str = "INFO") -> None:
    """One line per event on stderr (journald adds the time stamp when run under systemd)."""
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", force=True)


class Daemon:
    """Runs components until SIGTERM/SIGINT or :meth:`stop`; exit code 0 on a clean stop."""

    def __init__(self, name: str, components: Sequence[Component], workers: int = 2):
        self.name = name
        self.components = list(components)
        self.loop: asyncio.AbstractEventLoop | None = None
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=f"{name}-work")
        self._stop: asyncio.Event | None = None
        self._tasks: list[asyncio.Task] = []

    def run(self) -> int:
        return asyncio.run(self._main())

    async def _main(self) -> int:
        self.loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            self.loop.add_signal_handler(sig, self._on_signal, sig)
        started: list[Component] = []
        code = 0
        try:
            for c in self.components:
                await c.start(self)
                started.append(c)
                log.info("%s: started %s", self.name, c.name)
            log.info("%s: running", self.name)
            await self._stop.wait()
        except Exception as exc:  # a component that cannot start stops the daemon, cleanly
            log.error("%s: %s", self.name, describe(exc))
            code = 1
        finally:
            for t in self._tasks:
                t.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            for c in reversed(started):
                try:
                    await c.close()
                    log.info("%s: closed %s", self.name, c.name)
                except Exception:  # guarded: the others must still close
                    log.exception("%s: closing %s failed", self.name, c.name)
            self.pool.shutdown(wait=True, cancel_futures=True)
            log.info("%s: stopped", self.name)
        return code

    def _on_signal(self, sig: int) -> None:
        log.info("%s: %s received, shutting down", self.name, signal.Signals(sig).name)
        self.stop()

    def stop(self) -> None:
        if self._stop is not None:
            self._stop.set()

    def post(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn(*args)`` on the loop; safe from any thread (Zenoh callbacks)."""
        if self.loop is not None and not self.loop.is_closed():
            try:
                self.loop.call_soon_threadsafe(fn, *args)
            except RuntimeError:  # loop closing during shutdown
                pass

    def spawn(self, coro: Awaitable[Any], name: str) -> asyncio.Task:
        """A background task that is cancelled at shutdown; crashes are logged, not silent."""
        task = asyncio.ensure_future(coro)
        task.set_name(name)
        task.add_done_callback(self._done)
        self._tasks.append(task)
        return task

    def _done(self, task: asyncio.Task) -> None:
        if not task.cancelled() and task.exception() is not None:
            log.error("%s: task %s crashed: %r", self.name, task.get_name(), task.exception())

    async def offload(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run blocking work (numerics, file I/O) in the worker pool."""
        return await asyncio.get_running_loop().run_in_executor(self.pool, fn, *args)

    def every(self, period_s: float, fn: Callable[[], Any], name: str) -> asyncio.Task:
        """Call ``fn`` (sync or async) every ``period_s``; an exception is logged and retried."""
        async def tick() -> None:
            while True:
                try:
                    r = fn()
                    if asyncio.iscoroutine(r):
                        await r
                except asyncio.CancelledError:
                    raise
                except Exception:
                    log.exception("%s: %s failed", self.name, name)
                await asyncio.sleep(period_s)
        return self.spawn(tick(), name)


class ZenohComponent:
    """The daemon's Zenoh session, with link state logged once per change.

    A daemon that hosts the router (its config's mode is router) opens at once. Otherwise it is a *client*
    of the router (peers do not reach each other through a router without gossip and listening
    endpoints, which we do not want on a machine PC): the session is opened in the background,
    retried until the router answers, so the daemon runs (and captures, spooling them) while the
    router is down. Components declare their subscriptions in :meth:`on_ready` callbacks; after
    a router restart the client reconnects and re-declares by itself.
    """

    name = "zenoh"

    def __init__(self, config: zenoh.Config, hosts_router: bool, where: str,
                 caps: PayloadCaps | None = None, watch_s: float = 0.5, retry_s: float = 1.0):
        self.config, self.hosts_router, self.where = config, hosts_router, where
        self.caps = caps if caps is not None else PayloadCaps()   # every callback checks these
        self.watch_s, self.retry_s = watch_s, retry_s
        self.session: zenoh.Session | None = None
        self.connected: bool | None = None
        self.on_link: list[Callable[[bool], None]] = []
        self._ready: list[Callable[[], None]] = []
        self._closing = False
        self._daemon: Daemon | None = None

    @classmethod
    def of(cls, section: ZenohSection, resolve, who: str, may_listen: bool,
           lease_ms: int | None = None) -> "ZenohComponent":
        """The component for a config file's [zenoh] section (refused if it is insecure)."""
        if lease_ms is not None and section.lease_ms is None:
            section = section.model_copy(update={"lease_ms": lease_ms})
        config = section.checked_config(resolve, who, may_listen, connect_timeout_ms=2000)
        hosts = json.loads(config.get_json("mode")) == "router"
        return cls(config, hosts, section.described(), section.max_payload_bytes)

    async def start(self, daemon: Daemon) -> None:
        from .zconf import ZenohError
        self._daemon = daemon
        if self.hosts_router:
            try:
                self.session = await daemon.offload(zenoh.open, self.config)
            except zenoh.ZError as exc:
                raise ZenohError(f"cannot host a Zenoh router on {self.where}: "
                                 f"{str(exc).split(' at /')[0]}") from None
            self.connected = True
            return
        daemon.spawn(self._open_loop(daemon), "zenoh-open")

    async def _open_loop(self, daemon: Daemon) -> None:
        warned = False
        while not self._closing and self.session is None:
            try:
                s = await daemon.offload(zenoh.open, self.config)
            except zenoh.ZError:
                if not warned:
                    log.warning("zenoh: router %s not reachable yet; retrying in the background",
                                self.where)
                    warned = True
                await asyncio.sleep(self.retry_s)
                continue
            if self._closing:
                s.close()
                return
            self.session = s
            self.connected = bool(list(s.info.routers_zid()))
            log.info("zenoh: session open (%s)", self.where)
            for fn in self._ready:
                self._run_ready(fn)
            daemon.every(self.watch_s, self._watch, "zenoh-link")

    def _run_ready(self, fn: Callable[[], None]) -> None:
        try:
            fn()
        except Exception:
            log.exception("zenoh: declaring %s failed", getattr(fn, "__qualname__", fn))

    def on_ready(self, fn: Callable[[], None]) -> None:
        """Call ``fn()`` (on the loop) once the session is open: now, or when it opens."""
        if self.session is not None:
            self._run_ready(fn)
        else:
            self._ready.append(fn)

    def _watch(self) -> None:
        up = bool(list(self.session.info.routers_zid())) if self.session else False
        if up != self.connected:
            if up:
                log.info("zenoh: connected to router (%s)", self.where)
            else:
                log.warning("zenoh: lost the router; reconnecting in the background")
            self.connected = up
            for cb in self.on_link:
                cb(up)

    async def close(self) -> None:
        self._closing = True
        if self.session is not None:
            self.session.close()
            self.session = None


def undeclare(*entities) -> None:
    """Undeclare Zenoh entities (None skipped), each guarded: at shutdown one that fails (its
    session already closed) must not keep the others declared — a declared callback hangs exit."""
    for e in entities:
        if e is None:
            continue
        try:
            e.undeclare()
        except Exception:
            pass


def dumps(obj: Any) -> bytes:
    return json.dumps(obj, default=str).encode()


def now() -> float:
    return time.time()
