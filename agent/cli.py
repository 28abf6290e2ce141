"""`machdr-agent`: the edge agent's command line (a thin layer over agent.capture/spool/publish)."""

from __future__ import annotations

import logging
import math
import sys
from dataclasses import replace
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from machdr.shared.clitools import debug_option, emit_json, main_of, number_option, set_debug
from machdr.shared.errors import SafetyAbort, UsageError

app = typer.Typer(no_args_is_help=True, add_completion=False, rich_markup_mode="markdown",
                  help="Machine Dr. edge agent.")  # markdown: "[daemon] x" is not a rich tag


class LoopOpt(str, Enum):
    velocity = "velocity"
    position = "position"
    both = "both"


class DriverOpt(str, Enum):
    sim = "sim"
    replay = "replay"
    linuxcnc = "linuxcnc"


ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c",
                                                   help="agent.toml (default: simulated mcu5x).")]
ConnectOpt = Annotated[Optional[list[str]], typer.Option(
    "--connect", help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; "
    "overrides [zenoh] connect).")]
SpoolOpt = Annotated[Optional[Path], typer.Option("--spool", help="Spool folder (overrides config).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON document.")]


@app.callback()
def _root(debug: Annotated[bool, debug_option()] = False) -> None:
    set_debug(debug)
    logging.basicConfig(level=logging.DEBUG if debug else logging.WARNING,
                        format="%(name)s: %(levelname)s: %(message)s")


def _config(path: Path | None):
    from . import config
    return config.load(path) if path else config.default()


def _spool(cfg, spool: Path | None):
    from .spool import Spool
    return Spool(spool or cfg.path(cfg.agent.spool_dir), cfg.upload.chunk_size_bytes)


def _zenoh(cfg, connect: list[str] | None):
    """The [zenoh] section to publish with (``--connect`` replaces its endpoints and role
    file), or None when it names no router at all."""
    z = cfg.zenoh
    if connect:
        z = z.model_copy(update={"connect": list(connect), "role_file": None})
    return z if (z.connect or z.role_file) else None


def _upload(cfg, zenoh_section, spool, machine_id: str, only: set[str] | None = None):
    """Send pending captures; returns {capture_id: UploadResult-or-note}."""
    from machdr.shared import zconf
    from .publish import UploadResult, capture_signer, flush
    config = zenoh_section.checked_config(cfg.path, "machdr-agent", may_listen=False)
    try:
        with zconf.opened(config, f"session to {zenoh_section.described()}") as s:
            return {r.capture_id: r for r in flush(spool, s, machine_id, cfg.upload, only,
                                                     zenoh_section.max_payload_bytes,
                                                     capture_signer(cfg))}
    except zconf.ZenohError as exc:
        note = f"router unreachable ({exc.oneline()})"
        return {e.capture_id: UploadResult(e.capture_id, None, note) for e in spool.pending()
                if only is None or e.capture_id in only}


@app.command()
def capture(
    axis: Annotated[str, typer.Option("--axis", "-a", help="Axis to excite, e.g. Y.")],
    loop: Annotated[LoopOpt, typer.Option("--loop", "-l", help="Which loop(s).")] = LoopOpt.both,
    config_: ConfigOpt = None,
    machine: Annotated[Optional[str], typer.Option("--machine", "-m",
                       help="Machine TOML file or built-in name (overrides [agent] machine).")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Folder for the MCAP file.")] = None,
    no_publish: Annotated[bool, typer.Option("--no-publish", help="Do not spool or upload.")] = False,
    dry_run: Annotated[bool, typer.Option("--dry-run",
                       help="Predict excursion, current and duration; move nothing.")] = False,
    json_: JsonOpt = False,
    duration_s: Annotated[Optional[float], number_option("--duration-s", min=0.1, max=600.0,
                          help="Chirp duration per loop (overrides the config).")] = None,
    connect: ConnectOpt = None,
    spool: SpoolOpt = None,
    driver: Annotated[Optional[DriverOpt], typer.Option("--driver",
                      help="Driver (overrides [agent] driver).")] = None,
    replay: Annotated[Optional[Path], typer.Option("--replay",
                      help="Capture file for the replay driver.")] = None,
    seed: Annotated[Optional[int], typer.Option("--seed", help="Simulator noise seed.")] = None,
    position_mm: Annotated[Optional[float], number_option(
        "--position-mm", min=-1e5, max=1e5,
        help="Capture a linear axis here: moved there first (inside the envelope), back after.")] = None,
    position_deg: Annotated[Optional[float], number_option(
        "--position-deg", min=-1e5, max=1e5, help="The same for a rotary axis.")] = None,
) -> None:
    """Excite one axis with a safe chirp, record it to MCAP and publish it to the cloud."""
    from machdr.shared import machine as machines
    from . import capture as cap
    from .drivers import open_driver
    from .replay import excitation_of

    cfg = _config(config_)
    m = machines.load(machine or cfg.machine_spec())
    name = axis.upper()
    m.axis(name)
    machine_id = cfg.agent.machine_id or m.id
    loops = cap.loop_names(loop.value)
    position = _position(m.axis(name), name, position_mm, position_deg)
    if not dry_run and _via_daemon(cfg, name, loop.value, duration_s, no_publish, json_, position):
        return
    drv_name = (driver.value if driver else cfg.agent.driver)
    if replay and drv_name != "replay":
        drv_name = "replay"
    fixed = None
    if drv_name == "replay":
        fixed = excitation_of(replay or cfg.path(cfg.replay.file)) if (replay or cfg.replay.file) else None
    zsec = _zenoh(cfg, connect)
    job = cap.AxisCapture(m, name, loops, cfg, machine_id=machine_id, duration_s=duration_s,
                          fixed=fixed, driver_name=drv_name, position=position)
    drv = open_driver(drv_name, m, cfg, file=replay, seed=seed)
    try:
        start = job.start(drv)
        if dry_run:
            return _dry_run(job.plan(start, check=False), json_)
        plan = job.plan(start)
        if not no_publish and zsec is not None:   # spooled as soon as written, then uploaded below
            job = replace(job, spool=_spool(cfg, spool))
        result = _run_with_progress(job, drv, plan, out or cfg.path(cfg.agent.out_dir),
                                    show=not json_)
    finally:
        drv.close()
    sp = job.spool
    published, upload = False, "not published (--no-publish)" if no_publish else ""
    if not no_publish and zsec is None:
        upload = "not published (no Zenoh endpoint: give --connect, [zenoh] connect or role_file)"
    elif sp is not None:
        results = _upload(cfg, zsec, sp, machine_id)
        mine = results.get(result.capture_id)
        published = bool(mine and mine.delivered)
        left = len(sp.pending())
        if published:
            upload = f"published and acknowledged ({mine.ack.status})"
        elif mine and mine.ack is not None:
            upload = f"{mine.ack.status} by the cloud: {mine.ack.reason}"
        else:
            upload = f"upload pending: {mine.note if mine else 'not sent'}"
        if left:
            upload += f"; {left} capture(s) pending in {sp.pending_dir}"
    if json_:
        emit_json({"capture_id": result.capture_id, "files": [str(result.path.resolve())],
                   "published": published, "aborted": result.aborted, "reason": result.reason,
                   "upload": upload})
    else:
        typer.echo(f"capture {result.capture_id}: {result.path}")
        typer.echo(f"  {', '.join(f'{k} {v} samples' for k, v in result.samples.items())}"
                   + (", gains restored" if result.gains_restored else ""))
        typer.echo(f"  {upload}")
    if result.aborted:
        typer.echo(f"machdr-agent: capture aborted: {result.reason} (hint: the file is written and "
                   "marked aborted; check the axis, then lower the amplitude or fix the cause)",
                   err=True)
        # SystemExit, not typer.Exit: main_of runs click with standalone_mode=False, which turns
        # typer.Exit into a return value that the entry point drops
        raise SystemExit(130 if result.interrupted else 1)


def _position(ax, name: str, position_mm, position_deg) -> float | None:
    """The capture position in SI from --position-mm (linear) or --position-deg (rotary)."""
    if position_mm is not None and position_deg is not None:
        raise UsageError("give --position-mm or --position-deg, not both", hint="one per axis kind")
    if position_mm is not None and ax.kind != "linear":
        raise UsageError(f"axis {name} is rotary", hint=f"use --position-deg for {name}")
    if position_deg is not None and ax.kind != "rotary":
        raise UsageError(f"axis {name} is linear", hint=f"use --position-mm for {name}")
    return (position_mm * 1e-3 if position_mm is not None
            else math.radians(position_deg) if position_deg is not None else None)


def _via_daemon(cfg, axis: str, loop: str, duration_s, no_publish: bool, json_: bool,
                position: float | None = None) -> bool:
    """If an agent daemon owns the driver, ask it to capture; False when there is none."""
    from . import control
    state = cfg.path(cfg.daemon.state_dir)
    if not control.daemon_running(state):
        return False
    out = control.request(state, "capture", axis=axis, loop=loop, duration_s=duration_s,
                          publish=not no_publish, position=position)
    if json_:
        emit_json({k: out[k] for k in ("capture_id", "files", "published", "aborted", "reason", "upload")})
    else:
        typer.echo(f"capture {out['capture_id']} (by the running agent): {out['files'][0]}")
        typer.echo(f"  {out['upload']}")
    if out["aborted"]:
        typer.echo(f"machdr-agent: capture aborted: {out['reason']}", err=True)
        raise SystemExit(1)
    return True


def _run_with_progress(job, drv, plan, out_dir: Path, show: bool):
    """The capture workflow's excitation, recording and spooling, with a progress bar."""
    if not show:
        return job.run(drv, out_dir, plan=plan)
    total = sum(lp.chirp.samples(plan.sample_rate_hz) for lp in plan.loops)
    seen = {lp.loop: 0 for lp in plan.loops}
    with typer.progressbar(length=total, label=f"exciting {plan.axis}", file=sys.stderr) as bar:
        def progress(loop: str, done: int, _n: int) -> None:
            bar.update(done - seen[loop])
            seen[loop] = done
        return job.run(drv, out_dir, plan=plan, progress=progress)


def _dry_run(plan, json_: bool) -> None:
    doc = plan.summary()
    try:
        plan.check()
        doc["safe"], doc["problem"] = True, ""
    except SafetyAbort as exc:
        doc["safe"], doc["problem"] = False, exc.oneline()
    if json_:
        emit_json(doc)
    else:
        unit = "mm" if plan.machine.axis(plan.axis).kind == "linear" else "deg"
        typer.echo(f"dry run: axis {plan.axis} of {plan.machine_id}, {doc['duration_s']:g} s, "
                   f"gains {doc['gains']}")
        for loop, d in doc["loops"].items():
            e = d["excitation"]
            lo, hi = d[f"excursion_{unit}"]
            typer.echo(f"  {loop:8} chirp {e['f0_hz']:g}-{e['f1_hz']:g} Hz, {e['duration_s']:g} s, "
                       f"amplitude {e['amplitude']:.3g} {e['amplitude_unit']} ({e['amplitude_source']})"
                       f"; excursion [{lo:.4f}, {hi:.4f}] {unit}, peak current "
                       f"{d['peak_current_a']:.2f} A, following error "
                       f"{d[f'peak_following_error_{unit}']:.4f} {unit}")
        typer.echo("  envelope: " + ("ok" if doc["safe"] else doc["problem"]))
    if not doc["safe"]:
        raise SafetyAbort(doc["problem"].split(" (hint:")[0], hint="see the dry-run report")


@app.command()
def upload(config_: ConfigOpt = None, connect: ConnectOpt = None, spool: SpoolOpt = None,
           json_: JsonOpt = False) -> None:
    """Send every pending capture in the spool again; acknowledged ones leave it."""
    from machdr.shared import machine as machines
    from machdr.shared.errors import ConfigError
    cfg = _config(config_)
    zsec = _zenoh(cfg, connect)
    if zsec is None:
        raise ConfigError("no Zenoh endpoint to upload to",
                          hint="give --connect tcp/HOST:PORT, or [zenoh] connect or role_file in agent.toml")
    machine_id = cfg.agent.machine_id or machines.load(cfg.machine_spec()).id
    sp = _spool(cfg, spool)
    results = _upload(cfg, zsec, sp, machine_id)
    rows = [{"capture_id": cid, "published": r.delivered,
             "status": r.ack.status if r.ack else "pending", "note": r.note}
            for cid, r in results.items()]
    if json_:
        emit_json({"results": rows, "pending": [e.capture_id for e in sp.pending()]})
        return
    for r in rows:
        typer.echo(f"{r['capture_id']}: {r['status']} {r['note']}".rstrip())
    typer.echo(f"{len(sp.pending())} capture(s) pending")


@app.command(name="spool")
def spool_cmd(config_: ConfigOpt = None, spool: SpoolOpt = None, json_: JsonOpt = False) -> None:
    """List the captures waiting for the cloud's acknowledgement."""
    cfg = _config(config_)
    sp = _spool(cfg, spool)
    rows = [{"capture_id": e.capture_id, "axis": e.manifest.axis, "size_bytes": e.manifest.size_bytes,
             "sha256": e.manifest.sha256, "file": str(e.path)} for e in sp.pending()]
    if json_:
        emit_json(rows)
        return
    for r in rows:
        typer.echo(f"{r['capture_id']}  {r['axis']}  {r['size_bytes']} B  {r['file']}")
    typer.echo(f"{len(rows)} capture(s) pending in {sp.pending_dir}")


@app.command()
def inspect(file: Annotated[Path, typer.Argument(help="A capture file (.mcap or .mcap.part).")],
            recover: Annotated[bool, typer.Option("--recover",
                               help="Read what an interrupted file holds.")] = False,
            json_: JsonOpt = False) -> None:
    """Check a capture file and summarise it (metadata, samples per loop, abort state)."""
    import numpy as np
    from machdr.shared import capturefile
    c = capturefile.read(file, recover=recover)
    loops = {k: {"samples": len(r), "aborted": r.aborted, "reason": r.reason,
                 "peak_current_a": float(np.max(np.abs(r.current_a))) if len(r) else math.nan}
             for k, r in c.recordings.items()}
    doc = {"file": str(file), "capture_id": c.meta.capture_id, "machine_id": c.meta.machine_id,
           "axis": c.meta.axis, "driver": c.meta.driver, "sample_rate_hz": c.meta.sample_rate_hz,
           "gains": c.meta.gains.model_dump(), "aborted": c.meta.aborted, "reason": c.meta.reason,
           "recovered": c.recovered, "loops": loops}
    if json_:
        emit_json(doc)
        return
    typer.echo(f"{file}: capture {doc['capture_id']} of {doc['machine_id']} axis {doc['axis']} "
               f"({doc['driver']}, {doc['sample_rate_hz']:g} Hz)"
               + (" [recovered]" if c.recovered else ""))
    for k, v in loops.items():
        typer.echo(f"  {k:8} {v['samples']} samples" + (f", aborted: {v['reason']}" if v["aborted"] else ""))


@app.command()
def version() -> None:
    """Print the installed version."""
    from importlib.metadata import version as v
    typer.echo(v("machdr"))


from .cli_daemon import register  # noqa: E402  (daemon commands: run, log, pending, apply, rollback)

register(app)
main = main_of(app, "machdr-agent")
