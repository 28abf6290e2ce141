"""Settings scheduled along a linear axis's travel: support points (position, settings), linear
in between (docs/tuning.md, "Scheduled settings"; docs/model.md).

    GainSchedule(points=[SchedulePoint(position_mm=-300, gains=Gains(...)), ...])
    schedule.at(position_m)            # the settings the control runs with the table there

Between two points every scalar setting (Kpp, Kvp, Kvi and the feedforward gains) is
interpolated linearly in the table position, constant beyond the end points; the filters and the
feedforward's smoothing time are one set for all points (a validation error otherwise). So the
settings are a continuous function of a continuous position, and the controller output has no
step when the table crosses a point (the PI integrator holds integrated current, kept as it is).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .gains import SAME_REL, Gains, text

MAX_POINTS = 16
# interpolated per point; ff_time_s and the filters are common to every point
INTERPOLATED = ("kpp", "kvp", "kvi", "vel_ff", "acc_ff", "vis_ff", "coulomb_ff")
_FROZEN = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class SchedulePoint(BaseModel):
    """One support point: the settings the axis runs with its table at ``position_mm``."""

    model_config = _FROZEN
    position_mm: float = Field(ge=-1e6, le=1e6, allow_inf_nan=False, description="table position, mm")
    gains: Gains


class GainSchedule(BaseModel):
    """Settings at support points along the travel (sorted, at least two, one filter set)."""

    model_config = _FROZEN
    points: list[SchedulePoint] = Field(min_length=2, max_length=MAX_POINTS)

    @model_validator(mode="before")
    @classmethod
    def _from_list(cls, data):
        """``[[axes.X.schedule]]`` in a machine file is a list of points."""
        return {"points": data} if isinstance(data, (list, tuple)) else data

    @model_validator(mode="after")
    def _ordered(self) -> "GainSchedule":
        xs = [p.position_mm for p in self.points]
        if any(b <= a for a, b in zip(xs, xs[1:])):
            raise ValueError(f"schedule positions must increase: got {xs} mm (sort the points)")
        first = self.points[0].gains
        for p in self.points[1:]:
            if tuple(p.gains.filters) != tuple(first.filters):
                raise ValueError(f"schedule point at {p.position_mm:g} mm has other filters than "
                                 "the first: one filter set serves every point")
            if p.gains.ff_time_s != first.ff_time_s:
                raise ValueError(f"schedule point at {p.position_mm:g} mm has another ff_time_s: "
                                 "one smoothing time serves every point")
        return self

    @property
    def positions_mm(self) -> list[float]:
        return [p.position_mm for p in self.points]

    def table(self) -> tuple[np.ndarray, np.ndarray]:
        """(positions m (n,), settings (n, len(INTERPOLATED))) for a control's lookup."""
        x = np.array([p.position_mm * 1e-3 for p in self.points])
        return x, np.array([[float(getattr(p.gains, n)) for n in INTERPOLATED] for p in self.points])

    def at(self, position_m: float) -> Gains:
        """The settings with the table at ``position_m``: linear between the two points around
        it, the end point's beyond the ends."""
        x, tab = self.table()
        vals = {n: float(np.interp(position_m, x, tab[:, i])) for i, n in enumerate(INTERPOLATED)}
        first = self.points[0].gains
        return Gains(**vals, ff_time_s=first.ff_time_s, filters=first.filters)

    def travel_reasons(self, axis, name: str = "") -> list[str]:
        """Why this schedule may not run on ``axis`` (a machine-file Axis): only a linear axis
        with a travel, every point inside it."""
        tag = f"{name}: " if name else ""
        if axis.kind != "linear" or not axis.travel_mm:
            return [f"{tag}a schedule needs a linear axis with travel_mm"]
        lo, hi = axis.travel_mm
        return [f"{tag}schedule point {x:g} mm is outside the travel [{lo:g}, {hi:g}] mm"
                for x in self.positions_mm if not lo - 1e-9 <= x <= hi + 1e-9]

    def same(self, other: "GainSchedule | None", rel: float = SAME_REL) -> bool:
        """Same positions and, point by point, the same settings (see :data:`SAME_REL`)."""
        if other is None or len(other.points) != len(self.points):
            return False
        return all(math.isclose(a.position_mm, b.position_mm, rel_tol=rel, abs_tol=1e-9)
                   and a.gains.same(b.gains, rel) for a, b in zip(self.points, other.points))

    def as_dict(self) -> dict:
        """{"schedule": [{"position_mm", settings...}, ...]}: the audit log's form."""
        return {"schedule": [{"position_mm": p.position_mm, **p.gains.as_dict()} for p in self.points]}

    def text(self) -> str:
        return "; ".join(f"{p.position_mm:g} mm {text(p.gains)}" for p in self.points)


def settings_of(d: dict) -> "Gains | GainSchedule":
    """An audit entry's settings dict back as what was written: a schedule or one set."""
    if "schedule" in d:
        return GainSchedule(points=[SchedulePoint(position_mm=p["position_mm"],
                                                  gains=Gains(**{k: v for k, v in p.items()
                                                                 if k != "position_mm"}))
                                    for p in d["schedule"]])
    return Gains(**d)


def k_scale(axis, position_m: float | None) -> float:
    """K at ``position_m`` over the model's K (1 without ``plant.k_at``): the rule by which a
    model identified at mid-travel is carried to another table position (docs/model.md)."""
    p = axis.plant
    if position_m is None or axis.kind != "linear" or not p.k_at:
        return 1.0
    return p.k_at_m(position_m) / p.k


RIGID_SHARE = 1e-4   # Mt·R²/Je below this: a model without a table mass (the rigid-motor limit)


def drive_at(d, axis, position_m: float | None, payload_kg: float = 0.0):
    """The model ``d`` (a mid-travel Drive) with the table at ``position_m`` carrying
    ``payload_kg``: K scaled by :func:`k_scale`, the payload added to Mt. A model that does not
    know Mt (identified without it: the rigid-motor limit, whose Mt is a token share of Je)
    takes the payload as the machine file's table would: its inertia p·R² on the motor and
    the table mode lowered by √(Mt/(Mt + p)) with the file's Mt."""
    if not d.linear or (k_scale(axis, position_m) == 1.0 and not payload_kg):
        return d
    k = float(d.k) * k_scale(axis, position_m)
    mt, r2 = float(d.mt), float(d.r) ** 2
    if payload_kg and mt * r2 < RIGID_SHARE * (float(d.jm) + mt * r2):
        return d.replace(k=k, jm=float(d.jm) + payload_kg * r2, mt=mt * (1 + payload_kg / axis.plant.mt))
    return d.replace(k=k, mt=mt + payload_kg)


def drive_from(d, axis, position_m: float | None, payload_kg: float = 0.0):
    """The mid-travel, empty-table model of a model ``d`` identified with the table at
    ``position_m`` carrying ``payload_kg`` (the inverse of :func:`drive_at`): K divided by
    :func:`k_scale` there, the payload taken off Mt (kept where that would leave no table)."""
    if not d.linear or (k_scale(axis, position_m) == 1.0 and not payload_kg):
        return d
    k = float(d.k) / k_scale(axis, position_m)
    mt, r2 = float(d.mt), float(d.r) ** 2
    if payload_kg and mt * r2 < RIGID_SHARE * (float(d.jm) + mt * r2):   # as drive_at, undone
        return d.replace(k=k, jm=max(float(d.jm) - payload_kg * r2, float(d.jm) * 1e-3),
                         mt=mt / (1 + payload_kg / axis.plant.mt))
    return d.replace(k=k, mt=mt - payload_kg if mt > payload_kg else mt)


def extreme_points_mm(axis) -> list[float]:
    """The travel's ends and middle and every local minimum and maximum of K(x) inside the
    travel: K is piecewise linear between the ``plant.k_at`` points, so its extremes over any
    stretch of travel lie among these (the softest place of a screw fixed at both ends is its
    span's centre, which need not be mid-travel)."""
    lo, hi = axis.travel_mm
    xs = {lo, 0.5 * (lo + hi), hi}
    pts = [(float(x), float(k)) for x, k in (axis.plant.k_at or []) if lo < x < hi]
    if pts:
        ks = [axis.plant.k_at_m(lo * 1e-3)] + [k for _, k in pts] + [axis.plant.k_at_m(hi * 1e-3)]
        for i, (x, _) in enumerate(pts, start=1):
            d1, d2 = ks[i] - ks[i - 1], ks[i + 1] - ks[i]
            if d1 * d2 <= 0 and (d1 or d2):          # the slope turns (or starts/ends a flat)
                xs.add(x)
    return sorted(xs)


def support_points_mm(axis) -> list[float]:
    """Where a schedule for ``axis`` puts its points: the travel's ends and middle, and every
    ``plant.k_at`` point inside the travel (with ``plant.screw``, whose k_at is a dense derived
    grid, its quarters and the extremes of K instead); at most :data:`MAX_POINTS`, the extremes
    of K kept and the rest thinned evenly."""
    lo, hi = axis.travel_mm
    must = set(extreme_points_mm(axis))
    if axis.plant.screw is not None:
        return sorted(must | {lo + f * (hi - lo) for f in (0.25, 0.75)})[:MAX_POINTS]
    rest = sorted({float(x) for x, _ in (axis.plant.k_at or []) if lo < x < hi} - must)
    room = max(MAX_POINTS - len(must), 0)
    if len(rest) > room:
        rest = [rest[int(i * len(rest) / room)] for i in range(room)] if room else []
    return sorted(must | set(rest))[:MAX_POINTS]

