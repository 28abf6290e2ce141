"""The largest Kpp each position-loop limit allows, and loop metrics, on a frequency grid.

The open position loop is linear in Kpp, L_p = Kpp·L1 with L1 = Gv·Tx/s fixed by (Kvp, Kvi), so
every position constraint is a closed-form upper bound on Kpp read off L1 on the grid
(``docs/tuning.md``). All functions take populations: arrays (..., F) over a grid of F points,
crossings interpolated between grid points; the transcendental functions are evaluated only at
the crossing segments. Pure numerics, used by :mod:`machdr.cloud.tune`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from machdr.shared import margins, model
from machdr.shared.gains import GainArray
from machdr.shared.model import Drive

BW_LEVEL = 10 ** (-3 / 20)   # bandwidth at exactly -3 dB, as python-control and shared.margins


def _wrap_deg(a):
    return np.remainder(a + 180.0, 360.0) - 180.0


def _segments(mask: np.ndarray):
    """(row index tuple, column) of every True entry of a (..., F-1) segment mask."""
    idx = np.nonzero(mask)
    return idx[:-1], idx[-1]


def _reduce(shape, rows, vals, fn, fill):
    out = np.full(shape, fill, float)
    if vals.size:
        if shape == ():      # a single system: plain reduction
            return np.asarray(fn.reduce(np.append(vals, fill)))
        fn.at(out, rows, vals)
    return out


def _phase_cross(L: np.ndarray):
    """Segments where L crosses the negative real axis, and |L| there (interpolated)."""
    rows, c = _segments(margins.phase_crossings(L))
    a, b = L[rows + (c,)], L[rows + (c + 1,)]
    t = a.imag / (a.imag - b.imag)
    return rows, np.abs((a + t * (b - a)).real)


def _gain_cross(L: np.ndarray):
    """Segments where |L| crosses 1, and the phase margin there (deg, log-interpolated)."""
    up = (L.real ** 2 + L.imag ** 2) > 1
    rows, c = _segments(up[..., :-1] != up[..., 1:])
    a, b = L[rows + (c,)], L[rows + (c + 1,)]
    la, lb = np.log(np.abs(a)), np.log(np.abs(b))
    t = la / (la - lb)
    ph = np.angle(a, deg=True) + t * _wrap_deg(np.angle(b / a, deg=True))
    return rows, np.remainder(ph, 360.0) - 180.0


def k_gm(L1: np.ndarray, gm_db: float) -> np.ndarray:
    """Largest Kpp with every phase crossover at least gm_db below 0 dB."""
    rows, mag = _phase_cross(L1)
    return _reduce(L1.shape[:-1], rows, 10 ** (-gm_db / 20) / np.maximum(mag, 1e-300),
                   np.minimum, np.inf)


def k_pm(L1: np.ndarray, pm_deg: float) -> np.ndarray:
    """Largest Kpp with no gain crossover where arg L1 is within pm_deg of -180°:
    1/max|L1| over that phase sector, its edges interpolated."""
    a, b = -L1.real, L1.imag                 # -L1 = a + j·(-b); within the sector: |b| < a·tan
    bad = (a > 0) & (np.abs(b) < a * math.tan(math.radians(min(pm_deg, 89.999))))
    a2 = np.where(bad, L1.real ** 2 + L1.imag ** 2, 0.0)
    k = 1 / np.sqrt(np.max(a2, axis=-1))
    rows, c = _segments(bad[..., :-1] != bad[..., 1:])
    if c.size:
        p, q = L1[rows + (c,)], L1[rows + (c + 1,)]
        fp, fq = (np.abs(np.angle(-v, deg=True)) for v in (p, q))
        t = np.clip((pm_deg - fp) / (fq - fp), 0.0, 1.0)
        mag = np.exp(np.log(np.abs(p)) + t * (np.log(np.abs(q)) - np.log(np.abs(p))))
        k = np.minimum(k, _reduce(L1.shape[:-1], rows, 1 / mag, np.minimum, np.inf))
    return k


def k_peak(L1: np.ndarray, peak_db: float) -> np.ndarray:
    """Largest Kpp with |k·L1/(1 + k·L1)| <= M for all gains in [0, Kpp], at every ω."""
    m2 = 10 ** (peak_db / 10)
    a2, re = np.abs(L1) ** 2, L1.real
    with np.errstate(all="ignore"):
        if abs(m2 - 1) < 1e-12:
            k = np.where(re < 0, -1 / (2 * re), np.inf)
        else:
            A, B, C = a2 * (1 - m2), -2 * m2 * re, -m2
            disc = B * B - 4 * A * C
            sq = np.sqrt(np.maximum(disc, 0))
            r1, r2 = (-B - sq) / (2 * A), (-B + sq) / (2 * A)
            if m2 < 1:          # one positive root
                k = np.maximum(r1, r2)
            else:               # roots of one sign; the region [0, smaller root] if positive
                pos = (disc >= 0) & (re < 0)
                k = np.where(pos, np.minimum(r1, r2), np.inf)
    k = np.where(np.isnan(k), np.inf, k)
    return np.min(np.where(k > 0, k, 0.0), axis=-1)


def k_bandwidth(d: Drive, kvp, kvi, bw_hz, filters: tuple = ()) -> np.ndarray:
    """Kpp at which |Gp(j·2π·bw)| = 10^(-3/20) (the bandwidth equals bw when |Gp| falls
    monotonically): the positive root of k²|L1|²(1 − ℓ²) − 2ℓ²k·Re L1 − ℓ² = 0."""
    w = 2 * math.pi * np.asarray(bw_hz, float)
    L = model.position_open(d, GainArray(1.0, kvp, kvi, filters=filters), w[..., None])[..., 0]
    a2, re, l2 = np.abs(L) ** 2, L.real, BW_LEVEL ** 2
    return (l2 * re + np.sqrt(l2 * l2 * re * re + l2 * a2 * (1 - l2))) / (a2 * (1 - l2))


@dataclass(frozen=True)
class GridMetrics:
    """Loop metrics of a population from the frequency grid alone (crossings interpolated),
    without bisection or poles: the cheap metrics the search ranks candidates by. The final
    design is re-evaluated exactly with :func:`machdr.shared.margins.loop_metrics`."""

    gm_db: np.ndarray
    pm_deg: np.ndarray
    peak_db: np.ndarray
    bw_hz: np.ndarray


def grid_metrics(L: np.ndarray, T: np.ndarray, w: np.ndarray, dc=None) -> GridMetrics:
    """GM (largest |L| at a -180° crossing), PM (smallest at a 0 dB crossing), peak |T|
    (parabola through the grid maximum in log ω) and first -3 dB point of |T| re ``dc`` (the
    closed loop near ω = 0, as margins.bandwidth; default: its first grid value). Transcendental
    functions are evaluated only at the crossing segments."""
    shape = L.shape[:-1]
    rows, mag = _phase_cross(L)
    with np.errstate(all="ignore"):
        gm = -20 * np.log10(_reduce(shape, rows, mag, np.maximum, 0.0))
        rows, pmc = _gain_cross(L)
        pm = _reduce(shape, rows, pmc, np.minimum, np.inf)
        m2 = T.real ** 2 + T.imag ** 2
        i = np.clip(np.argmax(m2, axis=-1), 1, w.size - 2)
        y = 10 * np.log10(np.take_along_axis(m2, np.stack([i - 1, i, i + 1], -1), -1))
        den = y[..., 0] - 2 * y[..., 1] + y[..., 2]
        top = y[..., 1] - np.where(den < 0, (y[..., 2] - y[..., 0]) ** 2 / (8 * den), 0.0)
        peak = np.maximum(top, y[..., 1])
        level = BW_LEVEL ** 2 * (m2[..., :1] if dc is None else np.abs(dc)[..., None] ** 2)
        below = m2 < level
        first = np.argmax(below, axis=-1)
        found = np.any(below, axis=-1) & (first > 0)
        j = np.maximum(first, 1)
        a = np.log(np.take_along_axis(m2, (j - 1)[..., None], -1)[..., 0])
        b = np.log(np.take_along_axis(m2, j[..., None], -1)[..., 0])
        f = (a - np.log(level[..., 0])) / (a - b)
        lw = np.log(w)
        bw = np.exp(lw[j - 1] + f * (lw[j] - lw[j - 1])) / (2 * math.pi)
    return GridMetrics(gm_db=gm, pm_deg=pm, peak_db=peak, bw_hz=np.where(found, bw, np.nan))
