"""Servo tuning of one axis: the largest position bandwidth under margin and peak constraints.

The open position loop is linear in Kpp, L_p = Kpp·L1 with L1 = Gv·Tx/s fixed by (Kvp, Kvi). So
for each velocity design every position constraint becomes a closed-form upper bound on Kpp,
frequency by frequency (``docs/tuning.md``):

* GM ≥ g:      Kpp ≤ 10^(-g/20) / |L1(ω_pc)| at every phase crossover ω_pc
* PM ≥ p:      Kpp ≤ 1 / |L1(ω)| at every ω where arg L1 is within p of -180°
* |Gp| ≤ M:    Kpp ≤ the smallest positive root of |k·L1|² = M²·|1 + k·L1|², min over ω
* BWpos ≤ BWvel/r: Kpp ≤ the k with |Gp(j·ω_t)| = -3 dB at ω_t = 2π·BWvel/r

and the best Kpp is the smallest of them (the bandwidth grows with Kpp; :mod:`.kpp` computes
them). The search is then only over (Kvp, Kvi): a log grid evaluated as one population, zoomed
in around the best point a few times. Both methods use it: the paper's two-step (maximise
BWvel, then Kpp) and the joint search (maximise BWpos over all three gains). An axis whose
constraints cannot all be met gets the smallest relaxation that makes it feasible, named, and
is tuned under the relaxed limits.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from machdr.shared import margins, model
from machdr.shared import gains as gainset
from machdr.shared.gains import GainArray, Gains
from machdr.shared.model import Drive

from .kpp import GridMetrics, grid_metrics, k_bandwidth, k_gm, k_peak, k_pm

CONSTRAINTS = ("vel_peak_db", "vel_gm_db", "vel_pm_deg", "pos_peak_db", "pos_gm_db",
               "pos_pm_deg", "bw_ratio")
# how much of each constraint's unit counts as "one unit" when relaxations are compared
_SCALE = {"vel_peak_db": 1.0, "vel_gm_db": 1.0, "vel_pm_deg": 5.0, "pos_peak_db": 1.0,
          "pos_gm_db": 1.0, "pos_pm_deg": 5.0, "bw_ratio": 0.5}
# a constraint is "binding" when its slack is below this (same units)
_BIND = {"vel_peak_db": 0.02, "vel_gm_db": 0.1, "vel_pm_deg": 0.5, "pos_peak_db": 0.02,
         "pos_gm_db": 0.1, "pos_pm_deg": 0.5, "bw_ratio": 0.01}
# metric tolerances accepted as "satisfied" (the grid search works to about this precision)
_TOL = {"vel_peak_db": 2e-3, "vel_gm_db": 0.01, "vel_pm_deg": 0.05, "pos_peak_db": 2e-3,
        "pos_gm_db": 0.01, "pos_pm_deg": 0.05, "bw_ratio": 1e-3}
GRID = 12          # points per gain of the first grid
ZOOM = 7           # points per gain of each zoom level
LEVELS = 6
PER_DECADE = 46        # search grid density (points a decade from 0.2 Hz)
FINE_PER_DECADE = 400  # density of the polish grid (0.6 % steps; the peak is interpolated)


@dataclass(frozen=True)
class Constraints:
    """Constraint thresholds (``machdr.shared.machine.Tuning`` without the gain range)."""

    vel_peak_db: float = 0.0
    vel_gm_db: float = 10.0
    vel_pm_deg: float = 45.0
    pos_peak_db: float = 0.0
    pos_gm_db: float = 15.0
    pos_pm_deg: float = 45.0
    bw_ratio: float = 3.0

    @classmethod
    def from_tuning(cls, t) -> "Constraints":
        return cls(**{c: getattr(t, c) for c in CONSTRAINTS})

    def relaxed(self, **kw) -> "Constraints":
        return replace(self, **kw)


@dataclass(frozen=True)
class Box:
    """Gain bounds (lo, hi) per gain, and the current-setpoint filters the axis runs with, held
    fixed while the three gains are searched (so every loop the search sees includes them)."""

    kpp: tuple[float, float]
    kvp: tuple[float, float]
    kvi: tuple[float, float]
    filters: tuple = ()

    @classmethod
    def of(cls, axis, tuning) -> "Box":
        """The gains the agent allows (:func:`machdr.shared.gains.bounds`: ``axis.bounds`` where
        given, else ``tuning.gain_range`` × the machine file's gains, never the current ones,
        which would ratchet with every retune)."""
        out = gainset.bounds(axis, tuning.gain_range)
        if out["kvi"][0] <= 0:      # a log grid needs a positive floor; Kvi = 0 is P-only
            out["kvi"] = (max(out["kvi"][1] * 1e-4, 1e-9), out["kvi"][1])
        return cls(**out)

    def within_step(self, current, ratio: float) -> "Box":
        """Intersect with [current/ratio, current·ratio]: the most one recommendation may move
        a gain (the agent refuses larger steps; a big retune takes several verified steps)."""
        out = {}
        for name in ("kpp", "kvp", "kvi"):
            c = float(getattr(current, name))
            lo, hi = getattr(self, name)
            if c > 0:
                lo, hi = max(lo, c / ratio), min(hi, c * ratio)
            out[name] = (lo, hi) if lo <= hi else (c, c)
        return Box(**out, filters=self.filters)

    def contains(self, g: Gains, rel: float = 1e-9) -> bool:
        return all(lo * (1 - rel) <= float(getattr(g, n)) <= hi * (1 + rel)
                   for n, (lo, hi) in (("kpp", self.kpp), ("kvp", self.kvp), ("kvi", self.kvi)))


@dataclass
class Design:
    """One recommended gain set with its predicted metrics and constraint status."""

    method: str
    gains: dict
    velocity: dict
    position: dict
    binding: list = field(default_factory=list)
    infeasible: list = field(default_factory=list)
    limits: dict = field(default_factory=dict)

    @property
    def bw_hz(self) -> float:
        return float(self.position["bw_hz"] or 0.0)

    @property
    def feasible(self) -> bool:
        return not self.infeasible

    def as_dict(self) -> dict:
        return asdict(self)


# --- population evaluation ------------------------------------------------------------------

@dataclass
class Population:
    """Every candidate's gains, metrics and violations (positive = violated), arrays (P,)."""

    kvp: np.ndarray
    kvi: np.ndarray
    kpp: np.ndarray
    vel: GridMetrics
    pos: GridMetrics
    kmax: np.ndarray
    viol: dict


def _violations(lim: Constraints, vel, pos) -> dict:
    with np.errstate(all="ignore"):
        ratio = np.where(pos.bw_hz > 0, vel.bw_hz / pos.bw_hz, np.inf)
    v = {"vel_peak_db": vel.peak_db - lim.vel_peak_db, "vel_gm_db": lim.vel_gm_db - vel.gm_db,
         "vel_pm_deg": lim.vel_pm_deg - vel.pm_deg, "pos_peak_db": pos.peak_db - lim.pos_peak_db,
         "pos_gm_db": lim.pos_gm_db - pos.gm_db, "pos_pm_deg": lim.pos_pm_deg - pos.pm_deg,
         "bw_ratio": lim.bw_ratio - ratio}
    return {k: np.where(np.isnan(a), np.inf, a) - _TOL[k] for k, a in v.items()}


@functools.lru_cache(maxsize=64)   # one grid per (axis, box): every zoom level evaluates on it
def freq_hz(d: Drive, box: Box, per_decade: int = PER_DECADE) -> np.ndarray:
    """The axis's search grid (Hz, read-only): up to where every crossing of the box's gains
    lies, with 2 % steps over the screw mode (anti-resonance √(K/Mt) to resonance
    √(K·(1/Mt + R²/Jm))), where a lightly damped peak or phase crossing would fall between coarse
    points. ``d`` is one axis (scalar parameters), as everywhere in the search."""
    f = _with_mode(d, margins.grid_for(d, box.kvp[1], fmin_hz=0.2, per_decade=per_decade))
    f.flags.writeable = False
    return f


def _with_mode(d: Drive, f: np.ndarray) -> np.ndarray:
    """``f`` with the screw-mode band added (linear axes)."""
    if not d.linear:
        return f
    k, mt, jm, r = (float(getattr(d, n)) for n in ("k", "mt", "jm", "r"))
    fa, fr = math.sqrt(k / mt) / (2 * math.pi), math.sqrt(k * (1 / mt + r * r / jm)) / (2 * math.pi)
    lo, hi = 0.8 * fa, min(1.25 * fr, f[-1])
    if hi <= lo:
        return f
    mode = np.geomspace(lo, hi, int(math.log(hi / lo) / math.log(1.02)) + 2)
    return np.union1d(f, mode)


def evaluate(d: Drive, box: Box, lim: Constraints, kvp, kvi, bw_target_hz: float | None = None,
             w: np.ndarray | None = None) -> Population:
    """Evaluate (Kvp, Kvi) candidates; Kpp = the largest allowed (or the one giving the target
    bandwidth), clipped to its bounds."""
    w = 2 * math.pi * freq_hz(d, box) if w is None else w
    kvp, kvi = np.asarray(kvp, float), np.asarray(kvi, float)
    s = 1j * w
    g1 = GainArray(1.0, kvp, kvi, filters=box.filters)
    Lv = model.velocity_open(d, g1, w)
    Tv = Lv / (1 + Lv)
    vel = grid_metrics(Lv, Tv, w, _dc(d, g1))
    _, _, tx = model.mechanics(d, s)
    L1 = Tv * tx / s
    with np.errstate(all="ignore"):
        bwv = np.where(np.isfinite(vel.bw_hz), vel.bw_hz, 0.0)
        kmax = np.minimum.reduce([k_gm(L1, lim.pos_gm_db), k_pm(L1, lim.pos_pm_deg),
                                  k_peak(L1, lim.pos_peak_db),
                                  np.where(bwv > 0, k_bandwidth(d, kvp, kvi,
                                                                np.maximum(bwv, 1e-9) / lim.bw_ratio,
                                                                box.filters),
                                           0.0),
                                  np.full(kvp.shape, box.kpp[1])])
        if bw_target_hz is None:
            kpp = np.clip(kmax, *box.kpp)
        else:
            kpp = np.clip(k_bandwidth(d, kvp, kvi, np.full(kvp.shape, bw_target_hz),
                                       box.filters), *box.kpp)
        Lp = kpp[..., None] * L1
        pos = grid_metrics(Lp, Lp / (1 + Lp), w, 1.0)
    return Population(kvp, kvi, kpp, vel, pos, kmax, _violations(lim, vel, pos))


FLOOR = -1e9   # zoom scores above it are allowed candidates; below, not allowed


def _toward(pop: Population, ok: np.ndarray, value: np.ndarray, names=CONSTRAINTS,
            off=0.0) -> np.ndarray:
    """A zoom score: ``value`` where ``ok`` (and not NaN), else below :data:`FLOOR` by the total
    scaled violation (plus ``off``), so that a zoom from a grid with no allowed point still walks
    towards the allowed region, which may be smaller than one grid cell."""
    miss = sum(np.maximum(pop.viol[k], 0.0) / _SCALE[k] for k in names) + off
    good = ok & ~np.isnan(value)
    with np.errstate(invalid="ignore"):
        return np.where(good, value, FLOOR - 1.0 - np.nan_to_num(miss, nan=np.inf))


def _feasible(pop: Population, names=CONSTRAINTS) -> np.ndarray:
    return np.all([pop.viol[c] <= 0 for c in names], axis=0)


def _grid(lo, hi, n):
    a, b = np.meshgrid(np.geomspace(*lo, n), np.geomspace(*hi, n), indexing="ij")
    return a.ravel(), b.ravel()


def first_grid(d, box, lim, bw_target_hz=None) -> Population:
    """The level-0 population over the whole box (shared by the methods)."""
    kvp, kvi = _grid(box.kvp, box.kvi, GRID)
    return evaluate(d, box, lim, kvp, kvi, bw_target_hz)


def _zoom(d, box, lim, score_fn, bw_target_hz=None,
          start: Population | None = None) -> tuple[Population, int, int]:
    """Maximise score_fn(pop) (-inf where not allowed) over (Kvp, Kvi): grid, then zooms.

    Returns the population holding the best candidate, its index and the candidates evaluated.
    """
    pop = start if start is not None else first_grid(d, box, lim, bw_target_hz)
    evals = 0 if start is not None else pop.kvp.size
    n = GRID
    s = score_fn(pop)
    i = int(np.argmax(s))
    best = (float(s[i]), pop, i)
    kvp_b, kvi_b = box.kvp, box.kvi
    for _ in range(LEVELS):
        if not np.isfinite(best[0]):
            break
        _, bp, bi = best
        step_p = (kvp_b[1] / kvp_b[0]) ** (1.5 / (n - 1))
        step_i = (kvi_b[1] / kvi_b[0]) ** (1.5 / (n - 1))
        kvp_b = (max(bp.kvp[bi] / step_p, box.kvp[0]), min(bp.kvp[bi] * step_p, box.kvp[1]))
        kvi_b = (max(bp.kvi[bi] / step_i, box.kvi[0]), min(bp.kvi[bi] * step_i, box.kvi[1]))
        n = ZOOM
        kvp, kvi = _grid(kvp_b, kvi_b, n)
        pop = evaluate(d, box, lim, kvp, kvi, bw_target_hz)
        evals += kvp.size
        s = score_fn(pop)
        i = int(np.argmax(s))
        if s[i] > best[0]:
            best = (float(s[i]), pop, i)
    return best[1], best[2], evals


# --- relaxation --------------------------------------------------------------------------------

def relaxation(d: Drive, box: Box, lim: Constraints) -> tuple[Constraints, list[dict], int]:
    """The smallest relaxation making the axis feasible, and what was relaxed.

    For each constraint alone: the least violation among first-grid candidates meeting all the
    others; the cheapest (in units of ``_SCALE``) is then zoomed to its smallest value. If no single
    constraint suffices, every constraint violated at the least-violating candidate is relaxed to
    its violation there. Returns (relaxed limits, report, candidates evaluated).
    """
    pop0 = first_grid(d, box, lim)
    evals = pop0.kvp.size
    coarse = {}
    for c in CONSTRAINTS:            # on the first grid: which constraint alone could be relaxed
        ok = _feasible(pop0, [o for o in CONSTRAINTS if o != c])
        if np.any(ok):
            coarse[c] = float(np.min(np.maximum(pop0.viol[c][ok], 0.0)))
    if coarse:
        c = min(coarse, key=lambda k: coarse[k] / _SCALE[k])
        others = [o for o in CONSTRAINTS if o != c]
        pop, i, n = _zoom(d, box, lim, lambda p: np.where(_feasible(p, others), -p.viol[c], -np.inf),
                          start=pop0)
        need = {c: max(float(pop.viol[c][i]), 0.0)}
    else:
        total = lambda p: -sum(np.maximum(p.viol[k], 0) / _SCALE[k] for k in CONSTRAINTS)  # noqa
        pop, i, n = _zoom(d, box, lim, total, start=pop0)
        need = {k: float(pop.viol[k][i]) for k in CONSTRAINTS if pop.viol[k][i] > 0}
    evals += n
    new, report = {}, []
    for c, v in need.items():
        sign = -1 if c in ("vel_gm_db", "vel_pm_deg", "pos_gm_db", "pos_pm_deg", "bw_ratio") else 1
        # reported: what the delivered design meets (search tolerance included), rounded outwards
        value = getattr(lim, c) + sign * (v + 3 * _TOL[c])
        shown = (math.ceil(value * 1000) if sign > 0 else math.floor(value * 1000)) / 1000
        new[c] = shown - sign * _TOL[c]        # the search adds its tolerance back
        report.append({"constraint": c, "limit": getattr(lim, c), "needed": shown,
                       "relaxed_by": round(abs(shown - getattr(lim, c)), 4),
                       "reason": _why(c, d, box)})
    return lim.relaxed(**new), report, evals


def _why(c: str, d: Drive, box: Box) -> str:
    if c == "vel_peak_db" and not d.linear:
        jm, bm, kt = float(d.jm), float(d.bm), float(d.kt)
        crit = bm * bm + 2 * kt * (bm * box.kvp[1] - jm * box.kvi[0])
        if crit < 0:
            return ("a PI velocity loop on a rigid motor stays below 0 dB only if "
                    "Bm² + 2·Kt·(Bm·Kvp − Jm·Kvi) >= 0; with "
                    f"Bm = {bm:.3g}, Kvp <= {box.kvp[1]:g} and Kvi >= {box.kvi[0]:g} (bounds) "
                    f"it is {crit:.3g}")
    side = "velocity" if c.startswith("vel") else "position"
    return f"no gains inside the bounds meet the {side}-loop limit together with the others"


# --- the methods -------------------------------------------------------------------------------

def _design(d: Drive, lim: Constraints, box: Box, method: str, g: Gains, infeasible: list,
            w: np.ndarray | None = None) -> Design:
    """Exact metrics (with stability from the poles) of one gain set, and what binds."""
    w = 2 * math.pi * margins.grid_for(d, g.kvp) if w is None else w
    vel = margins.loop_metrics(d, g, "velocity", w / (2 * math.pi)).as_dict()
    pos = margins.loop_metrics(d, g, "position", w / (2 * math.pi)).as_dict()
    slack = constraint_slack(lim, vel, pos)
    binding = [c for c, s in slack.items() if abs(s) <= _BIND[c]]
    for name, (lo, hi) in (("kpp", box.kpp), ("kvp", box.kvp), ("kvi", box.kvi)):
        v = float(getattr(g, name))
        if v <= lo * 1.005:
            binding.append(f"{name}_min")
        elif v >= hi * 0.995:
            binding.append(f"{name}_max")
    infeasible = [_exact_need(e, slack, lim) for e in infeasible]
    broken = [c for c, s in slack.items() if s < -_TOL[c] * 5
              and c not in {i["constraint"] for i in infeasible}]
    for c in broken:   # never silent: anything the search could not hold is reported
        infeasible.append({"constraint": c, "limit": getattr(lim, c), "needed": None,
                           "relaxed_by": None, "reason": "violated by the best design found"})
    if not (vel["stable"] and pos["stable"]):
        infeasible.append({"constraint": "stability", "limit": None, "needed": None,
                           "relaxed_by": None, "reason": "the design is unstable"})
    held = {"filters": [f.model_dump() for f in g.filters]} if g.filters else {}
    return Design(method=method, gains={"kpp": float(g.kpp), "kvp": float(g.kvp),
                                        "kvi": float(g.kvi), **held},
                  velocity=vel, position=pos, binding=binding, infeasible=infeasible,
                  limits=asdict(lim))


def _exact_need(entry: dict, slack: dict, lim: Constraints) -> dict:
    """A relaxation entry, corrected to the design's exact value where the search's grid
    underestimated it (a sharp resonance peak between grid points): never report less."""
    c = entry["constraint"]
    if c not in slack or slack[c] >= -_TOL[c] * 5:
        return entry
    peak = c.endswith("peak_db")
    value = getattr(lim, c) - slack[c] if peak else getattr(lim, c) + slack[c]
    shown = (math.ceil(value * 1000) if peak else math.floor(value * 1000)) / 1000
    return {**entry, "needed": shown, "relaxed_by": round(abs(shown - entry["limit"]), 4),
            "reason": entry["reason"] + "; the design's exact value (the search grid saw less)"}


def constraint_slack(lim: Constraints, vel: dict, pos: dict) -> dict:
    """Slack of each constraint (>= 0 met), from metric dicts (None = infinite margin)."""
    inf = lambda v: math.inf if v is None else v  # noqa: E731
    ratio = (inf(vel["bw_hz"]) / pos["bw_hz"]) if pos["bw_hz"] else math.inf
    return {"vel_peak_db": lim.vel_peak_db - vel["peak_db"],
            "vel_gm_db": inf(vel["gm_db"]) - lim.vel_gm_db,
            "vel_pm_deg": inf(vel["pm_deg"]) - lim.vel_pm_deg,
            "pos_peak_db": lim.pos_peak_db - pos["peak_db"],
            "pos_gm_db": inf(pos["gm_db"]) - lim.pos_gm_db,
            "pos_pm_deg": inf(pos["pm_deg"]) - lim.pos_pm_deg,
            "bw_ratio": ratio - lim.bw_ratio}


def _fine(d: Drive, g: Gains | GainArray) -> tuple[GridMetrics, GridMetrics]:
    """Grid metrics of both loops on a dense grid (population of gains)."""
    w = 2 * math.pi * margins.grid_for(d, g.kvp, fmin_hz=0.2, per_decade=FINE_PER_DECADE)
    Lv = model.velocity_open(d, g, w)
    Tv = Lv / (1 + Lv)
    _, _, tx = model.mechanics(d, 1j * w)
    Lp = np.asarray(g.kpp, float)[..., None] * Tv * tx / (1j * w)
    Lv, Tv = (np.broadcast_to(a, Lp.shape) for a in (Lv, Tv))
    dc = np.broadcast_to(_dc(d, g), Lp.shape[:-1])
    return grid_metrics(Lv, Tv, w, dc), grid_metrics(Lp, Lp / (1 + Lp), w, 1.0)


def _dc(d: Drive, g: Gains | GainArray) -> np.ndarray:
    """|Gv| near ω = 0 (1 with an integral gain; kt·Kvp/(Bm + kt·Kvp) without)."""
    return np.abs(model.velocity_closed(d, g, np.array([1e-5]))[..., 0])


def polish(d: Drive, box: Box, lim: Constraints, g: Gains) -> Gains:
    """The largest Kpp near g.kpp meeting the position constraints on the dense grid.

    The search ranks candidates on a coarse grid (46 points a decade); here 57 Kpp values from
    0.88× to 1.03× are checked on a dense one (400 a decade) at once, and if none holds (a sharp
    mode the coarse grid misjudged) 60 more down to 0.2×; the final design is then evaluated
    exactly.
    """
    for lo, hi, n in ((0.88, 1.03, 57), (0.2, 0.88, 60)):   # the wide range only if needed
        ks = np.clip(float(g.kpp) * np.geomspace(lo, hi, n), *box.kpp)
        vel, pos = _fine(d, GainArray(ks, float(g.kvp), float(g.kvi), filters=box.filters))
        with np.errstate(all="ignore"):
            ok = ((pos.peak_db <= lim.pos_peak_db + _TOL["pos_peak_db"] / 2)
                  & (pos.gm_db >= lim.pos_gm_db - _TOL["pos_gm_db"] / 2)
                  & (pos.pm_deg >= lim.pos_pm_deg - _TOL["pos_pm_deg"] / 2)
                  & (vel.bw_hz / pos.bw_hz >= lim.bw_ratio - _TOL["bw_ratio"] / 2))
        if np.any(ok):
            return g.update(kpp=float(ks[np.nonzero(ok)[0][-1]]))
    return g


def _pick(pop: Population, i: int, box: Box) -> Gains:
    return Gains(kpp=float(pop.kpp[i]), kvp=float(pop.kvp[i]), kvi=float(pop.kvi[i]),
                 filters=box.filters)


def joint(d: Drive, box: Box, lim: Constraints, start=None) -> tuple[Gains | None, int]:
    """Maximise BWpos over (Kvp, Kvi, Kpp) under every constraint; None if infeasible."""
    score = lambda p: _toward(p, _feasible(p), p.pos.bw_hz)  # noqa: E731
    pop, i, n = _zoom(d, box, lim, score, start=start)
    return (_pick(pop, i, box) if score(pop)[i] > FLOOR else None), n


def two_step(d: Drive, box: Box, lim: Constraints, start=None) -> tuple[Gains | None, int]:
    """The paper's method: maximise BWvel under the velocity constraints, then the largest Kpp."""
    vel_c = [c for c in CONSTRAINTS if c.startswith("vel")]
    score = lambda p: _toward(p, _feasible(p, vel_c), p.vel.bw_hz, vel_c)  # noqa: E731
    pop, i, n = _zoom(d, box, lim, score, start=start)
    if not score(pop)[i] > FLOOR:
        return None, n
    return _pick(pop, i, box), n   # Kpp: the largest the position constraints allow (maybe none)


def at_bandwidth(d: Drive, box: Box, lim: Constraints, bw_hz: float) -> tuple[Gains | None, int]:
    """Gains giving exactly ``bw_hz`` with the largest margins (min relative slack of GM and PM
    of both loops), under every constraint."""
    def score(p):
        s = np.minimum.reduce([(p.vel.gm_db - lim.vel_gm_db) / lim.vel_gm_db,
                               (p.vel.pm_deg - lim.vel_pm_deg) / lim.vel_pm_deg,
                               (p.pos.gm_db - lim.pos_gm_db) / lim.pos_gm_db,
                               (p.pos.pm_deg - lim.pos_pm_deg) / lim.pos_pm_deg])
        return _toward(p, ok(p), s, off=np.abs(p.pos.bw_hz / bw_hz - 1))

    def ok(p):
        return _feasible(p) & (np.abs(p.pos.bw_hz / bw_hz - 1) < 2e-3)
    pop, i, n = _zoom(d, box, lim, score, bw_target_hz=bw_hz)
    return (_pick(pop, i, box) if score(pop)[i] > FLOOR else None), n


@dataclass
class AxisTuning:
    """Both methods' results for one axis, the limits they ran under and what was relaxed."""

    designs: dict
    limits: Constraints
    relaxed: list
    evaluations: int
    target: Constraints | None = None      # robust: the limits every case meets (limits: tightened)
    nominal_bw_hz: float | None = None     # robust: the axis's bandwidth designed on the nominal alone

    def best(self, method: str = "auto") -> Design:
        if method != "auto":
            return self.designs[method]
        return max(self.designs.values(), key=lambda x: (x.feasible or bool(self.relaxed)
                                                         and _only_relaxed(x, self.relaxed),
                                                         x.bw_hz))


def _only_relaxed(x: Design, relaxed: list) -> bool:
    names = {r["constraint"] for r in relaxed}
    return all(i["constraint"] in names for i in x.infeasible)


def tune_axis(d: Drive, box: Box, lim: Constraints, methods=("two-step", "joint")) -> AxisTuning:
    """Run the methods on one axis; relax the limits first if nothing meets them."""
    pop0 = first_grid(d, box, lim)
    evals = pop0.kvp.size
    g, n = joint(d, box, lim, start=pop0)
    evals += n
    relaxed: list = []
    run_lim = lim
    if g is None:
        run_lim, relaxed, n = relaxation(d, box, lim)
        pop0 = first_grid(d, box, run_lim)
        g, n2 = joint(d, box, run_lim, start=pop0)
        evals += n + n2 + pop0.kvp.size
    designs = {}
    for m in methods:
        if m == "joint":
            gm = g
        elif m == "two-step":
            gm, n = two_step(d, box, run_lim, start=pop0)
            evals += n
        else:
            raise ValueError(f"unknown method {m!r}")
        if gm is None:
            designs[m] = Design(method=m, gains={}, velocity={}, position={"bw_hz": 0.0},
                                infeasible=[{"constraint": "method", "limit": None,
                                             "needed": None, "relaxed_by": None,
                                             "reason": f"{m} found no design meeting the limits"}],
                                limits=asdict(run_lim))
        else:
            designs[m] = _design(d, run_lim, box, m, polish(d, box, run_lim, gm), relaxed)
    return AxisTuning(designs=designs, limits=run_lim, relaxed=relaxed, evaluations=evals)


@dataclass(frozen=True)
class Candidate:
    """One axis as the synchronisation sees it: its plant, bounds, tuning and current gains."""

    drive: Drive
    box: Box
    tuning: AxisTuning
    before: Gains


@dataclass(frozen=True)
class Synchronised:
    """A sync group's designs at its common bandwidth, and which axis set it."""

    designs: dict
    bw_hz: float
    limited_by: str


def synchronise(members: dict[str, Candidate], method: str = "auto") -> Synchronised:
    """Paper Section 4: the slowest member's best position bandwidth is the group's; every other
    member is redesigned to exactly that bandwidth with the largest margins. A member for which
    the method found nothing keeps its current gains (reported infeasible)."""
    chosen = {a: c.tuning.best(method) for a, c in members.items()}
    bw = min(x.bw_hz for x in chosen.values())
    out = {}
    for a, c in members.items():
        at, design = c.tuning, chosen[a]
        if not design.gains:
            design = _design(c.drive, at.limits, c.box, design.method, c.before,
                             at.relaxed + design.infeasible)
        if design.bw_hz > bw * (1 + 1e-3) and len(members) > 1:
            redo, _ = redesign_at(c.drive, c.box, at.limits, bw, design.method, at.relaxed)
            if redo is not None:
                design = replace(redo, method=f"{design.method}, synchronised")
            else:
                design.infeasible.append({"constraint": "sync", "limit": bw, "needed": None,
                                          "relaxed_by": None,
                                          "reason": f"no gains reach the group bandwidth "
                                                    f"{bw:.3g} Hz exactly; kept {design.bw_hz:.3g} Hz"})
        out[a] = design
    return Synchronised(designs=out, bw_hz=bw, limited_by=min(chosen, key=lambda a: chosen[a].bw_hz))


def redesign_at(d: Drive, box: Box, lim: Constraints, bw_hz: float, method: str,
                relaxed: list) -> tuple[Design | None, int]:
    """The design of an axis brought to the group bandwidth ``bw_hz`` (best margins)."""
    g, n = at_bandwidth(d, box, lim, bw_hz)
    if g is None:
        return None, n
    return _design(d, lim, box, method, match_bandwidth(d, box, g, bw_hz), relaxed), n


def match_bandwidth(d: Drive, box: Box, g: Gains, bw_hz: float) -> Gains:
    """Kpp adjusted so that the position bandwidth equals ``bw_hz`` (interpolated between 61
    dense-grid evaluations from 0.98× to 1.02×; Kvp and Kvi kept)."""
    ks = np.clip(float(g.kpp) * np.geomspace(0.98, 1.02, 61), *box.kpp)
    bw = _fine(d, GainArray(ks, float(g.kvp), float(g.kvi), filters=box.filters))[1].bw_hz
    ok = np.isfinite(bw)
    if np.sum(ok) < 2 or not (bw[ok].min() <= bw_hz <= bw[ok].max()):
        return g
    order = np.argsort(bw[ok])
    k = float(np.exp(np.interp(math.log(bw_hz), np.log(bw[ok][order]), np.log(ks[ok][order]))))
    return g.update(kpp=float(k))
