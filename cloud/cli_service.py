"""`machdr-cloud run | monitor | history`: the cloud daemon and the remote views of it."""

from __future__ import annotations

import datetime as dt
import sys
import time
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from machdr.shared.clitools import emit_json, number_option
from machdr.shared.errors import ConfigError, MachdrError

ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c", help="cloud.toml.")]
ConnectOpt = Annotated[Optional[list[str]], typer.Option("--connect", help="Router endpoint (repeatable).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON document.")]
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


class Role(str, Enum):
    all = "all"
    ingest = "ingest"
    monitor = "monitor"
    worker = "worker"
    router = "router"


def _cfg(path: Path | None):
    from . import config
    return config.load(path) if path else config.default()


def run(config_: ConfigOpt = None,
        listen: Annotated[Optional[list[str]],
                          typer.Option("--listen", help="Host the router on this endpoint (repeatable).")] = None,
        connect: Annotated[Optional[list[str]],
                           typer.Option("--connect", help="Join an existing router instead.")] = None,
        data_dir: Annotated[Optional[Path], typer.Option("--data-dir", help="Overrides [cloud] data_dir.")] = None,
        log_level: Annotated[Optional[str], typer.Option("--log-level")] = None,
        role: Annotated[Optional[Role], typer.Option(
            "--role", case_sensitive=False, help="Overrides [cloud] role: all (every part, the default), "
            "or one part of a fleet: ingest, monitor, worker, router (docs/deploy.md).")] = None,
        store_url: Annotated[Optional[str], typer.Option(
            "--store-url", help="Overrides [store] url: postgresql://user@host:port/db.")] = None) -> None:
    """Run the cloud daemon until SIGTERM: ingest, identify, tune, recommend, keep history."""
    from machdr.shared.daemon import setup_logging
    from . import service
    cfg = _cfg(config_)
    if store_url is not None:
        from . import config
        cfg = cfg.model_copy(update={"store": config.StoreSection(**{**cfg.store.model_dump(),
                                                                     "url": store_url})})
    z = {}
    if listen is not None or connect is not None:
        z = {"listen": list(listen or []), "connect": list(connect or [])}
    c = {"data_dir": str(data_dir.resolve())} if data_dir else {}
    if log_level:
        c["log_level"] = log_level.upper()
    if role is not None:
        c["role"] = role.value
    cfg = cfg.model_copy(update={"zenoh": cfg.zenoh.model_copy(update=z) if z else cfg.zenoh,
                                 "cloud": cfg.cloud.model_copy(update=c) if c else cfg.cloud})
    if not cfg.zenoh.listen and not cfg.zenoh.connect and not cfg.zenoh.role_file:
        raise ConfigError("no Zenoh endpoint", hint="give --listen, --connect or [zenoh] role_file")
    setup_logging(cfg.cloud.log_level)
    d, _ = service.build(cfg, cfg.cloud.role)
    raise SystemExit(d.run())


ZenohConfigOpt = Annotated[Optional[Path], typer.Option(
    "--config", "-c", help="A TOML file whose [zenoh] section says how to reach the router "
    "(role_file for TLS; e.g. deploy/monitor.toml); --connect overrides it.")]


def _session(connect: list[str] | None, config_: Path | None, who: str):
    """(an open-session context manager, the section's payload caps)."""
    from machdr.shared import zconf
    section, resolve = zconf.client_section(config_, connect, who, default=[DEFAULT_ROUTER])
    return zconf.client_session(section, resolve, who), section.max_payload_bytes


def monitor(machine: Annotated[Optional[str], typer.Option("--machine", help="Only this machine id.")] = None,
            connect: ConnectOpt = None,
            config_: ZenohConfigOpt = None,
            duration_s: Annotated[Optional[float], number_option(
                "--duration-s", min=0.1, help="Stop after this long (default: until Ctrl-C).")] = None,
            json_: Annotated[bool, typer.Option(
                "--json", help="Print one JSON snapshot at the end (implies --duration-s 3 if not given).")] = False,
            ) -> None:
    """Live view of every machine seen: alive, following error, current, gains, captures, tuning."""
    from .monitor import Fleet, render
    if json_ and duration_s is None:
        duration_s = 3.0
    opened, caps = _session(connect, config_, "machdr-cloud monitor")
    with opened as s:
        fleet = Fleet(machine or "*", caps).start(s)
        try:
            if json_:
                time.sleep(duration_s)
                emit_json(fleet.snapshot())
                return
            from rich.console import Console
            from rich.live import Live
            end = time.monotonic() + (duration_s or float("inf"))
            # into a file or pipe rich would assume 80 columns and cut every cell to "ga…"
            console = Console() if sys.stdout.isatty() else Console(width=200)
            with Live(render(fleet.snapshot()), refresh_per_second=4, screen=False,
                      console=console) as live:
                while time.monotonic() < end:
                    time.sleep(0.25)
                    live.update(render(fleet.snapshot()))
        except KeyboardInterrupt:
            pass
        finally:
            fleet.close()


def history(machine_id: Annotated[str, typer.Argument(help="Machine id, e.g. mcu5x.")],
            connect: ConnectOpt = None,
            config_: ZenohConfigOpt = None,
            data_dir: Annotated[Optional[Path], typer.Option(
                "--data-dir", help="Read the history database here instead of asking the cloud.")] = None,
            json_: JsonOpt = False) -> None:
    """Tuning history of one machine: captures, models, recommendations, applied changes."""
    from machdr.shared import topics
    topics.check_id(machine_id)   # refused as every command that names a machine refuses it
    if data_dir is not None:
        from .store import Store
        p = data_dir / "history.db"
        if not p.exists():
            raise ConfigError(f"no history database at {p}", hint="give the cloud's --data-dir")
        st = Store(p)
        try:
            known = st.machine_ids()
            events = st.history(machine_id) if machine_id in known else []
        finally:
            st.close()
    else:
        from .monitor import query
        opened, caps = _session(connect, config_, "machdr-cloud history")
        with opened as s:
            try:
                events = query(s, machine_id, "history", caps=caps)
                known = [machine_id] if events else [m["machine_id"] for m in
                                                     query(s, machine_id, "machines", caps=caps)]
            except LookupError as exc:
                raise MachdrError(f"the cloud did not answer: {exc}",
                                  hint="is `machdr-cloud run` up? or pass --data-dir") from None
    if machine_id not in known:
        raise MachdrError(f"no machine {machine_id!r} in the history",
                          hint=(f"known machines: {', '.join(known)}" if known else
                                "the history has no machines yet") +
                               " (`machdr-cloud monitor` lists the live ones)")
    if json_:
        emit_json(events)
        return
    width = max((len(str(e["id"])) for e in events), default=0)   # whole ids: they must be told apart
    for e in events:
        t = dt.datetime.fromtimestamp(e["at"] or 0, dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S")
        det = e.get("detail") or {}
        extra = det.get("reason") or det.get("status") or ""
        if e["kind"] == "capture":
            extra = (",".join(det.get("loops") or []) + (" ABORTED" if det.get("aborted") else "")
                     + ("" if det.get("received", True) else " (not received yet)")
                     + (f": {det['reason']}" if det.get("reason") else ""))
        typer.echo(f"{t}  {e['kind']:15} {e.get('axis') or '-':2} {str(e['id']):{width}} {extra}")


def register(app: typer.Typer) -> None:
    app.command("run")(run)
    app.command("monitor")(monitor)
    app.command("history")(history)
    app.command("demo")(demo)


def demo(out: Annotated[Optional[Path], typer.Option("--out", help="Output folder (default: out/demo-<time>).")] = None,
         duration_s: Annotated[float, number_option("--duration-s", min=1.0, max=60.0, help="Chirp per loop.")] = 10.0,
         json_: JsonOpt = False) -> None:
    """Run the whole system on the simulated MCU-5X: capture, identify, tune, apply, verify, report."""
    from . import demo as d
    folder = (out or Path("out") / time.strftime("demo-%Y%m%d-%H%M%S")).resolve()
    summary = d.run(folder, duration_s, say=(lambda *_: None) if json_ else typer.echo)
    if json_:
        emit_json(summary)
    else:
        typer.echo("")
        typer.echo(d.tables(summary))
