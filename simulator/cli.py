"""`machdr-sim`: the virtual machine tool — analytic responses, margins and trajectory tests."""

from __future__ import annotations

import math
from enum import Enum
from typing import Annotated, Optional

import numpy as np
import typer

from machdr.shared import machine as machines
from machdr.shared import margins, model
from machdr.shared.clitools import debug_option, emit_json, main_of, set_debug
from machdr.shared.errors import ConfigError

app = typer.Typer(no_args_is_help=True, add_completion=False,
                  help="The virtual MCU-5X / any machine file: analytic FRFs, margins, trajectory tests.")

MachineOpt = Annotated[str, typer.Option("--machine", "-m",
                                         help="Machine TOML file or built-in name (mcu5x).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON document.")]


class LoopName(str, Enum):
    velocity = "velocity"
    position = "position"


@app.callback()
def _root(debug: Annotated[bool, debug_option()] = False) -> None:
    set_debug(debug)


def axis_metrics(axis) -> dict:
    """Velocity- and position-loop metrics of one axis at its configured gains."""
    d, g = model.Drive.from_axis(axis), model.Gains.from_config(axis.gains)
    out = {lp: margins.loop_metrics(d, g, lp).as_dict() for lp in model.LOOPS}
    return {"stable": out["velocity"]["stable"] and out["position"]["stable"], **out}


@app.command()
def frf(machine: MachineOpt = "mcu5x",
        axis: Annotated[str, typer.Option("--axis", "-a", help="Axis name, e.g. X.")] = "X",
        loop: Annotated[LoopName, typer.Option(help="Which loop.")] = LoopName.position,
        open_: Annotated[bool, typer.Option("--open", help="Open loop instead of closed.")] = False,
        fmin_hz: Annotated[float, typer.Option(min=1e-3)] = 1.0,
        fmax_hz: Annotated[float, typer.Option(min=1e-3)] = 1000.0,
        points: Annotated[int, typer.Option(min=2, max=100_000)] = 400,
        json_: JsonOpt = False) -> None:
    """Analytic frequency response of one loop at the machine file's gains."""
    m = machines.load(machine)
    ax = m.axis(axis)
    if fmax_hz <= fmin_hz:
        raise ConfigError(f"--fmax-hz {fmax_hz} must exceed --fmin-hz {fmin_hz}")
    f = np.geomspace(fmin_hz, fmax_hz, points)
    h = model.response(model.Drive.from_axis(ax), model.Gains.from_config(ax.gains),
                       loop.value, not open_, 2 * math.pi * f)
    doc = {"axis": axis.upper(), "loop": loop.value, "closed": not open_, "freq_hz": f,
           "mag": np.abs(h), "phase_deg": np.degrees(np.unwrap(np.angle(h)))}
    if json_:
        emit_json(doc)
        return
    typer.echo(f"{'freq_hz':>12} {'mag_db':>10} {'phase_deg':>10}")
    for fi, mi, pi in zip(f, doc["mag"], doc["phase_deg"]):
        typer.echo(f"{fi:12.4g} {20 * math.log10(mi):10.3f} {pi:10.2f}")


@app.command(name="margins")
def margins_cmd(machine: MachineOpt = "mcu5x",
                axis: Annotated[Optional[str], typer.Option("--axis", "-a")] = None,
                json_: JsonOpt = False) -> None:
    """Gain/phase margins, closed-loop peak and bandwidth of each axis's loops."""
    m = machines.load(machine)
    names = [m.axis(axis) and axis.upper()] if axis else list(m.axes)
    rows = [{"axis": n, **axis_metrics(m.axes[n])} for n in names]
    if json_:
        emit_json(rows)
        return
    fmt = lambda v, p: "inf" if v is None else f"{v:.{p}f}"  # noqa: E731
    typer.echo(f"{'axis':4} {'loop':8} {'GM dB':>7} {'PM deg':>7} {'peak dB':>8} {'BW Hz':>8}  stable")
    for r in rows:
        for lp in model.LOOPS:
            x = r[lp]
            typer.echo(f"{r['axis']:4} {lp:8} {fmt(x['gm_db'], 1):>7} {fmt(x['pm_deg'], 1):>7} "
                       f"{fmt(x['peak_db'], 2):>8} {fmt(x['bw_hz'], 2):>8}  {x['stable']}")


main = main_of(app, "machdr-sim")
