"""Settings scheduled along the travel (issue 18): one design per support point, each on the plant
there and robust over the payload range and the model's ±kσ at that point, all at the group's
common bandwidth. Pure numerics (docs/tuning.md, "Scheduled settings").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from machdr.shared.gains import Gains
from machdr.shared.machine import Axis
from machdr.shared.model import Drive
from machdr.shared.schedule import GainSchedule, SchedulePoint, support_points_mm

from . import robust, tune


def schedulable(axis: Axis) -> bool:
    """A linear axis whose stiffness changes along a known travel (``plant.k_at``)."""
    return axis.kind == "linear" and bool(axis.plant.k_at) and bool(axis.travel_mm)


@dataclass(frozen=True)
class PointDesign:
    """One support point: its settings, the best bandwidth the point alone allows under its
    robust limits, and the worst of its cases at the settings."""

    position_mm: float
    gains: Gains
    best_bw_hz: float
    bw_hz: float
    worst: dict
    missed: dict
    cases: int

    def as_dict(self) -> dict:
        return {"position_mm": self.position_mm, "best_bw_hz": self.best_bw_hz,
                "bw_hz": self.bw_hz, "cases": self.cases, "missed": self.missed,
                "worst": {lp: {k: v for k, v in w.items() if k not in ("case", "cases")}
                          for lp, w in self.worst.items()}}


def design_point(axis: Axis, nominal: Drive, box: tune.Box, lim: tune.Constraints, after: Gains,
                 position_mm: float, bw_hz: float | None, stderr: dict | None = None,
                 sigma: float = robust.SIGMA) -> PointDesign:
    """The settings at ``position_mm``: the axis's ``after`` (its feedforward and filters, one
    set for every point) with Kpp, Kvp, Kvi designed on the plant there, robust over its cases
    (:func:`machdr.cloud.robust.cases_at`), at exactly ``bw_hz`` with the largest margins (the
    point's best where it cannot reach it; None: its best)."""
    cs = robust.cases_at(axis, nominal, position_mm, stderr, sigma)
    d = cs[0].drive
    box = dataclasses.replace(box, filters=tuple(after.filters))
    tuning, _, _ = robust.robust_tuning(d, box, lim, cs)
    best = tuning.best()
    design = best
    if bw_hz is not None and best.gains and best.bw_hz > bw_hz * (1 + 1e-3):
        redo, _ = tune.redesign_at(d, box, tuning.limits, bw_hz, best.method, tuning.relaxed)
        design = redo if redo is not None else best
    g = after.update(**{n: design.gains[n] for n in ("kpp", "kvp", "kvi")}) if design.gains else after
    w = robust.worst(cs, g)
    if bw_hz is not None and design.bw_hz < bw_hz * (1 - 1e-3):
        # the point's own search fell short of the group: the unscheduled settings hold on every
        # position (so on this point's cases too) at the group's bandwidth; keep them here
        w_after = robust.worst(cs, after)
        if not robust.deficits(w_after, lim):
            g, w, design = after, w_after, dataclasses.replace(design, position={"bw_hz": bw_hz})
    return PointDesign(position_mm=position_mm, gains=g, best_bw_hz=best.bw_hz,
                       bw_hz=float(design.bw_hz), worst=w, missed=robust.deficits(w, lim),
                       cases=len(cs))


def design(axis: Axis, nominal: Drive, box: tune.Box, lim: tune.Constraints, after: Gains,
           bw_hz: float | None, stderr: dict | None = None, sigma: float = robust.SIGMA,
           run=map) -> tuple[GainSchedule, list[PointDesign]]:
    """The axis's schedule at its support points (the travel's ends and middle and the k_at
    points inside it), each point at the group's bandwidth ``bw_hz``."""
    xs = support_points_mm(axis)
    pts = list(run(lambda x: design_point(axis, nominal, box, lim, after, x, bw_hz, stderr, sigma), xs))
    return GainSchedule(points=[SchedulePoint(position_mm=p.position_mm, gains=p.gains)
                                for p in pts]), pts
