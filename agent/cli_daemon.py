"""`machdr-agent run | log | pending | apply | rollback`: the daemon and what it did."""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Annotated, Optional

import typer

from machdr.shared.clitools import emit_json
from machdr.shared.errors import ConfigError

ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c", help="agent.toml.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON document.")]
StateOpt = Annotated[Optional[Path], typer.Option("--state-dir", help="Overrides [daemon] state_dir.")]


def _cfg(path: Path | None, state_dir: Path | None = None, **daemon):
    from . import config
    cfg = config.load(path) if path else config.default()
    upd = {k: v for k, v in daemon.items() if v is not None}
    if state_dir is not None:
        upd["state_dir"] = str(state_dir.resolve())
    if upd:
        cfg = cfg.model_copy(update={"daemon": cfg.daemon.model_copy(update=upd)})
    return cfg


def _state(cfg) -> Path:
    return cfg.path(cfg.daemon.state_dir)


def run(config_: ConfigOpt = None,
        connect: Annotated[Optional[list[str]], typer.Option("--connect", help="Router endpoint (repeatable).")] = None,
        policy: Annotated[Optional[str], typer.Option("--policy", help="manual | auto (overrides the config).")] = None,
        state_dir: StateOpt = None,
        log_level: Annotated[str, typer.Option("--log-level")] = "INFO") -> None:
    """Run the agent daemon until SIGTERM: monitoring, uploads, recommendations, control socket."""
    from machdr.shared.daemon import setup_logging
    from . import daemon as agentd
    if policy not in (None, "manual", "auto"):
        raise ConfigError(f"--policy {policy!r} is not manual or auto")
    cfg = _cfg(config_, state_dir, policy=policy)
    if connect:
        cfg = cfg.model_copy(update={"zenoh": cfg.zenoh.model_copy(update={"connect": list(connect),
                                                                         "role_file": None})})
    setup_logging(log_level)
    d, _ = agentd.build(cfg)
    raise SystemExit(d.run())


def _fmt_gains(g: dict | None) -> str:
    return "-" if not g else " ".join(f"{k}={v:.4g}" for k, v in g.items())


def log_cmd(config_: ConfigOpt = None, state_dir: StateOpt = None,
            axis: Annotated[Optional[str], typer.Option("--axis", "-a")] = None,
            limit: Annotated[int, typer.Option(min=1)] = 50, json_: JsonOpt = False) -> None:
    """Show the audit log: every capture, recommendation, apply, refusal and rollback."""
    from .audit import AuditLog
    cfg = _cfg(config_, state_dir)
    p = _state(cfg) / "audit.db"
    if not p.exists():
        raise ConfigError(f"no audit log at {p}", hint="has `machdr-agent run` run with this state dir?")
    log = AuditLog(p, cfg.agent.machine_id or "")
    rows = log.entries(axis=axis.upper() if axis else None, limit=limit)
    log.close()
    if json_:
        emit_json([e.as_dict() for e in rows])
        return
    for e in rows:
        t = dt.datetime.fromtimestamp(e.at, dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S")
        typer.echo(f"{t} {e.change_id[:12]} {e.action:11} {e.axis or '-':2} "
                   f"{_fmt_gains(e.before)} -> {_fmt_gains(e.after)}  {e.reason}")


def pending(config_: ConfigOpt = None, state_dir: StateOpt = None, json_: JsonOpt = False) -> None:
    """List recommendations waiting for `machdr-agent apply` (manual policy)."""
    from . import control
    cfg = _cfg(config_, state_dir)
    if control.daemon_running(_state(cfg)):
        recs = control.request(_state(cfg), "pending")["pending"]
    else:
        from machdr.shared.recommendation import Recommendation
        recs = [Recommendation.from_bytes(p.read_bytes()).model_dump(mode="json")
                for p in sorted((_state(cfg) / "pending").glob("*.json"))]
    if json_:
        emit_json(recs)
        return
    if not recs:
        typer.echo("no pending recommendations")
    for r in recs:
        typer.echo(f"{r['rec_id']}  {r['created_utc']}  {r['reason']}")
        for a in r["axes"]:
            typer.echo(f"    {a['axis']}: {_fmt_gains(a['before'])} -> {_fmt_gains(a['after'])}")


def _need_daemon(cfg):
    from . import control
    if not control.daemon_running(_state(cfg)):
        raise ConfigError("the agent daemon is not running",
                          hint="start `machdr-agent run` (it owns the driver), then retry")


def apply_cmd(rec_id: Annotated[str, typer.Argument(help="Id from `machdr-agent pending`.")],
              config_: ConfigOpt = None, state_dir: StateOpt = None,
              who: Annotated[str, typer.Option("--who", help="Recorded in the audit log.")] = "operator",
              json_: JsonOpt = False) -> None:
    """Apply a pending recommendation (checked again first; read back; logged)."""
    from . import control
    cfg = _cfg(config_, state_dir)
    _need_daemon(cfg)
    out = control.request(_state(cfg), "apply", rec_id=rec_id, who=who)
    emit_json(out) if json_ else typer.echo(f"{rec_id}: {out.get('status')} {out.get('reason', '')}")


def rollback(to: Annotated[Optional[str], typer.Option(
                 "--to", help="Restore the gains from before this change id.")] = None,
             config_: ConfigOpt = None, state_dir: StateOpt = None, json_: JsonOpt = False) -> None:
    """Undo the last applied recommendation (or one change with --to); read back, logged."""
    from . import control
    cfg = _cfg(config_, state_dir)
    _need_daemon(cfg)
    out = control.request(_state(cfg), "rollback", to=to)
    emit_json(out) if json_ else typer.echo(f"rolled back: {out['rolled_back']}")


def register(app: typer.Typer) -> None:
    app.command("run")(run)
    app.command("log")(log_cmd)
    app.command("pending")(pending)
    app.command("apply")(apply_cmd)
    app.command("rollback")(rollback)
