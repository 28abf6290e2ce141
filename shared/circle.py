"""The circular test (ISO 230-4 style): the commanded circle, the radial deviation of a measured
path, its quadrant glitches, and the same figures from the linear model. Pure numpy, no I/O.

SI inside (m, rad, s); a name ending in ``_um`` is in µm. The circle is run counter-clockwise
through the start point: first axis R(cos ωt − 1), second R sin ωt, centre (−R, 0), ω = v/R for
a feed v. The first axis reverses at 0° and 180°, the second at 90° and 270° (the quadrant
crossings, where Coulomb friction leaves its spike).

Linear model of one axis with tracking response T(jω) = x/x_ref at ω = v/R:

    circle_radial_um = R·| |T| − 1 |·1e6   (radial error if both axes had this response)
    following_um     = R·|1 − T|·1e6       (amplitude of the axis's following error)

Two axes T1, T2 draw x = Re(R·T1·e^(jωt)), y = Im(R·T2·e^(jωt)) about the centre, so

    r² = R²·[ (|T1|² + |T2|²)/2 + Re((T1² − T2²)·e^(2jωt))/2 ]

an ellipse whose radii are R·sqrt((|T1|² + |T2|²)/2 ± |T1² − T2²|/2): R·|T| for identical axes,
R·|T1| and R·|T2| when the two lag by the same phase.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import margins
from .gains import Gains
from .model import Drive
from .model import tracking as model_tracking

QUADRANTS_DEG = (0.0, 90.0, 180.0, 270.0)   # reversal of the first, second, first, second axis
GLITCH_BEFORE_DEG = 10.0                    # a glitch window opens this far before a reversal


# --- the commanded circle -------------------------------------------------------------------

@dataclass(frozen=True)
class CircleTest:
    """A circular test: radius and feed (ISO 230-4 style; the default is the tuner's)."""

    radius_m: float = 0.010
    feed_m_s: float = 0.100          # 6000 mm/min

    @property
    def freq_hz(self) -> float:
        return freq_hz(self.radius_m, self.feed_m_s)

    def summary(self) -> dict[str, float]:
        return {"radius_mm": self.radius_m * 1e3, "feed_mm_min": self.feed_m_s * 6e4,
                "freq_hz": self.freq_hz}


DEFAULT_TEST = CircleTest()   # R 10 mm at 6000 mm/min


def omega_rad_s(radius_m: float, feed_m_s: float) -> float:
    """Angular speed of the path, ω = v/R."""
    if not (radius_m > 0 and math.isfinite(radius_m)):
        raise ValueError(f"the radius must be finite and > 0, got {radius_m}")
    if not (feed_m_s > 0 and math.isfinite(feed_m_s)):
        raise ValueError(f"the feed must be finite and > 0, got {feed_m_s}")
    return feed_m_s / radius_m


def freq_hz(radius_m: float, feed_m_s: float) -> float:
    """Revolutions per second at feed v on radius R: v/(2πR)."""
    return omega_rad_s(radius_m, feed_m_s) / (2 * math.pi)


def centre(radius_m: float) -> np.ndarray:
    """The circle's centre relative to its start point."""
    return np.array([-radius_m, 0.0])


def reference(radius_m: float, freq: float, n: int, fs_hz: float) -> np.ndarray:
    """(n, 2) circle through the start point: [R(cos ωt − 1), R sin ωt], centre (−R, 0)."""
    w = 2 * math.pi * freq * np.arange(n) / fs_hz
    return radius_m * np.column_stack([np.cos(w) - 1.0, np.sin(w)])


# --- the measured circle --------------------------------------------------------------------

def radial_deviation(points: np.ndarray, radius_m: float, about: np.ndarray | None = None
                     ) -> np.ndarray:
    """Signed radial deviation r − R per point, m (outside the circle > 0); ``about`` the centre
    (default :func:`centre`)."""
    c = centre(radius_m) if about is None else np.asarray(about, dtype=float)
    return np.hypot(*(np.asarray(points, dtype=float) - c).T) - radius_m


def polar_angle(points: np.ndarray, radius_m: float) -> np.ndarray:
    """Angle of each point about the centre, rad in [0, 2π), counter-clockwise from the first
    axis."""
    p = np.asarray(points, dtype=float) - centre(radius_m)
    return np.mod(np.arctan2(p[:, 1], p[:, 0]), 2 * math.pi)


@dataclass(frozen=True)
class Glitch:
    """The radial spike at one quadrant crossing: the deviation from the smooth (elliptic)
    shape fitted away from the crossings, its largest excursion after the reversal."""

    axis: str
    reversal_deg: float
    angle_deg: float
    height_um: float

    def as_dict(self) -> dict:
        return {"axis": self.axis, "reversal_deg": self.reversal_deg,
                "angle_deg": self.angle_deg, "height_um": self.height_um}


@dataclass(frozen=True)
class Deviation:
    """Radial deviation of a measured circle over whole revolutions, µm (ISO 230-4 style:
    radial deviation max/min about the nominal centre, their difference the circular
    deviation, here 'roundness')."""

    max_radial_um: float
    min_radial_um: float
    roundness_um: float
    mean_radial_um: float
    glitches: list[Glitch] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"max_radial_um": self.max_radial_um, "min_radial_um": self.min_radial_um,
                "roundness_um": self.roundness_um, "mean_radial_um": self.mean_radial_um,
                "quadrant_glitches": [g.as_dict() for g in self.glitches]}


def _offset(theta: np.ndarray, at_rad: float) -> np.ndarray:
    """theta − at, wrapped to [−π, π)."""
    return np.mod(theta - at_rad + math.pi, 2 * math.pi) - math.pi


def smooth_radius(points: np.ndarray, radius_m: float, fit: np.ndarray | None = None
                  ) -> np.ndarray:
    """Radius of the centred ellipse a·x² + b·xy + c·y² = 1 fitted by least squares to the
    points where ``fit`` is true (default all), at each point's angle, m: the shape two linear
    axes draw at steady state (module docstring), without what friction adds."""
    p = np.asarray(points, dtype=float) - centre(radius_m)
    x, y = p[:, 0], p[:, 1]
    quad = np.column_stack([x * x, x * y, y * y])
    on = np.ones(len(p), dtype=bool) if fit is None else np.asarray(fit, dtype=bool)
    coef = np.linalg.lstsq(quad[on], np.ones(int(on.sum())), rcond=None)[0]
    r2 = np.hypot(x, y) ** 2
    return np.sqrt(r2 / np.maximum(quad @ coef, 1e-300))


def quadrant_glitches(points: np.ndarray, radius_m: float, axes: tuple[str, str],
                      after_deg: float = 30.0) -> list[Glitch]:
    """The spike at each of the four reversals (:data:`QUADRANTS_DEG`) of a counter-clockwise
    circle (points as for :func:`deviation`).

    The smooth part of the path (:func:`smooth_radius`, the ellipse two linear axes draw) is
    fitted to the points outside every window [reversal − GLITCH_BEFORE_DEG, reversal +
    ``after_deg``]; a glitch is the largest excursion of the radius from it in its window
    (signed: > 0 outward), and the angle where it is.
    """
    theta = polar_angle(points, radius_m)
    r = radial_deviation(points, radius_m) + radius_m
    lo, hi = math.radians(GLITCH_BEFORE_DEG), math.radians(after_deg)
    windows = [(q, (d >= -lo) & (d <= hi))
               for q in QUADRANTS_DEG for d in [_offset(theta, math.radians(q))]]
    quiet = ~np.any([w for _, w in windows], axis=0)
    resid = r - smooth_radius(points, radius_m, quiet if quiet.sum() >= 10 else None)
    out = []
    for i, (q, w) in enumerate(windows):
        if not w.any():
            continue
        k = np.flatnonzero(w)[np.argmax(np.abs(resid[w]))]
        out.append(Glitch(axes[i % 2], q, math.degrees(float(theta[k])), 1e6 * float(resid[k])))
    return out


def deviation(points: np.ndarray, radius_m: float, axes: tuple[str, str] = ("X", "Y"),
              glitch_after_deg: float = 30.0) -> Deviation:
    """Radial deviation figures and quadrant glitches of measured points (n, 2), relative to the
    start point of the commanded circle (:func:`reference`), over whole revolutions."""
    dev = radial_deviation(points, radius_m)
    um = 1e6 * dev
    return Deviation(float(um.max()), float(um.min()), float(np.ptp(um)), float(um.mean()),
                     quadrant_glitches(points, radius_m, axes, glitch_after_deg))


# --- the linear model -----------------------------------------------------------------------

def tracking(drive: Drive, gains: Gains, omega_rad_s: np.ndarray) -> np.ndarray:
    """T(jω) = x/x_ref of one axis over ``omega_rad_s``, feedforward and filters included
    (:func:`machdr.shared.model.tracking`; the closed position loop when the feedforward is off)."""
    return np.asarray(model_tracking(drive, gains, np.asarray(omega_rad_s, float)))


def tracking_response(drive: Drive, gains: Gains, omega: float) -> complex:
    """T(jω) of one axis at one frequency (:func:`tracking`)."""
    return complex(tracking(drive, gains, np.array([float(omega)]))[0])


def tracking_figures(drive: Drive, gains: Gains, grid_hz: np.ndarray, radius_m: float,
                     feed_m_s: float) -> dict[str, float | None]:
    """What a servo engineer reads of one axis's tracking: the peak of |T| (dB) and its -3 dB
    bandwidth (Hz, None if none), found on ``grid_hz`` and refined as the loops' are
    (:mod:`machdr.shared.margins`), and :func:`axis_figures` for a circle of ``radius_m`` at
    ``feed_m_s``."""
    w = 2 * math.pi * np.asarray(grid_hz, float)
    fn = lambda x: tracking(drive, gains, x)  # noqa: E731
    T = fn(w)
    dc = fn(np.array([1e-4 * w[0]]))[0]   # 0-d: the rows margins works on are one
    bw = float(margins.bandwidth(fn, w, T, dc)) / (2 * math.pi)
    pk = max(float(margins.peak(fn, w, T)), abs(complex(dc)))
    t = tracking_response(drive, gains, omega_rad_s(radius_m, feed_m_s))
    return {"peak_db": 20 * math.log10(pk), "bw_hz": None if math.isnan(bw) else bw,
            **axis_figures(t, radius_m)}


def axis_figures(t: complex, radius_m: float) -> dict[str, float]:
    """One axis's circle figures from its tracking response T at ω = v/R, µm."""
    return {"circle_radial_um": 1e6 * radius_m * abs(abs(t) - 1.0),
            "following_um": 1e6 * radius_m * abs(1.0 - t)}


def model_radii(t1: complex, t2: complex, radius_m: float) -> tuple[float, float]:
    """(smallest, largest) distance from the centre of the steady-state path, m (closed form)."""
    mean = (abs(t1) ** 2 + abs(t2) ** 2) / 2
    half = abs(t1 * t1 - t2 * t2) / 2
    return radius_m * math.sqrt(max(mean - half, 0.0)), radius_m * math.sqrt(mean + half)


def model_path(t1: complex, t2: complex, radius_m: float, points: int = 721
               ) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state path (x, y) about the centre over one revolution of x_ref = R cos ωt,
    y_ref = R sin ωt."""
    e = np.exp(1j * np.linspace(0, 2 * math.pi, points))
    return radius_m * np.real(t1 * e), radius_m * np.imag(t2 * e)


def model_deviation(t1: complex, t2: complex, radius_m: float) -> dict[str, float]:
    """Radial error of the circle from the linear model, µm: max and min of r − R, their
    difference (roundness) and the mean over the revolution."""
    r_min, r_max = model_radii(t1, t2, radius_m)
    x, y = model_path(t1, t2, radius_m, 3601)
    return {"max_radial_um": 1e6 * (r_max - radius_m), "min_radial_um": 1e6 * (r_min - radius_m),
            "roundness_um": 1e6 * (r_max - r_min),
            "mean_radial_um": 1e6 * float(np.mean(np.hypot(x[:-1], y[:-1]) - radius_m))}


def circle_path(d1: Drive, g1: Gains, d2: Drive, g2: Gains, radius_m: float,
                freq_hz: float, points: int = 721) -> tuple[np.ndarray, np.ndarray, complex, complex]:
    """Steady-state path (x, y) about the centre of a circle x = R cos ωt, y = R sin ωt followed
    by two axes with tracking responses G1, G2 (over one period), and G1, G2 at ω
    (:func:`model_path`)."""
    w = 2 * math.pi * freq_hz
    G1, G2 = tracking_response(d1, g1, w), tracking_response(d2, g2, w)
    x, y = model_path(G1, G2, radius_m, points)
    return x, y, G1, G2


def circle_error(d1: Drive, g1: Gains, d2: Drive, g2: Gains, radius_m: float,
                 freq_hz: float) -> dict:
    """Steady-state radial (contour) error r(t) − R of :func:`circle_path`, and each axis's
    tracking error R·|1 − G|, in µm."""
    x, y, G1, G2 = circle_path(d1, g1, d2, g2, radius_m, freq_hz)
    e = np.hypot(x, y) - radius_m
    track = [axis_figures(g, radius_m)["following_um"] for g in (G1, G2)]
    return {"radial_error_um_mean": float(1e6 * e.mean()),
            "radial_error_um_max_abs": float(1e6 * np.abs(e).max()),
            "tracking_error_um": [float(v) for v in track]}
