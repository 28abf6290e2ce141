"""Moving an axis to a capture position through its closed position loop: a smooth profile,
predicted and checked against the envelope before, every block checked during (docs/capture.md,
"At a position")."""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import numpy as np

from machdr.shared.driver import Driver
from machdr.shared.errors import DriverError, SafetyAbort
from machdr.shared.machine import Machine
from machdr.shared.messages import Prediction

from .config import AgentConfig
from .prediction import predict_series
from .safety import Envelope

log = logging.getLogger("machdr.agent.capture")

MOVE_TOLERANCE = 0.05   # of the way: the move must end this close to its target (after its hold)


def move_profile(distance: float, speed: float, fs_hz: float) -> np.ndarray:
    """x(t) = d/2·(1 − cos(πt/T)) relative to the start, T = π|d|/(2v) (at least 0.2 s): peak
    speed v, no step in speed or position at either end; samples at ``fs_hz``, the last = d."""
    t_end = max(math.pi * abs(distance) / (2 * speed), 0.2)
    n = int(math.ceil(t_end * fs_hz)) + 1
    return 0.5 * distance * (1 - np.cos(math.pi * np.minimum(np.arange(n) / fs_hz / t_end, 1.0)))


def check_target(env: Envelope, target: float) -> None:
    """SafetyAbort unless ``target`` (m or rad) lies inside the envelope's usable travel."""
    scale, unit = (1e3, "mm") if env.axis.kind == "linear" else (180 / math.pi, "deg")
    if not env.travel_lo <= target <= env.travel_hi:
        raise SafetyAbort(f"axis {env.axis_name}: capture position {target * scale:.3f} {unit} is "
                          f"outside the usable travel [{env.travel_lo * scale:.3f}, "
                          f"{env.travel_hi * scale:.3f}] {unit}",
                          hint="pick a position inside the travel less [limits] travel_margin")


def _inward(env: Envelope, start: float) -> Envelope:
    """The envelope of a move from ``start``: where the axis stands in the travel margin (at its
    home at a travel end, say), widened to it, so that the move into the usable travel is
    allowed (it goes from ``start`` towards the target, never further out) and its blocks are
    checked against that; a start outside the machine file's travel stays refused."""
    lo, hi = env.axis.travel_si or (-math.inf, math.inf)
    if not lo <= start <= hi or env.travel_lo <= start <= env.travel_hi:
        return env
    slack = min(env.following_error, 0.5 * (env.travel_lo - lo))   # noise about the start
    return replace(env, travel_lo=max(min(env.travel_lo, start - slack), lo),
                   travel_hi=min(max(env.travel_hi, start + slack), hi))


def move_axis(driver: Driver, machine: Machine, cfg: AgentConfig, axis: str, target: float) -> float:
    """Move ``axis`` to ``target`` (m or rad) through its closed position loop at its own
    settings, the profile predicted and checked against the envelope first, every block checked
    during it; returns the position reached. SafetyAbort if the move would leave (or left) the
    envelope, DriverError if the axis did not arrive."""
    ax = machine.axis(axis)
    start = driver.read_state(axis).position
    env = _inward(Envelope.of(axis, ax, cfg.limits, start), start)
    scale, unit = (1e3, "mm") if ax.kind == "linear" else (180 / math.pi, "deg")
    check_target(env, target)
    speed = (cfg.excitation.move_speed_mm_min / 6e4 if ax.kind == "linear"
             else math.radians(cfg.excitation.move_speed_deg_min) / 60)
    fs = float(machine.machine.sample_rate_hz)
    path = move_profile(target - start, speed, fs)
    # predicted there and back: the FFT's zero padding would otherwise step from d back to 0
    p = predict_series(ax, driver.read_gains(axis), "position", np.concatenate([path, path[::-1]]), fs)
    env.precheck(Prediction(loop="position", excursion_min=float(min(path.min(), 0.0)),
                            excursion_max=float(max(path.max(), 0.0)),
                            peak_current_a=float(np.max(np.abs(p["current_a"]))),
                            peak_following_error=float(np.max(np.abs(p["following_error"]))),
                            duration_s=path.size / fs))
    rec = driver.excite(axis, "position", path, check=env.check_block)
    if rec.aborted:
        raise SafetyAbort(f"axis {axis}: the move to {target * scale:.3f} {unit} stopped: {rec.reason}",
                          hint=f"lower [excitation] move_speed_{unit}_min or check the axis")
    reached = driver.read_state(axis).position
    if abs(reached - target) > MOVE_TOLERANCE * abs(target - start) + 1e-6:
        raise DriverError(f"axis {axis}: moved to {reached * scale:.4f} {unit}, not {target * scale:.4f}",
                          hint="the driver does not hold a position reference's end; report it")
    log.info("axis %s moved %.4f -> %.4f %s", axis, start * scale, reached * scale, unit)
    return reached


def move_back(driver: Driver, machine: Machine, cfg: AgentConfig, axis: str, origin: float) -> float:
    """Move ``axis`` back to where it stood before a capture at a position: to ``origin``, or,
    if that was in the travel margin (no move may end there), to the nearest end of the usable
    travel; returns the position reached."""
    env = Envelope.of(axis, machine.axis(axis), cfg.limits, origin)
    back = min(max(origin, env.travel_lo), env.travel_hi)
    if back != origin:
        log.info("axis %s returns to %.6g, the usable travel's end nearest where it was (%.6g, "
                 "in the travel margin)", axis, back, origin)
    return move_axis(driver, machine, cfg, axis, back)

