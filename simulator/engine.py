"""Time-domain simulation of one feed drive under sampled P-PI control, exact ZOH discretisation.

The continuous plant is the one of ``machdr.shared.model`` (two-mass linear axis or rigid rotary
axis) with the first-order current loop as a state. It is discretised exactly at the sample time
Ts; the dead time is a whole number of samples plus a fractional part handled exactly (see
``docs/simulator.md``). The controllers and the sensors run once per sample in a numba loop whose
state is carried between calls, so an excitation can be run block by block.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg
from numba import njit

from machdr.shared.gains import MAX_FILTERS, Gains
from machdr.shared.machine import Axis
from machdr.shared.schedule import GainSchedule   # _loop reads its table() in INTERPOLATED's order

VELOCITY, POSITION = 0, 1          # modes: speed command (position loop open) / position reference
MODES = {"velocity": VELOCITY, "position": POSITION}
OK, FOLLOWING_ERROR, TRAVEL = 0, 1, 2  # status codes of a block
STATUS_TEXT = {FOLLOWING_ERROR: "following error limit exceeded", TRAVEL: "travel limit exceeded"}

# Friction: −Fc·tanh(v/v_eps), v_eps the width of the switch (m/s on the table, rad/s on a rotary
# motor): Coulomb-like above a few v_eps, a steep viscous slope Fc/v_eps below (pre-sliding).
FRICTION_V_EPS = {"linear": 1e-5, "rotary": 1e-4}


@dataclass(frozen=True)
class DiscretePlant:
    """Discrete plant of one axis: z[k+1] = Φ z + Γa u[k-d-1] + Γb u[k-d] + Γf f[k].

    ``u`` is the current command (A), ``f`` the friction force (N, on the table) or torque
    (N·m, on the motor) held over the sample.
    States: linear [θ, θ', x, x', i], rotary [θ, θ', i].
    """

    phi: np.ndarray
    gamma_a: np.ndarray
    gamma_b: np.ndarray
    gamma_f: np.ndarray
    ts_s: float
    delay_samples: int           # d, whole samples of pure delay
    delay_frac_s: float          # fractional part of the pure delay, 0 <= frac < Ts
    r_m_rad: float
    linear: bool
    # position-dependent stiffness (k_at): the same matrices at table positions grid_m (uniform),
    # interpolated linearly in the table's position every sample; None: one plant everywhere
    schedule: "Schedule | None" = None

    @property
    def pos_index(self) -> int:
        """State index of the measured position (x on linear axes: full-closed loop)."""
        return 2 if self.linear else 0

    @property
    def friction_index(self) -> int:
        """State index of the speed the friction acts against (table x' or motor θ')."""
        return 3 if self.linear else 1


@dataclass(frozen=True)
class Sensors:
    """Measurement and friction model of one axis, SI (zeros switch an effect off)."""

    pos_quant: float = 0.0       # m (linear scale) or rad (encoder)
    speed_quant_rad_s: float = 0.0
    pos_noise: float = 0.0       # standard deviation, m or rad
    speed_noise_rad_s: float = 0.0
    current_noise_a: float = 0.0
    friction: float = 0.0        # Coulomb level, N (linear) or N·m (rotary)
    v_eps: float = 1.0           # tanh smoothing speed, m/s or rad/s

    @property
    def noisy(self) -> bool:
        return self.pos_noise > 0 or self.speed_noise_rad_s > 0 or self.current_noise_a > 0


@dataclass
class State:
    """Everything carried from one block to the next (mutated in place by :func:`run`)."""

    z: np.ndarray                # plant state
    ubuf: np.ndarray             # current commands u[k-d-1] .. u[k-1], oldest first
    # [PI integral (A), velocity-mode position reference (m or rad), samples at the current limit]
    ctrl: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # current-setpoint filter states (transposed direct form II, two per section)
    filt: np.ndarray = field(default_factory=lambda: np.zeros((MAX_FILTERS, 2)))
    # feedforward: [started, θ_ref[k-1], (unused), smoothed speed, smoothed acceleration,
    #               speed[k-1], acceleration[k-1]]
    ff: np.ndarray = field(default_factory=lambda: np.zeros(7))


@dataclass(frozen=True)
class DriveLimits:
    """Drive limits: current clamp (A) and the trips checked every sample (inf = none)."""

    current_a: float = math.inf
    following_error: float = math.inf   # m or rad
    travel_lo: float = -math.inf
    travel_hi: float = math.inf


@dataclass
class Block:
    """Measured series of one block, and how it ended."""

    speed_rad_s: np.ndarray
    position: np.ndarray
    current_a: np.ndarray
    following_error: np.ndarray
    n_done: int
    status: int


def continuous(axis: Axis) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """State matrices (A, B_u, B_f) of the axis with the current loop di/dt = ωc (u - i)."""
    p, kt = axis.plant, axis.kt
    wc = 2 * math.pi * axis.current_loop_hz
    if axis.kind == "linear":
        r = axis.r_m_rad
        a = np.zeros((5, 5))
        a[0, 1] = 1.0
        a[1] = [-r * r * p.k / p.jm, -p.bm / p.jm, r * p.k / p.jm, 0.0, kt / p.jm]
        a[2, 3] = 1.0
        a[3] = [p.k * r / p.mt, 0.0, -p.k / p.mt, -p.ct / p.mt, 0.0]
        a[4, 4] = -wc
        bu, bf = np.zeros(5), np.zeros(5)
        bu[4], bf[3] = wc, 1.0 / p.mt
        return a, bu, bf
    a = np.array([[0.0, 1.0, 0.0], [0.0, -p.bm / p.jm, kt / p.jm], [0.0, 0.0, -wc]])
    return a, np.array([0.0, 0.0, wc]), np.array([0.0, 1.0 / p.jm, 0.0])


def zoh(a: np.ndarray, b: np.ndarray, h_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(e^(A h), ∫0^h e^(A σ) dσ B) from one exponential of the augmented matrix."""
    n = a.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n], m[:n, n] = a * h_s, b * h_s
    e = scipy.linalg.expm(m)
    return e[:n, :n], e[:n, n]


def split_delay(delay_s: float, ts_s: float) -> tuple[int, float]:
    """Pure delay delay_s − Ts/2 as (whole samples d, fraction in s); the ZOH supplies Ts/2.

    A delay_s below Ts/2 cannot be represented (the sample-and-hold alone is longer); it is
    clipped to zero pure delay.
    """
    pure = max(delay_s - ts_s / 2, 0.0)
    d = int(math.floor(pure / ts_s + 1e-9))
    frac = pure - d * ts_s
    return d, (frac if frac > 1e-12 * ts_s else 0.0)


@dataclass(frozen=True)
class Schedule:
    """Discretisations of one axis at uniformly spaced table positions (stacked on axis 0)."""

    grid_m: np.ndarray
    phi: np.ndarray
    gamma_a: np.ndarray
    gamma_b: np.ndarray
    gamma_f: np.ndarray


SCHEDULE_POINTS = 65   # over the travel: ±30 % of k changes by < 1 % between neighbours


def stacked(plant: DiscretePlant) -> tuple[np.ndarray, ...]:
    """(grid, Φ, Γa, Γb, Γf) stacked over positions, one position where K is constant."""
    sc = plant.schedule
    if sc is None:
        return (np.zeros(1), plant.phi[None], plant.gamma_a[None], plant.gamma_b[None],
                plant.gamma_f[None])
    return sc.grid_m, sc.phi, sc.gamma_a, sc.gamma_b, sc.gamma_f


def discretise(axis: Axis, ts_s: float) -> DiscretePlant:
    """:func:`discretise_at` the axis's own plant; with ``plant.k_at`` (a linear axis with a
    travel) also at :data:`SCHEDULE_POINTS` positions over the travel, for the schedule."""
    base = discretise_at(axis, ts_s)
    if axis.kind != "linear" or not axis.plant.k_at or not axis.travel_si:
        return base
    grid = np.linspace(*axis.travel_si, SCHEDULE_POINTS)
    at = [discretise_at(axis.at(float(x)), ts_s) for x in grid]
    sched = Schedule(grid_m=grid, **{n: np.stack([getattr(p, n) for p in at])
                                     for n in ("phi", "gamma_a", "gamma_b", "gamma_f")})
    return replace(base, schedule=sched)


def discretise_at(axis: Axis, ts_s: float) -> DiscretePlant:
    """Exact discretisation of the axis at Ts with the delayed, sample-held current command.

    Inside a step the delayed command switches from u[k-d-1] to u[k-d] after ``frac`` seconds,
    so Γb integrates over the last Ts − frac and Γa over the first frac, propagated to the end.
    """
    a, bu, bf = continuous(axis)
    d, frac = split_delay(axis.delay_s, ts_s)
    phi, gamma_f = zoh(a, bf, ts_s)
    phi_late, gamma_b = zoh(a, bu, ts_s - frac)
    _, g_early = zoh(a, bu, frac)
    return DiscretePlant(phi=phi, gamma_a=phi_late @ g_early, gamma_b=gamma_b, gamma_f=gamma_f,
                 ts_s=ts_s, delay_samples=d, delay_frac_s=frac, r_m_rad=axis.r_m_rad,
                 linear=axis.kind == "linear")


def friction_v_eps(axis: Axis, ts_s: float) -> float:
    """Switch width v_eps of −Fc·tanh(v/v_eps): physical, the same at any Fc (the step is
    linearly implicit in the speed, stable for any width; docs/simulator.md)."""
    return FRICTION_V_EPS[axis.kind]


def sensors(axis: Axis, ts_s: float, realism: bool = True) -> Sensors:
    """The measurement/friction model from ``axis.realism``; all off if disabled."""
    rz = axis.realism
    if not (realism and rz.enabled):
        return Sensors()
    enc = 2 * math.pi / rz.encoder_counts_per_rev if rz.encoder_counts_per_rev > 0 else 0.0
    linear = axis.kind == "linear"
    # rotary axes have no scale: the encoder is the position sensor, its noise read as nrad
    return Sensors(pos_quant=rz.scale_resolution_nm * 1e-9 if linear else enc,
                   speed_quant_rad_s=enc / ts_s,
                   pos_noise=rz.position_noise_nm * 1e-9,
                   speed_noise_rad_s=rz.speed_noise_rad_s,
                   current_noise_a=rz.current_noise_a,
                   friction=rz.coulomb_friction,
                   v_eps=friction_v_eps(axis, ts_s))


def limits(axis: Axis) -> DriveLimits:
    """Current clamp and trips from the machine file (None there = no limit)."""
    lim = lambda v: math.inf if v is None else float(v)  # noqa: E731
    travel = axis.travel_si or (-math.inf, math.inf)
    return DriveLimits(current_a=lim(axis.current_limit_a),
                  following_error=lim(axis.max_following_error_si),
                  travel_lo=travel[0], travel_hi=travel[1])


def initial_state(plant: DiscretePlant, position: float = 0.0) -> State:
    """An axis at rest at ``position`` (m or rad; motor angle consistent with the screw)."""
    z = np.zeros(plant.phi.shape[0])
    z[0] = position / plant.r_m_rad
    if plant.linear:
        z[2] = position
    return State(z=z, ubuf=np.zeros(plant.delay_samples + 2))


def noise(rng: np.random.Generator | None, s: Sensors, n: int) -> np.ndarray:
    """Standard-normal-scaled noise rows (position, speed, current) for n samples."""
    out = np.zeros((3, n))
    if rng is not None and s.noisy:
        # drawn sample-major, so the noise sequence does not depend on how a run is blocked
        out[:] = rng.standard_normal((n, 3)).T
        out *= np.array([[s.pos_noise], [s.speed_noise_rad_s], [s.current_noise_a]])
    return out


def biquads(gains: Gains, ts_s: float) -> np.ndarray:
    """The current-setpoint filters as digital sections, rows [b0, b1, b2, a1, a2] (a0 = 1):
    Tustin's transform with the frequency prewarped at each filter's freq_hz, so that a notch's
    centre (and a lowpass's ωn) falls exactly where the continuous filter has it."""
    out = np.zeros((len(gains.filters), 5))
    for j, f in enumerate(gains.filters):
        num, den = f.sections()
        wn = 2 * math.pi * f.freq_hz
        k = wn / math.tan(wn * ts_s / 2)
        b, a = _tustin(num, k), _tustin(den, k)
        out[j] = [b[0] / a[0], b[1] / a[0], b[2] / a[0], a[1] / a[0], a[2] / a[0]]
    return out


def _tustin(c, k: float) -> tuple[float, float, float]:
    """c0 + c1·s + c2·s² with s = k·(1 − z⁻¹)/(1 + z⁻¹), times (1 + z⁻¹)²: coefficients of z⁰..z⁻²."""
    return (c[0] + c[1] * k + c[2] * k * k, 2 * c[0] - 2 * c[2] * k * k,
            c[0] - c[1] * k + c[2] * k * k)


def feedforward(gains: Gains, ts_s: float) -> np.ndarray:
    """[vel_ff, acc_ff, vis_ff, coulomb_ff, a, b]: the smoothing P(s) = 1/(1 + τ·s) by Tustin,
    y[k] = a·y[k−1] + b·(u[k] + u[k−1]), a = (2τ − Ts)/(2τ + Ts), b = Ts/(2τ + Ts) (τ = 0: a = 0,
    b = 1/2 is not "off", so then y = u exactly: a = 0, b = 0 flags it)."""
    tau = float(gains.ff_time_s)
    a, b = ((2 * tau - ts_s) / (2 * tau + ts_s), ts_s / (2 * tau + ts_s)) if tau > 0 else (0.0, 0.0)
    return np.array([gains.vel_ff, gains.acc_ff, gains.vis_ff, gains.coulomb_ff, a, b], float)


def run(plant: DiscretePlant, s: Sensors, gains: Gains, lim: DriveLimits, state: State, mode: str,
        command: np.ndarray, rng: np.random.Generator | None = None,
        lookahead: float | None = None, schedule: GainSchedule | None = None) -> Block:
    """Run ``command`` sample by sample from ``state`` (updated in place).

    Parameters
    ----------
    mode : "velocity" (command = speed command, rad/s, position loop open) or "position"
        (command = absolute position reference, m or rad).
    command : per-sample command, one value per Ts.
    rng : noise source; None gives noise-free measurements.
    lookahead : the position reference of the sample after this block (the feedforward's
        central differences need it; None: the reference stops at the block's last value).
    schedule : settings along the travel: every sample the gains and feedforward gains are
        interpolated at the measured position (the filters and ff_time_s are ``gains``', which
        must be the schedule's common ones); None: ``gains`` everywhere.

    Returns
    -------
    Block with the measured speed (rad/s), position (m or rad), current (A) and following error
    per sample; ``n_done`` < len(command) when a trip (``status``) stopped the block.
    """
    cmd = np.ascontiguousarray(command, dtype=float)
    n = cmd.size
    out = np.zeros((4, n))
    nz = noise(rng, s, n)
    grid, phis, gas, gbs, gfs = stacked(plant)
    sx, stab = schedule.table() if schedule is not None else (np.zeros(0), np.zeros((0, 7)))
    n_done, status = _loop(grid, phis, gas, gbs, gfs, sx, stab,
                           state.z, state.ubuf, state.ctrl, state.filt, state.ff,
                           biquads(gains, plant.ts_s), feedforward(gains, plant.ts_s),
                           MODES[mode], cmd, float(cmd[-1] if lookahead is None or n == 0
                                                  else lookahead), nz, out,
                           plant.ts_s, plant.r_m_rad, plant.pos_index, plant.friction_index,
                           float(gains.kpp), float(gains.kvp), float(gains.kvi),
                           s.pos_quant, s.speed_quant_rad_s, s.friction, s.v_eps,
                           lim.current_a, lim.following_error, lim.travel_lo, lim.travel_hi)
    return Block(speed_rad_s=out[0, :n_done], position=out[1, :n_done],
                 current_a=out[2, :n_done], following_error=out[3, :n_done],
                 n_done=int(n_done), status=int(status))


@njit(cache=True)
def _quant(v, q):
    return v if q <= 0.0 else q * np.round(v / q)


@njit(cache=True)
def _pi(e, integ, kvp, kvi, ts, i_lim, i_ff):
    """PI with backward-Euler integral plus the feedforward current ``i_ff``; clamping
    anti-windup: no integration into saturation."""
    trial = integ + kvi * ts * e
    u = kvp * e + trial + i_ff
    if u > i_lim:
        return i_lim, (integ if e > 0.0 else trial)
    if u < -i_lim:
        return -i_lim, (integ if e < 0.0 else trial)
    return u, trial


@njit(cache=True)
def _loop(grid, phis, gas, gbs, gfs, sx, stab, z, ubuf, ctrl, filt, ffs, bq, ffp, mode, cmd, look, nz, out, ts, r, ipos,
          ifric, kpp, kvp, kvi, q_pos, q_speed, fc, v_eps, i_lim, fe_lim, lo, hi):  # pragma: no cover
    nstate = z.size
    nbuf = ubuf.size
    znew = np.empty(nstate)
    npts = grid.size
    phi, ga, gb, gf = phis[0].copy(), gas[0].copy(), gbs[0].copy(), gfs[0].copy()
    dx = (grid[npts - 1] - grid[0]) / (npts - 1) if npts > 1 else 1.0
    nfilt = bq.shape[0]
    nsch = sx.size
    if nsch > 0:      # scheduled: the gains and feedforward gains are looked up every sample
        ffp = ffp.copy()
        for j in range(4):
            ffp[j] = stab[0, 3 + j]
    has_ff = ffp[0] != 0.0 or ffp[1] != 0.0 or ffp[2] != 0.0 or ffp[3] != 0.0
    for j in range(nsch):
        for c in range(3, 7):
            if stab[j, c] != 0.0:
                has_ff = True
    if mode != 1:
        ffs[0] = 0.0      # the feedforward starts afresh at the next position-mode run
    for k in range(cmd.size):
        # sample: what the drive measures at t = k·Ts, before this step's command acts
        pos_m = _quant(z[ipos] + nz[0, k], q_pos)
        speed_m = _quant(z[1] + nz[1, k], q_speed)
        cur_m = z[nstate - 1] + nz[2, k]
        if nsch > 0:   # linear between the support points around the measured position
            j0, wt = 0, 0.0
            if pos_m >= sx[nsch - 1]:
                j0, wt = nsch - 2, 1.0
            elif pos_m > sx[0]:
                while pos_m >= sx[j0 + 1]:
                    j0 += 1
                wt = (pos_m - sx[j0]) / (sx[j0 + 1] - sx[j0])
            kpp = (1.0 - wt) * stab[j0, 0] + wt * stab[j0 + 1, 0]
            kvp = (1.0 - wt) * stab[j0, 1] + wt * stab[j0 + 1, 1]
            kvi = (1.0 - wt) * stab[j0, 2] + wt * stab[j0 + 1, 2]
            for c in range(4):
                ffp[c] = (1.0 - wt) * stab[j0, 3 + c] + wt * stab[j0 + 1, 3 + c]
        i_ff = 0.0
        if mode == 1:
            ref = cmd[k]
            w_cmd = kpp * (ref - pos_m) / r
            if has_ff:
                th = ref / r
                if ffs[0] == 0.0:
                    ffs[:] = 0.0
                    ffs[0], ffs[1] = 1.0, th
                th_next = (cmd[k + 1] if k + 1 < cmd.size else look) / r
                v = (th_next - ffs[1]) / (2.0 * ts)          # central differences
                acc = (th_next - 2.0 * th + ffs[1]) / (ts * ts)
                ffs[1] = th
                if ffp[5] > 0.0:                             # smoothing P(s), Tustin
                    ffs[3] = ffp[4] * ffs[3] + ffp[5] * (v + ffs[5])
                    ffs[4] = ffp[4] * ffs[4] + ffp[5] * (acc + ffs[6])
                else:
                    ffs[3], ffs[4] = v, acc
                ffs[5], ffs[6] = v, acc
                w_cmd += ffp[0] * ffs[3]
                i_ff = ffp[1] * ffs[4] + ffp[2] * ffs[3]
                if v != 0.0:     # Coulomb current while the reference moves, the way the axis turns
                    i_ff += ffp[3] * np.sign(speed_m)
        else:
            ref = ctrl[1]
            w_cmd = cmd[k]
            ctrl[1] += r * w_cmd * ts
        fe = ref - pos_m
        out[0, k], out[1, k], out[2, k], out[3, k] = speed_m, pos_m, cur_m, fe
        if abs(fe) > fe_lim:
            return k + 1, 1
        if pos_m < lo or pos_m > hi:
            return k + 1, 2
        u, ctrl[0] = _pi(w_cmd - speed_m, ctrl[0], kvp, kvi, ts, i_lim, i_ff)
        if abs(u) >= i_lim:
            ctrl[2] += 1.0
        if nfilt > 0:    # current-setpoint filters in series, then the clamp again
            for j in range(nfilt):
                y = bq[j, 0] * u + filt[j, 0]
                filt[j, 0] = bq[j, 1] * u - bq[j, 3] * y + filt[j, 1]
                filt[j, 1] = bq[j, 2] * u - bq[j, 4] * y
                u = y
            u = min(max(u, -i_lim), i_lim)
        for j in range(nbuf - 1):
            ubuf[j] = ubuf[j + 1]
        ubuf[nbuf - 1] = u
        # delayed command: ubuf[0] = u[k-d-1] (early part of the step), ubuf[1] = u[k-d]
        f = 0.0
        if fc > 0.0:   # linearly implicit in the speed it acts on: stable for any v_eps
            vk = z[ifric]
            th = np.tanh(vk / v_eps)
            slope = -fc / v_eps * (1.0 - th * th)
            vfree = ga[ifric] * ubuf[0] + gb[ifric] * ubuf[1]
            for b in range(nstate):
                vfree += phi[ifric, b] * z[b]
            f = (-fc * th + slope * (vfree - vk)) / (1.0 - slope * gf[ifric])
        if npts > 1:    # K follows the table: the plant between the two grid points around it
            u_pos = min(max((z[ipos] - grid[0]) / dx, 0.0), npts - 1.0)
            j0 = min(int(u_pos), npts - 2)
            wt = u_pos - j0
            for a in range(nstate):
                ga[a] = (1.0 - wt) * gas[j0, a] + wt * gas[j0 + 1, a]
                gb[a] = (1.0 - wt) * gbs[j0, a] + wt * gbs[j0 + 1, a]
                gf[a] = (1.0 - wt) * gfs[j0, a] + wt * gfs[j0 + 1, a]
                for b in range(nstate):
                    phi[a, b] = (1.0 - wt) * phis[j0, a, b] + wt * phis[j0 + 1, a, b]
        for a in range(nstate):
            acc = ga[a] * ubuf[0] + gb[a] * ubuf[1] + gf[a] * f
            for b in range(nstate):
                acc += phi[a, b] * z[b]
            znew[a] = acc
        z[:] = znew
    return cmd.size, 0
