"""The engine: capture files → axis models → synchronised recommendation. Pure pipeline.

    models = identify_files(machine, ["X.mcap", "Y.mcap"])          # list[Identification]
    design = tune_machine(machine, models)                         # a MachineDesign

Capture files are read with :mod:`machdr.shared.capturefile`; everything numerical lives in
:mod:`.identify` and :mod:`.tune`. Synchronisation (paper Section 4): per sync group the slowest
axis's best position bandwidth is the group's, every other axis is redesigned to exactly that
bandwidth with the largest margins.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from machdr.shared import capturefile, margins, model
from machdr.shared import circle as circ
from machdr.shared.axismodel import AxisModel
from machdr.shared.driver import Recording
from machdr.shared.errors import ModelError
from machdr.shared.gains import FF_NAMES, Gains, Notch, ff_bounds, filter_freq_bounds
from machdr.shared.jsonsafe import plain
from machdr.shared.machine import Machine
from machdr.shared.model import Drive
from machdr.shared.recommendation import Infeasible, LoopPrediction, TrackingPrediction, WorstPrediction
from machdr.shared.schedule import drive_from

from . import identify as idf
from .identification import Identification, Known
from . import feedforward as ff
from . import robust
from . import scheduled
from . import stiffness
from . import steady as steadyfit
from . import sweeps
from . import tune
from .crosscheck import check_with_control
from .design import AxisDesign, GroupDesign, MachineDesign, MethodSummary

METHODS = ("two-step", "joint")
DISCRETE_PI = True   # the TNC (and the simulator) integrates the PI by backward Euler


# --- identification -----------------------------------------------------------------------------

@dataclass(frozen=True)
class LoopData:
    """One loop's recording with what identification needs to know about its excitation."""

    recording: Recording
    gains: Gains                       # as the loop ran (the position loop: feedforward off)
    f0_hz: float = 1.0
    f1_hz: float | None = None
    amplitude: float | None = None
    periods: int = 1
    running: Gains | None = None       # the axis's settings when they differ from ``gains``


def loops_of(captures: Iterable[capturefile.Capture]) -> dict[str, dict[str, LoopData]]:
    """{axis: {loop: LoopData}} from captures; a loop captured twice keeps the later capture."""
    out: dict[str, dict[str, LoopData]] = {}
    for cap in captures:
        g = cap.meta.gains
        for loop, rec in cap.recordings.items():
            e = cap.meta.excitation.get(loop)
            out.setdefault(cap.meta.axis.upper(), {})[loop] = LoopData(
                recording=rec, gains=e.gains if e and e.gains is not None else g,
                f0_hz=e.f0_hz if e else 1.0, f1_hz=e.f1_hz if e else None,
                amplitude=e.amplitude if e else None, periods=e.periods if e else 1,
                running=g if e and e.gains is not None else None)
    return out


def steady_of(captures: Iterable[capturefile.Capture]) -> dict[str, tuple[Recording, object]]:
    """{axis: (recording, SteadyRun)}: the constant-speed run of the capture whose velocity loop
    is identified (the newest, as :func:`loops_of`), where that capture ran one."""
    out = {}
    for cap in captures:
        if "velocity" in cap.recordings:
            out[cap.meta.axis.upper()] = ((cap.steady, cap.meta.steady) if cap.steady is not None
                                          and cap.meta.steady is not None else None)
    return {a: v for a, v in out.items() if v is not None}


def identify_loops(machine: Machine, axis: str, loops: dict[str, LoopData],
                   known_mt: float | None = None, solver: str = "lsq",
                   steady: "tuple[Recording, object] | None" = None) -> Identification:
    """Identify one axis from its loop recordings (Mt used only when ``known_mt`` is given);
    ``steady``: its constant-speed run (recording, SteadyRun), whose Be and Fc join the fit."""
    ax = machine.axis(axis)
    frfs, amps, gains = {}, {}, {}
    for loop, ld in loops.items():
        frfs[loop] = sweeps.frf_of(ld.recording, ld.f0_hz, ld.f1_hz,
                                   current_limit_a=ax.current_limit_a, periods=ld.periods)
        amps[loop] = ld.amplitude if ld.amplitude else _amplitude(ld.recording)
        gains[loop] = ld.gains
    ts = 1.0 / next(iter(loops.values())).recording.sample_rate_hz
    known = Known.from_axis(ax, known_mt)
    st, note = None, None
    if steady is not None:
        try:
            st = steadyfit.fit(steady[0], steady[1], known)
        except idf.IdentificationRefused as exc:   # the chirps still identify the axis
            note = f"constant-speed segments not used: {exc.oneline()}"
    ident = idf.identify_axis(axis.upper(), known, gains, frfs,
                              solver=solver, amplitudes=amps,
                              integrator_ts_s=ts if DISCRETE_PI else None, steady=st)
    if note:
        ident = ident.model_copy(update={"warnings": [*ident.warnings, note]})
    running = next((ld.running for ld in loops.values() if ld.running is not None), None)
    # the model's gains are what the axis runs (the tuner's "before"), not the position loop's
    return ident if running is None else ident.model_copy(update={"gains": running})


def _amplitude(rec: Recording) -> float:
    """The sweep amplitude read off the command (its 99.9th percentile of |command|)."""
    return float(np.quantile(np.abs(rec.command), 0.999))


def identify_captures(machine: Machine, captures: Iterable[capturefile.Capture],
                      known_mt: dict[str, float] | None = None, solver: str = "lsq",
                      refused: list | None = None) -> list[Identification]:
    """One model per axis found in the captures, in machine-file axis order.

    ``refused``: if a list is given, axes whose data are refused are appended to it as
    (axis, IdentificationRefused) and left out; otherwise the first refusal is raised.
    """
    caps = list(captures)
    for cap in caps:
        if cap.meta.machine_id != machine.id:
            raise ModelError(f"capture {cap.meta.capture_id} is of machine {cap.meta.machine_id!r}, "
                             f"not {machine.id!r}", hint="pass the matching --machine file")
    by_axis = loops_of(caps)
    unknown = sorted(a for a in by_axis if a not in machine.axes)
    if unknown:
        raise ModelError(f"captures of axis {', '.join(unknown)}, which machine {machine.id!r} "
                         "does not have", hint="pass the machine file the captures were taken with")
    order = [a for a in machine.axes if a in by_axis]
    steady = steady_of(caps)

    def one(a):
        try:
            ident = identify_loops(machine, a, by_axis[a], _with_payload(caps, a, known_mt), solver,
                                   steady.get(a))
        except idf.IdentificationRefused as exc:
            if refused is None:
                raise
            refused.append((a, exc))
            return None
        last = next(c for c in reversed(caps) if c.meta.axis.upper() == a)
        return ident.model_copy(update={"position": float(last.meta.start_position),
                                        "payload_kg": float(last.meta.payload_kg or 0.0)})
    return [x for x in _map(one, order) if x is not None]


def identify_positions(machine: Machine, captures: Iterable[capturefile.Capture],
                       known_mt: dict[str, float] | None = None,
                       identified: "dict[str, Identification] | None" = None,
                       refused: list | None = None) -> dict[str, list[Identification]]:
    """{axis: the identifications of its other measured plants}: per axis, every place (start
    position within :data:`machdr.shared.capturefile.SAME_POSITION`, payload) where a complete
    capture of both loops was taken, other than the newest one's (the nominal model's),
    identified from the newest capture there (``identified``: those already made, by capture
    id). The robust design meets its limits on each (docs/tuning.md, "Robust design").
    ``refused``: if a list is given, a place whose capture the identification refuses is left
    out and (capture id, IdentificationRefused) appended; otherwise the refusal is raised."""
    by_axis: dict[str, list[capturefile.Capture]] = {}
    for c in captures:
        if not c.meta.aborted and set(model.LOOPS) <= set(c.recordings):
            by_axis.setdefault(c.meta.axis.upper(), []).append(c)
    known = identified or {}
    out: dict[str, list[Identification]] = {}
    for axis, caps in by_axis.items():
        places: list[capturefile.Capture] = []
        for c in reversed(caps):                                   # newest first
            if not any(capturefile.same_place(c, p) for p in places):
                places.append(c)
        for c in places[1:]:
            got: list = []
            found = [known[c.meta.capture_id]] if c.meta.capture_id in known else \
                identify_captures(machine, [c], known_mt, refused=got if refused is not None else None)
            if not found:
                refused.append((c.meta.capture_id, got[0][1]))
                continue
            ident = found[0]
            out.setdefault(axis, []).append(ident.model_copy(update={
                "position": float(c.meta.start_position), "payload_kg": float(c.meta.payload_kg or 0.0)}))
    return out


def _with_payload(caps: list, axis: str, known_mt: dict[str, float] | None) -> float | None:
    """The known table mass of ``axis`` plus the payload its newest capture states
    (``capture --payload-kg``); None where no mass is known (then Mt is not fixed)."""
    mt = (known_mt or {}).get(axis)
    pay = next((c.meta.payload_kg for c in reversed(caps) if c.meta.axis.upper() == axis), None)
    return mt + pay if mt is not None and pay else mt


WORKERS = 2   # axes are independent; numpy releases the GIL in the larger array operations


def _map(fn, items):
    items = list(items)
    if WORKERS <= 1 or len(items) < 2:
        return [fn(i) for i in items]
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(WORKERS) as ex:
        return list(ex.map(fn, items))


def identify_files(machine: Machine, paths: Iterable[str | Path],
                   known_mt: dict[str, float] | None = None, solver: str = "lsq",
                   refused: list | None = None) -> list[Identification]:
    """Read capture files and identify every axis in them (see :func:`identify_captures`)."""
    return identify_captures(machine, [capturefile.read(p) for p in paths], known_mt, solver,
                             refused)


# --- tuning ----------------------------------------------------------------------------------------

Plants = dict[str, tuple[AxisModel, "Identification | None"]]


def plants(machine: Machine, models: "list[Identification] | None" = None) -> Plants:
    """{axis: (AxisModel, its Identification)}: the identified models, or (``models`` None) the
    machine file's plant with no identification."""
    if models is None:
        return {name: (AxisModel.from_axis(name, ax), None) for name, ax in machine.axes.items()}
    out = {}
    for ident in models:
        name = ident.axis.upper()
        ax = machine.axis(name)
        if ident.kind != ax.kind:
            raise ModelError(f"model of axis {name} is {ident.kind}, the machine file says {ax.kind}",
                             hint="identify with the same machine file")
        _check_place(name, ax, ident)
        out[name] = (ident.axis_model(Known.from_axis(ax)), ident)
    return out


def _check_place(name: str, ax, ident: Identification) -> None:
    """A model's ``position`` must lie on the axis's travel (m or rad: a position in mm would
    put the model far off it, and carry it from a place it never was)."""
    if ident.position is None or not ax.travel_si:
        return
    lo, hi = ax.travel_si
    slack = 0.1 * (hi - lo)
    if not lo - slack <= ident.position <= hi + slack:
        unit = "m" if ax.kind == "linear" else "rad"
        raise ModelError(f"model of axis {name}: position {ident.position:g} {unit} is off the travel "
                         f"[{lo:g}, {hi:g}] {unit}", hint=f"positions are in {unit} (SI), as identify "
                         "--json prints them")


def _before(machine: Machine, name: str, ident) -> Gains:
    """The gains the axis runs now: the identification's (followed through the agent's changes
    by the service), else the machine file's."""
    return ident.gains if ident is not None else machine.axes[name].gains


STRUCTURES = ("held", "full", "p-pi")


def tune_machine(machine: Machine, models: "list[Identification] | None" = None,
                 method: str = "auto", verify: bool = True, circle: bool = True,
                 max_step_ratio: float | None = None,
                 circle_test: circ.CircleTest = circ.DEFAULT_TEST,
                 structure: str = "held", schedule: bool | None = None,
                 measured: "dict[str, list[Identification]] | None" = None) -> MachineDesign:
    """The machine's design (``machdr-cloud tune --json``; docs/tuning.md). Each axis's tracking
    and, with ``circle``, every plane of two linear axes are predicted for ``circle_test``.

    ``structure`` "full": after the synchronised gains (with the axis's filters held), a notch at
    the table mode where it helps and the feedforward for the circle test under the axis's
    ``tracking_peak_db`` (:mod:`machdr.cloud.feedforward`); "p-pi": the paper's three gains, no
    filters, no feedforward. Keeping the axis's own feedforward and filters is "p-pi" with them
    held, as the daemon does until it verifies feedforward (docs/tuning.md). ``measured``: {axis:
    identifications of its plant at other positions or payloads} (:func:`identify_positions`),
    each a case the design must hold on (:func:`machdr.cloud.robust.measured`)."""
    if structure not in STRUCTURES:
        raise ModelError(f"unknown structure {structure!r}", hint="use held, full or p-pi")
    if method not in ("auto",) + METHODS:
        raise ModelError(f"unknown method {method!r}", hint="use auto, two-step or joint")
    plant = plants(machine, models)

    def one(name):
        am, ident = plant[name]
        t = machine.tuning_for(name)
        before = _before(machine, name, ident)
        held = () if structure == "p-pi" else before.filters
        box = dataclasses.replace(tune.Box.of(machine.axes[name], t), filters=held)
        if max_step_ratio:
            box = box.within_step(before, max_step_ratio)
        d = am.drive()
        lim = tune.Constraints.from_tuning(t)
        sigma = t.robust_sigma or robust.SIGMA
        at = (am.position, am.payload_kg)    # where the model was identified (file: mid, empty)
        refs[name] = drive_from(d, machine.axes[name], *at)
        others = robust.measured((measured or {}).get(name, []), machine.axes[name],
                                 t.robust_sigma or None)
        cases[name] = robust.cases(machine.axes[name], d, am.stderr if t.robust_sigma else None,
                                   sigma, at=at, measured=others)
        tuning, _, _ = robust.robust_tuning(d, box, lim, cases[name])
        return tune.Candidate(d, box, tuning, before)

    cases: dict[str, list] = {}
    refs: dict[str, Drive] = {}          # each axis's model carried to mid-travel, empty
    found = dict(zip(plant, _map(one, plant)))
    axes, groups = {}, []
    for grp in machine.groups():
        members = {a: found[a] for a in grp if a in found}
        if not members:
            continue
        if structure == "full":   # a notch on the axis that limits the group, where it lifts it
            members, sync, known = _full_sync(machine, members, method, circle_test)
        else:
            sync, known = tune.synchronise(members, method), {}
        lin = [a for a in sync.designs if machine.axes[a].kind == "linear"]
        matched = structure == "full" and len(lin) > 1   # the notch for the feedforward: see _matched
        args = {a: (machine, a, members[a], design, structure, circle_test,
                    _friction(machine, a, plant[a][1]), 1.0, known.get(a), not (matched and a in lin))
                for a, design in sync.designs.items()}
        first = dict(zip(args, _map(lambda x: _settings(*x), args.values())))
        after = {a: g for a, (g, _) in first.items()}
        if matched:
            after = _matched(machine, members, first, args, circle_test)
        designs = {a: _refiltered(members[a], x, after[a]) for a, x in sync.designs.items()}
        jobs = [(a, plant[a], members[a], design, verify, circle_test, after[a], cases[a],
                 tune.Constraints.from_tuning(machine.tuning_for(a))) for a, design in designs.items()]
        axes.update(zip(sync.designs, _map(lambda x: _axis_design(*x), jobs)))
        for a in sync.designs:
            if measured and measured.get(a) and plant[a][1] is not None and machine.axes[a].kind == "linear":
                k = stiffness.along_travel(a, machine.axes[a], [plant[a][1], *measured[a]])
                if k:
                    axes[a] = axes[a].model_copy(update={"stiffness": k})
            on = machine.tuning_for(a).schedule if schedule is None else schedule
            if on and scheduled.schedulable(machine.axes[a]):
                axes[a] = _with_schedule(machine, a, plant[a][0], refs[a], members[a], axes[a],
                                         sync.bw_hz)
        groups.append(GroupDesign(axes=list(members), bw_hz=sync.bw_hz, limited_by=sync.limited_by))
    out = [axes[a] for a in machine.axes if a in axes]
    return MachineDesign(machine=machine.id, method=method, groups=groups, axes=out,
                         circle=circle_prediction(machine, out, circle_test) if circle else [])


def _with_schedule(machine: Machine, name: str, am: AxisModel, ref: Drive, cand: "tune.Candidate",
                   design: AxisDesign, bw_hz: float) -> AxisDesign:
    """``design`` with the axis's settings scheduled along its travel at the group's bandwidth
    (each point's plant carried from ``ref``, the model at mid-travel, empty); a point that
    misses a limit on its worst case is reported infeasible (schedule)."""
    t = machine.tuning_for(name)
    err = dict(am.stderr or {})
    if err.get("k") and ref.linear:        # K's error about the mid-travel model
        err["k"] = float(err["k"]) * float(ref.k) / float(cand.drive.k)
    sched, pts = scheduled.design(machine.axes[name], ref, cand.box,
                                  tune.Constraints.from_tuning(t), design.after, bw_hz,
                                  err if t.robust_sigma else None,
                                  t.robust_sigma or robust.SIGMA, run=_map)
    miss = [Infeasible(constraint=n, limit=getattr(tune.Constraints.from_tuning(t), n),
                       relaxed_by=round(v, 4), reason=f"schedule: the point at {p.position_mm:g} mm "
                       f"misses it on the worst of its {p.cases} cases by {v:.3g}")
            for p in pts for n, v in p.missed.items()]
    return design.model_copy(update={"schedule": sched, "schedule_points": [p.as_dict() for p in pts],
                                     "infeasible": design.infeasible + miss})


def _metrics(d: Drive, g: Gains) -> dict:
    return {lp: margins.loop_metrics(d, g, lp).as_dict() for lp in model.LOOPS}


def _prediction(m: dict) -> LoopPrediction:
    return LoopPrediction(**{k: m.get(k) for k in ("gm_db", "pm_deg", "peak_db", "bw_hz")},
                          stable=bool(m.get("stable", True)))


def _summary(x: "tune.Design") -> MethodSummary:
    return MethodSummary(after=Gains(**x.gains) if x.gains else None, bw_hz=x.bw_hz,
                         feasible=x.feasible, infeasible=[Infeasible(**i) for i in x.infeasible],
                         velocity_bw_hz=x.velocity.get("bw_hz"))


def _tracking(d: Drive, g: Gains, test: circ.CircleTest) -> TrackingPrediction:
    spec = test.summary()
    return TrackingPrediction(**circ.tracking_figures(d, g, margins.grid_for(d), test.radius_m,
                                                      test.feed_m_s),
                              radius_mm=spec["radius_mm"], feed_mm_min=spec["feed_mm_min"])


NOTCH_TRIES = ((0.6, -10.0), (0.6, -20.0))   # (bandwidth as a fraction of the mode, depth dB)


def _full_sync(machine: Machine, members: dict, method: str, test: circ.CircleTest
               ) -> tuple[dict, "tune.Synchronised", dict]:
    """The full structure's synchronisation at the p-pi design's bandwidth (the slowest axis's
    best without filters added), where the slowest linear axis takes a notch at its table mode
    (the best of NOTCH_TRIES) if, re-designed with it at that bandwidth (largest margins), its
    feedforward tracks the circle test better: its gains then keep margins to spare, which the
    feedforward uses. The bandwidth the notch would lift the axis to is reported by
    bench/bench_feedforward.py (docs/tuning.md). Also {axis: its Feedforward} where designed on
    the way (the slowest axis's)."""
    sync = tune.synchronise(members, method)
    slow = sync.limited_by
    c, t = members[slow], machine.tuning_for(slow)
    if not sync.designs[slow].gains or _notched_box(machine, slow, c, *NOTCH_TRIES[0]) is None:
        return members, sync, {}
    bounds = ff_bounds(machine.axes[slow])

    def score(f) -> float:   # the slowest axis's feedforward objective on the circle test
        return math.inf if f is None else ff.score(f)
    best = (None, sync.designs[slow], ff.design(c.drive, Gains(**sync.designs[slow].gains), test,
                                                 t.tracking_peak_db, bounds))
    base = sync.designs[slow].method.split(",")[0]
    for width, depth in NOTCH_TRIES:
        box = _notched_box(machine, slow, c, width, depth)
        low = tune.redesign_at(c.drive, box, c.tuning.limits, sync.bw_hz, base, c.tuning.relaxed)[0]
        if low is None or not low.feasible and sync.designs[slow].feasible:
            continue
        f = ff.design(c.drive, Gains(**low.gains), test, t.tracking_peak_db, bounds)
        if score(f) < score(best[2]):
            best = (box, low, f)
    box, low, f = best
    if box is None:
        return members, sync, {slow: f}
    members = {**members, slow: dataclasses.replace(c, box=box)}
    designs = {**sync.designs, slow: dataclasses.replace(low, method=sync.designs[slow].method)}
    return members, dataclasses.replace(sync, designs=designs), {slow: f}


def _notched_box(machine: Machine, name: str, cand: "tune.Candidate", width: float,
                 depth_db: float) -> "tune.Box | None":
    """``cand``'s box with a notch at its table mode (bandwidth ``width``·f_t, ``depth_db``) added
    to its filters, or None where the axis has no table mode inside the allowed filter band or
    no room for a filter."""
    ax = machine.axes[name]
    fr = ff.table_mode_hz(cand.drive)
    lo, hi = filter_freq_bounds(ax, machine.machine.sample_rate_hz)
    if fr is None or not lo <= fr <= hi or len(cand.box.filters) >= ax.bounds.max_filters:
        return None
    notch = Notch(freq_hz=fr, bandwidth_hz=width * fr, depth_db=depth_db)
    return dataclasses.replace(cand.box, filters=cand.box.filters + (notch,))


def _refiltered(cand: "tune.Candidate", design: "tune.Design", after: Gains) -> "tune.Design":
    """``design`` with its loop metrics recomputed where the feedforward step added a filter (so
    the prediction and python-control's check see the loops as they will run)."""
    if tuple(after.filters) == tuple(cand.box.filters):
        return design
    g = Gains(kpp=after.kpp, kvp=after.kvp, kvi=after.kvi, filters=after.filters)
    box = dataclasses.replace(cand.box, filters=after.filters)
    return tune._design(cand.drive, cand.tuning.limits, box, design.method, g, cand.tuning.relaxed)


def _friction(machine: Machine, name: str, ident) -> float:
    """The axis's Coulomb friction (N on the table, N·m on a rotary motor): identified, else
    the machine file's (the virtual machine's)."""
    fr = (ident.friction or {}).get("coulomb") if ident is not None else None
    return float(fr) if fr is not None else float(machine.axes[name].realism.coulomb_friction)


def _matched(machine: Machine, members: dict, first: dict, args: dict,
             test: circ.CircleTest) -> dict[str, Gains]:
    """Matched tracking of a group's linear axes: the one that follows the circle test worst
    (its first design) gets the notch for its feedforward where one helps
    (:func:`machdr.cloud.feedforward.design_with_filters`), then every other one's feedforward
    is re-designed to track the test as it does (its T(jω)), filters held; axes that track alike
    draw a round contour, axes that each follow as well as they can draw an ellipse. ``first``:
    {axis: (settings, Feedforward)} of the first designs."""
    lin = [a for a in first if machine.axes[a].kind == "linear"]
    w = circ.omega_rad_s(test.radius_m, test.feed_m_s)
    track = lambda a, g: circ.tracking_response(members[a].drive, g, w)  # noqa: E731
    ref = max(lin, key=lambda a: abs(1 - track(a, first[a][0])))
    g_ref, _ = _settings(*args[ref][:8], first[ref][1], True)
    t_ref = track(ref, g_ref)
    redo = [a for a in lin if a != ref]
    new = dict(zip(redo, _map(lambda a: _retarget(machine, a, members[a].drive, first[a][0], test, t_ref),
                              redo)))
    return {**{a: g for a, (g, _) in first.items()}, ref: g_ref, **new}


def _retarget(machine: Machine, name: str, d: Drive, g: Gains, test: circ.CircleTest,
              target: complex) -> Gains:
    """``g`` with its feedforward re-designed to track ``test`` as ``target`` (T(jω) of another
    axis) does, its gains and filters held; ``g`` itself if none stays under the peak."""
    f = ff.design(d, g.update(**{n: 0.0 for n in FF_NAMES}), test, machine.tuning_for(name).tracking_peak_db,
                  ff_bounds(machine.axes[name]), target=target)
    return g if f is None else g.update(**f.settings())


def _settings(machine: Machine, name: str, cand: "tune.Candidate", design: "tune.Design",
              structure: str, test: circ.CircleTest, friction: float = 0.0,
              target: complex = 1.0, known: "ff.Feedforward | None" = None,
              notch: bool = True) -> tuple[Gains, "ff.Feedforward | None"]:
    """The recommended settings of one axis, and its designed feedforward (full) or None: its
    synchronised gains, and per ``structure`` no filters or feedforward (p-pi), the axis's own
    held (held), or designed (full: with the Coulomb feedforward cancelling ``friction``; a notch
    for the feedforward tried where ``notch``; ``known`` the design of the held gains if the
    caller has it)."""
    gains = Gains(**design.gains)
    if structure == "p-pi":
        return gains, None
    held = Gains(**{**design.gains, **{n: getattr(cand.before, n) for n in FF_NAMES},
                    "filters": cand.box.filters})
    if structure == "held":
        return held, None
    ax, t = machine.axes[name], machine.tuning_for(name)
    base = held.update(**{n: 0.0 for n in FF_NAMES})
    if notch:
        filters, f = ff.design_with_filters(
            cand.drive, base, test, t.tracking_peak_db, ff_bounds(ax), tune.Constraints.from_tuning(t),
            filter_freq_bounds(ax, machine.machine.sample_rate_hz), ax.bounds.max_filters, target, known)
    else:
        filters = held.filters
        f = known if known is not None else ff.design(cand.drive, base, test, t.tracking_peak_db, ff_bounds(ax),
                                                      target=target)
    out = held.update(filters=filters, **(f.settings() if f else {n: 0.0 for n in FF_NAMES if n != "coulomb_ff"}),
                      coulomb_ff=ff.coulomb(cand.drive, friction, ff_bounds(ax)))
    return out, f


def _worst(cs: list, after: Gains, lim) -> tuple[dict, list[Infeasible]]:
    """predicted["worst"] over the cases (none with only the nominal), and what it misses."""
    if len(cs) <= 1:
        return {}, []
    w = robust.worst(cs, after)
    count = w["velocity"]["cases"]     # the cases and the box corners checked with them
    worst = WorstPrediction(
        **{lp: LoopPrediction(**{k: w[lp][k] for k in ("gm_db", "pm_deg", "peak_db")},
                              stable=w[lp]["stable"]) for lp in robust.LIMIT},
        cases=count, case={f"{lp}.{k}": c for lp in robust.LIMIT for k, c in w[lp]["case"].items()})
    miss = [Infeasible(constraint=n, limit=getattr(lim, n), needed=None, relaxed_by=round(v, 4),
                       reason=f"robust: the worst of {count} cases misses it by {v:.3g}")
            for n, v in robust.deficits(w, lim).items()]
    return {"worst": worst}, miss


def _robustness(cand: "tune.Candidate", design: "tune.Design") -> dict:
    """The price of a robust design in bandwidth: the axis alone designed on its nominal plant
    against designed for every case, and the bandwidth it runs at in its group."""
    t = cand.tuning
    if t.nominal_bw_hz is None:
        return {}
    alone = t.best().bw_hz
    return {"nominal_bw_hz": t.nominal_bw_hz, "robust_bw_hz": alone, "group_bw_hz": design.bw_hz,
            "price_pct": round(100.0 * (1.0 - alone / t.nominal_bw_hz), 3) if t.nominal_bw_hz else None}


def _axis_design(name: str, plant, cand: "tune.Candidate", design: "tune.Design",
                 verify: bool, test: circ.CircleTest, after: Gains, cs: list | None = None,
                 lim=None) -> AxisDesign:
    am, ident = plant
    d = cand.drive
    worst, missed = _worst(cs or [], after, lim) if lim is not None else ({}, [])
    return AxisDesign(
        axis=name, method=design.method, before=cand.before, after=after, model=am,
        identified=None if ident is None else {"params": ident.params, "groups": ident.groups},
        predicted={**{lp: _prediction(getattr(design, lp)) for lp in model.LOOPS},
                   "tracking": _tracking(d, after, test), **worst},
        cases=[c.as_dict() for c in cs] if cs and len(cs) > 1 else [],
        predicted_before={**{lp: _prediction(m) for lp, m in _metrics(d, cand.before).items()},
                          "tracking": _tracking(d, cand.before, test)},
        binding=design.binding, infeasible=[Infeasible(**i) for i in design.infeasible] + missed,
        limits=dataclasses.asdict(cand.tuning.target) if cand.tuning.target else design.limits,
        tightened_limits=design.limits if cand.tuning.target and dataclasses.asdict(cand.tuning.target) != design.limits
        else {},
        robustness=_robustness(cand, design),
        methods={m: _summary(x) for m, x in cand.tuning.designs.items()},
        verified=plain(check_with_control(d, after, design)) if verify else None)


# --- circular test prediction ------------------------------------------------------------------

def circle_prediction(machine: Machine, axes: list[AxisDesign],
                      test: circ.CircleTest = circ.DEFAULT_TEST) -> list[dict]:
    """The circle ``test`` in every plane of two linear axes, before and after (linear model)."""
    by = {a.axis: a for a in axes if machine.axes[a.axis].kind == "linear"}
    lin = [a for a in machine.axes if a in by]
    out = []
    for i, a in enumerate(lin):
        for b in lin[i + 1:]:
            da, db = by[a].model.drive(), by[b].model.drive()
            spec = {"radius_m": test.radius_m, "freq_hz": test.freq_hz}
            out.append({"plane": a + b, **test.summary(), "source": "analytic steady state",
                        "before": circ.circle_error(da, by[a].before, db, by[b].before, **spec),
                        "after": circ.circle_error(da, by[a].after, db, by[b].after, **spec)})
    return out
