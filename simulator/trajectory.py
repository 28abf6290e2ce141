"""Trajectory tests of paper Section 5: circle, helix and harmonic references and their errors.

Pure numerics: a reference is built here, run through any ``Tracker`` (the simulator, or a
recording of a real machine) and evaluated over whole periods after the transient has died out.
References start at the axis's held position (relative coordinates), positions are SI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from numba import njit

from machdr.shared import circle as circ
from machdr.shared import model
from machdr.shared.errors import ConfigError, UsageError
from machdr.shared.gains import Gains
from machdr.shared.machine import Axis, Machine

# (axis name, reference relative to the start, m or rad) -> measured position relative to start
Tracker = Callable[[str, np.ndarray], np.ndarray]

SETTLE_DECAYS = 12.0          # transient allowed to decay to e^-12 ≈ 6e-6 of its start
SETTLE_RANGE_S = (0.2, 10.0)
MIN_SAMPLES_PER_PERIOD = 20  # a slower servo cannot draw the path
MAX_SAMPLES = 20_000_000      # ~2000 s at 10 kHz; a few hundred MB of arrays


@dataclass(frozen=True)
class Errors:
    """Tracking error per axis and contour error, SI (m or rad), over the evaluated periods."""

    tracking_rmse: dict[str, float]
    tracking_max: dict[str, float]
    contour_rmse: float = math.nan
    contour_max: float = math.nan
    circle: circ.Deviation | None = None   # the circle's signed radial deviation and glitches


# --- references -----------------------------------------------------------------------------

def _t(n: int, fs_hz: float) -> np.ndarray:
    return np.arange(n) / fs_hz


def circle(radius_m: float, freq_hz: float, n: int, fs_hz: float) -> np.ndarray:
    """(n, 2) circle through the start point: [R(cos ωt − 1), R sin ωt], centre (−R, 0)
    (:func:`machdr.shared.circle.reference`)."""
    return circ.reference(radius_m, freq_hz, n, fs_hz)


def helix(radius_m: float, freq_hz: float, pitch_m: float, n: int, fs_hz: float) -> np.ndarray:
    """(n, 3) helix: the :func:`circle` in the first two axes, rising ``pitch_m`` per turn."""
    t = _t(n, fs_hz)
    return np.column_stack([circle(radius_m, freq_hz, n, fs_hz), pitch_m * freq_hz * t])


def harmonic(amplitude: float, freq_hz: float, n: int, fs_hz: float) -> np.ndarray:
    """(n,) sine A sin ωt from the start position (m or rad)."""
    return amplitude * np.sin(2 * math.pi * freq_hz * _t(n, fs_hz))


# --- timing -----------------------------------------------------------------------------------

def settle_time_s(axis: Axis, gains: Gains) -> float:
    """Time for the position loop's slowest closed-loop mode to decay by e^-SETTLE_DECAYS."""
    d = model.Drive.from_axis(axis)
    p = model.poles(d, gains, "position")
    if gains.kvi == 0:  # model.char_poly adds a cancelled root at -1 rad/s for a pure P
        p = p[np.abs(p + 1.0) > 1e-6]
    slowest = float(np.min(-p.real))
    if slowest <= 0:
        raise ConfigError("the position loop is unstable at these gains",
                          hint="check the gains with `machdr-sim margins`")
    return float(np.clip(SETTLE_DECAYS / slowest, *SETTLE_RANGE_S))


def samples(settle_s: float, freq_hz: float, periods: int, fs_hz: float) -> tuple[int, int]:
    """(total samples, evaluated samples): the transient, then ``periods`` whole periods."""
    if not (math.isfinite(freq_hz) and freq_hz > 0) or periods < 1:
        raise UsageError(f"need a finite freq_hz > 0 and periods >= 1, got {freq_hz}, {periods}")
    if freq_hz > fs_hz / MIN_SAMPLES_PER_PERIOD:
        raise UsageError(f"{freq_hz:g} Hz leaves fewer than {MIN_SAMPLES_PER_PERIOD} servo samples "
                         f"a period at {fs_hz:g} Hz sampling",
                         hint=f"use at most {fs_hz / MIN_SAMPLES_PER_PERIOD:g} Hz")
    per = fs_hz / freq_hz
    n_settle = int(math.ceil(math.ceil(settle_s * freq_hz) * per))  # whole periods of transient
    n_eval = int(round(periods * per))
    if n_settle + n_eval > MAX_SAMPLES:
        raise UsageError(f"{freq_hz:g} Hz × {periods} periods needs {n_settle + n_eval:,} samples, "
                         f"more than the {MAX_SAMPLES:,} a run may take",
                         hint="raise the frequency or lower --periods")
    return n_settle + n_eval, n_eval


# --- errors -------------------------------------------------------------------------------------

def tracking(ref: np.ndarray, actual: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-column RMSE and max |error| of reference − actual."""
    e = np.asarray(ref) - np.asarray(actual)
    return np.sqrt(np.mean(e**2, axis=0)), np.max(np.abs(e), axis=0)


def radial_error(actual: np.ndarray, centre: np.ndarray, radius_m: float) -> np.ndarray:
    """Contour error of a circle: | |p − centre| − R | per sample."""
    return np.abs(circ.radial_deviation(actual, radius_m, centre))


def path_error(actual: np.ndarray, ref: np.ndarray, window: int, start: int = 0) -> np.ndarray:
    """Contour error: distance from each actual point (from index ``start``) to the reference
    polyline.

    Only the segments within ``window`` samples of the same time are searched, so a path that
    comes back near itself (a helix one turn up) is not mistaken for the nearest point; keep the
    window below half a period and above the tracking lag.
    """
    a = np.ascontiguousarray(actual, dtype=float)
    r = np.ascontiguousarray(ref, dtype=float)
    if a.shape != r.shape or a.ndim != 2:
        raise ValueError(f"actual and ref must be (n, d) of one shape, got {a.shape}, {r.shape}")
    return _path_error(a, r, int(window), int(start))


@njit(cache=True)
def _path_error(a, r, window, start):  # pragma: no cover - compiled
    n, dim = a.shape
    out = np.empty(n - start)
    for k in range(start, n):
        best = np.inf
        for j in range(max(k - window, 0), min(k + window, n - 1)):
            dd, num = 0.0, 0.0
            for c in range(dim):
                seg = r[j + 1, c] - r[j, c]
                dd += seg * seg
                num += (a[k, c] - r[j, c]) * seg
            t = 0.0 if dd == 0.0 else min(max(num / dd, 0.0), 1.0)
            dist = 0.0
            for c in range(dim):
                v = a[k, c] - r[j, c] - t * (r[j + 1, c] - r[j, c])
                dist += v * v
            best = min(best, dist)
        out[k - start] = math.sqrt(best)
    return out


# --- axis checks ------------------------------------------------------------------------------

def linear_axes(machine: Machine, names: str, count: int) -> list[str]:
    """``count`` distinct linear axes from a string like "XY", or UsageError."""
    letters = [c for c in names.upper() if not c.isspace()]
    if len(letters) != count:
        raise UsageError(f"{names!r} must name {count} axes, e.g. {'XYZ'[:count]!r}")
    if len(set(letters)) != count:
        raise UsageError(f"{names!r} names an axis twice", hint="use distinct axes, e.g. XY")
    for a in letters:
        if machine.axis(a).kind != "linear":
            raise UsageError(f"axis {a} is rotary; {names!r} needs linear axes",
                              hint="use `machdr-sim harmonic` for rotary axes")
    return letters


def rotary_axis(machine: Machine, name: str) -> str:
    """The named rotary axis, or UsageError."""
    if machine.axis(name).kind != "rotary":
        raise UsageError(f"axis {name.upper()} is linear; the harmonic test is for rotary axes",
                          hint="use `machdr-sim circle` for linear axes")
    return name.upper()


# --- evaluations ------------------------------------------------------------------------------

def _settle(machine: Machine, gains: dict[str, Gains], names: list[str]) -> float:
    return max(settle_time_s(machine.axes[a], gains.get(a, machine.axes[a].gains)) for a in names)


def _run(track: Tracker, names: list[str], ref: np.ndarray) -> np.ndarray:
    return np.column_stack([track(a, ref[:, i]) for i, a in enumerate(names)])


def _per_axis(names: list[str], ref: np.ndarray, act: np.ndarray) -> tuple[dict, dict]:
    rmse, mx = tracking(ref, act)
    return dict(zip(names, map(float, rmse))), dict(zip(names, map(float, mx)))


def evaluate_circle(track: Tracker, machine: Machine, plane: str, radius_m: float,
                    freq_hz: float, periods: int = 2, gains: dict[str, Gains] | None = None
                    ) -> Errors:
    """Circular test in ``plane`` (e.g. "XY"): tracking per axis, radial contour error.

    ``gains`` are the gains the tracker runs with (for the settling time; default: the file's).
    """
    names = linear_axes(machine, plane, 2)
    fs = machine.machine.sample_rate_hz
    n, n_eval = samples(_settle(machine, gains or {}, names), freq_hz, periods, fs)
    ref = circle(radius_m, freq_hz, n, fs)
    act = _run(track, names, ref)[-n_eval:]
    rmse, mx = _per_axis(names, ref[-n_eval:], act)
    c = radial_error(act, circ.centre(radius_m), radius_m)
    after = glitch_window_deg(machine, gains or {}, names, freq_hz)
    return Errors(rmse, mx, float(np.sqrt(np.mean(c**2))), float(np.max(c)),
                  circ.deviation(act, radius_m, (names[0], names[1]), after))


def glitch_window_deg(machine: Machine, gains: dict[str, Gains], names: list[str],
                      freq_hz: float) -> float:
    """How far past a reversal a quadrant glitch is looked for: the angle the path turns in
    three position-loop time constants (3/Kpp) of the slowest axis, clipped to [10°, 60°]."""
    kpp = min(float(gains.get(a, machine.axes[a].gains).kpp) for a in names)
    return float(np.clip(math.degrees(2 * math.pi * freq_hz * 3.0 / kpp), 10.0, 60.0))


def evaluate_helix(track: Tracker, machine: Machine, axes: str, radius_m: float, freq_hz: float,
                   pitch_m: float, periods: int = 2, gains: dict[str, Gains] | None = None
                   ) -> Errors:
    """Helix over three linear axes (circle in the first two, feed in the third)."""
    names = linear_axes(machine, axes, 3)
    fs = machine.machine.sample_rate_hz
    n, n_eval = samples(_settle(machine, gains or {}, names), freq_hz, periods, fs)
    ref = helix(radius_m, freq_hz, pitch_m, n, fs)
    act = _run(track, names, ref)
    rmse, mx = _per_axis(names, ref[-n_eval:], act[-n_eval:])
    window = max(int(0.45 * fs / freq_hz), 1)
    c = path_error(act, ref, window, start=n - n_eval)
    return Errors(rmse, mx, float(np.sqrt(np.mean(c**2))), float(np.max(c)))


def evaluate_harmonic(track: Tracker, machine: Machine, axis: str, amplitude_rad: float,
                      freq_hz: float, periods: int = 2, gains: dict[str, Gains] | None = None
                      ) -> Errors:
    """Sine of a rotary axis (paper Table 7): tracking error RMSE and max, rad."""
    name = rotary_axis(machine, axis)
    fs = machine.machine.sample_rate_hz
    n, n_eval = samples(_settle(machine, gains or {}, [name]), freq_hz, periods, fs)
    ref = harmonic(amplitude_rad, freq_hz, n, fs)[:, None]
    act = _run(track, [name], ref)[-n_eval:]
    rmse, mx = _per_axis([name], ref[-n_eval:], act)
    return Errors(rmse, mx)
