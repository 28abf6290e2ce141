"""Two-stage identification of a feed drive from closed-loop FRFs (paper Section 3, improved).

Parametrisation (``docs/identification.md``): the fit works on the identifiable quantities

    Je = Jm + Mt·R²,  Be = Bm + Ct·R²        (motor side, effective: what the velocity loop sees)
    ωn = √(K/Mt),     ζ = Ct / (2·√(K·Mt))    (table mode with the motor locked; linear axes)

With the table mass given (``known_mt``) the absolute Jm, Bm, Mt, Ct, K follow; without it the
coupled model is evaluated in its rigid-motor limit Mt·R² → 0 (motor rigid with Je, Be, table as a
second-order filter K/(Mt s² + Ct s + K)), and only Je, Be, K/Mt, Ct/Mt are reported.

Stage 1 fits (Je, Be) to the velocity loop θ'/ω_cmd with the rigid model, stage 2 fits (ωn, ζ)
to the position loop x/x_ref with stage 1 held, stage 3 refines all parameters on both FRFs at
once. Residuals are complex (log-magnitude and phase: the dead time shows in the phase), weighted
by coherence. Solvers: a bounded least-squares in transformed parameters (default) or the paper's
PSO. Garbage in raises :class:`IdentificationRefused`; it never yields a model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from machdr.shared import margins, model
from machdr.shared.errors import ModelError
from machdr.shared.jsonsafe import plain
from machdr.shared.frf import FRF
from machdr.shared.gains import Gains
from machdr.shared.model import Drive, pi_as_run

from . import pso as popt
from .identification import MU0, Identification, Known
from .sweeps import IdentificationRefused

MU_RANGE = (1e-4, 0.5)  # search range of the fitted Mt·R²/Je when Mt is not given
MU_START = 0.01
MU_TRUST = 0.1        # a fitted Mt is reported when its 1-σ error is below this fraction
COH_MAX = 0.999       # coherence weights are capped here (γ² = 1 would weigh infinitely)
COH_GOOD = 0.5        # a point counts as measured when γ² reaches this
MIN_GOOD_POINTS = 10
REFUSE_FIT_ERROR = 0.1   # weighted RMS of the complex log error (≈ 10 % of |G| or 6° of phase)
PAPER_PSO = dict(particles=35, iterations=4000)


# --- the parametrised model ---------------------------------------------------------------------

@dataclass(frozen=True)
class _Space:
    """The internal parameter vector x, by name, and its box.

    je: ln Je; be: Be/b_scale; fric: Fc/f_scale (Coulomb level, N on the table or N·m on a
    rotary motor); wn, zeta: ln ωn, ln ζ (linear); mu: ln(Mt·R²/Je) (linear, Mt not given).
    """

    known: Known
    names: tuple[str, ...]
    b_scale: float
    f_scale: float
    lo: np.ndarray
    hi: np.ndarray

    def mask(self, *names: str) -> np.ndarray:
        return np.array([n in names for n in self.names])

    def physical(self, x: np.ndarray) -> dict[str, np.ndarray]:
        x = np.atleast_2d(x)
        col = {n: x[:, i] for i, n in enumerate(self.names)}
        out = {"je": np.exp(col["je"]), "be": col["be"] * self.b_scale,
               "fric": col["fric"] * self.f_scale}
        for n in ("wn", "zeta", "mu"):
            if n in col:
                out[n] = np.exp(col[n])
        return out

    def drive(self, x: np.ndarray, rigid: bool = False, dd: "_Data | None" = None) -> Drive:
        """Population Drive for rows of x, parameters of shape (P, 1) or (P, F).

        ``rigid``: the motor alone (stage 1). With ``dd`` the Coulomb friction enters as its
        describing function, an equivalent viscous damping 4·Fc/(π·V) at the velocity amplitude V
        the measurement shows at each frequency (so parameters vary along the frequency axis).
        """
        p, kn = {k: v[:, None] for k, v in self.physical(x).items()}, self.known
        base = dict(kt=kn.kt, r=kn.r, current_loop_hz=kn.current_loop_hz, delay_s=kn.delay_s)
        r, r2 = kn.r, kn.r ** 2
        table = kn.linear and not rigid and "wn" in p
        fric = dd is not None and dd.amplitude > 0 and np.any(p["fric"] > 0)
        if table:
            mt = kn.mt if kn.mt is not None else p.get("mu", MU0) * p["je"] / r2
            ct = 2 * p["zeta"] * p["wn"] * mt
            k = p["wn"] ** 2 * mt
            jm, bm = p["je"] - mt * r2, p["be"] - ct * r2
            if fric:
                if dd.loop == "position":
                    v = dd.omega * np.abs(dd.h) * dd.amplitude
                else:   # table speed = R·motor speed·|K/N|
                    n = mt * (1j * dd.omega) ** 2 + ct * 1j * dd.omega + k
                    v = r * np.abs(dd.h) * dd.amplitude * np.abs(k / n)
                ct = ct + 4 * p["fric"] / (np.pi * np.maximum(v, 1e-12))
            return Drive(kind="linear", jm=jm, bm=bm, mt=mt, ct=ct, k=k, **base)
        bm = p["be"]
        if fric:
            v = np.abs(dd.h) * dd.amplitude * (dd.omega if dd.loop == "position" else 1.0)
            if kn.linear:       # table friction seen on the motor, table rigid: torque R·Fc
                v = v * (1.0 / r if dd.loop == "position" else 1.0)
                bm = bm + 4 * r * p["fric"] / (np.pi * np.maximum(v, 1e-12))
            else:
                bm = bm + 4 * p["fric"] / (np.pi * np.maximum(v, 1e-12))
        return Drive(kind="rotary", jm=p["je"] + 0 * bm, bm=bm, **base)


@dataclass(frozen=True)
class _Data:
    loop: str
    omega: np.ndarray
    h: np.ndarray
    wt: np.ndarray
    coherence: np.ndarray
    amplitude: float      # excitation amplitude (rad/s, or m / rad); 0: friction not modelled
    gains: Gains          # the gains this loop was measured at
    nodes: np.ndarray | None = None    # (F, K) rad/s: where each band's bins lie (FRF.nodes_hz)
    node_w: np.ndarray | None = None   # (F, K): their input-power weights


def _data(loop: str, frf: FRF, amplitude: float, gains: Gains) -> _Data:
    ok = np.isfinite(frf.h) & (np.abs(frf.h) > 0) & (frf.coherence > 0.05)
    coh = np.clip(frf.coherence[ok], 0.0, COH_MAX)
    nodes = None if frf.nodes_hz is None else 2 * math.pi * frf.nodes_hz[ok]
    node_w = None if frf.node_w is None else frf.node_w[ok]
    return _Data(loop, frf.omega_rad_s[ok], frf.h[ok], np.sqrt(coh / (1 - coh)),
                 frf.coherence[ok], float(amplitude or 0.0), gains, nodes, node_w)


def _response(space: _Space, gains: Gains, dd: _Data, x: np.ndarray, rigid=False) -> np.ndarray:
    """Closed-loop model response at the data's frequencies, rows of x → (P, F)."""
    d = space.drive(x, rigid, dd)
    if dd.nodes is None:
        return model.measured(d, dd.gains, dd.loop, dd.omega[:, None])[..., 0]
    # averaged over each band as H1 was (a lightly damped mode narrower than a band is not
    # flattened into extra damping)
    h = model.measured(d, dd.gains, dd.loop, dd.nodes)
    return np.sum(h * dd.node_w, axis=-1)


def _residuals(space: _Space, gains: Gains, data: list[_Data], x: np.ndarray,
               rigid: bool = False) -> np.ndarray:
    """Weighted complex log-ratio residuals, rows of x → (P, 2·N) real."""
    parts = []
    for dd in data:
        with np.errstate(all="ignore"):
            lr = np.log(_response(space, gains, dd, x, rigid) / dd.h) * dd.wt
        parts += [lr.real, lr.imag]
    r = np.concatenate(parts, axis=-1)
    return np.where(np.isfinite(r), r, 1e6)


@dataclass(frozen=True)
class _Prior:
    """What the constant-speed segments say of Be and Fc, as residuals of the fit: r =
    W·(x[idx] − mean) with WᵀW = s²·C⁻¹ (C their covariance in the internal units, s² the FRF
    residuals' variance), so a 1σ departure costs what one FRF residual of 1σ does."""

    idx: np.ndarray
    mean: np.ndarray
    white: np.ndarray

    def residuals(self, X: np.ndarray) -> np.ndarray:
        return (np.atleast_2d(X)[:, self.idx] - self.mean) @ self.white.T


def _prior(space: _Space, gains, data: list[_Data], x: np.ndarray, st) -> _Prior:
    """The segments' (Be, Fc) as a prior at the FRF residuals' scale (Fc only where the fit has
    friction: with it left out, Be alone, from its marginal error)."""
    r = _residuals(space, gains, data, x[None])[0]
    s2 = float(r @ r) / max(r.size - x.size, 1)
    with_fric = space.hi[space.names.index("fric")] > 1e-9
    d = np.array([1.0 / space.b_scale, 1.0 / space.f_scale])
    mean, cov = np.array([st.be, st.fc]) * d, st.cov * np.outer(d, d)
    names = ["be", "fric"] if with_fric else ["be"]
    k = len(names)
    cov = cov[:k, :k] + np.eye(k) * 1e-30
    u = np.linalg.cholesky(cov)
    white = math.sqrt(s2) * np.linalg.inv(u)
    return _Prior(np.array([space.names.index(n) for n in names]), mean[:k], white)


def _all_residuals(space, gains, data, X, rigid=False, prior: _Prior | None = None) -> np.ndarray:
    """The FRF residuals and, with ``prior``, the segments' after them."""
    r = _residuals(space, gains, data, X, rigid)
    return r if prior is None else np.concatenate([r, prior.residuals(X)], axis=-1)


def _cost(space, gains, data, rigid=False):
    return lambda X: np.sum(_residuals(space, gains, data, X, rigid) ** 2, axis=-1)


def _lsq(space, gains, data, x0, free: np.ndarray, rigid=False,
         prior: _Prior | None = None) -> np.ndarray:
    """Bounded least squares over the ``free`` entries of x, the others held at x0 (with
    ``prior``, the constant-speed segments' residuals too)."""
    x0 = np.clip(x0, space.lo, space.hi)
    if not np.any(free):
        return x0

    def fun(z):
        x = x0.copy()
        x[free] = z
        return _all_residuals(space, gains, data, x[None], rigid, prior)[0]

    def jac(z):   # forward differences, all perturbed points in one population call
        h = 1e-7 * np.maximum(1.0, np.abs(z))
        X = np.tile(x0, (z.size + 1, 1))
        X[:, free] = z
        X[1:, np.nonzero(free)[0]] += np.diag(h)
        r = _all_residuals(space, gains, data, X, rigid, prior)
        return ((r[1:] - r[0]) / h[:, None]).T

    lo, hi = space.lo[free], space.hi[free]
    z0 = np.clip(x0[free], lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))
    sol = least_squares(fun, z0, jac=jac, bounds=(lo, hi), method="trf", x_scale="jac",
                        xtol=1e-10, ftol=1e-12, gtol=1e-12, max_nfev=200)
    x = x0.copy()
    x[free] = sol.x
    return x


def _jacobian(fun, x: np.ndarray, lo, hi) -> np.ndarray:
    """Central differences, stepping inwards at a bound."""
    f0 = fun(x)
    jac = np.empty((f0.size, x.size))
    for i in range(x.size):
        h = 1e-6 * max(1.0, abs(x[i]))
        a, b = max(x[i] - h, lo[i]), min(x[i] + h, hi[i])
        xa, xb = x.copy(), x.copy()
        xa[i], xb[i] = a, b
        jac[:, i] = (fun(xb) - fun(xa)) / (b - a)
    return jac


# --- stages ---------------------------------------------------------------------------------------

def _guess_je(known: Known, gains: Gains, vel: FRF | None) -> float:
    """Cheap inertia guess from the velocity loop's -3 dB point: ω_b ≈ kt·Kvp/Je."""
    wb = 2 * math.pi * 50.0
    if vel is not None:
        mag = np.abs(vel.h)
        below = np.nonzero(mag < mag[0] / math.sqrt(2))[0]
        if below.size:
            wb = float(vel.omega_rad_s[below[0]])
    return known.kt * float(gains.kvp) / wb


def _space(known: Known, je0: float, fmax_hz: float, speed_amp: float, friction: bool) -> _Space:
    r2 = known.r ** 2
    je_lo = je0 / 100
    if known.mt is not None:
        je_lo = max(je_lo, 1.001 * known.mt * r2)
    b_scale = je0 * 2 * math.pi * 50.0
    names = ["je", "be", "fric"]
    lo = [math.log(je_lo), 0.0, 0.0]
    hi = [math.log(je0 * 100), 20.0, 5.0 if friction else 1e-12]
    if known.linear:
        names += ["wn", "zeta"]
        lo += [math.log(2 * math.pi * 1.0), math.log(1e-3)]
        hi += [math.log(2 * math.pi * max(fmax_hz, 10.0)), math.log(2.0)]
        if known.mt is None:
            names.append("mu")
            lo.append(math.log(MU_RANGE[0]))
            hi.append(math.log(MU_RANGE[1]))
    f_scale = b_scale * speed_amp / known.r
    return _Space(known, tuple(names), b_scale, f_scale, np.array(lo), np.array(hi))


def _table_grid(space, gains, data, x) -> np.ndarray:
    """Deterministic start for (ωn, ζ): the best point of a log grid, one vectorised call."""
    iw, iz = space.names.index("wn"), space.names.index("zeta")
    wn = np.linspace(space.lo[iw], space.hi[iw], 80)
    ze = np.linspace(math.log(0.01), math.log(0.8), 10)
    W, Z = (a.ravel() for a in np.meshgrid(wn, ze))
    X = np.tile(x, (W.size, 1))
    X[:, iw], X[:, iz] = W, Z
    c = _cost(space, gains, data)(X)
    return X[int(np.argmin(c))]


def fit(known: Known, gains: Gains, frfs: dict[str, FRF], solver: str = "lsq",
        pso_settings: dict | None = None, seed: int = 0,
        amplitudes: dict[str, float] | None = None) -> tuple[_Space, np.ndarray, list[_Data]]:
    """Fit the internal parameter vector; returns (space, x, data used).

    ``amplitudes``: the excitation amplitude per loop; with it the Coulomb friction is fitted
    (describing function), without it friction is left out of the model.
    """
    if solver not in ("lsq", "pso", "pso+lsq"):
        raise ModelError(f"unknown solver {solver!r}", hint="use 'lsq', 'pso' or 'pso+lsq'")
    amps = {lp: float((amplitudes or {}).get(lp) or 0.0) for lp in frfs}
    per_loop = gains if isinstance(gains, dict) else {lp: gains for lp in frfs}
    data = {lp: _data(lp, f, amps[lp], per_loop[lp]) for lp, f in frfs.items()}
    gains = per_loop.get("velocity") or per_loop[next(iter(frfs))]
    fmax = max(float(f.freq_hz.max()) for f in frfs.values())
    je0 = _guess_je(known, gains, frfs.get("velocity"))
    friction = all(a > 0 for a in amps.values())
    speed = amps.get("velocity") or (amps.get("position", 0.0) * 2 * math.pi * 10 / known.r) or 1.0
    space = _space(known, je0, fmax, speed, friction)
    start = {"je": math.log(je0), "be": 0.2, "fric": 0.0, "wn": math.log(2 * math.pi * 100),
             "zeta": math.log(0.1), "mu": math.log(MU_START)}
    x = np.array([start[n] for n in space.names])
    motor, table = space.mask("je", "be", "fric"), space.mask("wn", "zeta")
    opts = dict(PAPER_PSO if solver == "pso" else dict(particles=35, iterations=150, stall=40))
    opts.update(pso_settings or {})

    def swarm(data_, free, rigid=False, seed_=seed):
        def cost(X):
            full = np.tile(x, (X.shape[0], 1))
            full[:, free] = X
            return _cost(space, gains, data_, rigid)(full)
        r = popt.pso(cost, space.lo[free], space.hi[free], seed=seed_, x0=x[free], **opts)
        out = x.copy()
        out[free] = r.x
        return out

    # stage 1: the motor (rigid) on the velocity loop
    stage1 = [data["velocity"]] if "velocity" in data else list(data.values())
    if solver != "lsq":
        x = swarm(stage1, motor, rigid=True)
    if solver != "pso":
        x = _lsq(space, gains, stage1, x, motor, rigid=True)
    # stage 2: the table on the position loop, the motor held
    if known.linear and "position" in data:
        pos = [data["position"]]
        x = swarm(pos, table, seed_=seed + 1) if solver != "lsq" else _table_grid(space, gains, pos, x)
        if solver != "pso":
            x = _lsq(space, gains, pos, x, table)
    # stage 3: everything on every loop measured (the table only if the position loop was)
    everything = list(data.values())
    free = np.ones(len(space.names), bool) if "position" in data else motor
    if solver == "pso":
        x = swarm(everything, free, seed_=seed + 2)
    else:
        x = _lsq(space, gains, everything, x, free)
    return space, x, everything


# --- the result -------------------------------------------------------------------------------------

def _scalar(d: Drive) -> Drive:
    """A one-row population Drive as scalars."""
    f = lambda v: float(np.asarray(v).ravel()[0])  # noqa: E731
    return d.replace(**{k: f(getattr(d, k)) for k in ("jm", "bm", "kt", "r", "current_loop_hz",
                                                        "delay_s", "mt", "ct", "k")})


def _derived(space: _Space, x: np.ndarray) -> dict[str, float]:
    """Physical values of x: effective motor, table groups and, when Mt is given or fitted, the
    absolute Jm, Bm, Mt, Ct, K."""
    p = {k: float(v[0]) for k, v in space.physical(x).items()}
    kn = space.known
    out = {"je": p["je"], "be": p["be"], "fric": p["fric"]}
    if "wn" in p:
        out.update(wn=p["wn"], zeta=p["zeta"], k_mt=p["wn"] ** 2, ct_mt=2 * p["zeta"] * p["wn"])
        r2 = kn.r ** 2
        mt = kn.mt if kn.mt is not None else p["mu"] * p["je"] / r2
        ct = 2 * p["zeta"] * p["wn"] * mt
        out.update(jm=p["je"] - mt * r2, bm=p["be"] - ct * r2, mt=mt, ct=ct, k=p["wn"] ** 2 * mt,
                   mu=mt * r2 / p["je"])
    return out


def _uncertainty(space, gains, data, x, prior: _Prior | None = None
                 ) -> tuple[dict[str, float], np.ndarray]:
    """1-σ standard errors of the derived quantities from the residual Jacobian."""
    fun = lambda z: _all_residuals(space, gains, data, z[None], prior=prior)[0]  # noqa: E731
    jac = _jacobian(fun, x, space.lo, space.hi)
    r = fun(x)
    dof = max(r.size - x.size, 1)
    s2 = float(r @ r) / dof
    cov = np.linalg.pinv(jac.T @ jac) * s2
    names = list(_derived(space, x))
    gj = np.empty((len(names), x.size))
    for i in range(x.size):
        h = 1e-7 * max(1.0, abs(x[i]))
        xa, xb = x.copy(), x.copy()
        xa[i] -= h
        xb[i] += h
        da, db = _derived(space, xa), _derived(space, xb)
        gj[:, i] = [(db[n] - da[n]) / (2 * h) for n in names]
    var = np.einsum("ij,jk,ik->i", gj, cov, gj)
    return {n: float(math.sqrt(max(v, 0.0))) for n, v in zip(names, var)}, cov


def _delay_mismatch_s(space, gains, data, x) -> float:
    """Dead time the phase residual still shows (s): fit arg(G_model/H) ≈ ω·Δτ, weighted."""
    num = den = 0.0
    for dd in data:
        ph = np.angle(_response(space, gains, dd, x[None])[0] / dd.h)
        w2 = dd.wt ** 2
        num += float(np.sum(w2 * dd.omega * ph))
        den += float(np.sum(w2 * dd.omega ** 2))
    return num / den if den > 0 else 0.0


def _check_data(axis: str, frfs: dict[str, FRF]) -> None:
    if not frfs:
        raise IdentificationRefused(f"{axis}: no velocity or position capture to identify from")
    for loop, f in frfs.items():
        if loop not in model.LOOPS:
            raise ModelError(f"unknown loop {loop!r}", hint="use 'velocity' or 'position'")
        if f.h.size == 0 or not np.all(np.isfinite(f.h)):
            raise IdentificationRefused(f"{axis} {loop} loop: the FRF is empty or not finite")
        good = int(np.sum(f.coherence >= COH_GOOD))
        if good < MIN_GOOD_POINTS:
            raise IdentificationRefused(
                f"{axis} {loop} loop: only {good} FRF points have coherence >= {COH_GOOD} "
                "(the response is not explained by the command)")


def identify_axis(axis: str, known: Known, gains: Gains, frfs: dict[str, FRF],
                  solver: str = "lsq", pso_settings: dict | None = None,
                  seed: int = 0, amplitudes: dict[str, float] | None = None,
                  integrator_ts_s: float | None = None, steady=None) -> Identification:
    """Identify one axis from its closed-loop FRFs measured at ``gains``.

    Parameters
    ----------
    known : drive constants (kt, R, current loop, delay) and optionally the table mass.
    gains : the gains the loops were measured at (one set, or one per loop).
    frfs : {"velocity": θ'/ω_cmd, "position": x/x_ref}; either may be missing.
    solver : "lsq" (default), "pso" (the paper's swarm alone) or "pso+lsq".
    amplitudes : excitation amplitude per loop (rad/s, m or rad); given for every loop, the
        Coulomb friction is fitted too (reported as ``friction``), else it is not modelled.
    integrator_ts_s : sample time of a backward-Euler PI integrator (the TNC's, and the
        simulator's): its z/(z−1) acts as Kvi/s plus Kvi·Ts/2 added to Kvp, which the fit then
        uses (without it Je comes out low by Kvi·Ts/(2·Kvp), 0.5 % on mcu5x).
    steady : a :class:`machdr.cloud.steady.SteadyFit` of the capture's constant-speed segments:
        its Be and Fc join the fit as a prior (a last stage on every loop with their residuals
        added), and ``friction["steady"]`` reports them; None: the fit is as without segments.
    """
    _check_data(axis, frfs)
    fit_gains = gains
    if integrator_ts_s:
        per = gains if isinstance(gains, dict) else {lp: gains for lp in frfs}
        fit_gains = {lp: pi_as_run(g, integrator_ts_s) for lp, g in per.items()}
    space, x, data = fit(known, fit_gains, frfs, solver, pso_settings, seed, amplitudes)
    prior, frf_only = None, None
    if steady is not None:
        frf_only = _derived(space, x)
        prior = _prior(space, gains, data, x, steady)
        free = (np.ones(len(space.names), bool) if "position" in frfs
                else space.mask("je", "be", "fric"))
        x = _lsq(space, gains, data, x, free, prior=prior)
    der = _derived(space, x)
    err, _ = _uncertainty(space, gains, data, x, prior)
    d = _scalar(space.drive(x[None]))
    wts = np.concatenate([dd.wt for dd in data])
    r = _residuals(space, gains, data, x[None])[0]
    n = r.size // 2
    fit_error = float(math.sqrt(np.sum(r[:n] ** 2 + r[n:] ** 2) / np.sum(wts ** 2)))
    coh_mean = float(np.mean(np.concatenate([dd.coherence for dd in data])))
    coh_min = float(np.min(np.concatenate([dd.coherence for dd in data])))
    warnings: list[str] = []
    dtau = _delay_mismatch_s(space, gains, data, x)
    if fit_error > REFUSE_FIT_ERROR:
        why = (f"; its phase suggests {1e6 * dtau:+.0f} µs more dead time than delay_s"
               if abs(dtau) > max(0.2 * known.delay_s, 20e-6) else "")
        raise IdentificationRefused(
            f"{axis}: the linear model does not fit the measured FRF (weighted RMS error "
            f"{fit_error:.2f} > {REFUSE_FIT_ERROR}){why}; the response is not linear enough "
            "to identify",
            hint="re-record with a larger amplitude: the excitation may be below the speed "
                 "resolution or dominated by friction")
    one = lambda v: float(np.asarray(v).ravel()[0])  # noqa: E731
    if isinstance(gains, dict):   # metrics at the gains of the position loop's capture
        gains = gains.get("position") or next(iter(gains.values()))
    mets = {lp: margins.loop_metrics(d, gains, lp).as_dict() for lp in model.LOOPS}
    if not (mets["velocity"]["stable"] and mets["position"]["stable"]):
        raise IdentificationRefused(f"{axis}: the identified model is unstable at the capture's "
                                    "gains, which the machine ran stably")
    linear, table = known.linear, "wn" in der and "position" in frfs
    mt_given = known.mt is not None and linear
    # Mt not given: its share μ = Mt·R²/Je is fitted; trusted only when the data pin it down
    mt_fitted = linear and table and not mt_given and err["mu"] < MU_TRUST * der["mu"]
    if table and (mt_given or mt_fitted):
        params = {k: der[k] for k in ("jm", "bm", "mt", "ct", "k")}
        params["bm"] = max(der["bm"], 0.0)   # Be − Ct·R² < 0 is within its error: no motor damping
        stderr = {k: err[k] for k in ("jm", "bm", "mt", "ct", "k")}
        if mt_given:
            stderr["mt"] = 0.0
    else:
        params = {"jm": der["je"], "bm": der["be"]}
        stderr = {"jm": err["je"], "bm": err["be"]}
        if linear:
            params.update(mt=None, ct=None, k=None)
            stderr.update(mt=None, ct=None, k=None)
    groups = {}
    if table:
        groups = {"k_mt": der["k_mt"], "ct_mt": der["ct_mt"], "mass_ratio": der["mu"],
                  "k_mt_stderr": err["k_mt"], "ct_mt_stderr": err["ct_mt"],
                  "mass_ratio_stderr": err["mu"]}
    # warnings --------------------------------------------------------------------------------
    if coh_mean < 0.8:
        warnings.append(f"low coherence: mean γ² = {coh_mean:.2f} over the fitted band")
    width = space.hi - space.lo
    for name, xi, lo, hi, w in zip(space.names, x, space.lo, space.hi, width):
        if (name in ("wn", "zeta") and not table) or name in ("fric", "mu"):
            continue
        if xi - lo < 1e-4 * w or hi - xi < 1e-4 * w:
            phys = {"je": "jm", "be": "bm", "wn": "resonance", "zeta": "damping"}[name]
            side = "lower" if xi - lo < 1e-4 * w else "upper"
            if name == "be" and side == "lower":
                warnings.append("bm is at the lower end of its search range: no viscous damping "
                                "measurable (≈ 0)")
            else:
                warnings.append(f"{phys} is on its {side} search bound (check the data)")
    for name, val in params.items():   # what is reported, with the stderr reported beside it
        s = stderr.get(name)
        if val is None or not s or (name == "mt" and mt_given):
            continue
        if name == "bm" and abs(val) <= 1e-6 * space.b_scale:
            warnings.append(f"bm is zero within ±{s:.3g} N·m·s/rad (1σ)")
        elif s / abs(val) > 0.05:
            warnings.append(f"{name} is poorly identifiable: ±{100 * s / abs(val):.0f} % (1σ)")
    if table:
        for name in ("k_mt", "ct_mt"):
            if err[name] / der[name] > 0.05:
                warnings.append(f"{name.replace('_', '/')} is poorly identifiable: "
                                f"±{100 * err[name] / der[name]:.0f} % (1σ)")
        if der["wn"] / (2 * math.pi) > 0.9 * float(frfs["position"].freq_hz.max()):
            warnings.append("the table resonance lies above the measured band")
        if not (mt_given or mt_fitted):
            warnings.append("table mass not given and not resolved by the data "
                            f"(Mt·R²/Je = {der['mu']:.3g} ± {err['mu']:.2g}): only K/Mt and "
                            "Ct/Mt (resonance_hz, damping_ratio) are identifiable; jm, bm are "
                            "effective values (motor + reflected table), mt, ct, k are null")
        elif mt_fitted:
            warnings.append(f"table mass not given: Mt fitted from the motor/table coupling "
                            f"(Mt·R²/Je = {der['mu']:.3g} ± {err['mu']:.2g}); give --mass-kg "
                            "for K and Ct you can rely on")
        if (mt_given or mt_fitted) and der["bm"] < 0:
            warnings.append(f"bm came out negative ({der['bm']:.3g}): Ct·R² exceeds the effective "
                            "damping; reported as 0 — check the given table mass")
    elif linear:
        warnings.append("no position-loop capture: the table (K, Ct) is not identified")
    if abs(dtau) > max(0.2 * known.delay_s, 20e-6):
        warnings.append(f"the phase suggests {1e6 * dtau:+.0f} µs more dead time than the "
                        f"machine file's delay_s ({1e6 * known.delay_s:.0f} µs)")
    return Identification(
        axis=axis, kind=known.kind, params=params, stderr=stderr,
        effective={"jm": der["je"], "bm": der["be"],
                   "jm_stderr": err["je"], "bm_stderr": err["be"]},
        groups=groups, mt_source=(("given" if mt_given else "fitted" if mt_fitted else "unknown")
                                  if linear else None),
        fit_error=fit_error, coherence_mean=coh_mean, coherence_min=coh_min,
        resonance_hz=der["wn"] / (2 * math.pi) if table else None,
        damping_ratio=der["zeta"] if table else None,
        resonance_hz_stderr=err["wn"] / (2 * math.pi) if table else None,
        damping_ratio_stderr=err["zeta"] if table else None,
        bw_hz=one(mets["position"]["bw_hz"]) if mets["position"]["bw_hz"] is not None else None,
        margins=plain(mets), gains=gains,
        loops=sorted(frfs), solver=solver, warnings=warnings,
        friction=_friction(space, der, err, linear, steady, frf_only))


def _friction(space, der, err, linear, steady, frf_only) -> dict | None:
    """The Coulomb friction reported (the fit's, with the segments' prior where they were run),
    and with segments what they and the FRF alone measured."""
    fitted = space.hi[space.names.index("fric")] > 1e-9
    unit = "N (table)" if linear else "N·m (motor)"
    if steady is None:
        return {"coulomb": der["fric"], "stderr": err["fric"], "unit": unit} if fitted else None
    out = ({"coulomb": der["fric"], "stderr": err["fric"]} if fitted
           else {"coulomb": steady.fc, "stderr": steady.fc_stderr})
    return {**out, "unit": unit, "steady": steady.as_dict(linear),
            "frf": {"be": frf_only["be"], "coulomb": frf_only["fric"]}}
