"""Feedforward designed with the gains: the smallest following error on the circle test whose
tracking response stays under a peak (docs/tuning.md, "Feedforward").

Pure numpy over the model's tracking response (:func:`machdr.shared.model.tracking`), with the
feedback gains and the filters held. The candidates are the ideal rigid-body feedforward scaled:
``vel_ff`` = v, ``acc_ff`` = a·Je/kt, ``vis_ff`` = a·Be/kt (Je = Jm + Mt·R², Be = Bm + Ct·R² of
the identified model), with the smoothing ``ff_time_s``; a coarse grid, then a finer one around
its best. The peak max |T(jω)| is what keeps the feedforward from exciting the table mode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from machdr.shared import circle as circ
from machdr.shared import margins
from machdr.shared import model
from machdr.shared.gains import FF_NAMES, Gains, Notch
from machdr.shared.model import Drive

# coarse grid: vel_ff, acceleration scale a (acc_ff = a·Je/kt), viscous scale b (vis_ff = b·Be/kt),
# smoothing time (s); then a zoomed search from the best few (a 3⁴ neighbourhood, steps halved
# when the centre stays best)
VEL = np.array([0.0, 0.3, 0.55, 0.7, 0.85, 1.0])
ACC = np.array([0.0, 0.4, 1.0, 1.5])
VIS = np.array([0.0, 1.0, 2.0])
TAU_S = np.array([0.0, 5e-4, 2e-3, 6e-3, 1.5e-2, 3e-2])
STARTS, ZOOMS = 3, 14
RADIAL_WEIGHT = 10.0   # a radial error counts ten times a lag (docs/tuning.md, "Feedforward")


@dataclass(frozen=True)
class Feedforward:
    """The designed feedforward of one axis and what it gives on the circle test."""

    vel_ff: float
    acc_ff: float
    vis_ff: float
    ff_time_s: float
    peak_db: float
    following_um: float
    radial_um: float = 0.0

    def settings(self) -> dict[str, float]:
        return {"vel_ff": self.vel_ff, "acc_ff": self.acc_ff, "vis_ff": self.vis_ff,
                "ff_time_s": self.ff_time_s}


def ideal(d: Drive) -> tuple[float, float]:
    """(acc_ff, vis_ff) of a rigid axis: Je/kt and Be/kt, A per rad/s² and A per rad/s."""
    r2 = float(d.r) ** 2 if d.linear else 0.0
    je = float(d.jm) + (float(d.mt) * r2 if d.linear else 0.0)
    be = float(d.bm) + (float(d.ct) * r2 if d.linear else 0.0)
    return je / float(d.kt), be / float(d.kt)


def pieces(d: Drive, g: Gains, omega_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T0, K) with the tracking response of feedforward (v, a, b, τ) on ``g``'s feedback and
    filters T = T0 + (v·K[0] + a·K[1] + b·K[2])/(1 + τ·s): vel_ff = v, acc_ff = a·Je/kt,
    vis_ff = b·Be/kt (:func:`machdr.shared.model.tracking` is affine in them for a fixed τ).
    T0 is the closed position loop; shapes (F,) and (3, F)."""
    s = 1j * np.asarray(omega_rad_s, float)
    g = g.update(**{n: 0.0 for n in FF_NAMES})
    lp = model.position_open(d, g, omega_rad_s)
    n, q, tx = model.mechanics(d, s)
    f = model.setpoint_filter(g, s)
    h = model.actuator(d, s) * (1.0 if f is None else f) * n / q   # motor speed per PI output
    c = model.pi(g, s)
    common = tx * h / ((1 + c * h) * (1 + lp))
    acc, vis = ideal(d)
    return lp / (1 + lp), np.stack([common * c, common * s * acc, common * vis])


@dataclass(frozen=True)
class _Problem:
    """The tracking pieces on the peak grid (``t0``, ``k``, ``s``) and at the test frequency."""

    t0: np.ndarray
    k: np.ndarray
    s: np.ndarray
    t0_test: complex
    k_test: np.ndarray
    s_test: complex
    radius_m: float
    target: complex
    limit: float          # largest allowed |T| on the grid (linear)

    def evaluate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(peak |T| on the grid, objective µm, T at the test) of candidates x (n, 4) = (v, a, b, τ).
        Per distinct τ the response is a real matrix product: [Re T, Im T] = [v a b]·[Re, Im](K·P)."""
        taus, inv = np.unique(x[:, 3], return_inverse=True)
        f = self.s.size
        t0 = np.concatenate([self.t0.real, self.t0.imag])
        peak = np.empty(len(x))
        for u, tau in enumerate(taus):
            sel = inv == u
            m = self.k / (1 + tau * self.s)
            t = x[sel, :3] @ np.concatenate([m.real, m.imag], axis=1) + t0
            peak[sel] = np.sqrt((t[:, :f] ** 2 + t[:, f:] ** 2).max(axis=-1))
        tt = self.t0_test + (x[:, :3] @ self.k_test) / (1 + x[:, 3] * self.s_test)
        return peak, objective(tt, self.target, self.radius_m), tt


def objective(t, target: complex, radius_m: float):
    """R·(|target − T| + RADIAL_WEIGHT·||T| − 1|) at the test frequency, µm: the following
    error (target 1) or the mismatch with another axis, plus the radial error weighted."""
    return 1e6 * radius_m * (np.abs(target - t) + RADIAL_WEIGHT * np.abs(np.abs(t) - 1.0))


OFFSETS = np.array(np.meshgrid(*[[-1.0, 0.0, 1.0]] * 4, indexing="ij")).reshape(4, -1).T


def _search(p: _Problem, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every candidate evaluated, (x, objective with inf where the peak is exceeded), from the
    coarse grid and the zoomed search of its best few feasible points."""
    axes = [np.unique(np.clip(c, 0, h)) for c, h in zip((VEL, ACC, VIS, TAU_S), hi)]
    x = np.array(np.meshgrid(*axes, indexing="ij")).reshape(4, -1).T
    pk, j, _ = p.evaluate(x)
    j = np.where(pk <= p.limit, j, np.inf)
    xs, js = [x], [j]
    # the best of each smoothing time, then the best few of those: distinct basins
    firsts = [np.flatnonzero(x[:, 3] == t)[np.argmin(j[x[:, 3] == t])] for t in axes[3]]
    order = sorted((i for i in firsts if np.isfinite(j[i])), key=lambda i: j[i])[:STARTS]
    centres = x[order].copy()
    if not len(centres):
        return x, j
    step = np.tile(np.array([0.15, 0.25, 0.5, 0.0]) * np.maximum(hi, 1e-12), (len(centres), 1))
    step[:, 3] = np.maximum(0.5 * centres[:, 3], 2.5e-4)
    best = np.full(len(centres), np.inf)
    for _ in range(ZOOMS):
        cand = np.clip(centres[:, None, :] + OFFSETS[None] * step[:, None, :], 0, hi).reshape(-1, 4)
        pk, j, _ = p.evaluate(cand)
        j = np.where(pk <= p.limit, j, np.inf).reshape(len(centres), -1)
        xs.append(cand)
        js.append(j.ravel())
        i = np.argmin(j, axis=1)
        stay = j[np.arange(len(centres)), i] >= best
        step[stay] *= 0.5
        moved = ~stay
        centres[moved] = cand.reshape(len(centres), -1, 4)[moved, i[moved]]
        best[moved] = j[moved, i[moved]]
    return np.concatenate(xs), np.concatenate(js)


TIE_REL, TIE_UM = 0.01, 0.25   # candidates this close to the best objective count as equally good


def _pick(x: np.ndarray, j: np.ndarray) -> int:
    """The best candidate, ties (within :data:`TIE_REL` of the best objective or :data:`TIE_UM`
    µm, below what a circle test resolves) broken towards the least smoothing, then the least
    viscous and acceleration feedforward. The objective is flat at the µm level across very
    different settings; without this, repeated captures flip between basins 0.2 µm apart and the
    recommended feedforward between values 100 % apart (issue 18, repeatability)."""
    best = float(np.min(j))
    if not np.isfinite(best):
        return int(np.argmin(j))
    near = np.flatnonzero(j <= best + max(TIE_REL * best, TIE_UM))
    return int(near[np.lexsort((x[near, 1], x[near, 2], x[near, 3]))[0]])


PEAK_SLACK_DB = 0.005     # what the parabolic refinement may underestimate a golden-section one by
SEARCH_MARGIN_DB = 0.02   # the grid's peak may sit just below the refined one
SEARCH_PER_DECADE = 30    # peak grid of the search; the design's peak is then refined exactly


def peak_db_of(mag: np.ndarray) -> float:
    """max |T| (dB) of a response on a fine log grid, the top refined by a parabola through the
    three points around the grid maximum (in dB against log ω, equally spaced)."""
    db = 20 * np.log10(mag)
    i = int(np.argmax(db))
    if 0 < i < db.size - 1:
        lo, mid, hi = db[i - 1], db[i], db[i + 1]
        curv = lo - 2 * mid + hi
        if curv < 0:
            return float(mid - (hi - lo) ** 2 / (8 * curv))
    return float(db[i])


def design(d: Drive, g: Gains, test: circ.CircleTest, peak_db: float,
           bounds: dict[str, tuple[float, float]], grid_hz: np.ndarray | None = None,
           target: complex = 1.0) -> Feedforward | None:
    """The feedforward of ``d`` with feedback ``g`` that tracks ``test`` best under ``peak_db``
    (max |T| over ω, dB) inside ``bounds`` (:func:`machdr.shared.gains.ff_bounds`): the smallest
    :func:`objective`, i.e. following error plus the weighted radial error. None when even no
    feedforward exceeds the peak (then the feedback alone decides). With ``target`` another
    axis's T(jω) on the test, the one whose tracking matches it best (synchronised axes that
    track alike draw a round contour); ``following_um`` is then that mismatch."""
    return _design(d, g, test, peak_db, bounds, grid_hz, target)


def _design(d: Drive, g: Gains, test: circ.CircleTest, peak_db: float,
            bounds: dict[str, tuple[float, float]], grid_hz: np.ndarray | None = None,
            target: complex = 1.0) -> Feedforward | None:
    """The uncached :func:`design`."""
    grid_hz = search_grid_hz(d) if grid_hz is None else np.asarray(grid_hz, float)
    w, wt, R = 2 * math.pi * grid_hz, circ.omega_rad_s(test.radius_m, test.feed_m_s), test.radius_m
    acc, vis = ideal(d)
    t0, k = pieces(d, g, np.append(w, wt))
    scale = lambda name, unit: bounds[name][1] / unit if unit > 0 else 0.0  # noqa: E731
    hi = np.array([bounds["vel_ff"][1], scale("acc_ff", acc), scale("vis_ff", vis), bounds["ff_time_s"][1]])
    wd = 2 * math.pi * margins.grid_for(d)    # the grid the prediction refines its peak on
    t0d, kd = pieces(d, g, wd)
    margin_db = SEARCH_MARGIN_DB
    for _ in range(3):   # the search grid may miss the top of a sharp peak: search again below it
        prob = _Problem(t0[:-1], k[:, :-1], 1j * w, complex(t0[-1]), k[:, -1], 1j * wt, R, complex(target),
                        10 ** ((peak_db - margin_db) / 20))
        x, j = _search(prob, hi)
        i = _pick(x, j)
        if not np.isfinite(j[i]):
            return None
        v, a, b, tau = (float(c) for c in x[i])
        pk = peak_db_of(np.abs(t0d + (v * kd[0] + a * kd[1] + b * kd[2]) / (1 + tau * 1j * wd)))
        if pk <= peak_db - PEAK_SLACK_DB:
            tt = complex(prob.t0_test + (x[i, :3] @ prob.k_test) / (1 + tau * prob.s_test))
            return Feedforward(vel_ff=v, acc_ff=a * acc, vis_ff=b * vis, ff_time_s=tau, peak_db=pk,
                               following_um=1e6 * R * abs(complex(target) - tt),
                               radial_um=1e6 * R * abs(abs(tt) - 1))
        grid_pk = 20 * math.log10(float(prob.evaluate(x[i:i + 1])[0][0]))
        margin_db += pk - grid_pk + PEAK_SLACK_DB
    return None


def search_grid_hz(d: Drive) -> np.ndarray:
    """The search's peak grid: SEARCH_PER_DECADE points a decade, and the prediction's density
    around a linear axis's table modes (from √(k/Mt) to the locked-rotor one), whose peaks are
    sharp."""
    coarse = margins.grid_for(d, per_decade=SEARCH_PER_DECADE)
    fr = table_mode_hz(d)
    if fr is None:
        return coarse
    lo = 0.7 * math.sqrt(float(d.k) / float(d.mt)) / (2 * math.pi)
    dense = margins.grid_for(d)
    return np.union1d(coarse, dense[(dense >= lo) & (dense <= 1.3 * fr)])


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

NOTCH = (0.3, -20.0)   # (bandwidth_hz as a fraction of the mode's frequency, depth dB)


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
                        target: complex = 1.0, known: Feedforward | None = None
                        ) -> tuple[tuple, Feedforward | None]:
    """(filters, feedforward): the axis's own filters, plus a notch at the table mode (where it
    has none near it) if that lets the feedforward track the circle better under the peak while
    every feedback constraint stays met (or no worse than without it); the gains are held.
    ``known``: :func:`design` of ``g`` itself where the caller has it already."""
    best_f = known if known is not None else design(d, g, test, peak_db, bounds, target=target)
    best_filters = g.filters
    fr = table_mode_hz(d)
    if (fr is None or len(g.filters) >= max_filters or not freq_range_hz[0] <= fr <= freq_range_hz[1]
            or any(abs(f.freq_hz / fr - 1) < NOTCH[0] for f in g.filters)):
        return best_filters, best_f
    filters = g.filters + (Notch(freq_hz=fr, bandwidth_hz=NOTCH[0] * fr, depth_db=NOTCH[1]),)
    gn = g.update(filters=filters)
    f = design(d, gn, test, peak_db, bounds, target=target)
    if f is None or (best_f is not None and score(f) >= score(best_f)):
        return best_filters, best_f
    base = {lp: margins.loop_metrics(d, g, lp).as_dict() for lp in ("velocity", "position")}
    return (filters, f) if _no_worse(d, gn, base, limits) else (best_filters, best_f)


def score(f: Feedforward) -> float:
    """What the design minimises, µm: following (or mismatch) plus RADIAL_WEIGHT × radial."""
    return f.following_um + RADIAL_WEIGHT * f.radial_um
