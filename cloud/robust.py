"""Designs that hold on the real plant (issue 18): the cases a design must meet its limits on —
positions along the travel (K from ``plant.k_at``), payloads (``plant.mt_payload_kg``) and the
identified model's ±kσ — the worst of each loop's metrics over them, and the limits tightened
until the worst case meets the nominal limits. Pure numerics (docs/tuning.md, "Robust design").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence

from machdr.shared import margins
from machdr.shared.gains import Gains
from machdr.shared.machine import Axis
from machdr.shared.model import Drive
from machdr.shared.schedule import drive_at, drive_from, extreme_points_mm

from .identification import Known

SIGMA = 2.0              # the identified parameters' box: ±2σ
PERTURBED = ("jm", "bm", "mt", "ct", "k")
ROUNDS = 4               # tightening rounds at most
TOL = {"gm_db": 0.005, "pm_deg": 0.05, "peak_db": 0.005}   # what "met" allows (below the 0.01 dB / 0.1°)
LIMIT = {"velocity": ("vel_gm_db", "vel_pm_deg", "vel_peak_db"),
         "position": ("pos_gm_db", "pos_pm_deg", "pos_peak_db")}


@dataclass(frozen=True)
class Case:
    """One plant the design must hold on, and what it is."""

    label: str
    drive: Drive
    position_mm: float | None = None
    payload_kg: float = 0.0
    perturbed: str | None = None         # "k+2σ", ...
    about: str | None = None             # a perturbed case: the label of the plant it perturbs
    delta: tuple[str, float] | None = None   # (parameter, its change) of a perturbed case

    def as_dict(self) -> dict:
        return {"label": self.label, "position_mm": self.position_mm, "payload_kg": self.payload_kg,
                "perturbed": self.perturbed}


def cases(axis: Axis, nominal: Drive, stderr: dict | None = None, sigma: float = SIGMA,
          at: tuple[float | None, float] | None = None, measured: Sequence[Case] = ()) -> list[Case]:
    """The nominal plant; on a linear axis with ``k_at`` the travel's ends and middle and every
    extreme of K(x) inside it, with a payload range its ends (every position × payload); at
    each of these places each identified parameter at ±σ·its error (:func:`perturbed`; their
    corners are added where a metric is evaluated, :func:`worst`); and the ``measured`` plants
    (:func:`measured`).
    ``at`` (position m or None, payload kg): where the nominal model was identified (None: at
    mid-travel, empty); K scales as k_at(x)/k_at(there), a payload adds to its empty Mt."""
    pos, pay = at or (None, 0.0)
    here = None if pos is None or not nominal.linear else pos * 1e3
    out = [Case("nominal", nominal, position_mm=here, payload_kg=pay)]
    p = axis.plant
    if nominal.linear:
        ref = drive_from(nominal, axis, pos, pay)
        xs = [None]
        if p.k_at and axis.travel_mm:       # the ends, middle and every extreme of K(x)
            xs = extreme_points_mm(axis)
        mid = 0.5 * sum(axis.travel_mm or (0, 0))
        for x in xs:
            for m in _payloads(axis):
                if _same_case(x, m, mid if here is None else here, pay):
                    continue                                         # that is the nominal
                out.append(Case(_label(x, m), drive_at(ref, axis, None if x is None else x * 1e-3, m),
                                position_mm=x, payload_kg=m))
    return _with_errors(out, nominal, stderr, sigma) + list(measured)


def _with_errors(places: list[Case], nominal: Drive, stderr: dict | None, sigma: float,
                 name_first: bool = False) -> list[Case]:
    """``places`` (positions x payloads of the model ``nominal``, whose errors ``stderr`` are),
    each followed by its parameters at ±σ·error: the model's uncertainty holds wherever the table
    is (K's error scales with K there, the others are absolute). The first place's perturbed
    cases are named without it unless ``name_first``."""
    out = []
    for i, c in enumerate(places):
        err = dict(stderr or {})
        if err.get("k") and c.drive.linear and nominal.k:
            err["k"] = float(err["k"]) * float(c.drive.k) / float(nominal.k)
        prefix = c.label + ", " if i or name_first else ""
        out += [c] + [replace(x, position_mm=c.position_mm, payload_kg=c.payload_kg)
                      for x in perturbed(c.drive, err if stderr else None, sigma, prefix, c.label)]
    return out


def _same_case(x: float | None, m: float, here_mm: float, payload: float) -> bool:
    """Whether the case at (``x`` mm or None, ``m`` kg) is the nominal's place."""
    return (x is None or abs(x - here_mm) <= 0.1) and abs(m - payload) < 1e-9


def measured(idents: Sequence, axis: Axis, stderr_sigma: float | None = None) -> list[Case]:
    """Cases of plants identified at other places (positions, payloads): each as identified,
    with its own ±σ·error where ``stderr_sigma`` is given. ``idents``: Identifications
    carrying ``position`` and ``payload_kg``."""
    out = []
    for ident in idents:
        d = ident.axis_model(Known.from_axis(axis)).drive()
        x = None if ident.position is None else ident.position * (1e3 if d.linear else 180 / math.pi)
        unit = "mm" if d.linear else "°"
        where = ", ".join(([] if x is None else [f"{round(x, 1) + 0.0:g} {unit}"]) +
                          ([f"payload {ident.payload_kg:g} kg"] if ident.payload_kg else []))
        out.append(Case(f"measured {where}", d, position_mm=x if d.linear else None,
                        payload_kg=ident.payload_kg or 0.0))
        if stderr_sigma:
            out += perturbed(d, ident.stderr, stderr_sigma, f"measured {where}, ", f"measured {where}")
    return out


def cases_at(axis: Axis, nominal: Drive, position_mm: float, stderr: dict | None = None,
             sigma: float = SIGMA) -> list[Case]:
    """The cases of one support point of a schedule: the plant at ``position_mm`` (the
    mid-travel, empty model ``nominal``, whose errors ``stderr`` are, carried there by
    :func:`machdr.shared.schedule.drive_at`), each end of the payload range there, and each
    identified parameter at ±σ about each of them."""
    d = drive_at(nominal, axis, position_mm * 1e-3)
    out = [Case(_label(position_mm, 0.0), d, position_mm=position_mm)]
    out += [Case(_label(position_mm, m), drive_at(d, axis, None, m), position_mm=position_mm,
                 payload_kg=m) for m in _payloads(axis) if m]
    return _with_errors(out, nominal, stderr, sigma, name_first=True)


def _payloads(axis: Axis) -> list[float]:
    p = axis.plant
    return [0.0] if not p.mt_payload_kg else sorted(set(p.mt_payload_kg))


def perturbed(nominal: Drive, stderr: dict | None, sigma: float, prefix: str = "",
              about: str = "nominal") -> list[Case]:
    """Each identified parameter at ±σ·its standard error, one at a time about ``nominal`` (the
    plant of the case labelled ``about``); a damping (Bm, Ct) whose box reaches below zero at
    zero, a positive parameter's side that would not be positive left out."""
    out = []
    for name in PERTURBED:
        s = (stderr or {}).get(name)
        v = getattr(nominal, name, None)
        if not s or v is None or not math.isfinite(s):
            continue
        for sign in (1, -1):
            val = float(v) + sign * sigma * float(s)
            if name in ("bm", "ct"):
                val = max(val, 0.0)          # a damping's box ends at none, not below
            if val > 0 or (name in ("bm", "ct") and val != float(v)):
                out.append(Case(f"{prefix}{name}{'+' if sign > 0 else '-'}{sigma:g}σ",
                                nominal.replace(**{name: val}), perturbed=f"{name}{sign * sigma:+g}σ",
                                about=about, delta=(name, val - float(v))))
    return out


def _label(x, m) -> str:
    """A case's place in words; never "nominal" (the model's own place has that label, and a
    case is known by its label: :func:`corners`)."""
    parts = ([] if x is None else [f"x {x:g} mm"]) + ([f"payload {m:g} kg"] if m else [])
    return ", ".join(parts) or "empty table"


PICK = (("gm_db", min), ("pm_deg", min), ("peak_db", max))


def worst(cs: list[Case], g: Gains) -> dict[str, dict]:
    """Per loop, the worst over the cases and their box corners (:func:`corners`) of GM, PM
    (smallest) and peak (largest), the case each came from, whether every case is stable, and
    ``cases``, how many plants that is."""
    cs = list(cs)
    mets = [_metrics(c, g) for c in cs]
    extra = corners(cs, mets, g)
    cs, mets = cs + [c for c, _ in extra], mets + [m for _, m in extra]
    out = {}
    for loop in LIMIT:
        w = {"gm_db": math.inf, "pm_deg": math.inf, "peak_db": -math.inf, "stable": True, "case": {}}
        for c, m in zip(cs, mets):
            w["stable"] &= bool(m[loop]["stable"])
            for k, pick in PICK:
                v = _value(m[loop], k)
                if pick(v, w[k]) == v and v != w[k]:
                    w[k], w["case"][k] = v, c.label
        out[loop] = {k: (None if isinstance(v, float) and math.isinf(v) else v) for k, v in w.items()}
        out[loop]["cases"] = len(cs)
    return out


def _metrics(c: Case, g: Gains) -> dict[str, dict]:
    return {loop: margins.loop_metrics(c.drive, g, loop).as_dict() for loop in LIMIT}


def _value(m: dict, k: str) -> float:
    """A metric for comparison: a margin that is None (never crossed) is +inf, a peak -inf."""
    v = m[k]
    return (math.inf if k != "peak_db" else -math.inf) if v is None else float(v)


def corners(cs: list[Case], mets: list[dict], g: Gains) -> list[tuple[Case, dict]]:
    """The box corners a metric is worst at: for every plant with perturbed cases and every
    metric, each parameter moved all at once to the side (of its ±σ) where alone it makes the
    metric worse (not moved where neither side does), with their metrics at ``g``. The worst
    over the box of a metric monotonic in each parameter is at that corner; the one-at-a-time
    cases alone miss parameters that add up (K down and Mt up both lower the table mode)."""
    base = {c.label: (c, m) for c, m in zip(cs, mets) if c.about is None}
    kids: dict[str, list[tuple[Case, dict]]] = {}
    for c, m in zip(cs, mets):
        if c.about is not None and c.about in base and c.delta is not None:
            kids.setdefault(c.about, []).append((c, m))
    out, seen = [], set()
    for about, group in kids.items():
        c0, m0 = base[about]
        for loop in LIMIT:
            for k, pick in PICK:
                v0 = _value(m0[loop], k)
                sides: dict[str, list[tuple[float, Case]]] = {}
                for c, m in group:
                    sides.setdefault(c.delta[0], []).append((_value(m[loop], k), c))
                move = {}
                for name, opts in sides.items():
                    v, c = pick(opts, key=lambda o: o[0])
                    if pick(v, v0) == v and v != v0:
                        move[name] = c
                if len(move) < 2:
                    continue                    # one parameter: that is a one-at-a-time case
                tags = sorted(c.perturbed for c in move.values())
                if (about, tuple(tags)) in seen:
                    continue
                seen.add((about, tuple(tags)))
                vals = {n: float(getattr(c0.drive, n)) + c.delta[1] for n, c in move.items()}
                corner = replace(c0, label=f"{about}, corner {' '.join(tags)}",
                                 drive=c0.drive.replace(**vals), perturbed=" ".join(tags),
                                 about=about, delta=None)
                out.append((corner, _metrics(corner, g)))
    return out


def deficits(w: dict, lim) -> dict[str, float]:
    """How far the worst case misses each limit (only the missed ones, > their tolerance)."""
    out = {}
    for loop, (gm, pm, pk) in LIMIT.items():
        x = w[loop]
        for key, name, sign in (("gm_db", gm, 1), ("pm_deg", pm, 1), ("peak_db", pk, -1)):
            v = x[key]
            if v is None:
                continue
            miss = sign * (getattr(lim, name) - v)
            if miss > TOL[key]:
                out[name] = miss
    return out


PEAK_FLOOR_DB = 0.0   # a loop with integral action has |T(0)| = 1: no design peaks below 0 dB


def tightened(lim, miss: dict[str, float]):
    """The limits moved by what the worst case missed (and a tolerance more): GM and PM up,
    peaks down, but not below :data:`PEAK_FLOOR_DB` (or the limit, if it is below): a peak
    limit no gains can meet would make every design infeasible, so a case that misses there
    is reported instead (``infeasible``, "robust")."""
    kw = {}
    for name, d in miss.items():
        step = d + 2 * TOL["gm_db" if name.endswith("gm_db") else "pm_deg" if name.endswith("pm_deg") else "peak_db"]
        v = getattr(lim, name)
        kw[name] = v + step if not name.endswith("peak_db") else max(v - step, min(v, PEAK_FLOOR_DB))
    return replace(lim, **kw)


def robust_tuning(d: Drive, box, lim, cs: list[Case]):
    """(tuning, rounds, worst): :func:`machdr.cloud.tune.tune_axis` on the nominal plant with
    the limits tightened by what the worst case misses, until every case meets the limits the
    tuner had to meet (at most :data:`ROUNDS` more designs). With one case this is tune_axis."""
    from . import tune
    run = lim
    tuning = tune.tune_axis(d, box, run)
    if len(cs) <= 1:
        return tuning, 0, None
    target = tuning.limits           # the limits as given, or as the tuner had to relax them
    nominal_bw = tuning.best().bw_hz
    for r in range(ROUNDS + 1):
        best = tuning.best()
        if not best.gains:
            return tuning, r, None
        w = worst(cs, Gains(**best.gains, filters=box.filters))
        miss = deficits(w, target)
        if not miss or r == ROUNDS:
            return replace(tuning, target=target, nominal_bw_hz=nominal_bw), r, w
        run = tightened(run if r else target, miss)
        tuning = tune.tune_axis(d, box, run)
    return replace(tuning, target=target, nominal_bw_hz=nominal_bw), ROUNDS, w
