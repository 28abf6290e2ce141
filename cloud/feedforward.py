"""Feedforward designed with the gains: the smallest following error on the circle test whose
tracking response stays under a peak (docs/tuning.md, "Feedforward").

Pure numpy over the model's tracking response (:func:`machdr.shared.model.tracking`), with the
feedback gains and the filters held. The candidates are the ideal rigid-body feedforward scaled:
``vel_ff`` = v, ``acc_ff`` = a·Je/kt, ``vis_ff`` = a·Be/kt (Je = Jm + Mt·R², Be = Bm + Ct·R² of
the identified model), with the smoothing ``ff_time_s``; a coarse grid, then a finer one around
its best. The peak max |T(jω)| is what keeps the feedforward from exciting the table mode.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from machdr.shared import circle as circ
from machdr.shared import margins
from machdr.shared.gains import GainArray, Gains
from machdr.shared.model import Drive, tracking

# coarse grid: vel_ff, acceleration scale a, smoothing time (s)
VEL = np.linspace(0.0, 1.0, 11)
ACC = np.linspace(0.0, 1.2, 13)
TAU_S = np.array([0.0, 1e-4, 3e-4, 1e-3, 3e-3])
FINE = 5   # points per parameter in the refinement around the coarse best


@dataclass(frozen=True)
class Feedforward:
    """The designed feedforward of one axis and what it gives on the circle test."""

    vel_ff: float
    acc_ff: float
    vis_ff: float
    ff_time_s: float
    peak_db: float
    following_um: float

    def settings(self) -> dict[str, float]:
        return {"vel_ff": self.vel_ff, "acc_ff": self.acc_ff, "vis_ff": self.vis_ff,
                "ff_time_s": self.ff_time_s}


def ideal(d: Drive) -> tuple[float, float]:
    """(acc_ff, vis_ff) of a rigid axis: Je/kt and Be/kt, A per rad/s² and A per rad/s."""
    r2 = float(d.r) ** 2 if d.linear else 0.0
    je = float(d.jm) + (float(d.mt) * r2 if d.linear else 0.0)
    be = float(d.bm) + (float(d.ct) * r2 if d.linear else 0.0)
    return je / float(d.kt), be / float(d.kt)


def _evaluate(d: Drive, g: Gains, v, a, tau, w_grid, w_test: float, radius_m: float, ideal_ab,
              target: complex = 1.0):
    """(peak dB on the grid, R·|target − T(jω)| µm at the test) of every candidate (v, a, tau);
    ``target`` 1 is the following error, another axis's T(jω) the mismatch of their tracking."""
    acc, vis = ideal_ab
    ga = GainArray(g.kpp, g.kvp, g.kvi, vel_ff=v, acc_ff=a * acc, vis_ff=a * vis,
                   ff_time_s=tau, filters=g.filters)
    t = tracking(d, ga, np.append(w_grid, w_test))
    peak = 20 * np.log10(np.abs(t[..., :-1]).max(axis=-1))
    return peak, 1e6 * radius_m * np.abs(target - t[..., -1])


def _best(peak, follow, limit_db: float):
    ok = peak <= limit_db
    return None if not ok.any() else int(np.argmin(np.where(ok, follow, np.inf)))


def design(d: Drive, g: Gains, test: circ.CircleTest, peak_db: float,
           bounds: dict[str, tuple[float, float]], grid_hz: np.ndarray | None = None,
           target: complex = 1.0) -> Feedforward | None:
    """The feedforward of ``d`` with feedback ``g`` that follows ``test`` best under ``peak_db``
    (max |T| over ω, dB) inside ``bounds`` (:func:`machdr.shared.gains.ff_bounds`); None when
    even no feedforward exceeds the peak (then the feedback alone decides). With ``target``
    another axis's T(jω) on the test, the one whose tracking matches it best (synchronised axes
    that track alike draw a round contour); ``following_um`` is then that mismatch."""
    grid_hz = margins.grid_for(d, per_decade=60) if grid_hz is None else grid_hz
    w, wt, R = 2 * math.pi * np.asarray(grid_hz, float), circ.omega_rad_s(test.radius_m, test.feed_m_s), test.radius_m
    ab = ideal(d)
    a_hi = min(ACC[-1], bounds["acc_ff"][1] / ab[0] if ab[0] > 0 else ACC[-1],
               bounds["vis_ff"][1] / ab[1] if ab[1] > 0 else ACC[-1])
    v_hi, t_hi = bounds["vel_ff"][1], bounds["ff_time_s"][1]
    vs, as_, ts = (np.clip(VEL, 0, v_hi), np.clip(ACC, 0, a_hi), np.clip(TAU_S, 0, t_hi))
    V, A, T = (x.ravel() for x in np.meshgrid(vs, as_, ts, indexing="ij"))
    peak, follow = _evaluate(d, g, V, A, T, w, wt, R, ab, target)
    i = _best(peak, follow, peak_db)
    if i is None:
        return None
    # refine around the coarse best: half a coarse step either way
    steps = [np.diff(vs).max(initial=0.1), np.diff(as_).max(initial=0.1), 0.5 * max(T[i], 1e-4)]
    axes = [np.clip(np.linspace(c - s / 2, c + s / 2, FINE), 0, hi)
            for c, s, hi in zip((V[i], A[i], T[i]), steps, (v_hi, a_hi, t_hi))]
    V2, A2, T2 = (x.ravel() for x in np.meshgrid(*axes, indexing="ij"))
    V2, A2, T2 = np.append(V2, V[i]), np.append(A2, A[i]), np.append(T2, T[i])
    peak2, follow2 = _evaluate(d, g, V2, A2, T2, w, wt, R, ab, target)
    for _ in range(8):   # the grid may miss the top of a sharp peak: refine it, else the next best
        j = _best(peak2, follow2, peak_db)
        if j is None:
            return None
        f = Feedforward(vel_ff=float(V2[j]), acc_ff=float(A2[j] * ab[0]), vis_ff=float(A2[j] * ab[1]),
                        ff_time_s=float(T2[j]), peak_db=float(peak2[j]), following_um=float(follow2[j]))
        exact = circ.tracking_figures(d, g.update(**f.settings()), grid_hz, R, test.feed_m_s)["peak_db"]
        if exact <= peak_db:
            return dataclasses.replace(f, peak_db=exact)
        peak2[j] = exact
    return None


def coulomb(d: Drive, friction: float | None, bounds: dict[str, tuple[float, float]]) -> float:
    """``coulomb_ff`` (A, motor current) cancelling a Coulomb friction ``friction`` (N on the
    table of a linear axis, N·m on the motor of a rotary one): R·Fc/kt or Fc/kt, inside bounds.
    It cancels the friction the motor feels; the table's spring-back 2·Fc/k behind the screw at
    a reversal stays (``docs/simulator.md``, "Friction at a reversal")."""
    if not friction or friction <= 0:
        return 0.0
    amps = friction * (float(d.r) if d.linear else 1.0) / float(d.kt)
    lo, hi = bounds["coulomb_ff"]
    return float(min(max(amps, lo), hi))


# --- a notch at the table mode, chosen with the feedforward ---------------------------------------

NOTCH_WIDTH = (0.3, 0.6, 1.0)      # bandwidth_hz as a fraction of the mode's frequency
NOTCH_DEPTH_DB = (-10.0, -20.0)


def table_mode_hz(d: Drive) -> float | None:
    """The locked-rotor table mode of a linear axis, √(k·(1/Mt + R²/Jm))/2π; None on rotary."""
    if not d.linear or not float(d.k) > 0:
        return None
    return math.sqrt(float(d.k) * (1 / float(d.mt) + float(d.r) ** 2 / float(d.jm))) / (2 * math.pi)


def _no_worse(d: Drive, g: Gains, base: dict, limits) -> bool:
    """Every feedback constraint of ``g`` met, or no worse than ``base`` (the design without
    the notch, which may carry a relaxation the tuner reported)."""
    for lp, key in (("velocity", "vel"), ("position", "pos")):
        m = margins.loop_metrics(d, g, lp).as_dict()
        b = base[lp]
        if not m["stable"]:
            return False
        if m["peak_db"] > max(getattr(limits, f"{key}_peak_db"), b["peak_db"]) + 1e-3:
            return False
        for k, lim in (("gm_db", f"{key}_gm_db"), ("pm_deg", f"{key}_pm_deg")):
            v, v0 = (math.inf if x is None else x for x in (m[k], b[k]))
            if v < min(getattr(limits, lim), v0) - 1e-3:
                return False
    return True


def design_with_filters(d: Drive, g: Gains, test: circ.CircleTest, peak_db: float,
                        bounds: dict[str, tuple[float, float]], limits,
                        freq_range_hz: tuple[float, float] = (10.0, math.inf), max_filters: int = 4,
                        target: complex = 1.0) -> tuple[tuple, Feedforward | None]:
    """(filters, feedforward): the axis's own filters, plus a notch at the table mode where one
    lets the feedforward follow the circle better under the peak while every feedback
    constraint stays met (or no worse than without it); the feedback gains are held."""
    best_f, best_filters = design(d, g, test, peak_db, bounds, target=target), g.filters
    fr = table_mode_hz(d)
    if fr is None or len(g.filters) >= max_filters or not freq_range_hz[0] <= fr <= freq_range_hz[1]:
        return best_filters, best_f
    base = {lp: margins.loop_metrics(d, g, lp).as_dict() for lp in ("velocity", "position")}
    from machdr.shared.gains import Notch
    for width in NOTCH_WIDTH:
        for depth in NOTCH_DEPTH_DB:
            filters = g.filters + (Notch(freq_hz=fr, bandwidth_hz=width * fr, depth_db=depth),)
            gn = g.update(filters=filters)
            f = design(d, gn, test, peak_db, bounds, target=target)
            if f is None or (best_f is not None and f.following_um >= best_f.following_um):
                continue
            if _no_worse(d, gn, base, limits):
                best_f, best_filters = f, filters
    return best_filters, best_f
