"""Viscous damping and Coulomb friction from a capture's constant-speed segments. Pure.

    fit = steady.fit(recording, run, known)     # -> SteadyFit (Be, Fc, offset, covariance)

At a constant motor speed ω the velocity loop's integrator holds the current that balances the
drag, so over each hold's steady part (``SteadyRun.windows``, after the loop settled)

    kt·i = Be·ω + Fm·sign(ω) + kt·i0

with Be = Bm + Ct·R² (linear axis, motor side; rotary Be = Bm), Fm the Coulomb friction as a
motor torque (R·Fc on a linear axis, Fc in N on the table; Fc itself on a rotary axis) and i0 a
constant current (a weight on a vertical axis, an offset of the current measurement). ω of each
hold is the slope of the measured position over it (a straight-line fit; on a linear axis the
table's, divided by R), not the mean of the measured speed: a speed quantised coarser than its
noise keeps a mean off the true speed by up to half a step, which on a 2^20-count encoder is
0.03 rad/s and biased Fc threefold on the simulated Y axis. i of each hold is its mean current;
its variance from batch means (BATCHES consecutive batches). Weighted least squares over the
holds gives (Be, Fm, i0) and their covariance (docs/identification.md, "Constant speeds").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from machdr.shared.driver import Recording
from machdr.shared.messages import SteadyRun

from .identification import Known
from .sweeps import IdentificationRefused

BATCHES = 10          # batch means per hold window, for the variance of its mean current
MIN_WINDOW = 200      # samples a hold's steady part must have


@dataclass(frozen=True)
class SteadyFit:
    """What the constant-speed segments measured: Be (N·m·s/rad, motor side), Fc (N on the
    table of a linear axis, N·m on a rotary motor), the constant current i0 (A), and the
    covariance of (Be, Fc)."""

    be: float
    fc: float
    offset_a: float
    cov: np.ndarray              # 2 × 2, of (be, fc)
    chi2: float                  # of the weighted fit, with len(speeds) − 3 degrees of freedom
    speeds_rad_s: tuple[float, ...]   # measured per hold
    currents_a: tuple[float, ...]

    @property
    def be_stderr(self) -> float:
        return float(math.sqrt(max(self.cov[0, 0], 0.0)))

    @property
    def fc_stderr(self) -> float:
        return float(math.sqrt(max(self.cov[1, 1], 0.0)))

    def as_dict(self, linear: bool) -> dict:
        return {"be": self.be, "be_stderr": self.be_stderr, "coulomb": self.fc,
                "coulomb_stderr": self.fc_stderr, "offset_a": self.offset_a,
                "unit": "N (table)" if linear else "N·m (motor)", "holds": len(self.speeds_rad_s),
                "chi2": self.chi2}


def fit(rec: Recording, run: SteadyRun, known: Known) -> SteadyFit:
    """Least squares of the holds' mean currents on their speeds; IdentificationRefused if the
    run was aborted, a window is too short, or the speeds cannot tell Be from Fc."""
    if rec.aborted:
        raise IdentificationRefused(f"the constant-speed run was aborted: {rec.reason}")
    fs = rec.sample_rate_hz
    r = known.r if known.linear else 1.0
    pos, cur = np.asarray(rec.position, float), np.asarray(rec.current_a, float)
    rows, y, s, w_meas, i_meas = [], [], [], [], []
    for (a, b), v in zip(run.windows, run.speeds_rad_s):
        if b > pos.size or b - a < MIN_WINDOW:
            raise IdentificationRefused(f"constant-speed hold [{a}, {b}) is shorter than "
                                        f"{MIN_WINDOW} samples or past the recording's end")
        t = np.arange(b - a) / fs
        w = float(np.polyfit(t, pos[a:b], 1)[0]) / r
        seg = cur[a:b]
        m = (seg.size // BATCHES) * BATCHES
        sd = float(np.std(seg[:m].reshape(BATCHES, -1).mean(axis=1), ddof=1)) / math.sqrt(BATCHES)
        rows.append([w, math.copysign(1.0, v), 1.0])
        y.append(known.kt * float(seg.mean()))
        s.append(known.kt * max(sd, 1e-12))
        w_meas.append(w)
        i_meas.append(float(seg.mean()))
    X, y, s = np.array(rows), np.array(y), np.array(s)
    if len({round(abs(v), 12) for v in run.speeds_rad_s}) < 2 or len({row[1] for row in rows}) < 2:
        raise IdentificationRefused("the constant-speed holds need two speeds, each both ways, to "
                                    "tell the damping from the friction")
    Xw, yw = X / s[:, None], y / s
    cov = np.linalg.inv(Xw.T @ Xw)
    p = cov @ Xw.T @ yw
    chi2 = float(np.sum((Xw @ p - yw) ** 2))
    dof = len(y) - 3
    if dof > 0:   # the noise estimate is rough (a few batches): never claim less than the scatter
        cov = cov * max(1.0, chi2 / dof)
    # torque terms (N·m) to the reported quantities: Fc = Fm/R on the table of a linear axis
    scale = np.diag([1.0, 1.0 / r])
    return SteadyFit(be=float(p[0]), fc=float(p[1] / r), offset_a=float(p[2] / known.kt),
                     cov=scale @ cov[:2, :2] @ scale, chi2=chi2,
                     speeds_rad_s=tuple(w_meas), currents_a=tuple(i_meas))
