"""The constant-speed segments that end a velocity-loop capture (docs/capture.md, "Constant
speeds"): their speed profile, their settling, and the top speed the envelope allows, predicted
by the linear model like the chirps."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from machdr.shared.gains import Gains
from machdr.shared.machine import Axis
from machdr.shared.messages import Prediction, SteadyRun

from .config import AgentConfig
from .prediction import predict_series, two_digits_down


SETTLE_TOL = 0.002    # a hold has settled when the predicted current stays this close to its end
SETTLE_MARGIN = 1.5   # ... times this (friction's step at a reversal is not in the linear model)
SETTLE_MIN = 0.2      # of the hold, at least
MIN_WINDOW_S = 0.1    # a hold keeps at least this much steady time after settling


@dataclass(frozen=True)
class SteadyPlan:
    """The constant-speed run: its speed command (rad/s, velocity loop) and its record."""

    command: np.ndarray
    run: SteadyRun

    @property
    def samples(self) -> int:
        return int(self.command.size)


def steady_profile(speeds: Sequence[float], hold_s: float, ramp_s: float,
                   fs_hz: float) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Speed command through ``speeds`` (rad/s, signed, in order): from rest, a cosine ramp
    of ``ramp_s`` to each speed and a hold of ``hold_s`` there, then a ramp to rest and a
    hold of one ramp at zero. Returns the command and each hold's [first, end) sample."""
    nr, nh = max(int(round(ramp_s * fs_hz)), 1), max(int(round(hold_s * fs_hz)), 1)
    t = np.arange(1, nr + 1) / nr
    parts, holds, prev, n = [], [], 0.0, 0
    for v in list(speeds) + [0.0]:
        parts.append(prev + (v - prev) * 0.5 * (1 - np.cos(np.pi * t)))
        n += nr
        hold = nh if v != 0.0 else nr
        parts.append(np.full(hold, float(v)))
        if v != 0.0:
            holds.append((n, n + nh))
        n += hold
        prev = v
    return np.concatenate(parts), holds


def steady_speeds(fractions: Sequence[float], top: float) -> list[float]:
    """Each fraction of ``top`` both ways, alternating the first direction (+a, −a, −b, +b, …)
    so the excursions to either side stay alike and the run ends near its start."""
    out: list[float] = []
    for k, f in enumerate(sorted(fractions)):
        v = f * top
        out += [v, -v] if k % 2 == 0 else [-v, v]
    return out


def _settle_s(speed: np.ndarray, holds: list[tuple[int, int]], fs_hz: float, hold_s: float) -> float:
    """How long the predicted speed takes to stay within SETTLE_TOL of each hold's speed (the
    worst hold), times SETTLE_MARGIN, at least SETTLE_MIN of the hold."""
    worst = 0
    for a, b in holds:
        seg = speed[a:b]
        out = np.nonzero(np.abs(seg - seg[-1]) > SETTLE_TOL * max(abs(seg[-1]), 1e-300))[0]
        worst = max(worst, int(out[-1]) + 1 if out.size else 0)
    return max(SETTLE_MARGIN * worst / fs_hz, SETTLE_MIN * hold_s)


def _speed(axis: Axis, position: np.ndarray, fs_hz: float) -> np.ndarray:
    """Motor speed (rad/s) from a predicted position (m on the table, or rad)."""
    return np.gradient(position) * fs_hz / (axis.r_m_rad if axis.kind == "linear" else 1.0)


def plan_steady(axis: Axis, gains: Gains, cfg: AgentConfig, fs_hz: float) -> SteadyPlan:
    """The constant-speed segments of a capture (docs/capture.md, "Constant speeds"): each of
    ``[excitation.steady] speed_fractions`` of a top speed, both ways, held ``hold_s`` (longer
    if the velocity loop settles slowly). The top speed is the largest that keeps the
    predicted excursion within ``[limits] steady_excursion_*``, the peak current within
    ``auto_current_fraction`` of the limit, the following error within half its envelope, and
    the speed at most the move speed (``[excitation] move_speed_*``, the motor speed there)."""
    st, lim, ex = cfg.excitation.steady, cfg.limits, cfg.excitation
    linear = axis.kind == "linear"
    r = axis.r_m_rad if linear else 1.0
    top_speed = (ex.move_speed_mm_min / 6e4 / r if linear
                 else math.radians(ex.move_speed_deg_min) / 60)
    speeds = steady_speeds(st.speed_fractions, 1.0)
    cmd, holds = steady_profile(speeds, st.hold_s, st.ramp_s, fs_hz)
    unit = predict_series(axis, gains, "velocity", cmd, fs_hz)
    settle = _settle_s(_speed(axis, unit["position"], fs_hz), holds, fs_hz, st.hold_s)
    hold = max(st.hold_s, settle + MIN_WINDOW_S)
    if hold > st.hold_s:            # a slow loop: longer holds, the prediction made again
        cmd, holds = steady_profile(speeds, hold, st.ramp_s, fs_hz)
        unit = predict_series(axis, gains, "velocity", cmd, fs_hz)
    exc_cap = lim.steady_excursion_mm * 1e-3 if linear else math.radians(lim.steady_excursion_deg)
    caps = [top_speed, exc_cap / max(np.max(np.abs(unit["position"])), 1e-300)]
    if axis.current_limit_a:
        caps.append(lim.auto_current_fraction * axis.current_limit_a
                    / max(np.max(np.abs(unit["current_a"])), 1e-300))
    if axis.max_following_error_si:
        caps.append(0.5 * lim.following_error_fraction * axis.max_following_error_si
                    / max(np.max(np.abs(unit["following_error"])), 1e-300))
    top = two_digits_down(min(caps))
    speeds = steady_speeds(st.speed_fractions, top)
    cmd, holds = steady_profile(speeds, hold, st.ramp_s, fs_hz)
    p = {k: v * top for k, v in unit.items()}
    cut = int(round(settle * fs_hz))
    pred = Prediction(loop="velocity", excursion_min=float(min(p["position"].min(), 0.0)),
                      excursion_max=float(max(p["position"].max(), 0.0)),
                      peak_current_a=float(np.max(np.abs(p["current_a"]))),
                      peak_following_error=float(np.max(np.abs(p["following_error"]))),
                      duration_s=cmd.size / fs_hz)
    run = SteadyRun(speeds_rad_s=speeds, windows=[(a + cut, b) for a, b in holds], hold_s=hold,
                    ramp_s=st.ramp_s, settle_s=cut / fs_hz, prediction=pred)
    return SteadyPlan(cmd, run)
