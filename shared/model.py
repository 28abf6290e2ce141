"""Feed-drive model under cascaded P-PI control: analytic frequency responses, vectorised.

Every parameter may be a scalar or an array; arrays broadcast together to a *population* shape P,
and a frequency vector of shape (F,) gives responses of shape P + (F,). So a whole optimiser
population is evaluated in one numpy call. Equations: ``docs/model.md``.

Linear axis (coupled two-mass, full-closed loop)::

    Jm θ'' + Bm θ' + R K (R θ - x) = kt i        Mt x'' + Ct x' + K (x - R θ) = F
    i / i_cmd = 1 / (1 + s/ωc),  dead time e^(-s T) before the current command
    i_cmd = (Kvp + Kvi/s) (ω_cmd - θ'),  ω_cmd = Kpp (x_ref - x) / R

Rotary axis: rigid, Jm θ'' + Bm θ' = kt i, ω_cmd = Kpp (θ_ref - θ).

Current-setpoint filters F(s) (notch, lowpass; ``Gains.filters``) sit between the PI output and
the current loop, so every loop response, margin and pole includes them; the feedforward
(``vel_ff``, ``acc_ff``, ``vis_ff``, smoothed by P(s) = 1/(1 + ff_time_s·s)) changes only the
tracking response :func:`tracking`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from functools import cached_property
from typing import Literal

import numpy as np

from .errors import ModelError
from .gains import GainArray, Gains

Loop = Literal["velocity", "position"]
LOOPS = ("velocity", "position")


@dataclass(frozen=True)
class Drive:
    """Physical parameters of one axis (SI). Table fields are ignored for rotary axes."""

    kind: str
    jm: np.ndarray | float
    bm: np.ndarray | float
    kt: np.ndarray | float
    r: np.ndarray | float = 1.0
    current_loop_hz: np.ndarray | float = 2000.0
    delay_s: np.ndarray | float = 0.0
    mt: np.ndarray | float = 1.0
    ct: np.ndarray | float = 0.0
    k: np.ndarray | float = 1.0

    @property
    def linear(self) -> bool:
        return self.kind == "linear"

    @classmethod
    def from_axis(cls, axis) -> "Drive":
        """From a validated :class:`machdr.shared.machine.Axis`."""
        p = axis.plant
        table = dict(mt=p.mt, ct=p.ct, k=p.k) if axis.kind == "linear" else {}
        return cls(kind=axis.kind, jm=p.jm, bm=p.bm, kt=axis.kt, r=axis.r_m_rad,
                   current_loop_hz=axis.current_loop_hz, delay_s=axis.delay_s, **table)

    def replace(self, **kw) -> "Drive":
        return replace(self, **kw)

    def arrays(self) -> dict[str, np.ndarray]:
        """Numeric fields as arrays with one trailing axis for frequency broadcasting (read-only:
        built once per Drive, which is frozen; the search evaluates one Drive thousands of times)."""
        return self._arrays

    @cached_property
    def _arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for f in fields(self):
            if f.name != "kind":
                a = np.array(getattr(self, f.name), dtype=float)[..., None]
                a.flags.writeable = False
                out[f.name] = a
        return out


def pi_as_run(g: Gains, ts_s: float) -> Gains:
    """The continuous PI that a backward-Euler integrator at sample time ``ts_s`` (the TNC's and
    the simulator's) acts as: z/(z−1) is Kvi/s plus Kvi·Ts/2 added to Kvp."""
    return g.update(kvp=float(g.kvp) + float(g.kvi) * ts_s / 2) if ts_s else g


def _s(omega_rad_s) -> np.ndarray:
    return 1j * np.asarray(omega_rad_s, dtype=float)


def mechanics(d: Drive, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, Q, Tx) with motor speed / torque = N/Q and load position / motor angle = R·Tx.

    Linear: N = Mt s² + Ct s + K, Q = D/s where D is the two-mass determinant (its rigid-body
    root s = 0 removed analytically, which avoids cancellation at low frequency), Tx = K/N.
    Rotary: N = 1, Q = Jm s + Bm, Tx = 1.
    """
    p = d.arrays()
    jm, bm = p["jm"], p["bm"]
    if not d.linear:
        return np.ones_like(s * jm), jm * s + bm, np.ones_like(s * jm)
    mt, ct, k, r = p["mt"], p["ct"], p["k"], p["r"]
    n = mt * s**2 + ct * s + k
    q = (jm * mt * s**3 + (jm * ct + bm * mt) * s**2
         + (jm * k + bm * ct + r**2 * k * mt) * s + (bm * k + r**2 * k * ct))
    return n, q, k / n


def actuator(d: Drive, s: np.ndarray) -> np.ndarray:
    """Torque per speed-controller output: kt · current loop · dead time, N·m/A."""
    p = d.arrays()
    wc = 2 * math.pi * p["current_loop_hz"]
    return p["kt"] * np.exp(-s * p["delay_s"]) / (1 + s / wc)


def pi(g: Gains | GainArray, s: np.ndarray) -> np.ndarray:
    """PI speed controller Kvp + Kvi/s, A/(rad/s)."""
    _, kvp, kvi = g.arrays()
    return kvp + kvi / s


def setpoint_filter(g: Gains | GainArray, s: np.ndarray) -> np.ndarray | None:
    """F(s), the product of the current-setpoint filters between the PI and the current loop;
    None when there are none (then nothing is multiplied: the responses stay bit for bit)."""
    filters = getattr(g, "filters", ())
    if not filters:
        return None
    out = np.ones_like(s)
    for f in filters:
        num, den = f.sections()
        out = out * (num[0] + s * (num[1] + s * num[2])) / (den[0] + s * (den[1] + s * den[2]))
    return out


def _drive_path(d: Drive, g: Gains | GainArray, s: np.ndarray) -> np.ndarray:
    """Motor speed per PI output θ'/i_pre = F·A·N/Q, rad/s per A."""
    n, q, _ = mechanics(d, s)
    f = setpoint_filter(g, s)
    a = actuator(d, s) if f is None else f * actuator(d, s)
    return a * n / q


def velocity_open(d: Drive, g: Gains | GainArray, omega_rad_s) -> np.ndarray:
    """Open velocity loop L_v(jω) = C·F·A·N/Q (dimensionless)."""
    s = _s(omega_rad_s)
    n, q, _ = mechanics(d, s)
    f = setpoint_filter(g, s)
    if f is None:
        return pi(g, s) * actuator(d, s) * n / q
    return pi(g, s) * f * actuator(d, s) * n / q


def velocity_closed(d: Drive, g: Gains | GainArray, omega_rad_s) -> np.ndarray:
    """Closed velocity loop θ'/ω_cmd (position loop open)."""
    lv = velocity_open(d, g, omega_rad_s)
    return lv / (1 + lv)


def position_open(d: Drive, g: Gains | GainArray, omega_rad_s) -> np.ndarray:
    """Open position loop L_p(jω) = Kpp·Gv·Tx/s; R cancels (ω_cmd = Kpp·e/R)."""
    s = _s(omega_rad_s)
    n, q, tx = mechanics(d, s)
    f = setpoint_filter(g, s)
    lv = pi(g, s) * actuator(d, s) * n / q if f is None else pi(g, s) * f * actuator(d, s) * n / q
    kpp = g.arrays()[0]
    return kpp * lv / (1 + lv) * tx / s


def position_closed(d: Drive, g: Gains | GainArray, omega_rad_s) -> np.ndarray:
    """Closed position loop x/x_ref (θ/θ_ref for rotary axes)."""
    lp = position_open(d, g, omega_rad_s)
    return lp / (1 + lp)


def ff_smoothing(g: Gains | GainArray, s: np.ndarray) -> np.ndarray:
    """P(s) = 1/(1 + ff_time_s·s), the feedforward's smoothing (ff_time_s = 0: 1)."""
    return 1 / (1 + np.asarray(g.ff_time_s, float)[..., None] * s)


def tracking(d: Drive, g: Gains | GainArray, omega_rad_s) -> np.ndarray:
    """Tracking response T(jω) = x/x_ref (θ/θ_ref on rotary axes) with the feedforward::

        T = [L_p + Tx·P·G_v·(vel_ff + (acc_ff·s + vis_ff)/C)] / (1 + L_p)

    (``docs/model.md``). With every feedforward setting 0 this is :func:`position_closed`.
    The Coulomb feedforward is nonlinear (sign of the reference speed): time domain only.
    """
    lp = position_open(d, g, omega_rad_s)
    if all(not np.any(np.asarray(getattr(g, n), float)) for n in ("vel_ff", "acc_ff", "vis_ff")):
        return lp / (1 + lp)     # the feedback loop alone, exactly position_closed
    s = _s(omega_rad_s)
    _, _, tx = mechanics(d, s)
    c = pi(g, s)
    h = _drive_path(d, g, s)
    ff = (np.asarray(g.vel_ff, float)[..., None] * c + np.asarray(g.acc_ff, float)[..., None] * s
          + np.asarray(g.vis_ff, float)[..., None])
    return (lp + tx * ff_smoothing(g, s) * h * ff / (1 + c * h)) / (1 + lp)


def measured(d: Drive, g: Gains | GainArray, loop: str, omega_rad_s) -> np.ndarray:
    """What a capture of ``loop`` measures: the closed velocity loop θ'/ω_cmd (the drive runs no
    feedforward in velocity mode), or the tracking response x/x_ref of the position loop, which
    is :func:`position_closed` exactly when the feedforward is off."""
    if loop not in LOOPS:
        raise ModelError(f"unknown loop {loop!r}", hint="use 'velocity' or 'position'")
    if loop == "velocity":
        return velocity_closed(d, g, omega_rad_s)
    return tracking(d, g, omega_rad_s)


def response(d: Drive, g: Gains | GainArray, loop: str, closed: bool, omega_rad_s) -> np.ndarray:
    """The named loop's frequency response."""
    if loop not in LOOPS:
        raise ModelError(f"unknown loop {loop!r}", hint="use 'velocity' or 'position'")
    table = {("velocity", False): velocity_open, ("velocity", True): velocity_closed,
             ("position", False): position_open, ("position", True): position_closed}
    return table[(loop, bool(closed))](d, g, omega_rad_s)


# --- characteristic polynomials, for stability (dead time by a Padé approximant) -------------

def pade(delay_s, order: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Padé approximant of e^(-sT) as ascending coefficient arrays (num, den), shape P + (m+1,)."""
    t = np.asarray(delay_s, dtype=float)[..., None]
    k = np.arange(order + 1)
    c = np.array([math.factorial(2 * order - i) * math.factorial(order)
                  / (math.factorial(2 * order) * math.factorial(i) * math.factorial(order - i))
                  for i in k])
    den = c * t**k
    return den * (-1.0) ** k, den


def polymul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Product of ascending-coefficient polynomials, batched over leading axes."""
    shape = np.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    out = np.zeros(shape + (a.shape[-1] + b.shape[-1] - 1,))
    for j in range(b.shape[-1]):
        out[..., j:j + a.shape[-1]] += a * b[..., j:j + 1]
    return out


def polyadd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    n = max(a.shape[-1], b.shape[-1])
    pad = lambda x: np.concatenate(  # noqa: E731
        [x, np.zeros(x.shape[:-1] + (n - x.shape[-1],))], axis=-1)
    return pad(a) + pad(b)


def _mech_poly(d: Drive) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = {k: v[..., 0] for k, v in d.arrays().items()}
    jm, bm = p["jm"], p["bm"]
    if not d.linear:
        one = np.ones_like(jm)
        return one[..., None], np.stack([bm + 0 * jm, jm], -1), one[..., None]
    mt, ct, k, r = np.broadcast_arrays(p["mt"], p["ct"], p["k"], p["r"])
    jm, bm = np.broadcast_arrays(jm, bm)
    n = np.stack([k, ct, mt], -1)
    q = np.stack([bm * k + r**2 * k * ct, jm * k + bm * ct + r**2 * k * mt,
                  jm * ct + bm * mt, jm * mt], -1)
    return n, q, k[..., None]


def char_poly(d: Drive, g: Gains | GainArray, loop: str, pade_order: int = 3) -> np.ndarray:
    """Closed-loop characteristic polynomial (ascending), batched over the population.

    velocity: c_den·(1 + s/ωc)·pd·Q + kt·c_num·pn·N;  position: s·(velocity) + Kpp·kt·c_num·pn·Kx,
    with C·F = c_num/c_den (F the current-setpoint filters, :func:`filter_poly`). For Kvi = 0
    the PI is written as Kvp(s+1)/(s+1) so that every row keeps
    the same degree (adds a stable root at -1 rad/s).
    """
    n, q, kx = _mech_poly(d)
    p = {k: v[..., 0] for k, v in d.arrays().items()}
    kpp, kvp, kvi = (np.asarray(v, float) for v in (g.kpp, g.kvp, g.kvi))
    kvp, kvi = np.broadcast_arrays(kvp, kvi)
    integ = kvi > 0
    c_num = np.where(integ[..., None], np.stack([kvi, kvp], -1), np.stack([kvp, kvp], -1))
    c_den = np.where(integ[..., None], np.stack([0 * kvp, 1 + 0 * kvp], -1),
                     np.stack([1 + 0 * kvp, 1 + 0 * kvp], -1))
    wc = 2 * math.pi * p["current_loop_hz"]
    lag = np.stack([np.ones_like(wc), 1 / wc], -1)
    pn, pd = pade(p["delay_s"], pade_order)
    kt = p["kt"][..., None]
    f_num, f_den = filter_poly(g)
    if f_num is not None:     # F = f_num/f_den in series with the PI
        c_num, c_den = polymul(c_num, f_num), polymul(c_den, f_den)
    vel = polyadd(polymul(polymul(polymul(c_den, lag), pd), q), kt * polymul(polymul(c_num, pn), n))
    if loop == "velocity":
        return vel
    s1 = np.array([0.0, 1.0])
    extra = np.asarray(kpp, float)[..., None] * kt * polymul(polymul(c_num, pn), kx)
    return polyadd(polymul(s1, vel), extra)


def filter_poly(g: Gains | GainArray) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(num, den) of F(s) as ascending coefficients (each filter an exact second-order factor,
    normalised to unit DC gain), or (None, None) without filters."""
    filters = getattr(g, "filters", ())
    if not filters:
        return None, None
    num, den = np.ones(1), np.ones(1)
    for f in filters:
        a, b = f.sections()
        num, den = polymul(num, np.asarray(a, float)), polymul(den, np.asarray(b, float))
    return num, den


def poles(d: Drive, g: Gains | GainArray, loop: str, pade_order: int = 3) -> np.ndarray:
    """Closed-loop poles (rad/s), batched; the dead time enters through a Padé approximant."""
    delay = np.asarray(d.delay_s, float)
    if not np.any(delay > 0):
        pade_order = 0
    else:  # a zero delay in a mixed population would drop the degree of some rows
        d = d.replace(delay_s=np.maximum(delay, 1e-6))
    c = char_poly(d, g, loop, pade_order)
    c = c / c[..., -1:]
    m = c.shape[-1] - 1
    comp = np.zeros(c.shape[:-1] + (m, m))
    comp[..., 1:, :-1] = np.eye(m - 1)
    comp[..., :, -1] = -c[..., :-1]
    return np.linalg.eigvals(comp)


def stable(d: Drive, g: Gains | GainArray, loop: str) -> np.ndarray:
    """True where every closed-loop pole has a negative real part."""
    return np.all(poles(d, g, loop).real < 0, axis=-1)
