"""The dashboard as a daemon component: ``machdr-cloud run`` serves it when ``[http] enabled``.

uvicorn runs on its own thread and event loop, so HTTP load (figure drawing, many browsers)
never delays ingest or the pipeline on the daemon's loop; it installs no signal handlers there
(the daemon owns SIGTERM). The live view subscribes once the daemon's Zenoh session is open.
FastAPI and uvicorn are imported only when the component starts enabled.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from functools import lru_cache
from pathlib import Path

from machdr.shared.errors import ConfigError, MachdrError

log = logging.getLogger("machdr.cloud.dashboard")


class DashboardError(MachdrError, RuntimeError):
    """The dashboard cannot be served (port taken, bad host)."""

    hint = "choose a free [http] port (or --port) and a local [http] host"


class DashboardComponent:
    """``DashboardComponent(cfg, store, zenoh_component)``; a no-op unless ``cfg.http.enabled``.

    ``zenoh_component`` may be None (standalone without a router): then the pages show the
    history only and actions answer 503.
    """

    name = "dashboard"

    def __init__(self, cfg, store, zenoh_component=None, *, enabled: bool | None = None,
                 data_dir: Path | None = None):
        self.cfg, self.store, self.z = cfg, store, zenoh_component
        self.enabled = cfg.http.enabled if enabled is None else enabled
        self.data_dir = Path(data_dir) if data_dir else cfg.path(cfg.cloud.data_dir)
        self.ctx = None
        self.server = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        scheme = "https" if self.cfg.http.tls else "http"
        return f"{scheme}://{self.cfg.http.host}:{self.port}"

    @property
    def port(self) -> int:
        """The bound port (the configured one, or the one the OS chose for port 0)."""
        if self.server is not None and self.server.servers:
            return self.server.servers[0].sockets[0].getsockname()[1]
        return self.cfg.http.port

    def _machine_of(self):
        from machdr.shared import machine as machines

        @lru_cache(maxsize=64)
        def load(mid: str):
            spec = self.cfg.machine_spec(mid)
            if spec is None:
                return None
            try:
                return machines.load(spec)
            except MachdrError as exc:
                log.warning("dashboard: machine file of %s: %s", mid, exc.oneline())
                return None
        return load

    async def start(self, daemon) -> None:
        if not self.enabled:
            return
        import uvicorn

        from .actions import RequestLog
        from .app import Context, create_app
        from .live import Hub, LiveFleet
        h = self.cfg.http
        self.ctx = Context(store=self.store, data_dir=self.data_dir, http=h,
                           machine_of=self._machine_of(),
                           requests=RequestLog(self.data_dir / "dashboard.db"),
                           session=lambda: self.z.session if self.z is not None else None,
                           hub=Hub())
        if self.z is not None:
            def subscribe() -> None:
                self.ctx.fleet = LiveFleet(self.ctx.hub, self.z.caps).start(self.z.session)
            self.z.on_ready(subscribe)
        app = create_app(self.ctx)
        config = uvicorn.Config(app, host=h.host, port=h.port, log_level="warning",
                                access_log=False, lifespan="off", timeout_graceful_shutdown=2,
                                limit_concurrency=200, **self._tls())
        self.server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._serve, name="dashboard-http", daemon=True)
        self._thread.start()
        for _ in range(200):   # until bound (or failed): a port in use stops the daemon
            if self.server.started or not self._thread.is_alive():
                break
            await asyncio.sleep(0.05)
        if not self.server.started:
            self.server.should_exit = True
            why = self._error or "did not start within 10 s"
            raise DashboardError(f"cannot serve the dashboard on {h.host}:{h.port}: {why}")
        log.info("dashboard on %s (actions %s; reads %s)", self.url,
                 "enabled" if h.token else "disabled: no [http] token",
                 "need a login" if h.login_required else "open (loopback)")

    def _tls(self) -> dict:
        """uvicorn's ssl_certfile/ssl_keyfile for [http] tls_cert/tls_key (relative to the
        config file); a missing or unreadable file stops the start with a one-line error."""
        h = self.cfg.http
        if not h.tls:
            return {}
        import ssl
        cert, key = self.cfg.path(h.tls_cert), self.cfg.path(h.tls_key)
        for what, p in (("tls_cert", cert), ("tls_key", key)):
            if not p.is_file():
                raise ConfigError(f"[http] {what} {str(p)!r} not found",
                                  hint="give the PEM file's path (relative to cloud.toml's folder)")
        try:   # what uvicorn does at bind time, here to name the file in the error
            ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(cert, key)
        except (ssl.SSLError, OSError) as exc:
            raise ConfigError(f"[http] tls_cert {str(cert)!r} / tls_key {str(key)!r} do not load: "
                              f"{exc.strerror or exc}",
                              hint="give a PEM certificate and its unencrypted PEM key") from None
        return {"ssl_certfile": str(cert), "ssl_keyfile": str(key)}

    def _serve(self) -> None:
        try:
            self.server.run()
        except BaseException as exc:   # uvicorn exits (SystemExit) when it cannot bind
            self._error = exc if not isinstance(exc, SystemExit) else "address in use or not allowed"

    async def close(self) -> None:
        if self.ctx is not None:
            self.ctx.hub.close()      # end the event streams first, or shutdown waits on them
            if self.ctx.fleet is not None:
                self.ctx.fleet.close()
                self.ctx.fleet = None
        if self.server is not None:
            self.server.should_exit = True
        if self._thread is not None:
            await asyncio.get_running_loop().run_in_executor(None, self._thread.join, 10.0)
        if self.ctx is not None:
            self.ctx.requests.close()
