"""The design cross-checked by python-control (docs/tuning.md, "Verification with
python-control"): both loops rebuilt as transfer functions from the polynomials of docs/model.md,
independently of :mod:`machdr.shared.model`, and their margins, peaks, bandwidths and stability
compared with the engine's."""

from __future__ import annotations

import math

import numpy as np

from machdr.shared import margins
from machdr.shared.gains import Gains
from machdr.shared.model import Drive


def control_loops(d: Drive, g: Gains, pade_order: int = 3):
    """(L_v, L_p) as python-control transfer functions, dead time by a Padé approximant.

    Built from the polynomials of docs/model.md independently of :mod:`machdr.shared.model`,
    with C = Cn/s and A = An/Ad (filters F = Fn/Fd folded in: Cn·Fn, Ad·Fd):
    L_v = Cn·An·N/(s·Ad·Q), L_p = Kpp·K·Cn·An/(s·(s·Ad·Q + Cn·An·N))
    (rotary: N = 1, Q = Jm·s + Bm, K = 1).
    """
    import control as ct
    s = ct.tf("s")
    num, den = ct.pade(float(d.delay_s), pade_order) if d.delay_s > 0 else ([1.0], [1.0])
    poly = lambda c: ct.tf(np.atleast_1d(c), [1.0])  # noqa: E731  (a polynomial as a tf)
    An = float(d.kt) * poly(num)
    Ad = poly(den) * poly([1 / (2 * math.pi * float(d.current_loop_hz)), 1.0])
    Cn = float(g.kvp) * s + float(g.kvi)          # C = Cn / s
    for f in getattr(g, "filters", ()):           # current-setpoint filters: C·F = Cn·Fn/(s·Fd)
        fn, fd = f.sections()
        Cn = Cn * poly(list(reversed(fn)))
        Ad = Ad * poly(list(reversed(fd)))
    jm, bm = float(d.jm), float(d.bm)
    if d.linear:
        mt, c, k, r2 = float(d.mt), float(d.ct), float(d.k), float(d.r) ** 2
        N = mt * s ** 2 + c * s + k
        Q = jm * mt * s ** 3 + (jm * c + bm * mt) * s ** 2 + (jm * k + bm * c + r2 * k * mt) * s \
            + (bm * k + r2 * k * c)
    else:
        N, Q, k = poly(1.0), jm * s + bm, 1.0
    Lv = _ratio(Cn * An * N, s * Ad * Q)
    Lp = _ratio(float(g.kpp) * k * Cn * An, s * (s * Ad * Q + Cn * An * N))
    return Lv, Lp


def _ratio(num, den):
    """num/den of two polynomial tfs as one tf (no spurious common factors)."""
    import control as ct
    n = np.atleast_1d(np.squeeze(num.num[0][0])) / float(np.squeeze(num.den[0][0]))
    d = np.atleast_1d(np.squeeze(den.num[0][0])) / float(np.squeeze(den.den[0][0]))
    return ct.tf(n, d)


def check_with_control(d: Drive, g: Gains, design=None, pade_order: int = 3) -> dict:
    """Margins, peaks, bandwidths and stability of the design by python-control, and whether
    they agree with the engine's (GM 0.1 dB, PM 0.5°, peak 0.05 dB, bandwidth 1 %)."""
    import control as ct
    Lv, Lp = control_loops(d, g, pade_order)
    w = 2 * math.pi * margins.grid_for(d, g.kvp, fmin_hz=0.05, per_decade=800)
    out = {}
    for name, L in (("velocity", Lv), ("position", Lp)):
        T = ct.feedback(L, 1)
        gm, pm = ct.stability_margins(L)[:2]
        mag = np.abs(T(1j * w))
        bw = ct.bandwidth(T)
        out[name] = {"gm_db": 20 * math.log10(gm) if np.isfinite(gm) and gm > 0 else None,
                     "pm_deg": float(pm) if np.isfinite(pm) else None,
                     "peak_db": float(20 * np.log10(mag.max())),
                     "bw_hz": float(bw) / (2 * math.pi) if np.isfinite(bw) else None,
                     "stable": bool(np.all(np.real(ct.poles(T)) < 0))}
    if design is not None:
        tol = {"gm_db": 0.1, "pm_deg": 0.5, "peak_db": 0.05}
        diffs, agree = {}, True
        for lp in ("velocity", "position"):
            ours = getattr(design, lp)
            for k in ("gm_db", "pm_deg", "peak_db", "bw_hz"):
                a, b = ours.get(k), out[lp][k]
                if a is None or b is None:
                    ok = a is None and b is None
                    diffs[f"{lp}.{k}"] = None
                else:
                    diffs[f"{lp}.{k}"] = b - a
                    ok = abs(b - a) <= (tol[k] if k in tol else 0.01 * abs(a))
                agree &= ok
            agree &= out[lp]["stable"] == ours.get("stable")
        out["agree"], out["diff"] = bool(agree), diffs
    return out
