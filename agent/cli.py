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
    position_mm: Annotated[Optional[list[float]], number_option(
        "--position-mm", min=-1e5, max=1e5,
        help="Capture a linear axis here: moved there first (inside the envelope), back after. "
             "Repeatable: one capture per position, in the order given.")] = None,
    position_deg: Annotated[Optional[list[float]], number_option(
        "--position-deg", min=-1e5, max=1e5, help="The same for a rotary axis.")] = None,
    plan: Annotated[bool, typer.Option(
        "--plan", help="Capture at the travel's ends (inset inside the envelope) and its middle.")] = False,
    repeat: Annotated[int, typer.Option(
        "--repeat", min=1, max=50, help="Capture N times at each position (the run-to-run spread).")] = 1,
    payload_kg: Annotated[Optional[float], number_option(
        "--payload-kg", min=0.0, max=1e5,
        help="Load on the table (kg), recorded in the file for the identification.")] = None,
) -> None:
    """Excite one axis with a safe chirp, record it to MCAP and publish it to the cloud.

    With `--plan`, several `--position-mm`/`--position-deg` or `--repeat N`: a capture plan,
    one capture file per position and repeat (docs/capture.md, "Capture plan")."""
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
    positions = _positions(m.axis(name), name, position_mm, position_deg, plan)
    several = plan or len(positions) > 1 or repeat > 1
    if several and dry_run:
        raise UsageError("--dry-run plans one capture", hint="dry-run each --position-mm on its own")
    if payload_kg is not None and m.axis(name).kind != "linear":
        raise UsageError(f"axis {name} is rotary: it has no table mass", hint="drop --payload-kg")
    job = cap.AxisCapture(m, name, loops, cfg, machine_id=machine_id, duration_s=duration_s,
                          driver_name=None, position=positions[0] if positions else None,
                          payload_kg=payload_kg)
    if not dry_run and cap_daemon(cfg, job, positions, plan, repeat, no_publish, json_, several):
        return
    drv_name = (driver.value if driver else cfg.agent.driver)
    if replay and drv_name != "replay":
        drv_name = "replay"
    fixed = None
    if drv_name == "replay":
        fixed = excitation_of(replay or cfg.path(cfg.replay.file)) if (replay or cfg.replay.file) else None
    zsec = _zenoh(cfg, connect)
    job = replace(job, fixed=fixed, driver_name=drv_name)
    drv = open_driver(drv_name, m, cfg, file=replay, seed=seed)
    out_dir = out or cfg.path(cfg.agent.out_dir)
    try:
        start = job.start(drv)
        if dry_run:
            return _dry_run(job.plan(start, check=False), json_)
        if not no_publish and zsec is not None:   # spooled as soon as written, then uploaded below
            job = replace(job, spool=_spool(cfg, spool))
        if several:
            # --repeat N alone: N captures where the axis stands, each moved back there first
            # (a chirp leaves the axis a little off its start: on the simulated X 1.4 mm)
            where = positions or (cap.plan_positions(job, start) if plan else [start.position])
            results = _run_plan(job, drv, start, where, repeat, out_dir, show=not json_)
        else:
            results = [_run_with_progress(job, drv, job.plan(start), out_dir, show=not json_)]
    finally:
        drv.close()
    _report(cfg, job, zsec, results, no_publish, machine_id, json_, several)


def _report(cfg, job, zsec, results: list, no_publish: bool, machine_id: str, json_: bool,
            several: bool) -> None:
    """Upload what was spooled and say what happened to each capture; exit 1 if one aborted."""
    sp = job.spool
    ids = [r.capture_id for r in results]
    published, upload = {i: False for i in ids}, "not published (--no-publish)" if no_publish else ""
    if not no_publish and zsec is None:
        upload = "not published (no Zenoh endpoint: give --connect, [zenoh] connect or role_file)"
    elif sp is not None:
        sent = _upload(cfg, zsec, sp, machine_id)
        mine = [sent.get(i) for i in ids]
        published = {i: bool(x and x.delivered) for i, x in zip(ids, mine)}
        left = len(sp.pending())
        last = mine[-1]
        if all(published.values()):
            upload = f"published and acknowledged ({last.ack.status})"
        elif last and last.ack is not None and not last.delivered:
            upload = f"{last.ack.status} by the cloud: {last.ack.reason}"
        else:
            bad = next((x for x in mine if not (x and x.delivered)), None)
            upload = f"upload pending: {bad.note if bad else 'not sent'}"
        if left:
            upload += f"; {left} capture(s) pending in {sp.pending_dir}"
    ax = job.machine.axis(job.axis)
    scale, unit = (1e3, "mm") if ax.kind == "linear" else (180 / math.pi, "deg")
    if json_:
        one = results[-1]
        doc = {"capture_id": one.capture_id, "files": [str(r.path.resolve()) for r in results],
               "published": all(published.values()), "aborted": any(r.aborted for r in results),
               "reason": next((r.reason for r in results if r.aborted), one.reason), "upload": upload}
        if several:
            doc["captures"] = [{"capture_id": r.capture_id, "file": str(r.path.resolve()),
                                f"position_{unit}": r.meta.start_position * scale,
                                "payload_kg": r.meta.payload_kg, "aborted": r.aborted,
                                "reason": r.reason, "published": published[r.capture_id]}
                               for r in results]
        emit_json(doc)
    else:
        for r in results:
            where = f" at {r.meta.start_position * scale:.3f} {unit}" if several else ""
            typer.echo(f"capture {r.capture_id}{where}: {r.path}")
            typer.echo(f"  {', '.join(f'{k} {v} samples' for k, v in r.samples.items())}"
                       + (", gains restored" if r.gains_restored else ""))
        typer.echo(f"  {upload}")
    bad = next((r for r in results if r.aborted), None)
    if bad is not None:
        typer.echo(f"machdr-agent: capture aborted: {bad.reason} (hint: the file is written and "
                   "marked aborted; check the axis, then lower the amplitude or fix the cause)",
                   err=True)
        # SystemExit, not typer.Exit: main_of runs click with standalone_mode=False, which turns
        # typer.Exit into a return value that the entry point drops
        raise SystemExit(130 if bad.interrupted else 1)


def _run_plan(job, drv, start, positions: list[float], repeat: int, out_dir: Path,
              show: bool) -> list:
    """A capture plan: every position checked against the envelope before anything moves, then
    ``repeat`` captures at each, in order, each recording its place in the plan (one plan id);
    the axis goes back where it was at the end (not after an aborted capture: it rests where it
    stopped). Stops at the first abort."""
    from . import capture as cap
    from . import move
    jobs = [replace(job, position=p, return_after=False) for p in positions]
    plans = [j.plan(start) for j in jobs]          # SafetyAbort here: nothing has moved
    slots = iter(cap.plan_slots(cap.new_plan_id(job.machine_id or job.machine.id, job.axis),
                                len(positions), repeat))
    results = []
    for j, p in zip(jobs, plans):
        for _ in range(repeat):
            r = _run_with_progress(replace(j, capture_plan=next(slots)), drv, p, out_dir, show)
            results.append(r)
            if r.aborted:
                return results
    move.move_back(drv, job.machine, job.cfg, job.axis, start.position)
    return results


def cap_daemon(cfg, job, positions: list[float], plan: bool, repeat: int, no_publish: bool,
               json_: bool, several: bool) -> bool:
    """A running agent daemon captures (each position and repeat a request of its own, naming
    its place in the plan; with --plan the positions are computed from the machine file's
    gains); False when none runs."""
    from . import capture as cap
    from . import control
    state = cfg.path(cfg.daemon.state_dir)
    if not control.daemon_running(state):
        return False
    if plan and not positions:
        ax = job.machine.axis(job.axis)
        positions = cap.plan_positions(job, cap.Start(ax.gains, 0.0))
    wheres = [p for p in (positions or [None]) for _ in range(repeat)]
    slots = (cap.plan_slots(cap.new_plan_id(job.machine_id or job.machine.id, job.axis),
                            len(positions or [None]), repeat) if several else [None] * len(wheres))
    outs = []
    for i, (p, slot) in enumerate(zip(wheres, slots)):
        if p is None and i:   # --repeat N alone: every repeat where the first one began
            p = outs[0]["start_position"]
        out = control.request(state, "capture", axis=job.axis, loop=_loop_of(job.loops),
                              duration_s=job.duration_s, publish=not no_publish, position=p,
                              payload_kg=job.payload_kg,
                              capture_plan=slot.model_dump(mode="json") if slot else None)
        outs.append(out)
        if not json_:
            typer.echo(f"capture {out['capture_id']} (by the running agent): {out['files'][0]}")
            typer.echo(f"  {out['upload']}")
        if out["aborted"]:
            break
    if json_:
        doc = {k: outs[-1][k] for k in ("capture_id", "files", "published", "aborted", "reason", "upload")}
        if several:
            doc["files"] = [f for o in outs for f in o["files"]]
            doc["captures"] = [{k: o[k] for k in ("capture_id", "files", "aborted", "reason")} for o in outs]
        emit_json(doc)
    if outs[-1]["aborted"]:
        typer.echo(f"machdr-agent: capture aborted: {outs[-1]['reason']}", err=True)
        raise SystemExit(1)
    return True


def _loop_of(loops) -> str:
    return "both" if len(loops) > 1 else loops[0]


def _positions(ax, name: str, position_mm, position_deg, plan: bool) -> list[float]:
    """The capture positions in SI from --position-mm (linear) or --position-deg (rotary)."""
    if position_mm and position_deg:
        raise UsageError("give --position-mm or --position-deg, not both", hint="one per axis kind")
    if position_mm and ax.kind != "linear":
        raise UsageError(f"axis {name} is rotary", hint=f"use --position-deg for {name}")
    if position_deg and ax.kind != "rotary":
        raise UsageError(f"axis {name} is linear", hint=f"use --position-mm for {name}")
    if plan and (position_mm or position_deg):
        raise UsageError("--plan chooses the positions itself",
                         hint="give --plan or the positions, not both")
    return ([x * 1e-3 for x in position_mm] if position_mm
            else [math.radians(x) for x in position_deg] if position_deg else [])


def _run_with_progress(job, drv, plan, out_dir: Path, show: bool):
    """The capture workflow's excitation, recording and spooling, with a progress bar."""
    if not show:
        return job.run(drv, out_dir, plan=plan)
    total = sum(lp.chirp.samples(plan.sample_rate_hz) for lp in plan.loops) + (
        plan.steady.samples if plan.steady else 0)
    seen = {lp.loop: 0 for lp in plan.loops} | {"steady": 0}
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
        if "steady" in doc:
            d = doc["steady"]
            lo, hi = d[f"excursion_{unit}"]
            typer.echo(f"  steady   speeds {', '.join(f'{v:.3g}' for v in d['speeds_rad_s'])} "
                       f"rad/s, {d['duration_s']:.2f} s; excursion [{lo:.4f}, {hi:.4f}] {unit}, "
                       f"peak current {d['peak_current_a']:.2f} A, following error "
                       f"{d[f'peak_following_error_{unit}']:.4f} {unit}")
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
    if c.steady is not None:    # the constant-speed segments
        doc["steady"] = {"samples": len(c.steady), "aborted": c.steady.aborted,
                         "reason": c.steady.reason,
                         "speeds_rad_s": c.meta.steady.speeds_rad_s if c.meta.steady else None}
    if json_:
        emit_json(doc)
        return
    typer.echo(f"{file}: capture {doc['capture_id']} of {doc['machine_id']} axis {doc['axis']} "
               f"({doc['driver']}, {doc['sample_rate_hz']:g} Hz)"
               + (" [recovered]" if c.recovered else ""))
    for k, v in loops.items():
        typer.echo(f"  {k:8} {v['samples']} samples" + (f", aborted: {v['reason']}" if v["aborted"] else ""))
    if "steady" in doc:
        v = doc["steady"]
        typer.echo(f"  steady   {v['samples']} samples" + (f", aborted: {v['reason']}" if v["aborted"] else ""))


@app.command()
def version() -> None:
    """Print the installed version."""
    from importlib.metadata import version as v
    typer.echo(v("machdr"))


from .cli_daemon import register  # noqa: E402  (daemon commands: run, log, pending, apply, rollback)

register(app)
main = main_of(app, "machdr-agent")
