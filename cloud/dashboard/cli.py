"""`machdr-cloud dashboard`: the dashboard alone, against a cloud's data folder.

Reads the same history database as `machdr-cloud run` (SQLite in WAL mode: both may run at
once). With ``--connect`` (or ``[zenoh] connect`` in the config) it joins the router for live
updates and actions; without, it shows the history only and actions answer 503.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from machdr.shared.errors import ConfigError


def dashboard(config_: Annotated[Optional[Path], typer.Option(
                  "--config", "-c", help="cloud.toml ([http], [cloud] data_dir, machines).")] = None,
              data_dir: Annotated[Optional[Path], typer.Option(
                  "--data-dir", help="The cloud's data folder (history.db); overrides [cloud] data_dir.")] = None,
              connect: Annotated[Optional[list[str]], typer.Option(
                  "--connect", help="Router endpoint for live updates and actions (repeatable; "
                  "else the config's [zenoh] if it joins a router, e.g. role_file = \"monitor\").")] = None,
              host: Annotated[Optional[str], typer.Option(
                  "--host", help="Overrides [http] host (default 127.0.0.1).")] = None,
              port: Annotated[Optional[int], typer.Option(
                  "--port", min=1, max=65535, help="Overrides [http] port.")] = None,
              log_level: Annotated[Optional[str], typer.Option("--log-level")] = None) -> None:
    """Serve the web dashboard until SIGTERM (read-only unless [http] token is set)."""
    from machdr.cloud import config as cconf
    from machdr.cloud.store import Store
    from machdr.shared.daemon import Daemon, setup_logging

    from .component import DashboardComponent
    cfg = cconf.load(config_) if config_ else cconf.default()
    http = {k: v for k, v in (("host", host), ("port", port)) if v is not None}
    if http:   # validated again: --host 0.0.0.0 needs TLS and the token as the file's host does
        cfg = cconf.parse({**cfg.model_dump(exclude_unset=True, mode="json"),
                           "http": {**cfg.http.model_dump(exclude_unset=True), **http}},
                          str(config_ or "--host/--port"), cfg.base_dir)
    data = Path(data_dir) if data_dir else cfg.path(cfg.cloud.data_dir)
    db = data / "history.db"
    if not db.is_file():
        raise ConfigError(f"no history database at {db}",
                          hint="give the cloud's --data-dir (the folder with history.db)")
    setup_logging((log_level or cfg.cloud.log_level).upper())
    store = Store(db)
    z = _zenoh(cfg, connect)
    if z is None:
        import logging
        logging.getLogger("machdr.cloud.dashboard").info(
            "no --connect, and the config's [zenoh] hosts a router rather than joining one: "
            "history only (no live updates, actions answer 503)")

    class StoreComponent:
        name = "history"

        async def start(self, daemon):
            pass

        async def close(self):
            store.close()

    comps = [StoreComponent()] + ([z] if z else []) + [
        DashboardComponent(cfg, store, z, enabled=True, data_dir=data)]
    raise SystemExit(Daemon("machdr-dashboard", comps).run())


def _zenoh(cfg, connect: list[str] | None):
    """The dashboard's session as a client of the router: ``--connect`` endpoints, else the
    config's [zenoh] if it joins a router (connect, or a client role file); None otherwise."""
    from machdr.shared.daemon import ZenohComponent
    z = cfg.zenoh
    if connect:
        z = z.model_copy(update={"connect": list(connect), "listen": [], "role_file": None})
    elif not z.role_file:
        if not z.connect:
            return None
        z = z.model_copy(update={"listen": []})
    comp = ZenohComponent.of(z, cfg.path, "machdr-cloud dashboard", may_listen=False)
    return None if comp.hosts_router else comp


def register(app: typer.Typer) -> None:
    """Add ``dashboard`` to a typer app (machdr-cloud)."""
    app.command("dashboard")(dashboard)


def main() -> None:   # `python -m machdr.cloud.dashboard.cli` before the command is registered
    from machdr.shared.clitools import main_of
    app = typer.Typer(add_completion=False, rich_markup_mode="markdown")
    register(app)

    @app.callback()
    def _root() -> None:
        pass
    main_of(app, "machdr-cloud")()


if __name__ == "__main__":
    main()
