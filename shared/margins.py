"""Loop metrics: gain and phase margins, closed-loop peak, -3 dB bandwidth, stability; vectorised.

Crossings are found on a log-spaced grid and refined by bisection on the analytic response, so
the result does not depend on the grid's resolution. Conventions follow python-control's
``stability_margins``: of several phase crossovers the gain margin closest to 0 dB is reported,
of several gain crossovers the phase margin smallest in magnitude. Frequencies are rad/s inside,
Hz at the edges (``*_hz`` names).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import model
from .gains import GainArray, Gains
from .model import Drive

Fn = Callable[[np.ndarray], np.ndarray]  # omega (P+(k,)) or (F,) -> complex response P+(k,)
_ITER = 18   # bisection in log-ω over one 0.9 % grid cell: 0.009·2^-18 ≈ 3e-8 relative


@dataclass(frozen=True)
class LoopMetrics:
    """Metrics of one loop, arrays of the population shape (scalars for a single system)."""

    gm_db: np.ndarray       # +inf where the phase never crosses -180°
    pm_deg: np.ndarray      # +inf where |L| never crosses 1
    peak_db: np.ndarray     # max |T| over the grid, dB
    bw_hz: np.ndarray       # first -3 dB point of |T| relative to its DC gain; nan if none
    wpc_rad_s: np.ndarray   # phase-crossover frequency of the reported GM (nan if none)
    wgc_rad_s: np.ndarray   # gain-crossover frequency of the reported PM (nan if none)
    stable: np.ndarray

    def as_dict(self) -> dict:
        """JSON-ready dict of scalars (single system); infinite margins become None."""
        fin = lambda v: None if not np.isfinite(v) else float(v)  # noqa: E731
        return {"gm_db": fin(self.gm_db), "pm_deg": fin(self.pm_deg),
                "peak_db": fin(self.peak_db), "bw_hz": fin(self.bw_hz),
                "stable": bool(self.stable)}


def span_hz(d: Drive, kvp_max=None) -> float:
    """Upper end (Hz) of a grid that holds every crossing and peak of the drive's loops.

    The largest of 5 kHz, 2× the current loop, half the inverse dead time (the delay alone turns
    the phase by 180° there), 5× the coupled screw resonance and 10× the velocity loop's
    crossover kt·Kvp/J; over a population, the largest of each. Capped at 1 MHz.
    """
    p = {k: v[..., 0] for k, v in d.arrays().items()}
    je = p["jm"]   # the inertia the velocity loop moves: motor plus reflected table
    cands = [5000.0, 2 * np.max(p["current_loop_hz"])]
    if np.any(p["delay_s"] > 0):
        cands.append(0.5 / np.min(p["delay_s"][p["delay_s"] > 0]))
    if d.linear:
        je = je + p["mt"] * p["r"] ** 2
        w_res = np.sqrt(p["k"] * (1 / p["mt"] + p["r"] ** 2 / p["jm"]))
        cands.append(5 * np.max(w_res) / (2 * math.pi))
    if kvp_max is not None:
        cands.append(10 * np.max(p["kt"] * np.asarray(kvp_max, float) / je) / (2 * math.pi))
    return float(min(max(float(c) for c in cands), 1e6))


def grid_for(d: Drive, kvp_max=None, fmin_hz: float = 0.1, per_decade: int = 255) -> np.ndarray:
    """Log-spaced grid (Hz) from ``fmin_hz`` to :func:`span_hz`, ``per_decade`` points a decade."""
    fmax = span_hz(d, kvp_max)
    return np.geomspace(fmin_hz, fmax, int(per_decade * math.log10(fmax / fmin_hz)) + 1)


def _bisect(fn: Callable[[np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Root of a real fn in log-ω between lo and hi (fn(lo), fn(hi) of opposite sign), rows."""
    flo = fn(lo)
    for _ in range(_ITER):
        mid = np.sqrt(lo * hi)
        fm = fn(mid)
        left = np.sign(fm) == np.sign(flo)
        lo, flo = np.where(left, mid, lo), np.where(left, fm, flo)
        hi = np.where(left, hi, mid)
    return np.sqrt(lo * hi)


def _rows(fn: Fn, w: np.ndarray) -> np.ndarray:
    return fn(w[..., None])[..., 0]


def _select(cand: np.ndarray, score: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the candidate interval with the smallest score per row, and whether any."""
    s = np.where(cand, score, np.inf)
    return np.argmin(s, axis=-1), np.any(cand, axis=-1)


def _pick(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    return np.take_along_axis(a, idx[..., None], axis=-1)[..., 0]


def phase_crossings(L: np.ndarray) -> np.ndarray:
    """Grid segments (..., F-1) where L crosses the negative real axis.

    A segment where L jumps to the opposite side (more than 90° in one grid step) passes through
    an undamped pole at infinity, not through -1's axis: it is not a crossing.
    """
    a, b = L[..., :-1], L[..., 1:]
    cross = (np.signbit(a.imag) != np.signbit(b.imag)) & (a.real + b.real < 0)
    idx = np.nonzero(cross)            # few: test the turn only there
    with np.errstate(all="ignore"):
        cross[idx] = np.abs(np.angle(b[idx] / a[idx])) < 0.5 * math.pi
    return cross


def gain_margin(fn: Fn, w: np.ndarray, L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """GM in dB and its frequency from the open loop L on grid w (rad/s)."""
    cross = phase_crossings(L)
    gm_grid = -20 * np.log10(np.abs(0.5 * (L[..., :-1] + L[..., 1:])) + 1e-300)
    idx, anyc = _select(cross, np.abs(gm_grid))
    lo, hi = w[idx], w[idx + 1]
    wpc = _bisect(lambda x: _rows(fn, x).imag, lo, hi)
    gm = -20 * np.log10(np.abs(_rows(fn, wpc)))
    return np.where(anyc, gm, np.inf), np.where(anyc, wpc, np.nan)


def phase_margin(fn: Fn, w: np.ndarray, L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PM in degrees and its frequency from the open loop L on grid w (rad/s)."""
    lm = np.log(np.abs(L) + 1e-300)
    cross = np.sign(lm[..., :-1]) != np.sign(lm[..., 1:])
    pm_grid = np.remainder(np.angle(L[..., :-1], deg=True), 360.0) - 180.0
    idx, anyc = _select(cross, np.abs(pm_grid))
    lo, hi = w[idx], w[idx + 1]
    wgc = _bisect(lambda x: np.log(np.abs(_rows(fn, x))), lo, hi)
    pm = np.remainder(np.angle(_rows(fn, wgc), deg=True), 360.0) - 180.0
    return np.where(anyc, pm, np.inf), np.where(anyc, wgc, np.nan)


def bandwidth(fn: Fn, w: np.ndarray, T: np.ndarray, dc: np.ndarray) -> np.ndarray:
    """First frequency (rad/s) where |T| falls 3 dB below |T(0)|; nan where it never does.

    Exactly -3 dB (10^(-3/20)), as python-control's ``bandwidth``, not -3.01 dB (1/√2).
    """
    level = np.abs(dc)[..., None] * 10 ** (-3 / 20)
    below = np.abs(T) < level
    first = np.argmax(below, axis=-1)
    found = np.any(below, axis=-1) & (first > 0)
    i = np.maximum(first, 1)
    lo, hi = w[i - 1], w[i]
    wb = _bisect(lambda x: np.abs(_rows(fn, x)) - level[..., 0], lo, hi)
    return np.where(found, wb, np.nan)


def peak(fn: Fn, w: np.ndarray, T: np.ndarray) -> np.ndarray:
    """max |T| (linear), refined by golden-section search around the grid maximum."""
    i = np.argmax(np.abs(T), axis=-1)
    a = np.log(w[np.maximum(i - 1, 0)])
    b = np.log(w[np.minimum(i + 1, w.size - 1)])
    g = (math.sqrt(5) - 1) / 2
    mag = lambda x: np.abs(_rows(fn, np.exp(x)))  # noqa: E731
    for _ in range(_ITER):
        c, e = b - g * (b - a), a + g * (b - a)
        left = mag(c) > mag(e)
        a, b = np.where(left, a, c), np.where(left, e, b)
    return np.maximum(mag(0.5 * (a + b)), np.max(np.abs(T), axis=-1))


def metrics_from(open_fn: Fn, closed_fn: Fn, omega: np.ndarray, stable) -> LoopMetrics:
    """Metrics from callables giving the open and closed loop at any ω (rad/s)."""
    L, T = open_fn(omega), closed_fn(omega)
    gm, wpc = gain_margin(open_fn, omega, L)
    pm, wgc = phase_margin(open_fn, omega, L)
    dc = _rows(closed_fn, np.full(T.shape[:-1], 1e-4 * omega[0]))
    bw = bandwidth(closed_fn, omega, T, dc)
    pk = peak(closed_fn, omega, T)
    pk = np.maximum(pk, np.abs(dc))   # a loop that only falls off peaks at DC
    return LoopMetrics(gm_db=gm, pm_deg=pm, peak_db=20 * np.log10(pk), bw_hz=bw / (2 * math.pi),
                       wpc_rad_s=wpc, wgc_rad_s=wgc, stable=np.asarray(stable))


def loop_metrics(d: Drive, g: Gains | GainArray, loop: str, freq_hz: np.ndarray | None = None) -> LoopMetrics:
    """Metrics of the velocity or position loop of the drive(s) at the gain(s)."""
    w = 2 * math.pi * (grid_for(d, g.kvp) if freq_hz is None else np.asarray(freq_hz, float))
    return metrics_from(lambda x: model.response(d, g, loop, False, x),
                        lambda x: model.response(d, g, loop, True, x),
                        w, model.stable(d, g, loop))
