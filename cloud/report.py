"""A machine's tuning report: one self-contained HTML page and its plots as PNG files.

    path = write_report(store, data_dir, "mcu5x", "out/")      # -> out/report.html (+ *.png)

Per axis: the measured FRF of each loop with coherence against the identified model (paper
Fig. 7), the closed position loop before vs after tuning (Fig. 8), the identified parameters with
their 1σ uncertainties and warnings, the gains before/after with predicted bandwidths and margins;
per plane of two linear axes the circular test before vs after (Fig. 13); and the machine's
history (Fig. 11b). Everything is read from the cloud's history and its capture files; the page
embeds every image as a base64 PNG data URI, so it opens offline and can be mailed as one file.
"""

from __future__ import annotations

import math
import time
from enum import Enum
from pathlib import Path
from typing import Annotated, Literal, Optional

from typing import TYPE_CHECKING

import typer

from machdr.shared import gains as gainset
from machdr.shared.errors import MachdrError

from . import reportpage
from .reportpage import AxisPart, Figure

if TYPE_CHECKING:
    import numpy as np

    from machdr.shared.frf import FRF
    from machdr.shared.machine import Machine
    from machdr.shared.gains import Gains
    from machdr.shared.model import Drive

    from .store import Store

# numpy, the model, engine/identify (scipy, python-control), plots (matplotlib), capturefile
# (mcap) and the store are imported where they are used: registering the command on machdr-cloud
# must not slow down the start of every other command.

CircleSource = Literal["model", "simulator"]


class Circle(str, Enum):
    model = "model"
    simulator = "simulator"


HTML_NAME = "report.html"
MODEL_POINTS = 300


class ReportError(MachdrError, RuntimeError):
    """The report cannot be made (unknown machine, no history, output not writable)."""

    hint = "check the machine id and --data-dir; `machdr-cloud report --help`"


# --- data ------------------------------------------------------------------------------------

def _machine(machine_id: str, machine: Machine | str | None) -> Machine:
    from machdr.shared import machine as machines
    if machine is not None and not isinstance(machine, (str, Path)):
        return machine   # a Machine already
    from .config import default
    spec = machine or default().machine_spec(machine_id)
    if spec is None:
        raise ReportError(f"no machine file known for {machine_id!r}",
                          hint="pass --machine FILE (the machine's TOML) or --config cloud.toml")
    return machines.load(spec)


def _latest_rec(store: Store, machine_id: str, axis: str) -> tuple[dict | None, dict | None]:
    """(recommendation row, its document's entry for ``axis``) of the newest that tuned it
    (one recorded as ``no_change`` was not sent: the gains stayed those of the one before)."""
    for r in reversed(store.recommendations(machine_id)):
        if r["status"] == "no_change":
            continue
        for a in (r["design"] or {}).get("axes", []):
            if a.get("axis") == axis:
                return r, a
    return None, None


def _pi_as_run(g: Gains, fs_hz: float) -> Gains:
    """The gains as the drive's backward-Euler PI acts on the FRF (what identification fits):
    Kvp + Kvi·Ts/2 in place of Kvp (``identify.identify_axis``, ``integrator_ts_s``)."""
    from machdr.shared.model import pi_as_run
    from . import engine
    return pi_as_run(g, 1.0 / fs_hz) if engine.DISCRETE_PI else g


def _tuned_drive(doc_model: dict) -> Drive:
    """The Drive of a design's model (an :class:`AxisModel` as the history stores it)."""
    from machdr.shared.axismodel import AxisModel
    return AxisModel.model_validate(doc_model).drive()


def _gains(d: dict) -> Gains:
    from machdr.shared.gains import SETTING_NAMES, Gains
    return Gains(**{k: v for k, v in d.items() if k in (*SETTING_NAMES, "filters")})


def _measured(store: Store, data_dir: Path, m: Machine, part: AxisPart, capture_ids: list[str]
              ) -> dict[str, tuple[FRF, Gains, float, dict]]:
    """{loop: (FRF, gains as run, fs, capture row)} of the given captures; problems as notes."""
    from machdr.shared import capturefile
    from . import engine, sweeps
    ax = m.axis(part.axis)
    rows = {c["capture_id"]: c for c in store.captures(m.id, part.axis)}
    out = {}
    for cid in capture_ids:
        row = rows.get(cid)
        if row is None:
            part.notes.append(f"capture {cid} is not in the history")
            continue
        try:
            cap = capturefile.read(Path(data_dir) / row["path"])
        except (MachdrError, OSError) as exc:
            part.notes.append(f"capture {cid} cannot be read: {exc}")
            continue
        for loop, ld in engine.loops_of([cap]).get(part.axis, {}).items():
            try:
                frf = sweeps.frf_of(ld.recording, ld.f0_hz, ld.f1_hz,
                                    current_limit_a=ax.current_limit_a, periods=ld.periods)
            except MachdrError as exc:
                part.notes.append(f"{loop} loop of {cid}: {exc}")
                continue
            out[loop] = (frf, ld.gains, ld.recording.sample_rate_hz, row)
    return out


def _grid(frf: FRF) -> np.ndarray:
    import numpy as np
    return np.geomspace(float(frf.freq_hz.min()), float(frf.freq_hz.max()), MODEL_POINTS)


def _bode_figure(m: Machine, part: AxisPart, meas: dict) -> Figure | None:
    from machdr.shared import model
    from .identification import Identification, Known
    from . import plots
    d = Identification.parse(part.model["model"], "history").axis_model(
        Known.from_axis(m.axis(part.axis))).drive()
    loops = {}
    for loop, (frf, g, fs, _) in meas.items():
        f = _grid(frf)
        h = model.measured(d, _pi_as_run(g, fs), loop, 2 * math.pi * f)
        loops[loop] = [plots.Curve("measured (H1)", frf.freq_hz, frf.h, frf.coherence),
                       plots.Curve("identified model", f, h, style="model")]
    if not loops:
        return None
    return Figure(f"bode_{part.axis}.png",
                  f"{part.axis}: measured closed-loop FRFs (solid) with coherence against the "
                  "identified model (dashed), at the gains of the capture (paper Fig. 7).",
                  plots.bode(part.axis, loops, part.kind))


def _after_captures(store: Store, m: Machine, part: AxisPart) -> dict | None:
    """The newest position-loop capture run at the recommended gains (a verification)."""
    after = part.tuned["after"]
    for c in reversed(store.captures(m.id, part.axis)):
        g = (c["meta"] or {}).get("gains")
        if "position" in c["loops"] and not c["aborted"] and gainset.same(g, after):
            return c
    return None


def _position_figure(store: Store, data_dir: Path, m: Machine, part: AxisPart,
                     meas: dict) -> Figure:
    import numpy as np

    from machdr.shared import model
    from . import plots
    t = part.tuned
    d = _tuned_drive(t["model"])
    frf0 = meas.get("position", (None,))[0]
    f = _grid(frf0) if frf0 is not None else np.geomspace(0.5, 500.0, MODEL_POINTS)
    w = 2 * math.pi * f
    curves = []
    if frf0 is not None:
        curves.append(plots.Curve("measured, before", frf0.freq_hz, frf0.h, color=plots.BEFORE))
    row = _after_captures(store, m, part)
    if row is not None:
        got = _measured(store, data_dir, m, part, [row["capture_id"]]).get("position")
        if got is not None:
            curves.append(plots.Curve("measured, after (verification)", got[0].freq_hz, got[0].h,
                                      color=plots.AFTER))
    g0 = _before_gains(t, meas)
    for label, g, col in (("model, before (at the capture's gains)" if "position" in meas
                           else "model, before", g0, plots.BEFORE),
                          ("model, after (predicted)", _gains(t["after"]), plots.AFTER)):
        h = model.tracking(d, g, w)
        curves.append(plots.Curve(label, f, h, style="model", color=col))
    bw = {"before": (t.get("predicted_before") or {}).get("position", {}).get("bw_hz"),
          "after": (t.get("predicted") or {}).get("position", {}).get("bw_hz")}
    ratio = "θ/θ_ref" if part.kind == "rotary" else "x/x_ref"
    caption = (f"{part.axis}: closed position loop {ratio} at the gains before and after tuning "
               "(paper Fig. 8): the tuner's model (dashed) and measurements (solid)"
               + ("" if row is not None else "; no verification capture at the new gains yet")
               + ".")
    return Figure(f"position_loop_{part.axis}.png", caption,
                  plots.closed_position(part.axis, curves, bw))


def _before_gains(t: dict, meas: dict) -> Gains:
    """The gains "before" is drawn at: those the measured position-loop capture ran with (so the
    model and the measurement are compared at the same gains), else the recommendation's."""
    got = meas.get("position")
    if got is not None:
        return got[1]
    return _gains(t["before"])


def _db(h) -> list[float]:
    import numpy as np
    return [round(float(v), 3) for v in 20 * np.log10(np.maximum(np.abs(h), 1e-12))]


def _deg(h) -> list[float]:
    import numpy as np
    return [round(float(v), 2) for v in np.degrees(np.unwrap(np.angle(h)))]


def _curve(f, h, coherence=None) -> dict:
    """One curve for a browser's plot: 0.001 dB, 0.01° and 6 digits of frequency are plenty."""
    out = {"freq_hz": [float(f"{x:.6g}") for x in f], "mag_db": _db(h), "phase_deg": _deg(h)}
    if coherence is not None:
        out["coherence"] = [round(float(x), 4) for x in coherence]
    return out


def _crossings(f, L) -> dict:
    """Where the open loop crosses 0 dB (phase margin) and −180° (gain margin), in Hz."""
    import numpy as np
    mag, ph = np.abs(L), np.unwrap(np.angle(L))
    out = {"gain_crossover_hz": None, "phase_crossover_hz": None}
    i = np.nonzero((mag[:-1] >= 1) & (mag[1:] < 1))[0]
    if i.size:
        out["gain_crossover_hz"] = float(f[i[-1]])
    j = np.nonzero(((ph[:-1] + np.pi) * (ph[1:] + np.pi)) <= 0)[0]
    if j.size:
        out["phase_crossover_hz"] = float(f[j[0]])
    return out


def axis_plot_data(store: Store, data_dir: Path, m: Machine, axis: str) -> dict | None:
    """The axis's plots as data for the dashboard's interactive plots: per loop the measured
    FRF with coherence and the identified model at the same gains (the capture's); the open
    loops before and after with their crossovers; the closed position loop before/after,
    modelled and measured (the verification capture when there is one). Hz, dB, degrees."""
    import numpy as np

    from machdr.shared import model
    from .identification import Identification, Known
    part = AxisPart(axis=axis, kind=m.axes[axis].kind)
    part.model = store.latest_models(m.id).get(axis)
    part.rec, part.tuned = _latest_rec(store, m.id, axis)
    if part.model is None:
        return None
    meas = _measured(store, data_dir, m, part, part.model["capture_ids"])
    d_id = Identification.parse(part.model["model"], "history").axis_model(
        Known.from_axis(m.axis(axis))).drive()
    out = {"axis": axis, "kind": part.kind, "model_id": part.model["model_id"],
           "capture_ids": part.model["capture_ids"], "bode": {}, "notes": part.notes}
    for loop, (frf, g, fs, row) in meas.items():
        f = _grid(frf)
        out["bode"][loop] = {"capture_id": row["capture_id"], "gains": g.model_dump(mode="json"),
                             "measured": _curve(frf.freq_hz, frf.h, frf.coherence),
                             "model": _curve(f, model.measured(d_id, _pi_as_run(g, fs), loop, 2 * math.pi * f))}
    t = part.tuned
    if t is None:
        return out
    d = _tuned_drive(t["model"])
    frf0 = meas.get("position", (None,))[0]
    f = _grid(frf0) if frf0 is not None else np.geomspace(0.5, 500.0, MODEL_POINTS)
    w = 2 * math.pi * f
    g0, g1 = _before_gains(t, meas), _gains(t["after"])
    out["rec_id"] = part.rec["rec_id"]
    out["open_loop"] = {}
    for loop, fn in (("velocity", model.velocity_open), ("position", model.position_open)):
        out["open_loop"][loop] = {}
        for key, g, pr in (("before", g0, t.get("predicted_before")), ("after", g1, t.get("predicted"))):
            L = fn(d, g, w)
            p = (pr or {}).get(loop) or {}
            out["open_loop"][loop][key] = {**_curve(f, L), **_crossings(f, L),
                                           "gm_db": p.get("gm_db"), "pm_deg": p.get("pm_deg")}
    pos = {"model_before": _curve(f, model.tracking(d, g0, w)),
           "model_after": _curve(f, model.tracking(d, g1, w)),
           "bw_hz": {"before": (t.get("predicted_before") or {}).get("position", {}).get("bw_hz"),
                     "after": (t.get("predicted") or {}).get("position", {}).get("bw_hz")}}
    if frf0 is not None:
        pos["measured_before"] = _curve(frf0.freq_hz, frf0.h, meas["position"][0].coherence)
    row = _after_captures(store, m, part)
    if row is not None:
        got = _measured(store, data_dir, m, part, [row["capture_id"]]).get("position")
        if got is not None:
            pos["measured_after"] = _curve(got[0].freq_hz, got[0].h, got[0].coherence)
            pos["after_capture_id"] = row["capture_id"]
    out["position"] = pos
    return out


def circle_plot_data(m: Machine, rec: dict | None) -> dict:
    """Per plane the circle test before and after as polar data: angle [deg] and radial error
    e = r − R [µm] (the dashboard magnifies it when it draws)."""
    import numpy as np
    doc = (rec or {}).get("design") or {}
    out = {}
    for c in doc.get("circle", []):
        plane = c["plane"]
        radius_m, freq_hz = c["radius_mm"] * 1e-3, c["freq_hz"]
        p = {}
        for w in ("before", "after"):
            xy = _circle_model(doc, plane[0], plane[1], w, radius_m, freq_hz)
            idx = np.linspace(0, len(xy) - 1, min(len(xy), 360)).round().astype(int)
            xy = xy[idx]
            r = np.hypot(xy[:, 0], xy[:, 1])
            p[w] = {"angle_deg": [float(x) for x in np.degrees(np.arctan2(xy[:, 1], xy[:, 0]))],
                    "error_um": [float(x) for x in 1e6 * (r - radius_m)],
                    "max_abs_um": float(1e6 * np.max(np.abs(r - radius_m))),
                    "roundness_um": float(1e6 * np.ptp(r))}
        out[plane] = {"plane": plane, "radius_mm": c["radius_mm"], "freq_hz": freq_hz,
                      "feed_mm_min": c.get("feed_mm_min"), "rec_id": rec["rec_id"], **p}
    return out


def axis_part(store: Store, data_dir: Path, m: Machine, axis: str) -> AxisPart:
    """Everything the report shows for one axis (figures drawn)."""
    part = AxisPart(axis=axis, kind=m.axes[axis].kind)
    part.model = store.latest_models(m.id).get(axis)
    part.rec, part.tuned = _latest_rec(store, m.id, axis)
    if part.model is None:
        part.notes.append("not identified yet: no model in the history")
        return part
    meas = _measured(store, data_dir, m, part, part.model["capture_ids"])
    fig = _bode_figure(m, part, meas)
    if fig:
        part.figures.append(fig)
    if part.tuned is not None:
        part.figures.append(_position_figure(store, data_dir, m, part, meas))
    else:
        part.notes.append("not tuned yet: no recommendation covers this axis")
    return part


# --- circular test -----------------------------------------------------------------------------

def _circle_model(doc: dict, a: str, b: str, which: str, radius_m: float, freq_hz: float
                  ) -> np.ndarray:
    """Steady-state path (n, 2) about the centre, from the tuner's models (circle.circle_path)."""
    import numpy as np

    from machdr.shared import circle
    axes = {x["axis"]: x for x in doc["axes"]}
    x, y, _, _ = circle.circle_path(_tuned_drive(axes[a]["model"]), _gains(axes[a][which]),
                                    _tuned_drive(axes[b]["model"]), _gains(axes[b][which]),
                                    radius_m, freq_hz)
    return np.column_stack([x, y])


def _circle_sim(m: Machine, doc: dict, a: str, b: str, which: str, radius_m: float,
                freq_hz: float) -> np.ndarray:
    """One period after settling on the simulated TNC640 (machine-file plant, realism on)."""
    import numpy as np

    from machdr.simulator import trajectory
    from machdr.simulator.tnc640 import SimulatedTNC640
    axes = {x["axis"]: x for x in doc["axes"]}
    gs = {k: _gains(axes[k][which]) for k in (a, b)}
    fs = float(m.machine.sample_rate_hz)
    settle = max(trajectory.settle_time_s(m.axes[k], gs[k]) for k in (a, b))
    n, n_eval = trajectory.samples(settle, freq_hz, 1, fs)
    ref = trajectory.circle(radius_m, freq_hz, n, fs)
    with SimulatedTNC640(m, realism=True, seed=0) as sim:
        for k in (a, b):
            sim.write_gains(k, gs[k])
        act = np.column_stack([sim.follow(k, ref[:, i]) for i, k in enumerate((a, b))])
    return act[-n_eval:] + np.array([radius_m, 0.0])   # centre (-R, 0) moved to the origin


def circle_figures(m: Machine, rec: dict | None, source: CircleSource = "model"
                   ) -> tuple[list[Figure], list[dict]]:
    """Fig. 13 per plane of the recommendation's circle test, and a row per plane for the table."""
    import numpy as np

    from . import plots
    doc = (rec or {}).get("design") or {}
    figs, rows = [], []
    for c in doc.get("circle", []):
        plane = c["plane"]
        a, b = plane[0], plane[1]
        radius_m, freq_hz = c["radius_mm"] * 1e-3, c["freq_hz"]
        run = _circle_sim if source == "simulator" else None
        paths = {w: (run(m, doc, a, b, w, radius_m, freq_hz) if run else
                     _circle_model(doc, a, b, w, radius_m, freq_hz)) for w in ("before", "after")}
        radii = {w: np.hypot(*p.T) for w, p in paths.items()}
        err = {w: float(np.max(np.abs(r - radius_m))) for w, r in radii.items()}
        # roundness (ISO 230-4 style, max − min radius): what synchronisation improves
        roundness = {w: 1e6 * float(np.ptp(r)) for w, r in radii.items()}
        mag = plots.magnification(radius_m, max(err.values()))
        label = ("simulated TNC640, machine-file plant" if run else
                 "identified models, steady state")
        figs.append(Figure(f"circle_{plane}.png",
                           f"Circular test in {plane}, R = {c['radius_mm']:g} mm at {freq_hz:g} Hz "
                           f"({label}), before vs after tuning; radial error magnified ×{mag:g} "
                           "(paper Fig. 13).",
                           plots.circles(plane, radius_m, freq_hz, paths,
                                         {w: 1e6 * e for w, e in err.items()}, mag, label)))
        rows.append({"plane": plane, "radius_mm": c["radius_mm"], "freq_hz": freq_hz,
                     "magnification": mag, "source": label,
                     "max_um": {w: 1e6 * e for w, e in err.items()}, "roundness_um": roundness,
                     "doc": {w: c.get(w) or {} for w in ("before", "after")}})
    return figs, rows


# --- writing ---------------------------------------------------------------------------------

def write_report(store: Store, data_dir: str | Path, machine_id: str, out_dir: str | Path,
                 machine: Machine | str | None = None, circle: CircleSource = "model") -> Path:
    """Write ``out_dir/report.html`` and its plots as PNG files beside it; returns the HTML path.

    Parameters
    ----------
    store : the cloud's history.
    data_dir : the folder capture paths in the history are relative to.
    machine : the machine (or its file / built-in name); default: what the cloud config knows
        for ``machine_id``.
    circle : "model" draws the circular test from the tuner's identified models (steady state,
        the numbers of the recommendation); "simulator" runs it on the simulated TNC640 with the
        machine file's plant (time domain, friction and quantisation included).
    """
    t0 = time.monotonic()
    m = _machine(machine_id, machine)
    if m.id != machine_id:
        raise ReportError(f"machine file is of {m.id!r}, not {machine_id!r}",
                          hint="pass the matching --machine file")
    if not store.captures(machine_id) and not store.models(machine_id):
        known = ", ".join(x["machine_id"] for x in store.machines()) or "none"
        raise ReportError(f"the history has no captures of machine {machine_id!r} "
                          f"(machines known: {known})")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"cannot create {out}: {exc}", hint="choose a writable --out folder") from None
    parts = [axis_part(store, Path(data_dir), m, a) for a in m.axes]
    rec = next((r for r in reversed(store.recommendations(machine_id))
                if (r["design"] or {}).get("circle")), None)
    cfigs, crows = circle_figures(m, rec, circle)
    figs = [f for p in parts for f in p.figures] + cfigs
    for f in figs:
        (out / f.name).write_bytes(f.data)
    from .dashboard.approval import verdicts
    html = reportpage.page(m, parts, cfigs, crows, store.history(machine_id),
                           store.captures(machine_id), store.models(machine_id),
                           store.recommendations(machine_id),
                           generated_utc=reportpage.utc(time.time()),
                           seconds=time.monotonic() - t0,
                           verdicts=verdicts(store, machine_id, list(m.axes)))
    path = out / HTML_NAME
    path.write_text(html, encoding="utf-8")
    return path


# --- command line ----------------------------------------------------------------------------

def report(machine_id: Annotated[str, typer.Argument(help="Machine id, e.g. mcu5x.")],
           out: Annotated[Path, typer.Option(
               "--out", help="Folder for report.html and its PNG files (created).")],
           data_dir: Annotated[Optional[Path], typer.Option(
               "--data-dir", help="The cloud's data folder (history.db and captures/); "
                                  "default: the config's cloud.data_dir.")] = None,
           config: Annotated[Optional[Path], typer.Option(
               "--config", help="cloud.toml (machine files, data_dir).")] = None,
           machine: Annotated[Optional[str], typer.Option(
               "--machine", "-m", help="Machine TOML file or built-in name; default: from "
                                       "the config, or the built-in of that id.")] = None,
           circle: Annotated[Circle, typer.Option(
               help="Circular test from the identified models or on the simulator.")] = "model",
           ) -> None:
    """Write an HTML report (Bode plots, before/after, circle test, history) of a machine."""
    from . import config as cconf
    circle = Circle(circle).value
    cfg = cconf.load(config) if config else cconf.default()
    data = Path(data_dir) if data_dir else cfg.path(cfg.cloud.data_dir)
    db = data / "history.db"
    if not db.is_file():
        raise ReportError(f"no history database at {db}",
                          hint="give the cloud's --data-dir (the folder with history.db)")
    if machine is None and machine_id in cfg.machines:
        machine = cfg.machine_spec(machine_id)
    from .store import Store
    store = Store(db)
    try:
        path = write_report(store, data, machine_id, out, machine, circle)  # type: ignore[arg-type]
    finally:
        store.close()
    typer.echo(str(path))


def register(app) -> None:
    """Add ``report MACHINE_ID --out DIR [--data-dir DIR]`` to a typer app (machdr-cloud)."""
    app.command("report")(report)
