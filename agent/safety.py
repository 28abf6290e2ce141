"""The safety envelope of a capture: checked before (on the model's prediction) and during (per
block) the excitation, and a guard that restores every parameter a capture touched.

Limits come from the machine file (travel, following-error limit, current limit) scaled by the
fractions of ``[limits]`` in agent.toml; see docs/capture.md, "Safety envelope".
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from machdr.shared.driver import Driver, Recording
from machdr.shared.errors import DriverError, SafetyAbort
from machdr.shared.gains import Gains
from machdr.shared.machine import Axis
from machdr.shared.messages import Prediction

from .config import SafetyLimits

log = logging.getLogger("machdr.agent.safety")


def _unit(axis: Axis) -> tuple[float, str]:
    """Display scale and unit of positions on this axis (mm or deg)."""
    return (1e3, "mm") if axis.kind == "linear" else (180 / math.pi, "deg")


@dataclass(frozen=True)
class Envelope:
    """Absolute limits for one axis during one capture, SI (inf = no limit)."""

    axis_name: str
    axis: Axis
    travel_lo: float
    travel_hi: float
    following_error: float
    current_a: float
    predicted_current_a: float      # refuse before the run above this predicted peak
    start_position: float

    @classmethod
    def of(cls, name: str, axis: Axis, limits: SafetyLimits, start_position: float) -> "Envelope":
        scale, _ = _unit(axis)
        margin = (limits.travel_margin_mm / 1e3 if axis.kind == "linear"
                  else math.radians(limits.travel_margin_deg))
        lo, hi = axis.travel_si or (-math.inf, math.inf)
        fe = axis.max_following_error_si or math.inf
        cur = axis.current_limit_a or math.inf
        return cls(axis_name=name, axis=axis, travel_lo=lo + margin, travel_hi=hi - margin,
                   following_error=fe * limits.following_error_fraction,
                   current_a=cur * limits.current_fraction,
                   predicted_current_a=cur * limits.predicted_current_fraction,
                   start_position=start_position)

    # --- before ---------------------------------------------------------------------------------

    def precheck(self, p: Prediction) -> None:
        """Raise SafetyAbort if the predicted motion or current leaves the envelope."""
        scale, unit = _unit(self.axis)
        lo, hi = self.start_position + p.excursion_min, self.start_position + p.excursion_max
        where = f"axis {self.axis_name} {p.loop} loop"
        if not self.travel_lo <= self.start_position <= self.travel_hi:
            raise SafetyAbort(f"{where}: start position {self.start_position * scale:.3f} {unit} is "
                              f"outside the usable travel [{self.travel_lo * scale:.3f}, "
                              f"{self.travel_hi * scale:.3f}] {unit}",
                              hint="move the axis towards the middle of its travel first")
        if lo < self.travel_lo or hi > self.travel_hi:
            raise SafetyAbort(f"{where}: predicted excursion [{lo * scale:.3f}, {hi * scale:.3f}] "
                              f"{unit} leaves the usable travel [{self.travel_lo * scale:.3f}, "
                              f"{self.travel_hi * scale:.3f}] {unit}",
                              hint="lower the amplitude, raise f0_hz, or move the axis to mid-travel")
        if p.peak_current_a > self.predicted_current_a:
            raise SafetyAbort(f"{where}: predicted peak current {p.peak_current_a:.2f} A exceeds "
                              f"{self.predicted_current_a:.2f} A (limits.predicted_current_fraction "
                              "of the current limit)", hint="lower the excitation amplitude")
        if p.peak_following_error > self.following_error:
            raise SafetyAbort(f"{where}: predicted following error "
                              f"{p.peak_following_error * scale:.3f} {unit} exceeds "
                              f"{self.following_error * scale:.3f} {unit}",
                              hint="lower the excitation amplitude")

    # --- during ---------------------------------------------------------------------------------

    def check_block(self, rec: Recording) -> str | None:
        """Why to abort after this block (None: go on): NaN, travel, following error, current."""
        scale, unit = _unit(self.axis)
        for name in ("position", "following_error", "current_a", "speed_rad_s"):
            a = np.asarray(getattr(rec, name), float)
            if a.size and not np.all(np.isfinite(a)):
                return f"non-finite {name} measured"
        if rec.position.size:
            lo, hi = float(np.min(rec.position)), float(np.max(rec.position))
            if lo < self.travel_lo or hi > self.travel_hi:
                bad = lo if lo < self.travel_lo else hi
                return (f"position {bad * scale:.3f} {unit} outside the usable travel "
                        f"[{self.travel_lo * scale:.3f}, {self.travel_hi * scale:.3f}] {unit}")
        if rec.following_error.size:
            fe = float(np.max(np.abs(rec.following_error)))
            if fe > self.following_error:
                return (f"following error {fe * scale:.3f} {unit} above "
                        f"{self.following_error * scale:.3f} {unit}")
        if rec.current_a.size:
            cur = float(np.max(np.abs(rec.current_a)))
            if cur > self.current_a:
                return f"current {cur:.2f} A above {self.current_a:.2f} A"
        return None


class GainGuard:
    """Snapshot an axis's settings on entry; on exit make sure the control runs them again.

    If they differ on exit (the capture, a driver or anything else changed them) the snapshot
    is written back and read back; a failed restore raises DriverError (never silent). ``restored``
    says whether a write was needed. An axis running a schedule (settings along its travel) gets
    its schedule back: a capture writes one set for its position loop.
    """

    def __init__(self, driver: Driver, axis: str):
        self.driver, self.axis = driver, axis
        self.before: Gains | None = None
        self.schedule = None
        self.after: Gains | None = None
        self.restored = False

    def __enter__(self) -> "GainGuard":
        read = getattr(self.driver, "read_schedule", None)
        self.schedule = read(self.axis) if read is not None else None
        self.before = self.driver.read_gains(self.axis)
        return self

    def restore(self) -> Gains:
        if self.schedule is not None:
            return self._restore_schedule()
        now = self.driver.read_gains(self.axis)
        if not now.same(self.before):
            log.warning("axis %s gains changed during the capture (%s); restoring %s",
                        self.axis, now, self.before)
            self.driver.write_gains(self.axis, self.before)
            now = self.driver.read_gains(self.axis)
            if not now.same(self.before):
                raise DriverError(f"axis {self.axis}: gains read back as {now} after restoring "
                                  f"{self.before}", hint="check the control's parameters by hand")
            self.restored = True
        self.after = now
        return now

    def _restore_schedule(self) -> Gains:
        if not self.schedule.same(self.driver.read_schedule(self.axis)):
            log.info("axis %s: its schedule back after the capture", self.axis)
            self.driver.write_schedule(self.axis, self.schedule)
            if not self.schedule.same(self.driver.read_schedule(self.axis)):
                raise DriverError(f"axis {self.axis}: the schedule read back differs after "
                                  "restoring it", hint="check the control's parameters by hand")
            self.restored = True
        self.after = self.driver.read_gains(self.axis)
        return self.after

    def __exit__(self, *exc) -> None:
        self.restore()
