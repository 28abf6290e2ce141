"""The agent's own check of a recommendation, before any gain reaches the drive.

Independent of the cloud's tuner: the "before" gains must be the axis's gains now, bounds from
the agent's machine file, a maximum change per step, and the margins recomputed here from the
model the recommendation carries. A recommendation
passes only if every axis passes (a sync group is applied whole or not at all).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from machdr.shared import gains as gainset
from machdr.shared import margins
from machdr.shared.gains import GAIN_NAMES as GAINS
from machdr.shared.gains import SETTING_NAMES as SETTINGS
from machdr.shared.gains import Gains
from machdr.shared.machine import Machine
from machdr.shared.recommendation import AxisRecommendation, Recommendation
from machdr.shared.schedule import GainSchedule

@dataclass(frozen=True)
class Policy:
    """How recommendations are handled: ``manual`` keeps them pending, ``auto`` applies them."""

    mode: str = "manual"
    max_step_ratio: float = 2.0      # each gain may change by at most this factor per step
    # each feedforward setting may change by at most this fraction of its allowed range per step
    # (absolute, since 0 is its natural value; 1.0: anywhere inside its bounds in one step)
    max_ff_step: float = 1.0
    margin_slack_db: float = 0.5     # tolerance on GM (dB) and, ×2, on PM (deg) vs the machine's
    check_peaks: bool = True         # enforce peak limits unless the cloud reported them infeasible


def bounds(machine: Machine, axis: str) -> dict[str, tuple[float, float]]:
    """Allowed range per gain: the file's absolute bounds, else gain_range × the file's gains."""
    return gainset.bounds(machine.axis(axis), machine.tuning_for(axis).gain_range)


def check_axis(machine: Machine, rec: AxisRecommendation, current: Gains,
               policy: Policy, running: GainSchedule | None = None) -> list[str]:
    """Reasons this axis's recommendation is refused (empty: it passes). ``running``: the
    schedule the axis runs now, if any (each new point's step is taken from it at the point)."""
    if rec.axis not in machine.axes:
        return [f"axis {rec.axis} is not on machine {machine.id}"]
    reasons = _stale(rec, current) + _bounds(machine, rec) + _steps(machine, rec, current, policy)
    if rec.model.kind != machine.axes[rec.axis].kind:
        reasons.append(f"{rec.axis}: model kind {rec.model.kind} does not match the machine")
    reasons = reasons or _margins(machine, rec, policy)
    return reasons or (_schedule(machine, rec, current, policy, running) if rec.schedule is not None else [])


def _schedule(machine: Machine, rec: AxisRecommendation, current: Gains,
              policy: Policy, running: GainSchedule | None = None) -> list[str]:
    """Each support point checked like one design: inside the travel, bounds, the step from the
    settings the axis runs now at that position (its running schedule's there, else its one
    set), and its margins on the recommendation's model carried to the point (from where it
    was identified, K scaled by the machine file's k_at, as the cloud's design did)."""
    ax = machine.axis(rec.axis)
    out = rec.schedule.travel_reasons(ax, rec.axis)
    if out:
        return out
    for p in rec.schedule.points:
        model = rec.model
        if model.kind == "linear":   # from where it was identified to the point, empty table
            d = model.drive_at(ax, p.position_mm * 1e-3)
            model = model.model_copy(update={"k": float(d.k), "mt": float(d.mt), "jm": float(d.jm),
                                             "position": p.position_mm * 1e-3, "payload_kg": 0.0})
        at = rec.model_copy(update={"after": p.gains, "model": model, "schedule": None})
        base = running.at(p.position_mm * 1e-3) if running is not None else current
        why = _bounds(machine, at) + _steps(machine, at, base, policy) or _margins(machine, at, policy)
        out += [f"{w} (schedule point {p.position_mm:g} mm)" for w in why]
    return out


def _stale(rec: AxisRecommendation, current: Gains) -> list[str]:
    """A recommendation computed from other gains than the axis has is stale: its predictions
    and its step were for another starting point."""
    if rec.before.same(current):
        return []
    off = [g for g in SETTINGS if not gainset.same({g: getattr(rec.before, g)},
                                                   {g: getattr(current, g)}, names=(g,))]
    pairs = [f"{g} {float(getattr(rec.before, g)):g} vs {float(getattr(current, g)):g}" for g in off]
    if not current.update(filters=rec.before.filters).same(current):
        pairs.append(f"filters {gainset.filters_text(rec.before.filters)} vs "
                     f"{gainset.filters_text(current.filters)}")
    pair = ", ".join(pairs)
    return [f"{rec.axis}: computed from other gains than the axis has ({pair}); capture again"]


def _bounds(machine: Machine, rec: AxisRecommendation) -> list[str]:
    out = []
    for g, (lo, hi) in bounds(machine, rec.axis).items():
        v = getattr(rec.after, g)
        if not math.isfinite(v) or not lo <= v <= hi:
            out.append(f"{rec.axis}.{g} = {v:g} outside the allowed [{lo:g}, {hi:g}]")
    why = gainset.setting_reasons(machine.axis(rec.axis), rec.after, machine.machine.sample_rate_hz)
    return out + [f"{rec.axis}.{w.replace(' is outside', ' outside the allowed')}" for w in why]


def _steps(machine: Machine, rec: AxisRecommendation, current: Gains,
           policy: Policy) -> list[str]:
    out = []
    for g in GAINS:
        new, old = getattr(rec.after, g), getattr(current, g)
        if old > 0 and new > 0 and max(new / old, old / new) > policy.max_step_ratio * (1 + 1e-9):
            out.append(f"{rec.axis}.{g} changes {old:g} -> {new:g}, more than "
                       f"x{policy.max_step_ratio:g} in one step")
        elif (old == 0) != (new == 0):
            out.append(f"{rec.axis}.{g} switches between zero and non-zero ({old:g} -> {new:g})")
    for g, (lo, hi) in gainset.ff_bounds(machine.axis(rec.axis)).items():
        new, old = float(getattr(rec.after, g)), float(getattr(current, g))
        step = policy.max_ff_step * (hi - lo)
        if abs(new - old) > step * (1 + 1e-9) + 1e-12:
            out.append(f"{rec.axis}.{g} changes {old:g} -> {new:g}, more than {step:g} "
                       f"({policy.max_ff_step:g} of its range) in one step")
    return out


def _margins(machine: Machine, rec: AxisRecommendation, policy: Policy) -> list[str]:
    t = machine.tuning_for(rec.axis)
    d = rec.model.drive()
    g = rec.after
    out = []
    limits = {"velocity": (t.vel_gm_db, t.vel_pm_deg, t.vel_peak_db),
              "position": (t.pos_gm_db, t.pos_pm_deg, t.pos_peak_db)}
    infeasible = {i.constraint for i in rec.infeasible}
    for loop, (gm_min, pm_min, peak_max) in limits.items():
        m = margins.loop_metrics(d, g, loop)   # the same grid as the cloud's tuner
        if not bool(m.stable):
            out.append(f"{rec.axis} {loop} loop unstable on the recommendation's own model")
            continue
        if float(m.gm_db) < gm_min - policy.margin_slack_db:
            out.append(f"{rec.axis} {loop} GM {float(m.gm_db):.1f} dB < {gm_min:g} dB")
        if float(m.pm_deg) < pm_min - 2 * policy.margin_slack_db:
            out.append(f"{rec.axis} {loop} PM {float(m.pm_deg):.1f} deg < {pm_min:g} deg")
        prefix = "vel" if loop == "velocity" else "pos"
        if (policy.check_peaks and f"{prefix}_peak_db" not in infeasible
                and float(m.peak_db) > peak_max + policy.margin_slack_db):
            out.append(f"{rec.axis} {loop} peak {float(m.peak_db):.2f} dB > {peak_max:g} dB")
    return out


def check(machine: Machine, rec: Recommendation, current: dict[str, Gains],
          policy: Policy, control=None,
          running: dict[str, GainSchedule | None] | None = None) -> dict[str, list[str]]:
    """Refusal reasons per axis (only axes with reasons); empty dict: the whole set passes.
    ``running``: the schedules the axes run now (read on the driver's thread, see
    ``DriverOwner.schedules``), from which a scheduled recommendation's steps are taken.
    ``control``: the driver, whose ``setting_reasons(axis, gains)`` (where it has one) says
    what the control itself cannot run, so such a set is refused before anything is written; a
    schedule needs a control with ``write_schedule`` (``setting_reasons(..., schedule=)``)."""
    if rec.machine_id != machine.id:
        return {"*": [f"recommendation is for machine {rec.machine_id!r}, this is {machine.id!r}"]}
    out = {}
    for ax in rec.axes:
        if ax.axis not in current:
            out[ax.axis] = [f"axis {ax.axis} is not on machine {machine.id}"]
            continue
        reasons = check_axis(machine, ax, current[ax.axis], policy, (running or {}).get(ax.axis))
        can = getattr(control, "setting_reasons", None)
        if not reasons and can is not None:
            reasons = (can(ax.axis, ax.after) if ax.schedule is None
                       else can(ax.axis, ax.after, schedule=ax.schedule))
        if not reasons and ax.schedule is not None and control is not None \
                and not hasattr(control, "write_schedule"):
            reasons = [f"axis {ax.axis}: this control does not support position-scheduled settings; "
                       "tune without --schedule"]
        if reasons:
            out[ax.axis] = reasons
    return out
