"""`machdr-sim`: the virtual machine tool — analytic responses, margins and trajectory tests."""

from __future__ import annotations

import json
import math
import tomllib
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from machdr.shared import machine as machines
from machdr.shared import margins, model, tomlconfig
from machdr.shared.clitools import debug_option, emit_json, main_of, number_option, set_debug
from machdr.shared.errors import ConfigError, UsageError

# tnc640/trajectory pull in numba; imported inside the commands that need them

app = typer.Typer(no_args_is_help=True, add_completion=False, rich_markup_mode="markdown",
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
    d, g = model.Drive.from_axis(axis), axis.gains
    out = {lp: margins.loop_metrics(d, g, lp).as_dict() for lp in model.LOOPS}
    return {"stable": out["velocity"]["stable"] and out["position"]["stable"], **out}


@app.command()
def frf(machine: MachineOpt = "mcu5x",
        axis: Annotated[str, typer.Option("--axis", "-a", help="Axis name, e.g. X.")] = "X",
        loop: Annotated[LoopName, typer.Option(help="Which loop.")] = LoopName.position,
        open_: Annotated[bool, typer.Option("--open", help="Open loop instead of closed.")] = False,
        fmin_hz: Annotated[float, number_option(min=1e-3, max=1e7)] = 1.0,
        fmax_hz: Annotated[float, number_option(min=1e-3, max=1e7)] = 1000.0,
        points: Annotated[int, typer.Option(min=2, max=100_000)] = 400,
        json_: JsonOpt = False) -> None:
    """Analytic frequency response of one loop at the machine file's gains."""
    m = machines.load(machine)
    ax = m.axis(axis)
    if fmax_hz <= fmin_hz:
        raise UsageError(f"--fmax-hz {fmax_hz:g} must exceed --fmin-hz {fmin_hz:g}")
    f = np.geomspace(fmin_hz, fmax_hz, points)
    h = model.response(model.Drive.from_axis(ax), ax.gains,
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


# --- trajectory tests (paper Section 5) ---------------------------------------------------------

GainsOpt = Annotated[Optional[Path], typer.Option(
    "--gains", help="TOML/JSON file: axis -> {kpp, kvp, kvi}, or `machdr-cloud tune --json` output.")]
PeriodsOpt = Annotated[int, typer.Option(min=1, max=1000, help="Whole periods evaluated.")]
RealismOpt = Annotated[bool, typer.Option(
    "--realism/--no-realism", help="Quantisation, noise and friction on (default) or off.")]
GAIN_KEYS = ("kpp", "kvp", "kvi")


def _decode(path: Path) -> dict:
    """A gains file as a dict: JSON by suffix .json, TOML by .toml, else whichever parses."""
    text = tomlconfig.read_text(path, "gains file")
    parsers = {".json": (json.loads,), ".toml": (tomllib.loads,)}.get(
        path.suffix.lower(), (json.loads, tomllib.loads))
    for parse in parsers:
        try:
            doc = parse(text)
        except ValueError:  # JSONDecodeError and TOMLDecodeError are both ValueErrors
            continue
        if isinstance(doc, dict):
            return doc
    raise ConfigError(f"gains file {str(path)!r} is neither a TOML nor a JSON table",
                      hint="write axis -> {kpp, kvp, kvi}, e.g. X = {kpp = 50, kvp = 10, kvi = 1000}")


def _tune_doc(doc: dict) -> dict:
    """`machdr-cloud tune --json` output -> axis -> gains table."""
    out = {}
    for row in doc["axes"]:
        if not isinstance(row, dict) or "axis" not in row or not isinstance(row.get("after"), dict):
            raise ConfigError("gains file: every entry of 'axes' needs 'axis' and an 'after' table")
        out[str(row["axis"])] = row["after"]
    return out


def load_gains(path: Path, m: machines.Machine) -> dict[str, machines.Gains]:
    """Gains per axis from a file; missing gains keep the machine file's, unknown keys fail."""
    doc = _decode(path)
    table = _tune_doc(doc) if isinstance(doc.get("axes"), list) else doc
    out = {}
    for name, g in table.items():
        key, where = str(name).upper(), f"gains file {str(path)!r}"
        if key not in m.axes:
            raise ConfigError(f"{where}: machine {m.id!r} has no axis {name!r}",
                              hint=f"use one of {', '.join(m.axes)}")
        if not isinstance(g, dict) or set(g) - set(GAIN_KEYS):
            extra = sorted(set(g) - set(GAIN_KEYS)) if isinstance(g, dict) else g
            raise ConfigError(f"{where}: axis {key} has unknown entries {extra!r}",
                              hint="use only kpp, kvp and kvi")
        merged = {**m.axes[key].gains.model_dump(), **g}
        out[key] = tomlconfig.validate(machines.Gains, merged, f"{where}: axis {key}",
                                       hint="give kpp, kvp, kvi as positive numbers")
    return out


def _simulator(m: machines.Machine, gains: Optional[Path], realism: bool, seed: Optional[int]):
    """The simulated TNC640 with the file's gains written (checked by the driver)."""
    from machdr.simulator.tnc640 import SimulatedTNC640

    chosen = load_gains(gains, m) if gains else {}
    sim = SimulatedTNC640(m, realism=realism, seed=seed)
    for name, g in chosen.items():
        sim.write_gains(name, g)
    return sim, chosen


def _tracker(sim, limited: dict):
    """sim.follow, also noting the fraction of samples each axis spent at its current limit."""
    def track(axis: str, ref: np.ndarray) -> np.ndarray:
        from machdr.shared.errors import SafetyAbort

        rec = sim.track(axis, ref)
        if rec.aborted:
            raise SafetyAbort(f"axis {rec.axis}: {rec.reason}",
                              hint="lower the feed (or frequency) or the radius, or check the gains")
        limited[rec.axis] = rec.extra["current_limited_samples"] / max(len(rec), 1)
        return rec.position - rec.extra["start_position"]
    return track


def _contour_doc(e, limited: dict, **meta) -> dict:
    mm = lambda d: {k: v * 1e3 for k, v in d.items()}  # noqa: E731
    return {"tracking_rmse_mm": mm(e.tracking_rmse), "tracking_max_mm": mm(e.tracking_max),
            "contour_rmse_mm": e.contour_rmse * 1e3, "contour_max_mm": e.contour_max * 1e3,
            "current_limited_fraction": limited, **meta}


def feed_to_freq_hz(m: machines.Machine, radius_mm: float, feed_mm_min: float) -> float:
    """Revolutions per second of a circle at a feed, or a one-line UsageError when the sample
    rate cannot draw it (fewer than trajectory.MIN_SAMPLES_PER_PERIOD samples a revolution)."""
    from machdr.shared import circle as circ
    from machdr.simulator import trajectory

    if not (radius_mm > 0 and feed_mm_min > 0):
        raise UsageError(f"the radius ({radius_mm:g} mm) and the feed ({feed_mm_min:g} mm/min) "
                         "must be > 0", hint="e.g. --radius-mm 10 --feed-mm-min 6000")
    f = circ.freq_hz(radius_mm * 1e-3, feed_mm_min / 60e3)
    fs = m.machine.sample_rate_hz
    f_max = fs / trajectory.MIN_SAMPLES_PER_PERIOD
    if f > f_max:
        most = f_max * 2 * math.pi * radius_mm * 60
        raise UsageError(f"{feed_mm_min:g} mm/min on R {radius_mm:g} mm is {f:g} revolutions/s, "
                         f"fewer than {trajectory.MIN_SAMPLES_PER_PERIOD} servo samples a "
                         f"revolution at {fs:g} Hz sampling",
                         hint=f"use at most {most:.6g} mm/min at this radius, or a larger radius")
    return f


def circle_model(m: machines.Machine, plane: str, gains: dict[str, machines.Gains],
                 radius_m: float, freq_hz: float) -> dict:
    """The circle from the linear model of the machine file's plant at the gains in use (PI as the
    simulator integrates it): two-axis radial error, and per axis circle_radial_um, following_um."""
    from machdr.shared import circle as circ
    from machdr.simulator import trajectory

    names = trajectory.linear_axes(m, plane, 2)
    ts = 1.0 / m.machine.sample_rate_hz
    w = 2 * math.pi * freq_hz
    t = {a: circ.tracking_response(model.Drive.from_axis(m.axes[a]),
                                   model.pi_as_run(gains.get(a, m.axes[a].gains), ts), w)
         for a in names}
    return {**circ.model_deviation(t[names[0]], t[names[1]], radius_m),
            "axes": {a: circ.axis_figures(t[a], radius_m) for a in names}}


def virtual_circle(m: machines.Machine, plane: str, gains: dict[str, machines.Gains] | None = None,
                   radius_mm: float = 1.0, freq_hz: float | None = 8.0, periods: int = 2,
                   realism: bool = True, seed: Optional[int] = None,
                   feed_mm_min: float | None = None) -> dict:
    """The circular test on the simulator with the given gains (None: the file's): the paper's
    Table 8 figures, the ISO 230-4 style radial deviation and quadrant glitches, and the linear
    model's figures beside them. ``feed_mm_min``, when given, sets the frequency."""
    from machdr.simulator import trajectory
    from machdr.simulator.tnc640 import SimulatedTNC640

    trajectory.linear_axes(m, plane, 2)
    if feed_mm_min is not None:
        freq_hz = feed_to_freq_hz(m, radius_mm, feed_mm_min)
    elif freq_hz is None:
        raise UsageError("give the circle's feed or its frequency", hint="e.g. --feed-mm-min 6000")
    else:
        feed_mm_min = 2 * math.pi * radius_mm * freq_hz * 60
    sim = SimulatedTNC640(m, realism=realism, seed=seed)
    for name, g in (gains or {}).items():
        sim.write_gains(name, g)
    limited: dict = {}
    e = trajectory.evaluate_circle(_tracker(sim, limited), m, plane, radius_mm * 1e-3, freq_hz,
                                   periods, gains or {})
    dev = e.circle.as_dict() if e.circle else {}
    return _contour_doc(e, limited, plane=plane.upper(), radius_mm=radius_mm,
                        feed_mm_min=feed_mm_min, freq_hz=freq_hz, periods=periods,
                        realism=realism, **dev,
                        linear_model=circle_model(m, plane, gains or {}, radius_mm * 1e-3, freq_hz))


def _print_deviation(doc: dict) -> None:
    """The ISO 230-4 style lines of a circle's document."""
    typer.echo(f"  radial deviation: max {doc['max_radial_um']:+.2f} um, min "
               f"{doc['min_radial_um']:+.2f} um, roundness (max - min) {doc['roundness_um']:.2f} "
               f"um, mean radius error {doc['mean_radial_um']:+.2f} um")
    glitches = ", ".join(f"{g['axis']} at {g['reversal_deg']:g} deg: {g['height_um']:+.2f} um "
                         f"at {g['angle_deg']:.1f} deg" for g in doc["quadrant_glitches"])
    typer.echo(f"  quadrant glitches (reversing axis, spike, where): {glitches}")
    lm = doc["linear_model"]
    per = ", ".join(f"{a} following {v['following_um']:.2f} um, circle radial "
                    f"{v['circle_radial_um']:.2f} um" for a, v in lm["axes"].items())
    typer.echo(f"  linear model (no friction, no current limit): max {lm['max_radial_um']:+.2f} "
               f"um, min {lm['min_radial_um']:+.2f} um, roundness {lm['roundness_um']:.2f} um; {per}")


def _print_errors(title: str, doc: dict, unit: str) -> None:
    typer.echo(title)
    rmse, mx = doc[f"tracking_rmse_{unit}"], doc[f"tracking_max_{unit}"]
    typer.echo(f"  {'axis':4} {f'tracking RMSE {unit}':>18} {f'max {unit}':>10}")
    for a in rmse:
        typer.echo(f"  {a:4} {rmse[a]:18.5f} {mx[a]:10.5f}")
    if f"contour_rmse_{unit}" in doc:
        typer.echo(f"  contour error RMSE {doc[f'contour_rmse_{unit}']:.5f} {unit}, "
                   f"max {doc[f'contour_max_{unit}']:.5f} {unit}")
    for a, frac in doc["current_limited_fraction"].items():
        if frac > 0:
            typer.echo(f"  note: axis {a} ran at its current limit in {100 * frac:.1f} % of the "
                       "samples; the errors include that saturation")


SeedOpt = Annotated[Optional[int], typer.Option(help="Noise seed (default: the machine file's).")]


@app.command()
def circle(machine: MachineOpt = "mcu5x",
           plane: Annotated[str, typer.Option(help="Two linear axes, e.g. XY, XZ, YZ.")] = "XY",
           radius_mm: Annotated[float, number_option(min=1e-6, help="Circle radius, mm.")] = 1.0,
           feed_mm_min: Annotated[Optional[float], number_option(
               min=1e-6, help="Feed along the path, mm/min (ISO 230-4 style; or --freq-hz).")
           ] = None,
           freq_hz: Annotated[Optional[float], number_option(
               min=1e-3, help="Revolutions per second (or --feed-mm-min; neither: 8 Hz).")] = None,
           gains: GainsOpt = None, periods: PeriodsOpt = 2, realism: RealismOpt = True,
           seed: SeedOpt = None, json_: JsonOpt = False) -> None:
    """Circular test: radial deviation (max, min, roundness), quadrant glitches, tracking error per
    axis and the linear model's figures (ISO 230-4 style; paper Table 8)."""
    if feed_mm_min is not None and freq_hz is not None:
        raise UsageError("--feed-mm-min and --freq-hz both set the circle's speed",
                         hint="give one of them")
    m = machines.load(machine)
    chosen = load_gains(gains, m) if gains else None
    doc = virtual_circle(m, plane, chosen, radius_mm, 8.0 if freq_hz is None else freq_hz,
                         periods, realism, seed, feed_mm_min)
    if json_:
        emit_json(doc)
        return
    _print_errors(f"circle {plane.upper()}, R = {radius_mm:g} mm at {doc['feed_mm_min']:.6g} "
                  f"mm/min ({doc['freq_hz']:.4g} Hz), last {periods} periods, realism "
                  f"{'on' if realism else 'off'}", doc, "mm")
    _print_deviation(doc)


@app.command()
def spiral(machine: MachineOpt = "mcu5x",
           axes: Annotated[str, typer.Option(
               help="Three linear axes: circle in the first two, feed in the third.")] = "XYZ",
           radius_mm: Annotated[float, number_option(min=1e-6)] = 2.0,
           freq_hz: Annotated[float, number_option(min=1e-3)] = 1.0,
           pitch_mm: Annotated[float, number_option(help="Rise per turn.")] = 2.0,
           gains: GainsOpt = None, periods: PeriodsOpt = 2, realism: RealismOpt = True,
           seed: SeedOpt = None, json_: JsonOpt = False) -> None:
    """Helix over three linear axes (paper Figure 12, Table 6): tracking and contour error."""
    from machdr.simulator import trajectory

    m = machines.load(machine)
    trajectory.linear_axes(m, axes, 3)
    sim, chosen = _simulator(m, gains, realism, seed)
    limited: dict = {}
    e = trajectory.evaluate_helix(_tracker(sim, limited), m, axes, radius_mm * 1e-3, freq_hz,
                                  pitch_mm * 1e-3, periods, chosen)
    doc = _contour_doc(e, limited, axes=axes.upper(), radius_mm=radius_mm, freq_hz=freq_hz,
                       pitch_mm=pitch_mm, periods=periods, realism=realism)
    if json_:
        emit_json(doc)
        return
    _print_errors(f"spiral {axes.upper()}, R = {radius_mm:g} mm at {freq_hz:g} Hz, pitch "
                  f"{pitch_mm:g} mm, last {periods} periods, realism {'on' if realism else 'off'}",
                  doc, "mm")


@app.command()
def harmonic(machine: MachineOpt = "mcu5x",
             axis: Annotated[str, typer.Option("--axis", "-a", help="A rotary axis.")] = "A",
             amplitude_deg: Annotated[float, number_option(min=1e-9)] = 10.0,
             freq_hz: Annotated[float, number_option(min=1e-3)] = 2.0,
             gains: GainsOpt = None, periods: PeriodsOpt = 2, realism: RealismOpt = True,
             seed: SeedOpt = None, json_: JsonOpt = False) -> None:
    """Sine of a rotary axis (paper Table 7): tracking error RMSE and max."""
    from machdr.simulator import trajectory

    m = machines.load(machine)
    name = trajectory.rotary_axis(m, axis)
    sim, chosen = _simulator(m, gains, realism, seed)
    limited: dict = {}
    e = trajectory.evaluate_harmonic(_tracker(sim, limited), m, name,
                                     math.radians(amplitude_deg), freq_hz, periods, chosen)
    doc = {"axis": name, "tracking_rmse_deg": math.degrees(e.tracking_rmse[name]),
           "tracking_max_deg": math.degrees(e.tracking_max[name]),
           "current_limited_fraction": limited, "amplitude_deg": amplitude_deg,
           "freq_hz": freq_hz, "periods": periods, "realism": realism}
    if json_:
        emit_json(doc)
        return
    _print_errors(f"harmonic {name}, {amplitude_deg:g} deg at {freq_hz:g} Hz, last {periods} "
                  f"periods, realism {'on' if realism else 'off'}",
                  {**doc, "tracking_rmse_deg": {name: doc["tracking_rmse_deg"]},
                   "tracking_max_deg": {name: doc["tracking_max_deg"]}}, "deg")


@app.command(name="hal-rig")
def hal_rig(directory: Annotated[Path, typer.Option("--dir", help="Folder for rig.hal, the "
                                                    "components and halrun's log.")],
            machine: MachineOpt = "mcu5x",
            start: Annotated[bool, typer.Option("--start", help="Run it with halrun; print one "
                                                "JSON line.")] = False,
            stop: Annotated[bool, typer.Option("--stop", help="End the rig started in --dir.")] = False,
            substeps: Annotated[int, typer.Option(min=5, max=100, help="Plant substeps per servo "
                                                  "period.")] = 5,
            realism: Annotated[bool, typer.Option("--realism/--no-realism",
                                                  help="Friction, quantisation and noise.")] = True,
            user: Annotated[Optional[str], typer.Option("--user", help="Run halrun as this user "
                                                        "when root (default $SUDO_USER, else "
                                                        "nobody).")] = None,
            velocity_drive: Annotated[Optional[list[str]], typer.Option(
                "--velocity-drive", help="An axis whose velocity loop is the drive's "
                "(velocity-mode amplifier; repeatable).")] = None) -> None:
    """A LinuxCNC HAL session of the machine file's axes (docs/linuxcnc.md)."""
    from machdr.simulator import halrig

    if start and stop:
        raise UsageError("give --start or --stop, not both")
    if stop:
        emit_json({"stopped": halrig.stop(directory), "dir": str(directory.resolve())})
        return
    m = machines.load(machine)
    if start:
        emit_json(halrig.start(m, directory, substeps, realism, user=user,
                               velocity_drives=tuple(velocity_drive or ())))
        return
    files = halrig.write(m, directory, substeps, realism, tuple(velocity_drive or ()))
    emit_json({"hal": str(files.hal.resolve()), "servo_hz": float(m.machine.sample_rate_hz),
               "axes": list(m.axes), "components": [str(c) for c in files.comps]})


main = main_of(app, "machdr-sim")
